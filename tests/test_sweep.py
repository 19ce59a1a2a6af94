"""A sweep (``quadstep.sweep``): R runs as one compiled program are the R runs made one by one.

The runs are real (tiny_cfg's shapes, native training with its until_success check, the
MJX final judgement), three seeds.  Validation, confirmation and held-out starts are 4
each, so one compiled MJX judgement serves every stage.
"""

import copy
import json
import math
import os
import signal

import numpy as np
import pytest

from quadstep import config
from quadstep.errors import ConfigError, RunError
from quadstep.runs import checkpoint, rundir, training
from quadstep.runs.sweeping import SweepInterrupted, sweep

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def cfg(tiny_cfg):
    return config.replace(
        tiny_cfg,
        {
            "rollout.engine": "native",
            "ga.champion_starts": 4,
            "ga.confirm_starts": 4,
            "ga.champion_candidates": 2,
        },
    )


@pytest.fixture(scope="module", autouse=True)
def one_mjx(tiny_mjx):
    """Every judgement in this module runs on the session's compiled MJX recording (tiny_mjx:
    the same world and episodes, 4 starts), with the run's own config."""
    from quadstep.engines import mjx

    def shared(world, cfg, population=1, starts=None, record=None):
        an = copy.copy(tiny_mjx)
        an.cfg = cfg
        return an

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(mjx, "MJXEngine", shared)
        yield


@pytest.fixture(scope="module")
def one_by_one(cfg, tmp_path_factory):
    """The three runs made by ``train``, one after the other: their run directories."""
    root = tmp_path_factory.mktemp("singles")
    for s in SEEDS:
        training.train(cfg, s, root / f"seed{s}", plots=False, video=False, log=None)
    return [root / f"seed{s}" for s in SEEDS]


@pytest.fixture(scope="module")
def swept(cfg, tmp_path_factory):
    """The same three runs as one sweep: their run directories."""
    root = tmp_path_factory.mktemp("sweep")
    runs = sweep(cfg, SEEDS, root, plots=False, video=False, log=None)
    assert [r.seed for r in runs] == list(SEEDS) and all(r.finished for r in runs)
    return [root / f"seed{s}" for s in SEEDS]


def _rows(out):
    """metrics.csv without its wall-clock columns (NaN as None, so rows compare)."""
    return [
        {
            k: (None if isinstance(v, float) and math.isnan(v) else v)
            for k, v in r.items()
            if k not in rundir.WALL_FIELDS
        }
        for r in rundir.read_metrics(out)
    ]


def _npz(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _same_run(a, b):
    """Two run directories hold the same run, bit for bit, timings aside."""
    assert _rows(a) == _rows(b)
    for name in (rundir.BEST, rundir.HISTORY):
        x, y = _npz(a / name), _npz(b / name)
        assert x.keys() == y.keys()
        for k in x:
            assert np.array_equal(x[k], y[k], equal_nan=True), (name, k)
    sa, sb = (json.loads((d / rundir.SUMMARY).read_text()) for d in (a, b))
    sa.pop("run"), sb.pop("run")
    assert sa == sb
    (_, pa), (_, pb) = checkpoint.listing(a)[0], checkpoint.listing(b)[0]
    ca, cb = checkpoint.read(pa)[0], checkpoint.read(pb)[0]
    for k in ca:
        if k.startswith("state."):
            assert np.array_equal(ca[k], cb[k], equal_nan=True), k


def test_a_sweep_of_three_seeds_is_the_three_runs_made_one_by_one(one_by_one, swept):
    """Bit for bit: the same metrics (wall-clock columns aside), best.npz, best_history.npz,
    summary.json (timings aside) and final state.  Each run's episodes are the same rows of
    one native batch (each simulation and controller row is independent of the others), and
    its GA is the same generation vmapped over runs with its own keys."""
    for a, b in zip(one_by_one, swept, strict=True):
        _same_run(a, b)
        meta = json.loads((b / rundir.RUN).read_text())
        assert meta["finished"] and meta["sweep"]["runs"] == len(SEEDS)


def test_an_interrupted_sweep_resumes_to_the_uninterrupted_one(cfg, swept, tmp_path):
    """SIGINT after the first block: every run checkpoints; resuming ends where the
    uninterrupted sweep did: a sweep of two of the runs, one of which lost its checkpoint
    and starts again from generation 0 while the other resumes at generation 2 (runs at
    different generations), and ``train(resume=True)`` of the third, alone."""
    sent = []

    def log(line):
        if line.startswith("[seed") and " gen " in f" {line.split('] ', 1)[1]}" and not sent:
            sent.append(line)
            os.kill(os.getpid(), signal.SIGINT)  # noted by the loop, raised after the block

    with pytest.raises(SweepInterrupted) as e:
        sweep(cfg, SEEDS, tmp_path, plots=False, video=False, log=log)
    assert e.value.generation == cfg.ga.generations_per_call
    assert all(checkpoint.listing(tmp_path / f"seed{s}") for s in SEEDS)
    for _, p in checkpoint.listing(tmp_path / "seed1"):  # that run starts again, seed 0 goes on
        p.unlink()
    sweep(cfg, SEEDS[:2], tmp_path, resume=True, plots=False, video=False, log=None)
    training.train(
        cfg, SEEDS[2], tmp_path / f"seed{SEEDS[2]}", resume=True, plots=False, video=False, log=None
    )
    for s, b in zip(SEEDS, swept, strict=True):
        _same_run(tmp_path / f"seed{s}", b)


def test_runs_of_other_shapes_are_refused_and_nothing_is_written(cfg, tmp_path):
    other = config.replace(cfg, {"ga.population": 16})
    with pytest.raises(ConfigError, match=r"differs from run 0 in ga\.population: 8 != 16"):
        sweep([cfg, other], [0, 1], tmp_path / "runs", log=None)
    with pytest.raises(RunError, match="share a run directory"):
        sweep(cfg, [0, 1], [tmp_path / "a", tmp_path / "a"], log=None)
    with pytest.raises(RunError, match="2 configs for 3 seeds"):
        sweep([cfg, cfg], [0, 1, 2], tmp_path / "runs", log=None)
    with pytest.raises(RunError, match="compact=nan: give a fraction"):
        sweep(cfg, [0, 1], tmp_path / "runs", log=None, compact=float("nan"))
    assert not (tmp_path / "runs").exists() and not (tmp_path / "a").exists()


def test_a_mutation_std_per_run_is_the_run_with_that_config_to_the_last_bit(cfg):
    """ga.mutation_std differs per run as a vmapped strategy param (an argument of the compiled
    block), where a single run compiles it in as a constant; XLA simplifies the mutation
    ``std * normal`` with a constant std otherwise than with an argument, so the mutated genes
    differ in the last bit (measured: at most 6e-8, 1-2 ulp, after a block), and so may the
    fitness (equal on the Intel Xeon of 16 Dec; one value an ulp apart on an AVX2 AMD EPYC,
    17 Dec).  Runs of one config (a seeds sweep) get the
    constant, and are bit for bit (the test above).  A run that is not live (it stopped at
    success) keeps its state bit for bit while the others evolve."""
    import jax

    from quadstep.evolve import generation as evolve
    from quadstep.evolve import sweep as core_sweep
    from quadstep.model import world

    w = world.load(cfg.world)
    cfgs = [config.replace(cfg, {"ga.mutation_std": v}) for v in (0.05, 0.2)]
    evs = [evolve.Evolver(w, c, 0, engine="native") for c in cfgs]
    ev = core_sweep.SweepEvolver(evs)
    assert not ev.shared and np.allclose(np.asarray(ev.params.mutation_std), [0.05, 0.2])
    total = np.int32(cfg.ga.generations)
    start = ev.init()
    swept, _ = ev.block(None, start, ev.keys, ev.params, np.array([True, True]), total)
    one, _ = evs[1].block(None, evs[1].init(), total)
    a, b = core_sweep.unstack(swept, 1), jax.device_get(one)
    assert np.abs(a.strategy.population - b.strategy.population).max() <= 2e-7
    np.testing.assert_allclose(a.strategy.fitness, b.strategy.fitness, rtol=1e-6)
    assert int(a.generation) == int(b.generation) == cfg.ga.generations_per_call

    frozen, _ = ev.block(None, start, ev.keys, ev.params, np.array([False, True]), total)
    for x, y in zip(
        jax.tree.leaves(core_sweep.unstack(frozen, 0)),
        jax.tree.leaves(core_sweep.unstack(start, 0)),
        strict=True,
    ):
        assert np.array_equal(x, y, equal_nan=True)
    assert np.array_equal(core_sweep.unstack(frozen, 1).strategy.population, a.strategy.population)


def test_the_command_line_refuses_runs_of_other_shapes_in_one_line(tmp_path, cache_dir):
    from conftest import run_cli

    out = tmp_path / "runs"
    p = run_cli("sweep", ["--seeds", "0-1", "--out", str(out), "--vary", "ga.population=16,32"], cache_dir)
    assert p.returncode == 2, p.stdout + p.stderr
    line = p.stderr.strip()
    assert line.startswith("error: ") and "ga.population: 16 != 32" in line and "\n" not in line
    assert not out.exists()
    p = run_cli("sweep", ["--seeds", "x-1", "--out", str(out)], cache_dir)
    assert p.returncode == 2 and "--seeds" in p.stderr and "e.g. 0-9" in p.stderr, p.stderr


@pytest.mark.parametrize("compact", [0.5, 1.0], ids=["frozen", "regrouped"])
def test_a_run_that_stops_at_success_waits_frozen_while_the_others_go_on(
    compact, cfg, one_by_one, tmp_path, monkeypatch
):
    """Seed 1's check is made to pass after its first block (the check only: the physics and
    the GA are real): it stops there, its state that of generation 2 of its run alone, while
    seeds 0 and 2 go on, bit for bit their runs alone: in the batch of three (2 of 3 live is
    above compact=0.5), or in a batch of two re-formed and compiled again (compact=1)."""
    from quadstep.runs import until_success

    real = until_success.SuccessCheck

    class SeedOnePasses(real):
        def __init__(self, world, cfg, seed):
            super().__init__(world, cfg, seed)
            self.seed = seed

        def __call__(self, state):
            rate = super().__call__(state)
            return 1.0 if self.seed == 1 else rate

    monkeypatch.setattr(until_success, "SuccessCheck", SeedOnePasses)
    lines = []
    sweep(cfg, SEEDS, tmp_path, plots=False, video=False, log=lines.append, compact=compact)
    assert any("batch re-formed" in x for x in lines) == (compact == 1.0), lines
    for i in (0, 2):
        _same_run(one_by_one[i], tmp_path / f"seed{SEEDS[i]}")
    stopped, alone = tmp_path / "seed1", one_by_one[1]
    rows, rows_alone = _rows(stopped), _rows(alone)
    assert len(rows) == cfg.ga.generations_per_call and rows[-1]["validation_success"] == 1.0
    drop = lambda rs: [{k: v for k, v in r.items() if k != "validation_success"} for r in rs]  # noqa: E731
    assert drop(rows) == drop(rows_alone[: len(rows)])
    assert json.loads((stopped / rundir.SUMMARY).read_text())["until_success"]["stopped"]
    at_stop = checkpoint.read(checkpoint.path_for(alone, cfg.ga.generations_per_call))[0]
    final = checkpoint.read(checkpoint.listing(stopped)[0][1])[0]
    for k in final:
        if k.startswith("state."):
            assert np.array_equal(final[k], at_stop[k], equal_nan=True), k


@pytest.mark.parametrize("engine", ["mjx", "native"])
def test_the_memory_check_counts_the_batch_the_engine_runs_at_once(engine, cfg, tiny_world, monkeypatch):
    """On a machine that holds one run's generation and no more, a sweep of three is refused
    for MJX (one batch of 3 x the population) and let through natively (each run's batch in
    turn, each checked by its own setup)."""
    from types import SimpleNamespace

    from quadstep.runs import memory, sweeping

    def one_run_fits(c, world, eng):
        if c.ga.population > cfg.ga.population:
            raise RunError(f"ga.population={c.ga.population}: too big")

    monkeypatch.setattr(memory, "check_memory", one_run_fits)
    setups = [SimpleNamespace(cfg=cfg, world=tiny_world, evolver=SimpleNamespace(engine=engine))] * 3
    if engine == "native":
        sweeping._check_memory(setups)
    else:
        with pytest.raises(RunError, match="a sweep of 3 runs is one batch of 3 x the population"):
            sweeping._check_memory(setups)
