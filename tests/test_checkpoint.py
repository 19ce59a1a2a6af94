"""Checkpoints: exact round trip, exact resume, and every way a file can be wrong refused.

The states are real: tiny_evolver's compiled block (shared with test_evolve) run
on real MJX physics.
"""

import json
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadstep import atomic, config
from quadstep.runs import checkpoint, rundir
from quadstep.runs.checkpoint import CheckpointError


def _rows(m, n0=0):
    """Metrics rows as quadstep.train makes them (wall-clock columns made up)."""
    n = len(m.generation)
    rows = []
    for j in range(n):
        row = m.row(j)
        # as training writes them; a validation rate on the block's last row (finite: NaN != NaN)
        row.update(stage=0, validation_success=0.25 * (j == n - 1), wall_s=0.125 + j, env_steps_per_s=1000 + n0 + j,
                   elapsed_s=1.5 + n0 + j)  # fmt: skip
        rows.append(row)
    return rows


@pytest.fixture(scope="module")
def blocks(tiny_evolver):
    """(s1, rows1, s2, rows2): the state after one and after two blocks, uninterrupted."""
    ev, mx, rep = tiny_evolver
    total = jnp.int32(ev.cfg.ga.generations)
    s1, m1 = ev.block(mx, jax.device_put(ev.init(), rep), total)
    s2, m2 = ev.block(mx, s1, total)
    r1 = _rows(jax.device_get(m1))
    return s1, r1, s2, r1 + _rows(jax.device_get(m2), len(r1))


@pytest.fixture
def ctx(tiny_evolver, tiny_cfg):
    """What checkpoint.load checks against: (template, cfg_dict, seed, versions)."""
    ev, _, _ = tiny_evolver
    return ev.init(), config.to_dict(tiny_cfg), 0, rundir.versions()


def _save(run_dir, state, rows, ctx, **kw):
    _, cfg_dict, seed, vers = ctx
    return checkpoint.save(run_dir, state, rows, rundir.METRIC_FIELDS, cfg_dict, seed, vers, **kw)


def _equal_trees(a, b):
    la, ta = jax.tree_util.tree_flatten(jax.device_get(a))
    lb, tb = jax.tree_util.tree_flatten(jax.device_get(b))
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def test_round_trip_is_bit_exact_and_pickle_free(tmp_path, blocks, ctx):
    s1, rows1, _, _ = blocks
    path = _save(tmp_path, s1, rows1, ctx)
    assert path == tmp_path / "checkpoints" / "ckpt-000002.npz"
    ck = checkpoint.load(path, *ctx)
    _equal_trees(ck.state, s1)
    assert ck.generation == 2 and ck.seed == 0
    assert ck.metrics == rows1  # floats exact, ints still ints
    assert all(
        type(a) is type(b)
        for r, q in zip(ck.metrics, rows1, strict=True)
        for a, b in zip(r.values(), q.values(), strict=True)
    )
    # every member is a plain .npy array: nothing to unpickle
    with zipfile.ZipFile(path) as z:
        assert all(n.endswith(".npy") for n in z.namelist())
    with np.load(path, allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
        meta = json.loads(str(z["meta"]))
    assert meta["config_hash"] == config.digest(ctx[1])
    assert meta["versions"]["quadstep"] == rundir.versions()["quadstep"]
    assert meta["train_key"] == checkpoint.train_key_data(0)


def test_a_resumed_block_equals_the_uninterrupted_one(tmp_path, tiny_evolver, blocks, ctx):
    """Checkpoint after block 1, read it back, run block 2: the same bits as never stopping."""
    ev, mx, rep = tiny_evolver
    s1, rows1, s2, rows2 = blocks
    ck = checkpoint.load(_save(tmp_path, s1, rows1, ctx), *ctx)
    state, m = ev.block(mx, jax.device_put(ck.state, rep), jnp.int32(ev.cfg.ga.generations))
    _equal_trees(state, s2)
    resumed = ck.metrics + _rows(jax.device_get(m), len(ck.metrics))
    assert resumed == rows2


@pytest.mark.parametrize(
    "damage",
    ["truncated", "flipped byte", "empty", "not a zip", "meta missing"],
)
def test_a_damaged_checkpoint_is_refused(tmp_path, blocks, ctx, damage):
    s1, rows1, _, _ = blocks
    path = _save(tmp_path, s1, rows1, ctx)
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "flipped byte":
        # inside the population array's data: only the zip's CRC-32 can tell
        with zipfile.ZipFile(path) as z:
            info = z.getinfo("state.strategy.population.npy")
        head = data[info.header_offset : info.header_offset + 30]
        start = (
            info.header_offset
            + 30
            + int.from_bytes(head[26:28], "little")
            + int.from_bytes(head[28:30], "little")
        )
        at = start + info.file_size // 2
        path.write_bytes(data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1 :])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "not a zip":
        path.write_text("hello")
    else:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files if k != "meta"}
        np.savez(path, **arrays)
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        checkpoint.load(path, *ctx)


def test_a_checkpoint_of_another_config_says_what_differs(tmp_path, blocks, ctx):
    s1, rows1, _, _ = blocks
    template, cfg_dict, seed, vers = ctx
    other = json.loads(json.dumps(cfg_dict))
    other["ga"]["mutation_std"] = 0.2
    other["rollout"]["aggregate"] = "q25"
    path = checkpoint.save(tmp_path, s1, rows1, rundir.METRIC_FIELDS, other, seed, vers)
    with pytest.raises(CheckpointError, match="another config") as e:
        checkpoint.load(path, template, cfg_dict, seed, vers)
    assert "ga.mutation_std: 0.2 != 0.05" in str(e.value)
    assert 'rollout.aggregate: "q25" != "min"' in str(e.value)


@pytest.mark.parametrize("package", ["quadstep", "jax", "evosax", "mujoco-core", "mujoco-mjx", "numba"])
def test_a_checkpoint_of_other_package_versions_is_refused(tmp_path, blocks, ctx, package):
    s1, rows1, _, _ = blocks
    template, cfg_dict, seed, vers = ctx
    path = checkpoint.save(
        tmp_path, s1, rows1, rundir.METRIC_FIELDS, cfg_dict, seed, {**vers, package: "0.0.1"}
    )
    with pytest.raises(CheckpointError, match=f"{package} 0.0.1 \\(checkpoint\\) != "):
        checkpoint.load(path, template, cfg_dict, seed, vers)


def test_the_versions_name_the_mujoco_that_is_imported_and_older_checkpoints_still_resume(
    tmp_path, blocks, ctx
):
    """``import mujoco`` comes from mujoco-core here (mujoco itself is not installed): its
    version is recorded; a checkpoint written before that key was recorded still resumes."""
    import mujoco

    s1, rows1, _, _ = blocks
    template, cfg_dict, seed, vers = ctx
    assert mujoco.__version__ in (vers["mujoco"], vers["mujoco-core"])
    older = {k: v for k, v in vers.items() if k != "mujoco-core"}
    path = checkpoint.save(tmp_path, s1, rows1, rundir.METRIC_FIELDS, cfg_dict, seed, older)
    checkpoint.load(path, template, cfg_dict, seed, vers)


def test_a_checkpoint_of_another_seed_is_refused(tmp_path, blocks, ctx):
    s1, rows1, _, _ = blocks
    template, cfg_dict, _, vers = ctx
    path = checkpoint.save(tmp_path, s1, rows1, rundir.METRIC_FIELDS, cfg_dict, 7, vers)
    with pytest.raises(CheckpointError, match="seed 7, not 0"):
        checkpoint.load(path, template, cfg_dict, 0, vers)


def test_a_state_of_another_shape_or_layout_is_refused(blocks, ctx):
    s1, _, _, _ = blocks
    arrays = checkpoint.flatten_state(s1)
    template = ctx[0]
    bigger = dict(arrays, **{"state.best_genome": np.zeros(401, np.float32)})
    with pytest.raises(
        CheckpointError, match=r"state.best_genome is float32\[401\], this run needs float32\[400\]"
    ):
        checkpoint.restore_state(bigger, template)
    as_f64 = dict(arrays, **{"state.best_fitness": np.float64(1.0)})
    with pytest.raises(CheckpointError, match="best_fitness is float64"):
        checkpoint.restore_state(as_f64, template)
    missing = {k: v for k, v in arrays.items() if k != "state.strategy.population"}
    with pytest.raises(CheckpointError, match="has no state.strategy.population"):
        checkpoint.restore_state(missing, template)
    extra = dict(arrays, **{"state.strategy.mean": np.zeros(400, np.float32)})
    with pytest.raises(CheckpointError, match="does not have: state.strategy.mean"):
        checkpoint.restore_state(extra, template)


def _at_generation(state, rows, g):
    """The state relabelled as finished at generation g, with g rows (for listing tests)."""
    state = jax.device_get(state)._replace(generation=np.int32(g))
    return state, [dict(rows[0], generation=i) for i in range(g)]


def test_the_newest_good_checkpoint_wins_and_temporaries_are_ignored(tmp_path, blocks, ctx):
    s1, rows1, _, _ = blocks
    for g in (2, 4, 6):
        _save(tmp_path, *_at_generation(s1, rows1, g), ctx)
    (tmp_path / "checkpoints" / ".ckpt-000008.npz.tmp-999").write_bytes(b"torn")
    ck = checkpoint.latest(tmp_path, *ctx)
    assert ck.generation == 6

    # the newest one damaged on disk: skipped with a warning, the one before is used
    newest = tmp_path / "checkpoints" / "ckpt-000006.npz"
    newest.write_bytes(newest.read_bytes()[:100])
    warnings = []
    ck = checkpoint.latest(tmp_path, *ctx, warn=warnings.append)
    assert ck.generation == 4 and len(warnings) == 1 and "ckpt-000006.npz" in warnings[0]

    # every one damaged: an error, not a silent fresh start
    for _, p in checkpoint.listing(tmp_path):
        p.write_bytes(b"")
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        checkpoint.latest(tmp_path, *ctx, warn=lambda s: None)

    removed = rundir.remove_temporaries(tmp_path)
    assert [p.name for p in removed] == [".ckpt-000008.npz.tmp-999"]


def test_a_run_dir_without_checkpoints_has_none(tmp_path, ctx):
    assert checkpoint.latest(tmp_path, *ctx) is None


def test_only_the_newest_are_kept(tmp_path, blocks, ctx):
    s1, rows1, _, _ = blocks
    for g in (1, 2, 3, 4, 5):
        _save(tmp_path, *_at_generation(s1, rows1, g), ctx, keep=2)
    assert [g for g, _ in checkpoint.listing(tmp_path)] == [5, 4]


def test_metrics_rows_must_match_the_generation(tmp_path, blocks, ctx):
    s1, rows1, _, _ = blocks
    with pytest.raises(ValueError, match="1 metrics rows for 2 finished generations"):
        _save(tmp_path, s1, rows1[:1], ctx)
    assert not (tmp_path / "checkpoints").exists() or not any((tmp_path / "checkpoints").iterdir())


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    target = tmp_path / "x.bin"
    atomic.atomic_write_bytes(target, b"old")

    def fail(fh):
        fh.write(b"half of the new")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic.atomic_write(target, fail)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.bin"]


def test_config_diff_names_each_dotted_key():
    a = {"ga": {"population": 8, "strategy": "elitist_ga"}, "world": {"timestep": 0.01}}
    b = {"ga": {"population": 16, "strategy": "elitist_ga"}, "world": {}}
    assert config.diff(a, b) == ["ga.population: 8 != 16", "world.timestep: 0.01 != (absent)"]
    assert config.digest(a) == config.digest(json.loads(json.dumps(a)))
    assert config.digest(a) != config.digest(b)
