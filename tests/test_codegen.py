"""The jaxpr -> numba generator (``quadstep.engines.codegen``) against JAX itself.

Each primitive the generator handles is run by JAX (float64, XLA on the CPU) and by the
generated numba function on the same inputs, edge values included (zeros, negative
zeros, infinities, NaN).  Arithmetic, comparisons, selects and the structural primitives
must agree bit for bit; the C library's transcendental functions (tanh, exp, atan2, ...)
differ from XLA's by a few ulps, hence a relative tolerance of 1e-13 for them.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadstep.engines import codegen

EDGES = np.array([0.0, -0.0, 1.0, -1.0, 0.5, -2.5, 3.0, 1e-300, -1e300, np.inf, -np.inf, np.nan, 0.7, -0.3])
N = len(EDGES)


def _compiled(fn, sizes, name, tmp_path_factory, inplace=None):
    """fn generated, written to a fresh directory, loaded: (module function, kernel)."""
    k = codegen.generate(fn, sizes, name=name, inplace=inplace)
    module = codegen.load(codegen.write(codegen.module_source([k]), tmp_path_factory.mktemp("kernels")))
    return getattr(module, name), k


def _run(kernel_fn, kernel, *inputs):
    outs = [np.zeros(n) for j, n in enumerate(kernel.out_sizes)]
    kernel_fn(kernel.consts, *[np.array(a, np.float64) for a in inputs], *outs)
    return outs


def _jax(fn, *inputs):
    with jax.enable_x64(True):
        return [np.asarray(o) for o in jax.jit(fn)(*[jnp.asarray(a, jnp.float64) for a in inputs])]


def _same(a, b, rtol=0.0, what=""):
    """Equal bit for bit (NaN equal to NaN, the sign of zero compared), or within rtol."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    both_nan = np.isnan(a) & np.isnan(b)
    if rtol == 0.0:
        same = (a == b) & (np.signbit(a) == np.signbit(b))
    else:
        same = np.isclose(a, b, rtol=rtol, atol=0.0) | (a == b)
    bad = ~(same | both_nan)
    assert not bad.any(), f"{what} differs at {np.flatnonzero(bad)}: {a[bad]} != {b[bad]}"


EXACT_UNARY = {
    "neg": lambda x: -x,
    "abs": jnp.abs,
    "sign": jnp.sign,
    "square": jnp.square,
    "sqrt": jnp.sqrt,
    "floor": jnp.floor,
    "ceil": jnp.ceil,
    "is_finite": lambda x: jnp.isfinite(x).astype(jnp.float64),
    "not": lambda x: (~(x > 0)).astype(jnp.float64),
    "relu": lambda x: jnp.maximum(x, 0.0),
    "clip": lambda x: jnp.clip(x, -1.0, 1.0),
    "integer_pow": lambda x: x**3,
}
LIBM_UNARY = {
    "tanh": jnp.tanh,
    "exp": jnp.exp,
    "log": lambda x: jnp.log(jnp.abs(x)),
    "sin": jnp.sin,
    "cos": jnp.cos,
    "logistic": jax.nn.sigmoid,
}


def _each(kfn, k, *columns):
    """The kernel (of one element per input) on every row of the columns: (n, outputs)."""
    return np.stack([_run(kfn, k, *(np.array([c[i]]) for c in columns))[0] for i in range(len(columns[0]))])


@pytest.fixture(scope="module")
def unary(tmp_path_factory):
    fns = {**EXACT_UNARY, **LIBM_UNARY}

    def fn(x):
        return (jnp.concatenate([f(x) for f in fns.values()]),)

    return fn, fns, *_compiled(fn, [1], "unary", tmp_path_factory)


def test_unary_primitives_are_jaxs(unary):
    fn, fns, kfn, k = unary
    got = _each(kfn, k, EDGES)
    want = np.stack([_jax(fn, np.array([x]))[0] for x in EDGES])
    finite = np.isfinite(EDGES) & (np.abs(EDGES) < 1e200)  # libm and XLA may round huge ones apart
    for j, name in enumerate(fns):
        if name in LIBM_UNARY:
            _same(got[finite, j], want[finite, j], rtol=1e-13, what=name)
        else:
            _same(got[:, j], want[:, j], what=name)


BINARY = {
    "add": lambda a, b: a + b,
    "sub": lambda a, b: a - b,
    "mul": lambda a, b: a * b,
    "div": lambda a, b: a / b,
    "max": jnp.maximum,
    "min": jnp.minimum,
    "lt": lambda a, b: (a < b).astype(jnp.float64),
    "le": lambda a, b: (a <= b).astype(jnp.float64),
    "eq": lambda a, b: (a == b).astype(jnp.float64),
    "ne": lambda a, b: (a != b).astype(jnp.float64),
    "and": lambda a, b: ((a > 0) & (b > 0)).astype(jnp.float64),
    "or": lambda a, b: ((a > 0) | (b > 0)).astype(jnp.float64),
    "where": lambda a, b: jnp.where(a > b, a, b),
    "int": lambda a, b: (
        jnp.where(jnp.isfinite(a) & (jnp.abs(a) < 1e9), a, 0.0).astype(jnp.int32).astype(jnp.float64)
    ),
}


@pytest.fixture(scope="module")
def binary(tmp_path_factory):
    def fn(a, b):
        return (jnp.concatenate([f(a, b) for f in BINARY.values()]),)

    return fn, *_compiled(fn, [1, 1], "binary", tmp_path_factory)


def test_binary_primitives_are_jaxs_bit_for_bit(binary):
    fn, kfn, k = binary
    a, b = np.repeat(EDGES, N), np.tile(EDGES, N)
    got = _each(kfn, k, a, b)
    want = _jax(jax.vmap(lambda x, y: fn(x[None], y[None])), a, b)[0]
    for j, name in enumerate(BINARY):
        _same(got[:, j], want[:, j], what=name)


def test_atan2_and_hypot_are_jaxs_to_a_few_ulps(tmp_path_factory):
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=12), rng.normal(size=12)

    def fn(a, b):
        return (jnp.concatenate([jnp.arctan2(a, b), jnp.hypot(a, b)]),)

    kfn, k = _compiled(fn, [12, 12], "trig", tmp_path_factory)
    _same(_run(kfn, k, a, b)[0], _jax(fn, a, b)[0], rtol=1e-13)


def test_structure_dots_and_reductions_are_jaxs(tmp_path_factory):
    """Reshape, slices with strides, gather by constant indices, concatenate, transpose,
    broadcast, dot_general (with a batch axis and constant zeros), reductions."""
    rng = np.random.default_rng(1)
    x, w = rng.normal(size=24), rng.normal(size=12)
    idx = np.array([3, 0, 7, 7])
    m = np.zeros((3, 4))
    m[0, 1], m[2, 3] = 2.0, -1.5  # mostly zeros, as the CPGs' coupling matrix

    def fn(x, w):
        a = x.reshape(2, 3, 4)
        b = w.reshape(3, 4)
        batched = jnp.einsum("bij,bjk->bik", a[:, :2, :2], a[:, :2, 1:3])
        parts = [
            a[:, ::2, 1:].reshape(-1),
            x[idx],
            jnp.transpose(a, (2, 0, 1)).reshape(-1),
            jnp.broadcast_to(w[:4], (2, 4)).reshape(-1),
            (a.reshape(6, 4) @ b.T).reshape(-1),
            (b @ jnp.asarray(m).T).reshape(-1),
            batched.reshape(-1),
            jnp.stack(
                [a.sum(axis=1).reshape(-1), a.max(axis=(0, 2)).repeat(8)[:8].astype(jnp.float64)]
            ).reshape(-1),
            (a > 0).all(axis=2).astype(jnp.float64).reshape(-1),
            (a > 1).any(axis=0).astype(jnp.float64).reshape(-1),
            jnp.min(b, axis=0),
        ]
        return (jnp.concatenate(parts),)

    kfn, k = _compiled(fn, [24, 12], "structure", tmp_path_factory)
    got, want = _run(kfn, k, x, w)[0], _jax(fn, x, w)[0]
    _same(got, want, rtol=1e-14)  # sums of products: the order of XLA's dot may differ


def test_outputs_written_in_place_keep_what_they_do_not_change(tmp_path_factory):
    """An in-place output reads its buffer whole first: a swap comes out swapped, and the
    elements left as they were are not written."""

    def fn(row):
        return (jnp.concatenate([row[1:2], row[0:1], row[2:] * 2.0]),)

    kfn, k = _compiled(fn, [4], "swap", tmp_path_factory, inplace={0: 0})
    row = np.array([1.0, 2.0, 3.0, 4.0])
    kfn(k.consts, row)
    assert row.tolist() == [2.0, 1.0, 6.0, 8.0]


def test_constants_are_read_at_run_time_so_one_source_serves_other_numbers():
    """Float constants (but zeros) are not in the source: the same structure with other
    numbers gives the same source and other constants."""
    k1 = codegen.generate(lambda x: (x * 2.5 + 0.0,), [3], name="f")
    k2 = codegen.generate(lambda x: (x * 7.25 + 0.0,), [3], name="f")
    assert k1.source == k2.source
    assert set(k1.consts) == {2.5} and set(k2.consts) == {7.25}


def test_an_unsupported_primitive_is_named():
    with pytest.raises(NotImplementedError, match="cumsum"):
        codegen.generate(lambda x: (jnp.cumsum(x),), [3], name="f")


def test_inputs_and_outputs_are_flat_float64_buffers():
    with pytest.raises(ValueError, match="float64 buffers"):
        codegen.generate(lambda x: (x > 0,), [3], name="f")


def test_the_lifted_constants_hold_infinities_exactly():
    k = codegen.generate(lambda x: (jnp.where(x > 0, jnp.inf, -math.pi),), [2], name="f")
    assert np.inf in k.consts and -math.pi in k.consts
