"""The memory a run will need, checked before anything is allocated or written: every size
that scales it is in the estimate, a block longer than the run is clipped, and XLA's own
account of the compiled block is checked too."""

import shutil
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import TINY_TRAIN, assert_one_error_line, in_process, snapshot

import quadstep as qs
from quadstep.cli import train  # the command line under test
from quadstep.errors import RunError
from quadstep.evolve.strategies import GAConfig
from quadstep.runs import memory

SIZES = {
    "ga.population": 16,
    "rollout.n_starts": 4,
    "ga.generations_per_call": 4,
    "ga.champion_starts": 16,
    "ga.confirm_starts": 16,
    "ga.champion_candidates": 16,
    "success.heldout_starts": 16,
    "rollout.episode_seconds": 2.0,
}
"""Each size that scales a run's memory, at a value above tiny_cfg's."""


@pytest.mark.parametrize("key", sorted(SIZES))
def test_every_size_that_scales_memory_raises_the_estimate(key, tiny_world, tiny_cfg):
    base = tiny_cfg.replace(**{"ga.generations": 100, "ga.champion_starts": 8, "ga.confirm_starts": 8})
    bigger = base.replace(**{key: SIZES[key]})
    small, big = (memory.memory_needs(c, tiny_world, "native") for c in (base, bigger))
    assert all(big[k] >= small[k] for k in small) and any(big[k] > small[k] for k in small), key


def test_a_block_longer_than_the_run_is_clipped_to_it():
    assert GAConfig(generations=3, generations_per_call=2**31 - 1).block == 3
    assert GAConfig(generations=180, generations_per_call=5).block == 5


def test_the_estimate_covers_what_xla_reports_for_the_compiled_block(tiny_evolver, tiny_world, tiny_cfg):
    ev, mx, rep = tiny_evolver
    import jax

    compiled = ev.block.lower(mx, jax.device_put(ev.init(), rep), np.int32(tiny_cfg.ga.generations)).compile()
    stats = compiled.memory_analysis()
    xla = stats.argument_size_in_bytes + stats.output_size_in_bytes + stats.temp_size_in_bytes
    need = memory.memory_needs(tiny_cfg, tiny_world, ev.engine)
    assert xla <= need["generation"] + need["block"], (xla, need)
    memory.check_compiled(compiled, "the tiny block")  # fits


def test_a_compiled_program_larger_than_the_machine_is_refused():
    huge = SimpleNamespace(argument_size_in_bytes=0, output_size_in_bytes=2**50, temp_size_in_bytes=0)
    with pytest.raises(RunError, match="needs .* GiB of memory.*ga.generations_per_call"):
        memory.check_compiled(SimpleNamespace(memory_analysis=lambda: huge), "the block")


def _copy(run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(run, out)
    return out, snapshot(out)


def test_a_start_set_too_large_for_memory_is_refused_and_the_old_run_kept(tiny_run, tmp_path, capsys):
    out, before = _copy(tiny_run[0], tmp_path)
    p = in_process(
        train.main,
        [*TINY_TRAIN, "--set", "ga.champion_starts=100000000", "--overwrite", "--out", str(out)],
        capsys,
    )
    assert_one_error_line(p.returncode, p.stderr, "ga.champion_starts")
    assert snapshot(out) == before


def test_a_block_longer_than_the_run_runs_the_run(tiny_cfg, tmp_path):
    """tiny_cfg's shapes, its block of 2 generations reached by clipping (compiled already)."""
    cfg = tiny_cfg.replace(**{"ga.generations": 2, "ga.generations_per_call": 2**31 - 1})
    lines: list[str] = []
    run = qs.train(cfg, seed=0, out=tmp_path / "r", plots=False, video=False, log=lines.append)
    assert any("is longer than the run: blocks of 2" in line for line in lines), lines
    assert len(run.metrics) == 2 and run.cfg.ga.generations_per_call == 2**31 - 1
