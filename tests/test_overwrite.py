"""``--overwrite`` loses nothing until the new run has finished its first block: the old
run is set aside in the directory and put back, byte for byte, if the new run fails at any
step before that (an error, a signal, running out of memory), and by the next command on
the directory if the new run was killed outright."""

import os
import shutil
from pathlib import Path

import pytest
from conftest import TINY, TINY_TRAIN
from conftest import snapshot as _snapshot

import quadstep as qs
from quadstep.cli import train  # the command line under test
from quadstep.runs import checkpoint, lifecycle, rundir


def _fake_run(d: Path) -> Path:
    """A run directory's kinds of files (no physics needed to move files)."""
    (d / checkpoint.CKPT_DIR).mkdir(parents=True)
    (d / rundir.TENSORBOARD).mkdir()
    (d / "eval-mjx-heldout0").mkdir()
    for name in (rundir.CONFIG, rundir.RUN, rundir.METRICS, rundir.BEST, rundir.SUMMARY, "path.png"):
        (d / name).write_bytes(os.urandom(64))
    (d / checkpoint.CKPT_DIR / "ckpt-000004.npz").write_bytes(os.urandom(64))
    (d / rundir.TENSORBOARD / "events.out.tfevents.1.host").write_bytes(os.urandom(64))
    (d / "eval-mjx-heldout0" / "episode.json").write_bytes(os.urandom(64))
    (d / "my-notes.txt").write_text("the user's own file")
    return d


def _new_run_writes(d: Path) -> None:
    for name in (rundir.RUN, rundir.CONFIG, rundir.METRICS, "fitness.png"):
        (d / name).write_bytes(b"new")
    (d / checkpoint.CKPT_DIR).mkdir(exist_ok=True)
    (d / checkpoint.CKPT_DIR / "ckpt-000002.npz").write_bytes(b"new")


def test_set_aside_then_restore_gives_back_the_run_byte_for_byte(tmp_path):
    d = _fake_run(tmp_path / "run")
    before = _snapshot(d)
    moved = rundir.set_aside(d)
    assert len(moved) == 9 and (d / "my-notes.txt").exists()
    assert not rundir.existing(d) and not (d / "eval-mjx-heldout0").exists()
    _new_run_writes(d)
    assert rundir.restore(d)
    assert _snapshot(d) == before and not (d / rundir.ASIDE).exists()
    assert not rundir.restore(d)  # nothing aside: nothing done


def test_a_restore_or_a_move_cut_off_half_way_finishes_on_the_next_try(tmp_path):
    d = _fake_run(tmp_path / "run")
    before = _snapshot(d)
    # cut off while setting aside: half the files moved, the marker still there
    aside = d / rundir.ASIDE
    rundir.set_aside(d)
    (aside / ".moving").touch()
    os.replace(aside / rundir.BEST, d / rundir.BEST)
    assert rundir.restore(d) and _snapshot(d) == before
    # cut off while putting back: the new run's files gone, half the old ones back
    rundir.set_aside(d)
    _new_run_writes(d)
    rundir.clear(d)
    (aside / ".restoring").touch()
    os.replace(aside / rundir.CONFIG, d / rundir.CONFIG)
    assert rundir.restore(d) and _snapshot(d) == before


def test_a_replaced_run_is_kept_until_the_first_block_is_done(tmp_path):
    d = _fake_run(tmp_path / "run")
    rundir.set_aside(d)
    rundir.drop_aside(d)
    assert not (d / rundir.ASIDE).exists() and (d / "my-notes.txt").exists()
    assert not rundir.existing(d)


@pytest.fixture(scope="module")
def old_run(tiny_run, tmp_path_factory):
    """A copy of the finished tiny run and its bytes."""
    src, _ = tiny_run
    return src, _snapshot(src)


def _then_fail(fn, error):
    def wrapped(*a, **k):
        fn(*a, **k)
        raise error

    return wrapped


STEPS = [
    ("rundir.set_aside", RuntimeError("injected")),
    ("rundir.write_meta", KeyboardInterrupt()),
    ("rundir.write_config", OSError(28, "No space left on device")),
    ("rundir.write_metrics", RuntimeError("injected")),
    ("lifecycle.Progress.record", MemoryError("RESOURCE_EXHAUSTED: out of memory")),
    ("rundir.write_history", RuntimeError("injected")),
    ("checkpoint.save", RuntimeError("injected")),
]


@pytest.mark.parametrize(("step", "error"), STEPS, ids=[s for s, _ in STEPS])
def test_a_new_run_that_fails_at_any_step_before_its_first_block_leaves_the_old_run(
    old_run, tmp_path, monkeypatch, step, error
):
    src, before = old_run
    out = tmp_path / "run"
    shutil.copytree(src, out)
    assert _snapshot(out) == before
    owner, name = step.rsplit(".", 1)
    target = {"rundir": rundir, "checkpoint": checkpoint, "lifecycle.Progress": lifecycle.Progress}[owner]
    monkeypatch.setattr(target, name, _then_fail(getattr(target, name), error))
    cfg = qs.default_config().replace(**{"ga.population": 8, "ga.generations": 3, **TINY})
    with pytest.raises(type(error)):
        qs.train(cfg, seed=4, out=out, overwrite=True, plots=False, video=False, log="quiet")
    assert _snapshot(out) == before, f"the old run changed after a failure at {step}"


def test_a_new_run_killed_outright_is_undone_by_the_next_command(old_run, tmp_path, capsys):
    """What a kill -9 between the set-aside and the first block leaves (the old run aside, the
    new run's first files), and what the next command makes of it."""
    src, before = old_run
    out = tmp_path / "run"
    shutil.copytree(src, out)
    rundir.set_aside(out)
    _new_run_writes(out)
    capsys.readouterr()
    rc = train.main([*TINY_TRAIN, "--no-video", "--no-plots", "--out", str(out)])
    got = capsys.readouterr()
    assert rc == 2 and "put back the run" in got.out, got
    assert "already holds a run" in got.err
    assert _snapshot(out) == before
