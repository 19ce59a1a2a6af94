"""A terrain curriculum (``curriculum.key``, ``curriculum.stages``): the step rises a stage
each time the stop at success's check passes, from the same population; metrics.csv records
each generation's stage; the run stops when the last stage passes; a staged run stopped at a
stage's end and resumed is the run that never stopped, bit for bit.

The runs are real (native training, MJX checks and judgement) in test_until_success's easy
world, where a few random genomes already reach the goal: a step of 0.04, then the run's own
0.05 x leg B."""

import json

import numpy as np
import pytest

import quadstep as qs
from quadstep import config
from quadstep.errors import ConfigError
from quadstep.evolve import curriculum
from quadstep.runs import rundir, until_success

EASY = {
    "ga.population": 16,
    "ga.generations_per_call": 2,
    "ga.elites": 2,
    "rollout.n_starts": 2,
    "rollout.episode_seconds": 6.0,
    "success.heldout_starts": 4,
    "success.robust_starts": 0,
    "ga.champion_starts": 4,
    "success.rate": 0.25,
    "ga.stop_rate": 0.25,
    "ga.confirm_starts": 4,
    "world.step_x": 0.31,
    "world.goal_x": 0.9,
    "world.step_height_ratio": 0.05,
    "curriculum.key": "world.step_height_ratio",
    "curriculum.stages": "0.04",
}
SEED = 3


def _cfg(generations: int) -> config.Config:
    return config.default_config().replace(EASY, **{"ga.generations": generations})


def _train(out, generations: int, **kw):
    return qs.train(_cfg(generations), seed=SEED, out=out, plots=False, video=False, log="quiet", **kw)


@pytest.fixture(scope="module")
def staged(tmp_path_factory, cache_dir):
    """A staged run of at most 12 generations, never stopped."""
    return _train(tmp_path_factory.mktemp("staged") / "run", 12)


def _evolved(rows):
    """The rows without their wall-clock columns, NaN as None (NaN equals nothing)."""
    nan = lambda v: None if isinstance(v, float) and v != v else v  # noqa: E731
    return [{k: nan(v) for k, v in r.items() if k not in rundir.WALL_FIELDS} for r in rows]


def test_the_step_rises_stage_by_stage_and_the_run_stops_at_the_last(staged):
    rows = staged.metrics
    stages = [r["stage"] for r in rows]
    assert stages == sorted(stages) and stages[0] == 0 and stages[-1] == 1, stages
    cfg = staged.cfg
    for a, b in zip(rows, rows[1:], strict=False):  # a stage ends where its check passed
        assert (b["stage"] == a["stage"] + 1) == until_success.passed(cfg, [a])
        if b["stage"] != a["stage"]:
            assert b["best_ever"] == b["best"]  # the new stage's record starts again
    summary = json.loads((staged.dir / rundir.SUMMARY).read_text())
    assert summary["until_success"]["stopped"]
    figures = summary["curriculum"]["stages"]
    assert [f["value"] for f in figures] == [0.04, 0.05]
    assert all(f["passed"] for f in figures)
    assert figures[-1]["elapsed_s"] == summary["until_success"]["time_to_success_s"]
    assert figures[0]["from_generation"] == 0 and figures[-1]["to_generation"] == rows[-1]["generation"]


def test_a_staged_run_stopped_at_a_stage_resumes_bit_for_bit(staged, tmp_path):
    """Two generations (the first stage passes at its end and the budget ends there), then
    resumed to 12: the next stage begins from the checkpoint as in the run that never stopped."""
    out = tmp_path / "run"
    first = _train(out, 2)
    assert [r["stage"] for r in first.metrics] == [0, 0]
    assert until_success.passed(first.cfg, first.metrics)  # the boundary falls at the stop
    resumed = _train(out, 12, resume=True)
    assert _evolved(resumed.metrics) == _evolved(staged.metrics)
    assert np.array_equal(resumed.best.genome, staged.best.genome)


def test_a_new_stage_forgets_the_record_and_keeps_the_population(tiny_evolver):
    ev, _, _ = tiny_evolver
    state = ev.init()
    state = state._replace(best_fitness=np.float32(5.0), best_generation=np.int32(3))
    state = state._replace(strategy=state.strategy.replace(evaluations=state.strategy.evaluations + 2))
    new = curriculum.restart(state)
    assert float(new.best_fitness) == -np.inf and int(new.best_generation) == -1
    assert not np.asarray(new.strategy.evaluations).any()
    assert np.array_equal(new.strategy.population, state.strategy.population)
    assert np.array_equal(new.strategy.fitness, state.strategy.fitness)


def test_stage_configs_and_values():
    cfg = _cfg(4)
    assert curriculum.values(cfg) == [0.04, 0.05] and curriculum.n_stages(cfg) == 2
    assert curriculum.stage_config(cfg, 0).world.step_height_ratio == 0.04
    assert curriculum.stage_config(cfg, 1) is cfg
    stairs = cfg.replace(**{"world.terrain": "stairs", "world.goal_x": 1.6, "curriculum.key": "world.stairs",
                            "curriculum.stages": "1, 2"})  # fmt: skip
    assert curriculum.values(stairs) == [1, 2, 3]
    assert curriculum.n_stages(config.default_config()) == 1


@pytest.mark.parametrize(
    ("updates", "match"),
    [
        ({"curriculum.key": "ga.population"}, "a curriculum raises one of world.step_height_ratio"),
        ({"curriculum.stages": ""}, "with no curriculum.stages: give the values before"),
        ({"curriculum.stages": "0.03,abc"}, "'abc' is not a number"),
        ({"curriculum.stages": "0.03,0.05"}, "a value repeats"),
        ({"ga.until_success": False}, "set ga.until_success=true"),
        (
            {"curriculum.stages": "0.03,-0.1"},
            r"curriculum stage 1 \(world.step_height_ratio=-0.1\) makes no run",
        ),
    ],
)
def test_a_curriculum_that_cannot_run_is_refused_with_what_to_change(updates, match):
    with pytest.raises(ConfigError, match=match):
        config.validate(_cfg(4).replace(updates))


def test_a_sweep_refuses_a_curriculum(tmp_path):
    with pytest.raises(ConfigError, match="a curriculum .* runs with python -m quadstep.train"):
        qs.sweep(_cfg(4), seeds=[0, 1], outs=[tmp_path / "a", tmp_path / "b"], log="quiet")
    assert not any(tmp_path.iterdir())
