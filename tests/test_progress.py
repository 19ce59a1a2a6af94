"""How runs report themselves: progress bar, plain lines, quiet, TensorBoard; the train CLI's manners."""

import io
import struct
import sys
import time

import pytest
from conftest import TINY_TRAIN, run_cli

from quadstep import config
from quadstep.runs import progress

ROW = {"generation": 4, "best": 329.3, "mean": 104.9, "best_ever": 330.0, "best_final_distance": 0.49}


class Terminal(io.StringIO):
    """A stream that says it is a terminal (what Reporter('auto') checks)."""

    def isatty(self):
        return True


def test_auto_mode_is_a_bar_on_a_terminal_and_lines_elsewhere(monkeypatch):
    monkeypatch.setenv("TERM", "xterm")
    assert progress.Reporter("auto", Terminal()).mode == "bar"
    assert progress.Reporter("auto", io.StringIO()).mode == "lines"
    monkeypatch.setenv("TERM", "dumb")
    assert progress.Reporter("auto", Terminal()).mode == "lines"


def test_lines_mode_prints_a_line_per_block():
    out = io.StringIO()
    r = progress.Reporter("lines", out)
    r.generations([dict(ROW, generation=3), ROW], 50, 26_100.0, 661.0)
    r("a message")
    r.close()
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("gen    5/50") and "26.1k steps/s" in lines[0] and "left 11m01s" in lines[0]
    assert lines[1] == "a message" and len(lines) == 2
    assert "validation" not in lines[0]  # until_success off, or not checked (NaN)
    assert "validation" not in progress.generation_line(
        dict(ROW, validation_success=float("nan")), 50, 1.0, 1.0
    )
    assert "validation  72%" in progress.generation_line(dict(ROW, validation_success=0.72), 50, 1.0, 1.0)


def test_bar_shows_progress_speed_and_eta_and_keeps_messages_above_it(monkeypatch):
    monkeypatch.setenv("COLUMNS", "120")
    out = Terminal()
    r = progress.Reporter("bar", out, refresh_s=0.05)
    r.generations([ROW], 50, 26_100.0, 70.6)
    r("compiled")
    text = out.getvalue()
    bar = text.split("\r")[-1]
    assert bar.startswith("gen 5/50 |") and "10%" in bar and "26.1k steps/s" in bar and "ETA 1m11s" in bar
    assert len(bar) <= 120
    assert "\r\x1b[2Kcompiled\n" in text  # the bar line is cleared, the message printed, the bar redrawn
    # between blocks the ETA keeps counting down
    deadline = time.monotonic() + 5
    while "ETA 1m10s" not in out.getvalue() and time.monotonic() < deadline:
        time.sleep(0.05)
    r.close()
    assert "ETA 1m10s" in out.getvalue()
    assert out.getvalue().endswith("\n")


def test_narrow_terminal_drops_the_bar_not_the_figures():
    line = progress.bar_line(ROW, 50, 26_100.0, 70.0, width=60)
    assert len(line) <= 60 and "|" not in line and line.startswith("gen 5/50")


def test_quiet_prints_nothing():
    out = Terminal()
    r = progress.Reporter("quiet", out)
    r.generations([ROW], 50, 1.0, 1.0)
    r("hello")
    r.close()
    assert out.getvalue() == ""


def test_a_plain_callable_becomes_a_lines_reporter():
    got = []
    r = progress.as_reporter(got.append)
    r.generations([ROW], 50, 1000.0, 1.0)
    r("x")
    assert len(got) == 2 and got[0].startswith("gen    5/50") and got[1] == "x"
    assert progress.as_reporter(r) is r


def _events(logdir):
    """Every scalar (tag, step, value) in the TFRecord event files under logdir."""
    from tensorboardX.proto import event_pb2

    out = []
    for f in sorted(logdir.glob("events.out.tfevents.*")):
        data = f.read_bytes()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            ev = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4
            for v in ev.summary.value:
                out.append((v.tag, ev.step, v.simple_value))
    return out


def test_tensorboard_gets_every_metric_of_every_generation(tmp_path):
    pytest.importorskip("tensorboardX")
    logdir = tmp_path / "tb"
    r = progress.Reporter("quiet", tensorboard=logdir)
    assert not logdir.exists()  # nothing is written before the first generation
    r.generations([dict(ROW, generation=0, best=1.0), dict(ROW, generation=1, best=2.0)], 50, 1.0, 1.0)
    r.close()
    ev = _events(logdir)
    assert ("fitness/best", 0, 1.0) in ev and ("fitness/best", 1, 2.0) in ev
    assert {t for t, _, _ in ev} >= {"fitness/mean", "fitness/best_ever", "run/best_final_distance"}


def test_without_the_extra_tensorboard_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # as if the extra were not installed
    with pytest.raises(progress.TensorBoardMissing, match="uv sync --extra tensorboard"):
        progress.Reporter("lines", tensorboard="tb")


def test_config_describe_marks_what_differs_from_the_defaults():
    cfg = config.override(config.default_config(), ["ga.population=8", "video.width=320"])
    text = config.describe(cfg)
    assert "*population=8" in text and "*width=320" in text
    assert text.count("*") == 3  # the two changed fields, and the header's legend
    assert "generations=" in text and "*generations" not in text


# -- the train CLI (its tiny run, made once per session) ---------------------------------------


def test_train_prints_the_config_first_and_the_files_last(tiny_run):
    out, p = tiny_run
    lines = p.stdout.splitlines()
    assert lines[0].startswith("config (") and any("*population=8" in line for line in lines[:16])
    assert f"python -m quadstep.evaluate {out}" in lines[-1]
    listing = "\n".join(lines[-16:])
    for f in ("best.mp4", "best.npz", "metrics.csv", "summary.json", "fitness_spread.png"):
        assert f in listing, f
    assert (out / "best.mp4").stat().st_size > 1000


def test_train_quiet_without_video_prints_nothing_and_films_nothing(tmp_path, cache_dir):
    out = tmp_path / "q"
    p = run_cli("train", [*TINY_TRAIN, "--quiet", "--no-video", "--no-plots", "--out", str(out)], cache_dir)
    assert p.returncode == 0, p.stderr
    assert p.stdout == "" and p.stderr == ""
    assert (out / "best.npz").is_file() and not (out / "best.mp4").exists()


def test_train_help_names_the_new_options():
    p = run_cli("train", ["--help"], "")
    default = f"default {config.default_config().ga.population}"
    for opt in ("--quiet", "--no-video", "--tensorboard", "--config", "(default: off)", default):
        assert opt in p.stdout, opt
