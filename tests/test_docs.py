"""The docs stay true: every module, file, CLI flag and config key they name exists, no doc
names a path outside the repository, and the README's two commands and its API block work
as written.

Read from the text (cheap): README.md, DEVELOPERS.md, docs/*.md, experiments/README.md,
docs/data/README.md and the package's docstrings and comments.  docs/log/ is dated history,
kept as written: only the outside-path rule applies there.
"""

import ast
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

from quadstep import config

ROOT = Path(__file__).resolve().parent.parent
REFERENCE_DOCS = sorted(
    [
        ROOT / "README.md",
        ROOT / "DEVELOPERS.md",
        ROOT / "experiments" / "README.md",
        ROOT / "docs" / "data" / "README.md",
        *(ROOT / "docs").glob("*.md"),
    ]
)
LOG_DOCS = sorted((ROOT / "docs" / "log").glob("*.md"))
SOURCES = sorted([*(ROOT / "quadstep").rglob("*.py"), *(ROOT / "experiments").glob("*.py")])

TOP_DIRS = ("quadstep", "experiments", "tests", "docs", "notebooks", "assets", ".ci")
EXTERNAL_FLAGS = {
    # uv, pytest and jupyter options the docs show beside ours
    "--frozen", "--extra", "--with", "--quiet", "--durations", "--lf", "--follow",
    "--xla_force_host_platform_device_count",
}  # fmt: skip
FILE_SUFFIXES = {"py", "md", "json", "npz", "png", "mp4", "gif", "csv", "xml", "txt", "ipynb", "sh"}
NOT_KEYS = {"world.model"}
"""Dotted names in the sources that look like config keys and are not: a World's MjModel."""
DEFAULT = config.default_config()
SECTIONS = tuple(f.name for f in __import__("dataclasses").fields(config.Config))


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def _docstrings_and_comments(path: Path) -> str:
    """A source file's docstrings and comments: its prose (code may name what docs must not)."""
    text = path.read_text()
    parts = [m.group(0) for m in re.finditer(r"#[^\n]*", text)]
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                parts.append(doc)
    return "\n".join(parts)


def _texts(with_sources: bool = True) -> list[tuple[str, str]]:
    out = [(_rel(p), p.read_text()) for p in REFERENCE_DOCS]
    if with_sources:
        out += [(_rel(p), _docstrings_and_comments(p)) for p in SOURCES]
    return out


def _module_exists(dotted: str) -> bool:
    """Whether ``quadstep.a.b.c`` names a module, or a top-level name of the longest module
    prefix (read from its source: nothing is imported)."""
    parts = dotted.split(".")
    for n in range(len(parts), 0, -1):
        name = ".".join(parts[:n])
        spec = importlib.util.find_spec(name) if n == 1 else None
        path = ROOT.joinpath(*parts[:n])
        file = path.with_suffix(".py") if not path.is_dir() else path / "__init__.py"
        if not file.exists() and not (n == 1 and spec):
            continue
        rest = parts[n:]
        if not rest:
            return True
        tree = ast.parse(file.read_text())
        names = set()
        for node in tree.body:
            if isinstance(node, ast.FunctionDef | ast.ClassDef | ast.AsyncFunctionDef):
                names.add(node.name)
            elif isinstance(node, ast.Assign | ast.AnnAssign):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                names |= {t.id for t in targets if isinstance(t, ast.Name)}
            elif isinstance(node, ast.ImportFrom | ast.Import):
                names |= {(a.asname or a.name).split(".")[0] for a in node.names}
        if file.name == "__init__.py":
            names |= set(re.findall(r'"(\w+)"', file.read_text()))  # the lazy face's names
        return rest[0] in names
    return False


def _flags() -> set[str]:
    """Every option any of our command lines or experiments declares (read from the source)."""
    flags = {"--help"}
    for path in [*(ROOT / "quadstep" / "cli").glob("*.py"), *(ROOT / "experiments").glob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument"):
                continue
            names = [
                a.value for a in node.args if isinstance(a, ast.Constant) and str(a.value).startswith("--")
            ]
            flags |= set(names)
            action = next((k.value for k in node.keywords if k.arg == "action"), None)
            if getattr(action, "attr", "") == "BooleanOptionalAction":
                flags |= {"--no-" + n[2:] for n in names}
    return flags


def test_every_module_and_name_the_docs_give_exists():
    wrong = []
    for where, text in _texts():
        for m in re.finditer(r"(?<![\w/])quadstep(?:\.[A-Za-z_]\w*)+", text):
            name = m.group(0)
            if name.split(".")[-1].isupper() and len(name.split(".")) == 2:
                continue  # a placeholder: python -m quadstep.NAME
            if not _module_exists(name):
                wrong.append(f"{where}: {name}")
    assert not wrong, "names that do not exist:\n" + "\n".join(sorted(set(wrong)))


def test_every_repository_path_the_docs_give_exists():
    wrong = []
    pattern = r"(?<![\w./-])((?:{})/[\w./*-]*\w)".format("|".join(re.escape(d) for d in TOP_DIRS))
    for where, text in _texts():
        base = (ROOT / where).parent
        for m in re.finditer(pattern, text):
            path = m.group(1)
            if re.search(r"--(out|export|json|figure)[ =]$", text[max(0, m.start() - 12) : m.start()]):
                continue  # what a command will write
            if "*" in path or "<" in path or path.endswith(("seed", "_")):
                continue  # a pattern or a prefix (docs/data/strategies_*, .../seed<N>)
            if not ((ROOT / path).exists() or (base / path).exists()):
                wrong.append(f"{where}: {path}")
        if where.endswith(".md"):  # relative markdown links
            for link in re.findall(r"\]\((?![a-z]+:)([^)#\s]+)", text):
                if not (base / link).exists():
                    wrong.append(f"{where}: link {link}")
    assert not wrong, "paths that do not exist:\n" + "\n".join(sorted(set(wrong)))


def test_every_flag_the_docs_give_is_an_option_of_ours():
    known = _flags() | EXTERNAL_FLAGS
    wrong = []
    for where, text in _texts(with_sources=False):
        for flag in re.findall(r"(?<![\w-])--[a-z][a-z0-9_-]*", text):
            if flag not in known:
                wrong.append(f"{where}: {flag}")
    assert not wrong, "flags no command line has:\n" + "\n".join(sorted(set(wrong)))


def test_every_config_key_the_docs_give_exists():
    valid = set(config.keys())
    pattern = r"(?<![\w./-])({})\.([a-z_][a-z0-9_]*)".format("|".join(SECTIONS))
    wrong = []
    for where, text in _texts():
        for m in re.finditer(pattern, text):
            if m.group(2) in FILE_SUFFIXES:
                continue
            if f"{m.group(1)}.{m.group(2)}" in valid or m.group(0) in NOT_KEYS:
                continue
            if hasattr(getattr(DEFAULT, m.group(1)), m.group(2)):
                continue  # a section's method or property (ann.n_genes, rollout.check)
            if where.endswith(".py") and any(
                _module_exists(f"{_rel(mod)[:-3].replace('/', '.')}.{m.group(2)}")
                for mod in (ROOT / "quadstep").rglob(f"{m.group(1)}.py")
            ):
                continue  # a module's function (rollout.run_keys), not a config key
            else:
                wrong.append(f"{where}: {m.group(0)}")
    assert not wrong, "config keys that do not exist:\n" + "\n".join(sorted(set(wrong)))


@pytest.mark.parametrize("path", [*REFERENCE_DOCS, *LOG_DOCS], ids=_rel)
def test_no_doc_names_a_path_outside_the_repository(path):
    text = path.read_text()
    outside = re.findall(r"(?<![\w.~])/(?:tmp|work|home|root|mnt|scratch|shared)/\S*", text)
    for up in re.findall(r"(?<![\w./])(?:\.\./)+[\w./-]*", text):  # relative: must stay inside
        if not (path.parent / up).resolve().is_relative_to(ROOT):
            outside.append(up)
    assert not outside, f"{_rel(path)} names paths outside the repository: {outside}"


@pytest.mark.parametrize("path", REFERENCE_DOCS, ids=_rel)
def test_reference_docs_do_not_talk_about_how_the_work_was_organised(path):
    words = re.findall(r"\b(?:issues? \d+|tickets?|queued)\b", path.read_text(), re.IGNORECASE)
    assert not words, f"{_rel(path)}: {words}"


def _readme_block(heading: str, lang: str) -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split(heading, 1)[1]
    return section.split(f"```{lang}\n", 1)[1].split("```", 1)[0]


def test_the_readmes_two_commands_are_the_makefiles_train_and_test():
    block = _readme_block("## Set-up", "bash")
    commands = [line.split("#")[0].strip() for line in block.splitlines() if line.strip()]
    assert commands == ["make train", "make test"], commands
    for target, expected in (("train", "python -m quadstep.train --seed 3"), ("test", "pytest")):
        p = subprocess.run(
            ["make", "-n", target, "ARGS=--seed 3" if target == "train" else "ARGS="],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert p.returncode == 0, p.stderr
        assert expected in p.stdout, p.stdout


def test_make_trains_command_runs_a_tiny_run_and_a_resume_keeps_its_flags(tiny_run, tmp_path):
    """``make train`` runs ``python -m quadstep.train``: tiny_run is that command on the tiny
    run's arguments (rc 0).  A resume keeps the --no-video and --no-plots its run began with
    (read from the command run.json recorded)."""
    import json
    import shutil

    from quadstep.cli import train

    assert "quadstep.train" in json.loads((tiny_run[0] / "run.json").read_text())["argv"]
    out = tmp_path / "r"
    shutil.copytree(tiny_run[0], out)
    meta = json.loads((out / "run.json").read_text())
    meta["argv"] = [*meta["argv"], "--no-video", "--no-plots"]  # as if it began without them
    (out / "run.json").write_text(json.dumps(meta))
    for name in ("summary.json", "best.mp4", "fitness.png", "path.png"):
        (out / name).unlink()
    assert train.main(["--resume", str(out), "-q"]) == 0  # the finished run finishes again
    assert (out / "summary.json").exists()
    assert not (out / "best.mp4").exists() and not (out / "fitness.png").exists()


def test_the_readmes_api_block_runs_as_written_on_a_tiny_config(tmp_path, monkeypatch):
    """The README's Python block, with its config line swapped for the tiny config."""
    from conftest import TINY

    block = _readme_block("## Python API", "python")
    lines = block.splitlines()
    cfg_lines = [i for i, line in enumerate(lines) if line.startswith("cfg = ")]
    assert len(cfg_lines) == 1, "the API block sets cfg on one line"
    tiny = {"ga.population": 8, "ga.generations": 3, **TINY}
    lines[cfg_lines[0]] = f"cfg = qs.default_config().replace(**{tiny!r})"
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile("\n".join(lines), "README.md", "exec"), namespace)  # noqa: S102
    run = namespace["run"]
    assert (tmp_path / "runs" / "demo" / "summary.json").exists()
    assert run.best_genome.shape == (400,)
    assert sys.modules.get("quadstep") is namespace["qs"]
