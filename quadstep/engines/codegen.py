"""A JAX function of a few small arrays, written out as one numba function.

The native engine runs the model's control step inside MuJoCo's threads, where no JAX
call can happen.  Rather than a second, hand-written copy of the equations, ``generate``
traces the one JAX source (in float64) and writes its jaxpr out as the Python source of
a numba function in which every array element is a scalar local: no array is allocated,
and the equations a change edits are the ones every engine runs.

    kernel = generate(fn, [8, 3], name="step")   # fn(a (8,), b (3,)) -> (out (5,),)
    kernel.source    # "def step(c, a0, a1, o0): ..." (c: the lifted constants)
    kernel.consts    # float64 (n,): the constants the source reads from c
    module = load(write(module_source([kernel]), kernel_dir()))   # module.step(kernel.consts, a, b, out)

The function's arguments and results are flat float64 buffers; what they hold (bools,
step indices) is converted inside ``fn`` with ``astype``.  Float constants (but exact
zeros) are read from the argument ``c`` instead of being written into the source, so the
source depends on the model's structure, not on its numbers: a new step height or gain
reuses the compiled kernel (numba's cache is keyed by the source).

Each primitive keeps its JAX meaning (float64 IEEE arithmetic, NaN-propagating max and
min, select); transcendental functions are the C library's, so results agree with JAX's
float64 to a few ulps (``tests/test_codegen.py``).  Structural primitives (reshape,
slice, gather with constant indices, concatenate, ...) move elements and emit no code:
they are run by JAX itself on arrays of element ids.  A sum of products skips a constant
zero factor (exact for finite values).  Primitives outside ``ELEMENTWISE``,
``STRUCTURAL`` and the few below raise ``NotImplementedError`` naming them.
"""

from __future__ import annotations

import fcntl
import hashlib
import importlib.util
import math
import re
import sys
import types
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numba
import numpy as np
from jax.extend import core as jcore

from quadstep import atomic, devices

PRELUDE = """\
import math

import numba
import numpy as np

_OPTS = dict(cache=True, error_model="numpy", nogil=True)


@numba.njit(**_OPTS)
def _max(a, b):  # XLA's: NaN wins, and +0 over -0
    if a > b or a != a:
        return a
    if b > a or b != b:
        return b
    return b if math.copysign(1.0, a) < 0.0 else a


@numba.njit(**_OPTS)
def _min(a, b):  # XLA's: NaN wins, and -0 over +0
    if a < b or a != a:
        return a
    if b < a or b != b:
        return b
    return b if math.copysign(1.0, a) > 0.0 else a


@numba.njit(**_OPTS)
def _where(p, a, b):
    return a if p else b


@numba.njit(**_OPTS)
def _sign(a):
    return 1.0 if a > 0 else (-1.0 if a < 0 else a)


@numba.njit(**_OPTS)
def _logistic(a):
    return 1.0 / (1.0 + math.exp(-a))


@numba.njit(**_OPTS)
def _float(b):
    return 1.0 if b else 0.0


@numba.njit(**_OPTS)
def _idiv(a, b):
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b > 0) else -q


@numba.njit(**_OPTS)
def _irem(a, b):
    return a - b * _idiv(a, b)
"""
"""The helpers every generated module starts with (numba jits them; LLVM inlines them)."""


class Kernel(NamedTuple):
    """A generated function: ``source`` defines ``name(c, a0, ..., o0, ...)`` (inputs then
    outputs, flat float64 buffers; an output in ``inplace`` is its input's buffer and not a
    parameter of its own); ``consts`` (float64 (n,)) is what ``c`` must hold."""

    name: str
    source: str
    consts: np.ndarray
    in_sizes: tuple[int, ...]
    out_sizes: tuple[int, ...]


class _Emitter:
    """The source lines of one function, and its lifted constants."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.consts: list[float] = []
        self.n = 0

    def new(self, expr: str) -> str:
        name = f"t{self.n}"
        self.n += 1
        self.lines.append(f"    {name} = {expr}")
        return name

    def text(self, x: Any) -> str:
        """An element as source: a local or buffer read (a str), or a constant (a Python scalar)."""
        if isinstance(x, str):
            return x
        if isinstance(x, bool):
            return "True" if x else "False"
        if isinstance(x, int):
            return str(x)
        if x == 0.0 and math.copysign(1.0, x) > 0:
            return "0.0"
        self.consts.append(float(x))
        return f"c[{len(self.consts) - 1}]"


def _const(x: Any) -> bool:
    return not isinstance(x, str)


def _scalar(value: Any, dtype: np.dtype) -> Any:
    """A constant element as the Python scalar of its jaxpr dtype."""
    if dtype == np.bool_:
        return bool(value)
    if np.issubdtype(dtype, np.integer):
        return int(value)
    return float(value)


def _elements(value: Any) -> np.ndarray:
    """A constant array as an object array of Python scalars."""
    a = np.asarray(value)
    out = np.empty(a.shape, object)
    for idx in np.ndindex(a.shape):
        out[idx] = _scalar(a[idx], a.dtype)
    return out


def _binary(fmt: str) -> Callable[..., str]:
    return lambda e, a, b: fmt.format(e.text(a), e.text(b))


def _unary(fmt: str) -> Callable[..., str]:
    return lambda e, a: fmt.format(e.text(a))


ELEMENTWISE: dict[str, Callable[..., str]] = {
    "add": _binary("({} + {})"),
    "sub": _binary("({} - {})"),
    "mul": _binary("({} * {})"),
    "div": _binary("({} / {})"),
    "max": _binary("_max({}, {})"),
    "min": _binary("_min({}, {})"),
    "pow": _binary("({} ** {})"),
    "atan2": _binary("math.atan2({}, {})"),
    "lt": _binary("({} < {})"),
    "gt": _binary("({} > {})"),
    "le": _binary("({} <= {})"),
    "ge": _binary("({} >= {})"),
    "eq": _binary("({} == {})"),
    "ne": _binary("({} != {})"),
    "and": _binary("({} & {})"),
    "or": _binary("({} | {})"),
    "xor": _binary("({} ^ {})"),
    "neg": _unary("(-{})"),
    "abs": _unary("abs({})"),
    "sign": _unary("_sign({})"),
    "square": lambda e, a: f"({e.text(a)} * {e.text(a)})",
    "sqrt": _unary("math.sqrt({})"),
    "exp": _unary("math.exp({})"),
    "log": _unary("math.log({})"),
    "tanh": _unary("math.tanh({})"),
    "sin": _unary("math.sin({})"),
    "cos": _unary("math.cos({})"),
    "logistic": _unary("_logistic({})"),
    "rem": _binary("math.fmod({}, {})"),
    "is_finite": _unary("math.isfinite({})"),
    "floor": _unary("np.floor({})"),
    "ceil": _unary("np.ceil({})"),
}
"""Primitive -> the source of one element of its result."""

_INTEGER = {"div": "_idiv({}, {})", "rem": "_irem({}, {})", "sign": "(({0} > 0) - ({0} < 0))"}
"""Integer forms of primitives whose float source would give a float (C's truncation)."""

_EXACT: dict[str, Callable[..., Any]] = {
    "add": np.add,
    "sub": np.subtract,
    "mul": np.multiply,
    "div": np.divide,
    "neg": np.negative,
    "abs": np.abs,
    "max": np.maximum,
    "min": np.minimum,
    "lt": np.less,
    "gt": np.greater,
    "le": np.less_equal,
    "ge": np.greater_equal,
    "eq": np.equal,
    "ne": np.not_equal,
    "and": np.logical_and,
    "or": np.logical_or,
    "not": np.logical_not,
    "square": lambda a: a * a,
}
"""Primitives folded where every input is a constant: IEEE-exact, so folding them gives
what the compiled code would."""

STRUCTURAL = frozenset({
    "reshape", "squeeze", "expand_dims", "broadcast_in_dim", "slice", "concatenate", "gather",
    "transpose", "rev", "copy", "copy_p", "split", "pad", "stack", "unstack",
})  # fmt: skip
"""Primitives that only move elements (run by JAX on arrays of element ids)."""

_CALLS = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
          "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr"}  # fmt: skip
"""Primitives that call a sub-jaxpr (inlined), and the parameter that holds it."""

_REDUCE = {"reduce_sum": "add", "reduce_max": "max", "reduce_min": "min", "reduce_and": "and",
           "reduce_or": "or"}  # fmt: skip
"""Reductions, and the binary primitive that folds their elements in order."""


def _apply(e: _Emitter, prim: str, args: list[np.ndarray], dtype: np.dtype) -> np.ndarray:
    """An elementwise primitive over (broadcast) object arrays."""
    arrs = np.broadcast_arrays(*[np.asarray(a, object) for a in args])
    out = np.empty(arrs[0].shape, object)
    for idx in np.ndindex(out.shape):
        xs = [a[idx] for a in arrs]
        if all(_const(x) for x in xs) and prim in _EXACT:
            with np.errstate(all="ignore"):
                out[idx] = _scalar(_EXACT[prim](*xs), dtype)
        elif prim == "not":
            out[idx] = e.new(f"(not {e.text(xs[0])})" if dtype == np.bool_ else f"(~{e.text(xs[0])})")
        elif prim in _INTEGER and np.issubdtype(dtype, np.integer):
            out[idx] = e.new(_INTEGER[prim].format(*map(e.text, xs)))
        else:
            out[idx] = e.new(ELEMENTWISE[prim](e, *xs))
    return out


def _structural(eqn: Any, args: list[np.ndarray]) -> list[np.ndarray]:
    """Run a structural primitive with JAX on element ids; gather's and dynamic indices must be
    constants (they are taken as the indices themselves)."""
    ids, flat, base = [], [], 0
    index_operand = {"gather": 1}.get(eqn.primitive.name)
    for j, a in enumerate(args):
        a = np.asarray(a, object)
        if j == index_operand:
            if not all(_const(x) for x in a.reshape(-1)):
                raise NotImplementedError("gather with indices computed at run time")
            ids.append(jnp.asarray(np.asarray(a.tolist(), dtype=eqn.invars[j].aval.dtype)))
            continue
        ids.append(jnp.asarray(np.arange(base, base + a.size, dtype=np.int32).reshape(a.shape)))
        base += a.size
        flat.extend(a.reshape(-1).tolist())
    params = dict(eqn.params)
    if eqn.primitive.name == "gather":
        params["fill_value"] = None
    outs = eqn.primitive.bind(*ids, **params)
    outs = outs if eqn.primitive.multiple_results else [outs]
    result = []
    for o in outs:
        o = np.asarray(o)
        r = np.empty(o.shape, object)
        for idx in np.ndindex(o.shape):
            r[idx] = flat[int(o[idx])]
        result.append(r)
    return result


def _dot(e: _Emitter, eqn: Any, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """dot_general: each output element the sum, in order, of its products (zero factors skipped)."""
    (ca, cb), (ba, bb) = eqn.params["dimension_numbers"]
    dtype = eqn.outvars[0].aval.dtype
    a, b = np.asarray(a, object), np.asarray(b, object)
    fa = [d for d in range(a.ndim) if d not in ca and d not in ba]
    fb = [d for d in range(b.ndim) if d not in cb and d not in bb]
    nb = int(np.prod([a.shape[d] for d in ba], dtype=int))
    k = int(np.prod([a.shape[d] for d in ca], dtype=int))
    aa = np.transpose(a, [*ba, *fa, *ca]).reshape(nb, -1, k)
    bb_ = np.transpose(b, [*bb, *cb, *fb]).reshape(nb, k, -1)
    out = np.empty((nb, aa.shape[1], bb_.shape[2]), object)
    for n, i, j in np.ndindex(out.shape):
        terms = []
        for x, y in zip(aa[n, i], bb_[n, :, j], strict=True):
            if (_const(x) and x == 0) or (_const(y) and y == 0):
                continue
            if _const(x) and _const(y):
                terms.append(_scalar(x * y, dtype))
            elif _const(x) and x == 1:
                terms.append(y)
            elif _const(y) and y == 1:
                terms.append(x)
            else:
                terms.append(f"{e.text(x)} * {e.text(y)}")
        acc: Any = 0.0 if not terms else terms[0]
        if isinstance(acc, str) and " " in acc:  # a product: materialised, elements are atomic
            acc = e.new(acc)
        for t in terms[1:]:
            acc = e.new(f"{e.text(acc)} + {e.text(t)}")
        out[n, i, j] = acc
    shape = [a.shape[d] for d in ba] + [a.shape[d] for d in fa] + [b.shape[d] for d in fb]
    return out.reshape(shape)


def _reduce(e: _Emitter, eqn: Any, a: np.ndarray) -> np.ndarray:
    prim, axes = _REDUCE[eqn.primitive.name], tuple(eqn.params["axes"])
    a = np.asarray(a, object)
    keep = [d for d in range(a.ndim) if d not in axes]
    a = np.transpose(a, keep + list(axes)).reshape([a.shape[d] for d in keep] + [-1])
    out = np.empty(a.shape[:-1], object)
    dtype = eqn.outvars[0].aval.dtype
    for idx in np.ndindex(out.shape):
        acc = a[idx][0]
        for x in a[idx][1:]:
            acc = _apply(e, prim, [np.array(acc, object), np.array(x, object)], dtype).item()
        out[idx] = acc
    return out


def _convert(e: _Emitter, a: np.ndarray, dtype: np.dtype, source: np.dtype) -> np.ndarray:
    a = np.asarray(a, object)
    out = np.empty(a.shape, object)
    for idx in np.ndindex(a.shape):
        x = a[idx]
        if _const(x):
            out[idx] = _scalar(np.asarray(x).astype(dtype), dtype)
        elif dtype == np.bool_:
            out[idx] = e.new(f"({x} != 0)")
        elif np.issubdtype(dtype, np.integer):
            out[idx] = e.new(f"int({x})")
        elif source == np.bool_:
            out[idx] = e.new(f"_float({x})")
        else:
            out[idx] = e.new(f"float({x})")
    return out


def _select(e: _Emitter, args: list[np.ndarray]) -> np.ndarray:
    which, *cases = np.broadcast_arrays(*[np.asarray(a, object) for a in args])
    if len(cases) != 2:
        raise NotImplementedError("select_n of more than two cases")
    out = np.empty(which.shape, object)
    for idx in np.ndindex(out.shape):
        p, no, yes = which[idx], cases[0][idx], cases[1][idx]
        if _const(p):
            out[idx] = yes if p else no
        elif _const(no) and _const(yes) and no == yes and type(no) is type(yes):
            out[idx] = no
        else:
            out[idx] = e.new(f"_where({p}, {e.text(yes)}, {e.text(no)})")
    return out


def _run(e: _Emitter, jaxpr: Any, consts: Sequence[Any], args: list[np.ndarray]) -> list[np.ndarray]:
    """Emit ``jaxpr``'s equations; returns its outputs as object arrays of elements."""
    env: dict[Any, np.ndarray] = {}

    def read(v: Any) -> np.ndarray:
        if isinstance(v, jcore.Literal):
            return _elements(v.val)
        return env[v]

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        env[v] = _elements(c)
    for v, a in zip(jaxpr.invars, args, strict=True):
        env[v] = a
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        dtype = eqn.outvars[0].aval.dtype if eqn.outvars else None
        if name in _CALLS:
            sub = eqn.params[_CALLS[name]]
            outs = _run(e, sub.jaxpr, sub.consts, ins)
        elif name in STRUCTURAL:
            outs = _structural(eqn, ins)
        elif name == "convert_element_type":
            outs = [_convert(e, ins[0], np.dtype(eqn.params["new_dtype"]), eqn.invars[0].aval.dtype)]
        elif name == "select_n":
            outs = [_select(e, ins)]
        elif name == "clamp":
            lo, x, hi = ins
            outs = [_apply(e, "min", [_apply(e, "max", [x, lo], dtype), hi], dtype)]
        elif name == "integer_pow":
            y = eqn.params["y"]
            if y < 1:
                raise NotImplementedError(f"integer_pow with y={y}")
            acc = ins[0]
            for _ in range(y - 1):
                acc = _apply(e, "mul", [acc, ins[0]], dtype)
            outs = [acc]
        elif name == "dot_general":
            outs = [_dot(e, eqn, *ins)]
        elif name in _REDUCE:
            outs = [_reduce(e, eqn, ins[0])]
        elif name == "iota":
            outs = [_elements(eqn.primitive.bind(**eqn.params))]
        elif name in ELEMENTWISE or name == "not":
            outs = [_apply(e, name, ins, dtype)]
        else:
            raise NotImplementedError(
                f"the native kernel generator does not support JAX's {name!r} (write the model's "
                f"step with the primitives of quadstep.engines.codegen, or add {name!r} there)"
            )
        for v, o in zip(eqn.outvars, outs, strict=True):
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


_TEMP = re.compile(r"\bt\d+\b")


def _live(lines: list[str]) -> list[str]:
    """The lines a write needs: a temporary no later line reads is dropped (an element of an
    array that nothing uses, a flag unpacked and never read), so numba compiles less."""
    needed: set[str] = set()
    kept = []
    for line in reversed(lines):
        target, expr = line.strip().split(" = ", 1)
        if _TEMP.fullmatch(target) and target not in needed:
            continue
        needed.update(_TEMP.findall(expr))
        kept.append(line)
    return kept[::-1]


def generate(
    fn: Callable[..., Sequence[jax.Array]],
    in_sizes: Sequence[int],
    *,
    name: str,
    inplace: dict[int, int] | None = None,
) -> Kernel:
    """The numba source of ``fn`` (traced once, in float64).

    Args:
      fn: a function of len(in_sizes) flat float64 arrays returning a tuple of flat
        float64 arrays (the outputs).
      in_sizes: each input's length.
      name: the generated function's name.
      inplace: output index -> input index: that output is written into the input's own
        buffer (the input is read whole before anything is written); elements that come
        out as they went in are not written.
    """
    inplace = inplace or {}
    with jax.enable_x64(True):
        closed = jax.make_jaxpr(fn)(*[jnp.zeros(n, jnp.float64) for n in in_sizes])
    e = _Emitter()
    args = [np.array([f"a{j}[{i}]" for i in range(n)], object) for j, n in enumerate(in_sizes)]
    for v in closed.jaxpr.invars:
        if v.aval.dtype != np.float64 or v.aval.ndim != 1:
            raise ValueError(f"generate: inputs are flat float64 buffers, not {v.aval}")
    outs = _run(e, closed.jaxpr, closed.consts, args)
    params = [f"a{j}" for j in range(len(in_sizes))]
    writes, out_sizes = [], []
    for k, out in enumerate(outs):
        if closed.jaxpr.outvars[k].aval.dtype != np.float64 or closed.jaxpr.outvars[k].aval.ndim != 1:
            raise ValueError(
                f"generate: outputs are flat float64 buffers, not {closed.jaxpr.outvars[k].aval}"
            )
        out = np.asarray(out, object).reshape(-1)
        out_sizes.append(out.size)
        buf = f"a{inplace[k]}" if k in inplace else f"o{k}"
        if k not in inplace:
            params.append(buf)
        writes += [(buf, i, x) for i, x in enumerate(out) if not (k in inplace and x == f"{buf}[{i}]")]
    # every read of a buffer that is written happens before the first write
    written = {buf for buf, _, _ in writes}
    writes = [
        (b, i, e.new(x) if isinstance(x, str) and x.split("[")[0] in written else x) for b, i, x in writes
    ]
    e.lines += [f"    {b}[{i}] = {e.text(x)}" for b, i, x in writes]
    lines = _live(e.lines)
    body = "\n".join(lines) if lines else "    pass"
    # the signature makes numba compile at import (into its cache), every buffer a float64[::1]
    sig = f"void({', '.join(['float64[::1]'] * (len(params) + 1))})"
    source = f'@numba.njit("{sig}", **_OPTS)\ndef {name}(c, {", ".join(params)}):\n{body}\n'
    return Kernel(name, source, np.array(e.consts, np.float64), tuple(in_sizes), tuple(out_sizes))


def module_source(kernels: Sequence[Kernel], extra: str = "", cache: bool = True) -> str:
    """One module's source: the prelude, each kernel, then ``extra`` (more numba code);
    ``cache``: numba keeps what it compiles beside the module's file (``write``)."""
    header = "# Generated by quadstep.engines.codegen from the model's JAX source: do not edit.\n"
    prelude = PRELUDE if cache else PRELUDE.replace("cache=True", "cache=False")
    return header + prelude + "".join(f"\n\n{k.source}" for k in kernels) + (f"\n\n{extra}" if extra else "")


def kernel_dir() -> Path | None:
    """Where generated modules are kept, and numba's cache of them beside each: ``numba/`` in
    the compilation cache's directory.  None where there is none (``cache_dir=''``) or it
    cannot be written: the modules are then compiled in memory (``load_source``)."""
    if devices.compilation_cache_off():
        return None
    base = jax.config.jax_compilation_cache_dir or devices.default_cache_dir()
    d = Path(base) / "numba"
    try:
        d.mkdir(parents=True, exist_ok=True)
        atomic.check_can_write(d)
    except OSError:
        return None
    return d


def _digest(source: str) -> str:
    return hashlib.sha256(f"{source}\n{numba.__version__}".encode()).hexdigest()[:20]


def write(source: str, directory: Path) -> Path:
    """A module's source kept as ``<directory>/k<digest>.py`` (written once, atomically: a file
    of that name is always that source, so numba's cache of it is never stale)."""
    path = directory / f"k{_digest(source)}.py"
    if not path.is_file():
        atomic.atomic_write_text(path, source)
    return path


def module_name(path: Path) -> str:
    """The name a generated module at ``path`` is imported as (its digest's)."""
    return f"quadstep_kernels_{path.stem[1:]}"


def source_name(source: str) -> str:
    """The name the module of ``source`` is imported as, from a file (``write``) or not."""
    return f"quadstep_kernels_{_digest(source)}"


def load_source(source: str) -> Any:
    """The module of ``source`` compiled in memory, once per process (``module_source(...,
    cache=False)``: with nowhere to keep numba's cache)."""
    name = source_name(source)
    if name not in sys.modules:
        module = types.ModuleType(name)
        sys.modules[name] = module  # its numba functions are found by the module's name
        try:
            exec(compile(source, f"<{name}>", "exec"), module.__dict__)  # noqa: S102
        except BaseException:
            del sys.modules[name]
            raise
    return sys.modules[name]


def load(path: Path) -> Any:
    """The generated module at ``path`` (``write``'s), imported once per process: its numba
    functions compile as it is imported (they have signatures), or load from numba's cache
    beside the file; one process at a time imports a file, so that the others load what the
    first compiled instead of compiling it too."""
    name = module_name(path)
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        # in sys.modules while it runs: numba's cache records (and a later process imports)
        # the module of what it compiles by name
        sys.modules[name] = module
        try:
            with open(path.with_suffix(".lock"), "a") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                spec.loader.exec_module(module)
        except BaseException:
            del sys.modules[name]
            raise
    return sys.modules[name]
