"""Warm starts (``--init-from``, ``qs.train(..., init=run)``): a new run on another config
begins from another run's last population, records where it came from, refuses a
source of another network, and resumes bit for bit from what it began with.

The warm run changes only what no compiled program reads (``video.width``), so it reuses the
tiny runs' compiled programs; another world or GA setting is the same code path."""

import json
import shutil

import numpy as np
import pytest

import quadstep as qs
from quadstep.cli import train  # the command line under test
from quadstep.runs import checkpoint, rundir, warm


def _other(cfg):
    return cfg.replace(**{"video.width": 320, "ga.generations": 2})


@pytest.fixture(scope="module")
def warm_run(tiny_run, tiny_cfg, tmp_path_factory):
    """tiny_run's population, two generations of another config."""
    out = tmp_path_factory.mktemp("warm") / "run"
    run = qs.train(_other(tiny_cfg), seed=5, out=out, init=tiny_run[0], plots=False, video=False, log="quiet")
    return run


def test_a_warm_start_begins_from_the_sources_last_population(warm_run, tiny_run):
    src = tiny_run[0]
    arrays, meta = checkpoint.read(checkpoint.listing(src)[0][1])
    record = warm_run.meta["init_from"]
    assert record == {"run": str(src), "from": "population", "generation": meta["generation"]}
    began = rundir.read_init(warm_run.dir, warm_run.cfg.ann.n_genes)
    assert np.array_equal(began, arrays["state.strategy.population"])
    assert warm_run.cfg.video.width == 320 and warm_run.finished


def test_a_champion_seeds_a_population_of_its_mutants(tiny_evolver, tiny_cfg):
    ev, _, _ = tiny_evolver
    champion = np.linspace(-1, 1, tiny_cfg.ann.n_genes, dtype=np.float32)
    pop = np.asarray(ev.init(champion).strategy.population)
    assert pop.shape == (tiny_cfg.ga.population, tiny_cfg.ann.n_genes)
    assert np.array_equal(pop[0], champion)
    spread = np.std(pop[1:] - champion)
    assert 0.5 * tiny_cfg.ga.mutation_std < spread < 2 * tiny_cfg.ga.mutation_std


def test_a_source_of_another_network_is_refused_with_the_reason(tiny_run, tiny_cfg, tmp_path):
    with pytest.raises(qs.QuadstepError, match="its network .* is not this run's .*ann.hidden=12"):
        warm.read(tiny_run[0], tiny_cfg.replace(**{"ann.hidden": 12}), population_based=True)
    with pytest.raises(qs.QuadstepError, match="no such run directory"):
        warm.read(tmp_path / "nothing", tiny_cfg, population_based=True)
    with pytest.raises(qs.QuadstepError, match="a resume continues from its own checkpoints"):
        qs.train(tiny_cfg, seed=3, out=tiny_run[0], resume=True, init=tiny_run[0], log="quiet")


def test_a_warm_run_resumed_from_nothing_is_the_same_run(warm_run, tmp_path, capsys):
    """Its checkpoints lost, the run resumes from init.npz (not the source, which may have
    changed since) and makes the same generations."""
    out = tmp_path / "run"
    shutil.copytree(warm_run.dir, out)
    shutil.rmtree(out / checkpoint.CKPT_DIR)
    for name in (rundir.SUMMARY, rundir.BEST, rundir.HISTORY):
        (out / name).unlink()
    meta = json.loads((out / rundir.RUN).read_text())
    meta.pop("finished")
    meta["init_from"]["run"] = str(tmp_path / "gone")  # the source is not read again
    (out / rundir.RUN).write_text(json.dumps(meta))
    assert train.main(["--resume", str(out), "-q", "--no-video", "--no-plots"]) == 0, capsys.readouterr().err
    again = qs.load(out)
    strip = lambda rows: [{k: v for k, v in r.items() if k not in rundir.WALL_FIELDS} for r in rows]  # noqa: E731
    same = lambda rows: json.dumps(strip(rows), sort_keys=True)  # noqa: E731  (NaN == NaN as text)
    assert same(again.metrics) == same(warm_run.metrics)
    assert np.array_equal(again.best_genome, warm_run.best_genome)
