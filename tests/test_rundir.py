"""The run directory cannot be lost: --overwrite replaces only what a run writes and only once
the new run is known to start; one process at a time; a resume is exact or refused; every file
is written whole (strict JSON, atomic plots and videos); what --resume needs is in the checkpoint.

Most cases run ``quadstep.train.main`` in this process on a copy of the session's tiny run and
are refused before anything is compiled.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY
from conftest import assert_one_error_line as _refused
from conftest import snapshot as _snapshot

from quadstep import atomic
from quadstep.cli import train  # the command line under test
from quadstep.runs import checkpoint, rundir


def _main(args, capsys) -> tuple[int, str]:
    capsys.readouterr()
    rc = train.main([*args, "--cache-dir", ""])
    return rc, capsys.readouterr().err


@pytest.fixture
def finished(tiny_run, tmp_path) -> Path:
    """A copy of the session's finished tiny run (seed 3), with a user's own files beside ours."""
    d = tmp_path / "run"
    shutil.copytree(tiny_run[0], d)
    (d / "checkpoints" / "my-notes.txt").write_text("mine")
    (d / "tensorboard").mkdir(exist_ok=True)
    (d / "tensorboard" / "my-plot.png").write_bytes(b"mine too")
    (d / "README.txt").write_text("the user's")
    return d


def _tiny_args(run_dir: Path) -> list[str]:
    cfg = json.loads((run_dir / "config.json").read_text())
    keep = (*TINY, "video.width", "video.height")
    sets = [f"{k}={json.dumps(cfg[k.split('.')[0]][k.split('.')[1]])}" for k in keep]
    return [
        "--population",
        "8",
        "--generations",
        "3",
        "--seed",
        "3",
        *[a for s in sets for a in ("--set", s)],
    ]


@pytest.mark.parametrize(
    "extra, fragments",
    [
        (["--population", "10000000"], ["ga.population", "memory"]),  # passed validation, then OOM
        (["--generations", "3000000000"], ["ga.generations"]),  # an int32 overflow inside jax
    ],
    ids=["population 1e7", "generations 3e9"],
)
def test_a_run_that_cannot_start_does_not_touch_the_run_it_would_overwrite(
    finished, capsys, extra, fragments
):
    """--overwrite with a value that passes the flag's type but cannot run: refused before
    anything is compiled or deleted."""
    before = _snapshot(finished)
    rc, err = _main([*_tiny_args(finished), *extra, "--out", str(finished), "--overwrite"], capsys)
    _refused(rc, err, *fragments)
    assert _snapshot(finished) == before


def test_places_that_cannot_be_written_are_found_before_any_work(finished, tmp_path, capsys):
    """--out or --cache-dir under a regular file: one line, before training or an episode runs."""
    from quadstep.cli import evaluate

    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    rc, err = _main([*_tiny_args(finished), "--out", str(a_file / "run")], capsys)
    _refused(rc, err, "--out", "not a directory")
    capsys.readouterr()
    rc = train.main([*_tiny_args(finished), "--out", str(tmp_path / "new"), "--cache-dir", str(a_file / "c")])
    _refused(rc, capsys.readouterr().err, "--cache-dir", "cannot be used for the compilation cache")
    assert not (tmp_path / "new").exists()
    before = _snapshot(finished)
    rc = evaluate.main([str(finished), "--out", str(a_file / "ev"), "--cache-dir", ""])
    _refused(rc, capsys.readouterr().err, "not a directory")
    assert _snapshot(finished) == before


def test_overwrite_removes_only_what_a_run_writes(finished):
    """The files a run writes go; a user's files in the run directory, in checkpoints/ and in
    tensorboard/ stay."""
    mine = {p: p.read_bytes() for p in (finished / "README.txt", finished / "checkpoints" / "my-notes.txt",
                                        finished / "tensorboard" / "my-plot.png")}  # fmt: skip
    assert rundir.existing(finished)
    rundir.check_target(finished, overwrite=True)
    removed = rundir.clear(finished)
    assert {p.name for p in removed} >= {"config.json", "run.json", "metrics.csv", "best.npz", "summary.json"}
    assert not rundir.existing(finished) and not checkpoint.listing(finished)
    assert {p: p.read_bytes() for p in mine} == mine


def test_a_config_json_that_quadstep_did_not_write_is_never_overwritten(tmp_path, capsys):
    d = tmp_path / "someone-elses"
    d.mkdir()
    (d / "config.json").write_text('{"name": "my web app", "port": 8080}\n')
    before = _snapshot(d)
    rc, err = _main(["--population", "16", "--out", str(d), "--overwrite"], capsys)
    _refused(rc, err, "config.json", "not a quadstep config", "another --out")
    assert _snapshot(d) == before


def test_a_second_process_is_refused_while_a_run_holds_the_directory(finished, capsys):
    before = _snapshot(finished)
    with rundir.lock(finished):
        rc, err = _main(["--resume", str(finished)], capsys)
        _refused(rc, err, "another process is writing", str(finished))
        rc, err = _main([*_tiny_args(finished), "--out", str(finished), "--overwrite"], capsys)
        _refused(rc, err, "another process is writing")
    assert _snapshot(finished) == before
    with rundir.lock(finished):  # released when the holder ends, so it can be taken again
        pass


def test_a_resume_with_another_engine_is_refused(finished, capsys):
    meta = json.loads((finished / "run.json").read_text())
    assert meta["engine"] == "native"  # rollout.engine="auto" on a CPU
    meta["engine"] = "mjx"  # as a run from before the native engine reads
    rundir.write_meta(finished, meta)
    before = _snapshot(finished)
    rc, err = _main(["--resume", str(finished), "--generations", "4"], capsys)
    _refused(rc, err, "mjx engine", "rollout.engine='mjx'")
    assert _snapshot(finished) == before


def test_a_resume_of_an_mjx_run_on_another_device_count_is_refused(finished, capsys):
    meta = json.loads((finished / "run.json").read_text())
    meta.update(engine="mjx", devices=["TFRT_CPU_0", "TFRT_CPU_1"])  # an MJX run, sharded over 2
    rundir.write_meta(finished, meta)
    before = _snapshot(finished)
    args = ["--resume", str(finished), "--generations", "4", "--engine", "mjx", "--devices", "1"]
    rc, err = _main(args, capsys)
    _refused(rc, err, "2 devices", "--devices 2")
    assert _snapshot(finished) == before


def test_json_files_are_strict_json(tmp_path):
    """summary.json can hold no NaN (not JSON): non-finite numbers are written as null."""
    rundir.write_summary(tmp_path, {"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": -float("inf")}})
    text = (tmp_path / rundir.SUMMARY).read_text()
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in summary.json")) == {
        "a": None, "b": [1.0, None], "c": {"d": None}
    }  # fmt: skip


def test_plots_and_videos_are_written_whole_or_not_at_all(tmp_path, monkeypatch):
    """A write that fails half-way (a full disk) leaves the old file, or none: no 0-byte plot, no
    truncated best.mp4 that would later count as the video."""
    import matplotlib.figure

    from quadstep.viz import plots, video

    rows = [
        {"generation": g, "best": 1.0 + g, "mean": 1.0, "std": 0.1, "best_ever": 1.0 + g} for g in range(3)
    ]
    good = plots.fitness_curve(rows, tmp_path / "fitness.png", "min").read_bytes()

    def full_disk(self, fh, *a, **k):
        fh.write(b"\x89PNG half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", full_disk)
    with pytest.raises(OSError, match="No space"):
        plots.fitness_curve(rows, tmp_path / "fitness.png", "min")
    with pytest.raises(OSError, match="No space"):
        plots.fitness_curve(rows, tmp_path / "new.png", "min")
    monkeypatch.undo()
    assert (tmp_path / "fitness.png").read_bytes() == good and not (tmp_path / "new.png").exists()

    def frames():
        yield np.zeros((16, 16, 3), np.uint8)
        raise KeyboardInterrupt  # the render stopped half-way

    with pytest.raises(KeyboardInterrupt):
        video.write(tmp_path / "best.mp4", frames(), fps=25)
    assert not (tmp_path / "best.mp4").exists()
    assert not list(tmp_path.glob(".*.tmp-*"))


def test_what_resume_needs_is_in_the_checkpoint(finished):
    """best_history.npz can be rebuilt from the checkpoint: a missing or truncated one does not
    stop a resume."""
    from quadstep import config

    ck_path = checkpoint.listing(finished)[0][1]
    arrays, meta = checkpoint.read(ck_path)
    history = rundir.read_history(finished)
    assert history, "the tiny run raised its best at least once"
    stored = checkpoint.history_of(arrays)
    assert [(g, f) for g, _, f in stored] == [(g, f) for g, _, f in history]
    for (_, a, _), (_, b, _) in zip(stored, history, strict=True):
        np.testing.assert_array_equal(a, b)
    assert meta["config"] == config.to_dict(config.load(finished / "config.json"))


def test_a_failed_write_leaves_no_temporary_behind(tmp_path):
    target = tmp_path / "x.json"
    atomic.atomic_write_json(target, {"a": 1})

    def boom(fh):
        fh.write(b"{")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        atomic.atomic_write(target, boom)
    assert json.loads(target.read_text()) == {"a": 1} and sorted(tmp_path.iterdir()) == [target]


def test_a_full_disk_is_one_error_line_and_the_run_resumes_to_the_same_result(
    tiny_run, tmp_path, cache_dir, capsys, monkeypatch
):
    """The second checkpoint hits a full disk: one error line that says how to resume, exit 1,
    the first checkpoint intact; the resumed run ends as the session's uninterrupted tiny run."""
    from conftest import TINY_TRAIN

    out = tmp_path / "run"
    real_save, calls = checkpoint.save, []

    def full_disk(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(checkpoint.path_for(out, 3)))
        return real_save(*a, **k)

    monkeypatch.setattr(checkpoint, "save", full_disk)
    video = ["--set", "video.width=160", "--set", "video.height=96", "--no-video"]
    capsys.readouterr()
    rc = train.main([*TINY_TRAIN, *video, "--out", str(out), "--cache-dir", cache_dir, "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1, err
    assert err[0].startswith("error: No space left on device") and f"--resume {out}" in err[0], err
    assert [g for g, _ in checkpoint.listing(out)] == [2] and not (out / rundir.BEST).exists()
    monkeypatch.undo()
    rc = train.main(["--resume", str(out), "--no-video", "--cache-dir", cache_dir, "-q"])
    assert rc == 0, capsys.readouterr().err
    ref = tiny_run[0]
    wall = set(rundir.WALL_FIELDS)
    # NaN (a row without a validation check) is never equal to itself: compared as None
    same = lambda rows: [{k: None if v != v else v for k, v in r.items() if k not in wall} for r in rows]  # noqa: E731
    assert same(rundir.read_metrics(out)) == same(rundir.read_metrics(ref))
    a, b = rundir.read_best(out, 400), rundir.read_best(ref, 400)
    np.testing.assert_array_equal(a.genome, b.genome)
    assert (a.fitness, a.generation) == (b.fitness, b.generation)


def test_a_run_with_a_damaged_history_and_summary_resumes(tiny_run, tmp_path, cache_dir):
    """Killed in its final stage after best_history.npz was truncated and summary.json torn: the
    resume rebuilds the history from the checkpoint and redoes the final stage, to the same
    champion and held-out judgement."""
    from conftest import run_cli

    d = tmp_path / "run"
    shutil.copytree(tiny_run[0], d)
    ref = json.loads((d / rundir.SUMMARY).read_text())
    h = d / rundir.HISTORY
    h.write_bytes(h.read_bytes()[: h.stat().st_size // 2])
    (d / rundir.SUMMARY).write_text('{"best_fitness": 1')
    meta = json.loads((d / rundir.RUN).read_text())
    meta.pop("finished")
    (d / rundir.RUN).write_text(json.dumps(meta))
    p = run_cli("train", ["--resume", str(d), "--no-video", "-q"], cache_dir)
    assert p.returncode == 0, p.stderr[-2000:]
    got = json.loads((d / rundir.SUMMARY).read_text())
    assert got["heldout"] == ref["heldout"] and got["champion"] == ref["champion"]
    assert rundir.read_history(d) and json.loads((d / rundir.RUN).read_text())["finished"]
