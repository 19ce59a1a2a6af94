"""The traced-program cache: an entry is written once, loaded by a later "process" (a new
wrapper) without tracing, bit for bit the same; other shapes, keys or a damaged entry
trace again."""

import jax
import jax.numpy as jnp
import numpy as np

from quadstep import trace_cache
from quadstep.model import rollout


def _counted():
    """fn(x, tree) and the list that counts its traces."""
    traces = []

    def fn(x, tree):
        traces.append(1)
        return {"y": jnp.sin(x) * tree["a"], "n": (x.sum(), tree["b"] + 1)}

    return fn, traces


ARGS = (jnp.arange(5.0), {"a": jnp.float32(2.0), "b": jnp.arange(3)})


def test_an_entry_is_loaded_not_traced_and_gives_the_same_result(tmp_path):
    fn, traces = _counted()
    first = trace_cache.cached_jit(fn, "t", {"k": 1}, tmp_path)(*ARGS)
    assert len(traces) == 1 and len(list(tmp_path.glob("t-*.bin"))) == 1
    fresh, fresh_traces = _counted()  # a later process: a new function object, the same code
    call = trace_cache.cached_jit(fresh, "t", {"k": 1}, tmp_path)
    again = call(*ARGS)
    call(*ARGS)
    assert fresh_traces == []  # loaded from disk, once
    assert jax.tree.structure(again) == jax.tree.structure(first)
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(first), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(again["y"], jax.jit(fn)(*ARGS)["y"])  # and as a plain jit


def test_other_shapes_or_keys_trace_and_a_damaged_entry_is_replaced(tmp_path):
    fn, traces = _counted()
    trace_cache.cached_jit(fn, "t", {"k": 1}, tmp_path)(*ARGS)
    trace_cache.cached_jit(fn, "t", {"k": 2}, tmp_path)(*ARGS)
    trace_cache.cached_jit(fn, "t", {"k": 1}, tmp_path)(jnp.arange(6.0), ARGS[1])
    assert len(traces) == 3 and len(list(tmp_path.glob("t-*.bin"))) == 3
    entry = sorted(tmp_path.glob("t-*.bin"), key=lambda p: p.stat().st_mtime)[0]
    entry.write_bytes(entry.read_bytes()[:100])  # truncated, as by a crash without atomic writes
    out = trace_cache.cached_jit(fn, "t", {"k": 1}, tmp_path)(*ARGS)
    assert len(traces) == 4 and len(entry.read_bytes()) > 100
    np.testing.assert_array_equal(out["y"], jnp.sin(ARGS[0]) * 2.0)


def test_without_a_compilation_cache_nothing_is_saved_and_the_result_is_the_same(tmp_path, monkeypatch):
    fn, traces = _counted()
    cached = trace_cache.cached_jit(fn, "t", {}, tmp_path)(*ARGS)
    monkeypatch.setitem(jax.config.values, "jax_compilation_cache_dir", None)
    call = trace_cache.cached_jit(fn, "t", {}, None)
    out = call(*ARGS)
    call(*ARGS)
    assert len(traces) == 2 and len(list(tmp_path.iterdir())) == 1  # traced once here, not saved
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(cached), strict=True):
        np.testing.assert_array_equal(a, b)


def test_an_entry_that_cannot_be_written_or_serialised_only_costs_the_save(tmp_path, monkeypatch):
    fn, traces = _counted()
    blocked = tmp_path / "a-file"
    blocked.write_text("")  # the cache directory's place taken by a file: mkdir fails
    out = trace_cache.cached_jit(fn, "t", {}, blocked)(*ARGS)

    def unpicklable(*a, **k):
        raise TypeError("cannot pickle this structure")

    monkeypatch.setattr(trace_cache.pickle, "dumps", unpicklable)
    again = trace_cache.cached_jit(fn, "t", {}, tmp_path / "cache")(*ARGS)
    assert len(traces) == 2 and not (tmp_path / "cache").exists()
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(out), strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_program_export_refuses_is_jitted_as_it_is(tmp_path, monkeypatch):
    def refuse(*a, **k):
        raise ValueError("a custom call that is not stable")

    monkeypatch.setattr(jax.export, "export", refuse)
    fn, traces = _counted()
    out = trace_cache.cached_jit(fn, "t", {}, tmp_path)(*ARGS)
    assert not list(tmp_path.iterdir())
    np.testing.assert_array_equal(out["y"], jnp.sin(ARGS[0]) * 2.0)
    assert out["n"][1].tolist() == [1, 2, 3]


def test_a_new_mjx_recording_loads_the_traced_rollout_and_matches(
    tiny_mjx, tiny_world, tiny_cfg, monkeypatch
):
    """The MJX recording's entry (written by tiny_mjx's first call) serves a new MJX engine
    of the same settings without tracing, with the same episodes bit for bit."""
    from quadstep import engines
    from quadstep.model import ann

    starts = jax.tree.map(
        lambda x: x[: tiny_mjx.starts], rollout.run_starts(tiny_world, tiny_cfg, 0, "validation")
    )
    genome = np.asarray(ann.sample(tiny_cfg.ann, jax.random.key(3), 1)[0])
    ref = tiny_mjx.evaluate(genome, starts)

    def no_trace(*a, **k):
        raise AssertionError("traced again: the entry was not used")

    monkeypatch.setattr(jax.export, "export", no_trace)
    ev = engines.make(tiny_world, tiny_cfg, 1, tiny_mjx.starts, name="mjx", record=True).evaluate(
        genome, starts
    )
    for a, b in zip(jax.tree.leaves(ev), jax.tree.leaves(ref), strict=True):
        np.testing.assert_array_equal(a, b)
