"""The verdict's sensitivity: replicates of one genome with the last bits perturbed."""

import importlib.util
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from quadstep import engines
from quadstep.model import rollout
from quadstep.runs.run import load
from quadstep.studies import sensitivity

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def genome_and_starts(tiny_world, tiny_cfg):
    g = np.asarray(jax.random.normal(jax.random.key(5), (tiny_cfg.ann.n_genes,)), np.float32) * 0.3
    starts = jax.tree.map(np.asarray, rollout.sample_starts(tiny_world, tiny_cfg, jax.random.key(6), 3))
    return g, starts


def test_replicate_zero_is_the_genome_and_the_others_are_perturbed(tiny_world, tiny_cfg, genome_and_starts):
    g, starts = genome_and_starts
    s = sensitivity.spread(jax.random.key(0), tiny_world, tiny_cfg, g, starts, replicates=3, ulps=100_000)
    assert s.success.shape == s.fitness.shape == (3, 3) and s.counts.shape == (3,)
    alone = engines.make(tiny_world, tiny_cfg, 1, 3, name="native").evaluate(g, starts)
    np.testing.assert_array_equal(s.fitness[0], alone.summary.fitness)
    assert (s.fitness[1:] != s.fitness[0]).any(axis=1).all()  # each replicate has its own noise


def test_no_noise_gives_identical_replicates(tiny_world, tiny_cfg, genome_and_starts):
    g, starts = genome_and_starts
    s = sensitivity.spread(jax.random.key(0), tiny_world, tiny_cfg, g, starts, replicates=3, ulps=0)
    np.testing.assert_array_equal(s.fitness, np.broadcast_to(s.fitness[0], s.fitness.shape))
    assert not s.chaotic.any() and len(set(s.counts.tolist())) == 1


@pytest.mark.parametrize(
    ("kw", "match"),
    [({"replicates": 0}, "replicates=0"), ({"ulps": -1}, "ulps=-1"), ({"ulps": 0.5}, "ulps=0.5")],
)
def test_bad_arguments_are_refused(tiny_world, tiny_cfg, genome_and_starts, kw, match):
    g, starts = genome_and_starts
    with pytest.raises(ValueError, match=match):
        sensitivity.spread(jax.random.key(0), tiny_world, tiny_cfg, g, starts, **kw)
    with pytest.raises(ValueError, match="one genome"):
        sensitivity.spread(jax.random.key(0), tiny_world, tiny_cfg, g[:-1], starts)


def test_the_cli_tabulates_a_run(tiny_run, tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("sensitivity_cli", ROOT / "experiments" / "sensitivity.py")
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    run_dir, _ = tiny_run
    out = tmp_path / "rows.json"
    assert cli.main([str(run_dir), "--replicates", "2", "--starts", "validation", "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())
    assert row["starts"] == "validation" and len(row["replicates"]) == 2 and row["ulps"] == 1
    assert set(row["paths"]) == {"native"} and row["n"] == load(run_dir).cfg.ga.champion_starts
    assert "| seed | starts | bar |" in capsys.readouterr().out
    # a bad directory after a good one: an error line, and the good row is kept
    assert cli.main([str(run_dir), str(tmp_path / "nothing"), "--replicates", "1", "--out", str(out)]) == 2
    assert "error:" in capsys.readouterr().err and len(json.loads(out.read_text())) == 1
    assert cli.main([str(run_dir), "--replicates", "0"]) == 2
    assert "--replicates 0" in capsys.readouterr().err
