"""The package's layout: layers that point one way, no import cycle, few imports deferred.

Read from the source (no module is imported): every ``import`` of a quadstep module, at
module level or inside a function (but not under ``if TYPE_CHECKING``), is an edge of the
package's import graph.
"""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "quadstep"

LAYERS = (
    "model",
    "viz",
    "evolve.strategies",
    "evolve.curriculum",
    "config",
    "engines",
    "evolve",
    "runs",
    "studies",
    "perf",
    "cli",
)
"""Each layer imports only those before it (and the base modules at the package's top): the
model (pure functions of an episode), its plots and video, the GA's strategies (pure
functions of a population), the config that gathers their sections, the engines that run
the model, the compiled generation, runs, studies, benchmarks, command lines."""
BASE = ("constants", "errors", "atomic", "versions", "devices", "distributed", "trace_cache", "_mjx")
ENTRY_POINTS = ("train", "evaluate", "bench", "reproduce", "sweep", "__init__")
"""``python -m quadstep.X`` entry points and the lazy public face: they import the command
lines and the API (``quadstep.cli``, every layer) on demand."""

DEFERRED_MAX = 20


def _module(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[str, bool, int]]:
    """(module imported, inside a function, line) for every quadstep import of a file."""
    tree = ast.parse(path.read_text())
    found: list[tuple[str, bool, int]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and getattr(child.test, "id", None) == "TYPE_CHECKING":
                continue
            inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if (
                isinstance(child, ast.ImportFrom)
                and child.level == 0
                and (child.module or "").startswith("quadstep")
            ):
                for alias in child.names:  # "from quadstep.runs import lifecycle" imports a module
                    sub = f"{child.module}.{alias.name}"
                    target = (
                        sub
                        if (PACKAGE.parent / sub.replace(".", "/")).with_suffix(".py").exists()
                        else child.module
                    )
                    found.append((target, inner, child.lineno))
            elif isinstance(child, ast.Import):
                found.extend(
                    (a.name, inner, child.lineno) for a in child.names if a.name.startswith("quadstep")
                )
            visit(child, inner)

    visit(tree, False)
    return found


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        name = _module(path)
        graph[name] = {m for m, _, _ in _imports(path) if m != name and m != "quadstep"}
    return graph


def test_no_import_cycle():
    """No module needs, at import or at run time, a module that needs it back."""
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in graph:
                continue
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(nxt) :] + [nxt]))
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if len(parts) < 2 or parts[1] in BASE or (parts[1] in ENTRY_POINTS and len(parts) == 2):
        return None
    for i, layer in enumerate(LAYERS):  # the most specific first: evolve.strategies before evolve
        if ".".join(parts[1:]).startswith(layer) and "." in layer:
            return i
    return LAYERS.index(parts[1]) if parts[1] in LAYERS else None


def test_layers_point_one_way():
    """The model, then engines and evolution, then runs, then studies and command lines: no
    module imports one of a later layer (``runs`` never imports ``studies``, the model never
    imports ``viz``, nothing below the command lines imports them)."""
    bad = []
    for module, targets in _graph().items():
        mine = _layer(module)
        if mine is None:
            continue
        for t in targets:
            theirs = _layer(t)
            if theirs is not None and theirs > mine:
                bad.append(f"{module} imports {t}")
    assert not bad, bad


def test_few_imports_are_deferred_and_each_says_why():
    """quadstep's own modules are imported inside a function only where jax (or evosax, whose
    import starts JAX's backends) must not load yet, and each such line says so."""
    deferred = set()
    for path in PACKAGE.rglob("*.py"):
        lines = path.read_text().splitlines()
        for module, inner, line in _imports(path):
            if inner:
                block = "\n".join(lines[max(0, line - 3) : line + 1])
                assert "#" in block, f"{path.name}:{line} imports {module} in a function without saying why"
                deferred.add(f"{path.relative_to(PACKAGE)}:{line}")
    assert len(deferred) <= DEFERRED_MAX, sorted(deferred)


def test_no_module_reaches_into_anothers_private_names():
    """``from quadstep.x import _name`` and ``x._name`` of an imported quadstep module are for
    the module's own use (a private module, such as ``engines._mjdata``, its package's)."""
    bad = []
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text())
        modules = set()  # the names this file binds to quadstep modules
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("quadstep"):
                for a in node.names:
                    sub = f"{node.module}.{a.name}".replace(".", "/")
                    if (PACKAGE.parent / sub).with_suffix(".py").exists() or (PACKAGE.parent / sub).is_dir():
                        modules.add(a.asname or a.name)
                    elif a.name.startswith("_") and not a.name.startswith("__"):
                        bad.append(f"{_module(path)} imports {node.module}.{a.name}")
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in modules
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
            ):
                bad.append(f"{_module(path)} reads {node.value.id}.{node.attr}")
    assert not bad, sorted(set(bad))
