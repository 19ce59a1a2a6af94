"""How a run reports itself: a progress bar on a terminal, plain lines elsewhere, or nothing.

``Reporter`` is what ``quadstep.train`` takes as ``log``: call it with a line of
text for a message, and ``generations(rows, total, steps_per_s, left_s)``
after each block of generations.  Its mode:

  bar    (a terminal) one live line: generations done, a bar, best and mean E,
         the best's distance to the goal, env-steps/s and the time left, which
         keeps counting down between blocks; messages print above it.
  lines  (not a terminal: a log file, CI, a notebook) a line per block.
  quiet  nothing (errors still go to stderr, from the CLI).

Optionally every metric also goes to TensorBoard (``tensorboard=DIR``; needs the
``tensorboard`` extra: ``uv sync --extra tensorboard``).  ``as_reporter(print)``
wraps a plain callable in a lines-mode reporter, so ``quadstep.train(..., log=print)``
works.
"""

from __future__ import annotations

import shutil
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

from quadstep.errors import TensorBoardMissing

MODES = ("auto", "bar", "lines", "quiet")


def fmt_time(s: float) -> str:
    """Seconds as 1h02m, 3m05s."""
    s = int(round(max(0.0, s)))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def generation_line(row: dict, total: int, steps_per_s: float, left_s: float) -> str:
    """The plain line for the last generation of a block (the ``lines`` mode); with the
    block's validation success when until_success checked it."""
    v = row.get("validation_success")
    checked = f"validation {v:4.0%}  " if isinstance(v, int | float) and v == v else ""
    return (
        f"gen {row['generation'] + 1:4d}/{total}  best {row['best']:8.1f}  "
        f"mean {row['mean']:7.1f}  best-ever {row['best_ever']:8.1f}  "
        f"dist {row['best_final_distance']:.2f} m  {checked}"
        f"{steps_per_s / 1000:6.1f}k steps/s  left {fmt_time(left_s)}"
    )


def bar_line(row: dict, total: int, steps_per_s: float, left_s: float, width: int) -> str:
    """One terminal line of at most ``width`` characters: counts, bar, figures, ETA."""
    done = row["generation"] + 1
    head = f"gen {done}/{total} "
    tail = (
        f" {100 * done / total:3.0f}%  best {row['best_ever']:.1f}  mean {row['mean']:.1f}  "
        f"dist {row['best_final_distance']:.2f} m  {steps_per_s / 1000:.1f}k steps/s  ETA {fmt_time(left_s)}"
    )
    room = width - len(head) - len(tail) - 2
    if room < 10:  # a narrow terminal: drop the bar, then cut
        return (head + tail.strip())[: max(width - 1, 1)]
    fill = round(room * done / total)
    return f"{head}|{'█' * fill}{'·' * (room - fill)}|{tail}"


def _tb_writer_class():
    """tensorboardX's SummaryWriter, or TensorBoardMissing saying how to install it."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise TensorBoardMissing(
            "--tensorboard needs the optional tensorboard extra: run `uv sync --extra tensorboard` "
            "(or `pip install 'quadstep[tensorboard]'`), or leave out --tensorboard"
        ) from None
    return SummaryWriter


class Reporter:
    """Progress of a run (see the module docstring).

    Args:
      mode: "auto" (bar on a terminal, lines otherwise), "bar", "lines" or "quiet".
      stream: where text goes (default sys.stdout).
      emit: for lines mode, a callable taking each line instead of printing it.
      tensorboard: a directory to write TensorBoard scalars to, or None.
      refresh_s: how often the bar redraws between blocks (s).
    """

    def __init__(
        self,
        mode: str = "auto",
        stream: TextIO | None = None,
        *,
        emit: Callable[[str], Any] | None = None,
        tensorboard: str | Path | None = None,
        refresh_s: float = 1.0,
    ):
        if mode not in MODES:
            raise ValueError(f"progress mode {mode!r}: choose one of {', '.join(MODES)}")
        self.stream = stream or sys.stdout
        if mode == "auto":
            mode = "bar" if _is_terminal(self.stream) else "lines"
        self.mode = mode
        self._emit = emit
        # checked now (a missing extra fails before the run starts), opened at the first
        # generation (nothing is written into a run directory that a bad input stops)
        self._tb_class = _tb_writer_class() if tensorboard else None
        self._tb = None
        self.tensorboard = Path(tensorboard) if tensorboard else None
        self._lock = threading.Lock()
        self._state: tuple[dict, int, float, float, float] | None = None  # row, total, sps, left, at
        self._shown = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._refresh_s = refresh_s

    # -- messages -----------------------------------------------------------------------
    def __call__(self, message: str) -> None:
        """Print a message (above the bar, if there is one)."""
        if self.mode == "quiet":
            return
        if self._emit is not None:
            try:
                self._emit(message)
            except BrokenPipeError:
                self._broken(sys.stdout)
            return
        with self._lock:
            self._clear()
            self._write(message + "\n")
            self._draw()

    # -- generations ---------------------------------------------------------------------
    def generations(self, rows: Sequence[dict], total: int, steps_per_s: float, left_s: float) -> None:
        """After a block: rows are its metrics rows (dicts as metrics.csv holds, oldest first)."""
        if self._tb is None and self._tb_class is not None:
            self._tb = self._tb_class(logdir=str(self.tensorboard), flush_secs=10)
        if self._tb is not None:
            for row in rows:
                step = int(row["generation"])
                for k, v in row.items():
                    if k != "generation" and isinstance(v, int | float) and v == v:  # NaN: not checked
                        self._tb.add_scalar(_tb_tag(k), v, step)
        if not rows or self.mode == "quiet":
            return
        last = rows[-1]
        if self.mode == "lines":
            self(generation_line(last, total, steps_per_s, left_s))
            return
        with self._lock:
            self._state = (last, total, steps_per_s, left_s, time.monotonic())
            self._clear()
            self._draw()
        if self._thread is None:
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()

    def close(self) -> None:
        """End the bar (leave its last state on screen) and flush TensorBoard."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        with self._lock:
            if self._shown:
                self._shown = False
                self._write("\n")
            self._state = None
        if self._tb is not None:
            self._tb.flush()
            self._tb.close()
            self._tb = None
        self._tb_class = None

    def __enter__(self) -> Reporter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the bar ---------------------------------------------------------------------------
    def _draw(self) -> None:
        if self.mode != "bar" or self._state is None:
            return
        row, total, sps, left, at = self._state
        if row["generation"] + 1 >= total:
            left_now = 0.0
        else:
            left_now = max(0.0, left - (time.monotonic() - at))
        width = shutil.get_terminal_size((100, 24)).columns
        self._shown = self._write("\r" + bar_line(row, total, sps, left_now, width))

    def _clear(self) -> None:
        if self._shown:
            self._shown = False
            self._write("\r\x1b[2K")

    # -- a closed stream -------------------------------------------------------------------
    def _write(self, text: str) -> bool:
        """Write and flush text; False (and quiet from now on) if the reader has gone."""
        if self.mode == "quiet":
            return False
        try:
            self.stream.write(text)
            self.stream.flush()
        except BrokenPipeError:  # python -m quadstep.train | head -1: the run goes on, silently
            self._broken(self.stream)
            return False
        return True

    def _broken(self, stream: TextIO) -> None:
        """The reader of stream has gone: print nothing more (``reader_gone``)."""
        self.mode = "quiet"
        self._state = None
        self._shown = False
        reader_gone(stream)

    def _tick(self) -> None:
        while not self._stop.wait(self._refresh_s):
            with self._lock:
                if self._state is not None:
                    self._clear()
                    self._draw()


def reader_gone(stream: TextIO) -> None:
    """The reader of stream has gone (``| head``).  If it is the process's stdout, point its
    file descriptor at os.devnull, so that what is still buffered in it (and the
    interpreter's flush at exit) goes nowhere instead of raising BrokenPipeError again."""
    import os

    if stream is sys.stdout or stream is sys.__stdout__:
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, stream.fileno())
            os.close(null)
        except (AttributeError, ValueError, OSError):  # no real descriptor (a capture)
            pass


def _tb_tag(key: str) -> str:
    group = (
        "fitness" if key in ("best", "mean", "std", "worst", "q25", "median", "q75", "best_ever") else "run"
    )
    return f"{group}/{key}"


def _is_terminal(stream: TextIO) -> bool:
    import os

    try:
        return stream.isatty() and os.environ.get("TERM", "") != "dumb"
    except (AttributeError, ValueError):
        return False


def as_reporter(log: Callable[[str], Any] | Reporter | None) -> Reporter:
    """A Reporter from train's ``log``: itself, a lines-mode wrapper of a callable, or quiet."""
    if isinstance(log, Reporter):
        return log
    if log is None:
        return Reporter("quiet")
    return Reporter("lines", emit=log)
