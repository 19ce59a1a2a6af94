"""The strategy study: arms, budgets, the ES settings reaching evosax, the figures over seeds."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadstep import config
from quadstep.errors import RunError
from quadstep.evolve import generation as evolve
from quadstep.studies import strategies as st

ROOT = Path(__file__).resolve().parent.parent


def test_every_arm_makes_a_valid_config_of_the_same_budget():
    from quadstep.model import rollout

    for a in st.ARMS:
        for setting in a.search or ({},):
            cfg = st.arm_config(a, setting)
            assert cfg.ga.until_success and cfg.ga.champion_starts >= 1
            per_gen = rollout.env_steps_per_generation(cfg)
            assert st.BUDGET - per_gen < cfg.ga.generations * per_gen <= st.BUDGET
    assert st.arm_config(st.arm("default")).ga.generations == config.default_config().ga.generations
    assert st.arm_config(st.arm("default")).ga.strategy == "averaging_ga"
    # the arms measured before the default's 64 genomes keep the 128 they ran with
    assert st.arm_config(st.arm("default")).ga.population == 64
    # population_64 is the default with the unstaged check every arm before it ran with
    before = st.arm_config(st.arm("default")).replace(st.MEASURED_BEFORE)
    assert config.to_dict(st.arm_config(st.arm("population_64"))) == config.to_dict(before)
    assert st.arm_config(st.arm("default")).ga.check_first_starts == 8
    staged = {a.name for a in st.ARMS if st.arm_config(a).ga.check_first_starts}
    assert staged == {"default", "check_first_8"}
    small = st.arm_config(st.arm("population_32"))
    assert (small.ga.population, small.ga.generations, small.ga.generations_per_call) == (32, 360, 10)
    old = st.arm_config(st.arm("population_128"))
    assert (old.ga.population, old.ga.generations) == (128, 90)
    for a in st.ARMS:
        if a.name not in (
            "default",
            "population_64",
            "population_64_call_10",
            "population_32",
            "check_first_8",
            "worst_of_8",
            "paper_plain",
        ):
            assert st.arm_config(a, (a.search or ({},))[0]).ga.population == 128, a.name
    # the ablations are of the GA they ran with, the default before 17 December
    for name in ("elitist", "no_elites", "mean_of_4", "one_start", "worst_of_8"):
        assert st.arm_config(st.arm(name)).ga.strategy == "elitist_ga", name
    plain = st.arm_config(st.arm("paper_plain"))
    assert plain.ga.strategy == "simple_ga" and plain.rollout.n_starts == 1 and plain.ga.generations == 360
    with pytest.raises(RunError, match="unknown arm 'cmaes'.*cma_es"):
        st.arm("cmaes")


@pytest.mark.parametrize("name", ["open_es", "pgpe", "snes", "cma_es", "sep_cma_es"])
def test_an_es_samples_at_the_configured_std(name):
    """ga.mutation_std reaches the strategy: the first samples spread by it around the mean
    (evosax's own defaults, std 1.0, are twenty times the scale of these genomes)."""
    cfg = config.default_config().replace(
        **{"ga.strategy": name, "ga.population": 64, "ga.mutation_std": 0.05}
    )
    s, p = evolve.make_strategy(cfg.ga, cfg.ann.n_genes)
    mean = jnp.zeros(cfg.ann.n_genes)
    state = s.init(jax.random.key(0), mean, p)
    asked, _ = s.ask(jax.random.key(1), state, p)
    assert asked.shape == (64, cfg.ann.n_genes)
    assert float(jnp.std(asked - mean)) == pytest.approx(0.05, rel=0.2)


def _outcome(seed, t, ok=True, stopped=True):
    return {
        "seed": seed, "succeeded": ok, "succeeded_native": ok, "stopped": stopped,
        "false_stop": stopped and not ok, "time_to_success_s": t if ok else None,
        "best_fitness": 100.0 + seed, "wall_s": (t or 500.0) + 20, "heldout_mjx": 0.9 if ok else 0.1,
        "heldout_native": 0.9 if ok else 0.1, "generations_run": 10, "env_steps": 1_000_000 * (seed + 1),
    }  # fmt: skip


def test_the_figures_over_seeds_count_a_failed_seed_as_never():
    outs = [_outcome(0, 100.0), _outcome(1, 200.0), _outcome(2, 300.0), _outcome(3, None, ok=False)]
    s = st.summarise(outs)
    assert (s["seeds"], s["successes"], s["false_stops"]) == (4, 3, 1)
    assert s["median_s"] == 250.0 and s["worst_s"] == np.inf
    lo, hi = s["median_ci95_s"]
    assert 100.0 <= lo <= 250.0 <= hi
    assert st.search_score(outs) == (3, -250.0, 101.5)


def test_the_report_tabulates_and_plots_what_ran(tmp_path):
    for name, i, t in [("default", 0, 90.0), ("default", 1, 150.0), ("paper_plain", 0, None)]:
        d = tmp_path / name / f"seed{i}"
        d.mkdir(parents=True)
        (d / st.OUTCOME).write_text(json.dumps(_outcome(i, t, ok=t is not None, stopped=t is not None)))
    text = st.report(tmp_path, st.ARMS)
    assert "| default | defaults | 2 | 2/2 | 2/2 | 0 | 120 [90, 150] | 105–135 | 150 | 1.5 | 100 |" in text
    assert "| paper_plain | `experiments/paper_plain.json` | 1 | 0/1 |" in text  # its base is its setting
    assert "cma_es" not in text  # nothing ran
    assert (tmp_path / "strategies.png").stat().st_size > 0
    assert json.loads((tmp_path / "strategies.json").read_text())["default"]["successes"] == 2


def test_an_exported_record_rebuilds_the_report_without_the_run_directories(tmp_path):
    out, kept = tmp_path / "study", tmp_path / "record"
    for i, t in enumerate([90.0, 150.0]):
        d = out / "default" / f"seed{i}"
        d.mkdir(parents=True)
        (d / st.OUTCOME).write_text(json.dumps(_outcome(i, t)))
        (d / "metrics.csv").write_text("big\n")  # a run directory's files stay behind
    config.save(st.arm_config(st.arm("default")), out / "default" / "config.json")
    # a record of a run whose table showed no best fitness (transcribed) is kept as it is
    old = {**_outcome(2, None, ok=False, stopped=False), "best_fitness": None, "wall_s": None}
    old["machine"] = {"cpu": "another CPU", "cores": 2}  # the others name none: two kinds
    (kept / "default" / "seed2").mkdir(parents=True)
    (kept / "default" / "seed2" / st.OUTCOME).write_text(json.dumps(old))
    written = st.export(out, kept)
    assert sorted(p.relative_to(kept).as_posix() for p in written) == [
        "default/config.json", "default/seed0/outcome.json", "default/seed1/outcome.json"
    ]  # fmt: skip
    assert not (kept / "default" / "seed0" / "metrics.csv").exists()
    text = st.report(kept, st.ARMS)
    assert (
        "| default * | defaults | 3 | 2/3 | 2/3 | 0 | 150 [90, never] | 120–never | never | 2.0 | 100 |"
        in text
    )
    assert "more than one CPU model" in text and "more than one CPU model" not in st.table(out, st.ARMS)
    with pytest.raises(RunError, match="the study's own directory"):
        st.export(out, out)


def test_the_report_shows_the_search_and_its_choice(tmp_path):
    rows = [
        {"setting": {"ga.mutation_std": 0.03}, "successes": 0, "seeds": 2, "median_s": float("inf"),
         "median_best_fitness": 410.2},
        {"setting": {"ga.mutation_std": 0.1}, "successes": 1, "seeds": 2, "median_s": 140.0,
         "median_best_fitness": 980.0},
    ]  # fmt: skip
    (tmp_path / st.SEARCH).mkdir()
    found = {"cma_es": {"seeds": [1000, 1001], "budget": 23_040_000, "settings": rows, "chosen": 1}}
    (tmp_path / st.SEARCH / "search.json").write_text(json.dumps(found))
    st.report(tmp_path, st.ARMS)
    text = (tmp_path / "strategies.md").read_text()
    assert "| cma_es | ga.mutation_std=0.03 | 1000,1001 | 23.0 M | 0/2 | never | 410 |  |" in text
    assert "| cma_es | ga.mutation_std=0.1 | 1000,1001 | 23.0 M | 1/2 | 140 | 980 | yes |" in text
    assert st.chosen_setting(tmp_path, st.arm("cma_es")) == {"ga.mutation_std": 0.1}


def test_an_arm_without_its_search_is_refused(tmp_path):
    with pytest.raises(RunError, match="--search first"):
        st.chosen_setting(tmp_path, st.arm("cma_es"))
    assert st.chosen_setting(tmp_path, st.arm("default")) == {}


def test_a_finished_run_of_another_config_is_refused_not_kept(tmp_path):
    """An arm whose setting changed since its runs (the default, 18 December) must not
    count them as its own: the study names the directory to move, trains nothing."""
    run_dir = tmp_path / "default" / "seed0"
    run_dir.mkdir(parents=True)
    config.save(st.arm_config(st.arm("population_128")), run_dir.parent / "config.json")
    (run_dir / st.OUTCOME).write_text(json.dumps({"seed": 0}))
    with pytest.raises(RunError, match="another config than arm default's today; move"):
        st.train_one(st.arm_config(st.arm("default")), 0, run_dir)
    assert json.loads((run_dir / st.OUTCOME).read_text()) == {"seed": 0}


def test_the_command_has_help():
    p = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "strategies.py"), "--help"],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 0 and "--search" in p.stdout and "paper_plain" in p.stdout


def test_an_es_mean_is_a_champion_candidate(tiny_world, tiny_cfg):
    """A distribution-based strategy never scores its mean; the champion's choice and the
    stop still consider it (its training fitness NaN until the choice scores it)."""
    cfg = tiny_cfg.replace(**{"ga.strategy": "snes"})
    state = evolve.Evolver(tiny_world, cfg, seed=0, engine="native").init()
    assert len(evolve.champion_candidates(state, 2)[0]) == 1  # the mean is the best-so-far, the prior
    state = state._replace(strategy=state.strategy.replace(mean=state.strategy.mean + 0.01))
    genomes, fits, gens = evolve.champion_candidates(state, 2)
    np.testing.assert_array_equal(genomes[-1], np.asarray(state.strategy.mean))
    assert np.isnan(fits[-1]) and not np.isnan(fits[:-1]).any() and gens[-1] == -1
    ga_state = evolve.Evolver(tiny_world, tiny_cfg, seed=0, engine="native").init()
    assert not np.isnan(evolve.champion_candidates(ga_state, 2)[1]).any()  # a GA has no mean
