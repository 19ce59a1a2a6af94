"""The errors quadstep raises on purpose: one family, each message saying what to do.

Every error below is a ``QuadstepError``; catch that to catch them all.  Library
messages name Python arguments as ``name=value`` (``out=runs/demo``,
``checkpoint_every=0``) and config fields by their dotted keys
(``ga.population=1``); the command lines translate the arguments to their flags
(``--out runs/demo``) with ``cli_message`` and print one ``error:`` line, exit
code 2.  Each subclass is also the built-in error it refines (``ValueError``,
``RuntimeError``), so ``except ValueError`` keeps working.

Imports nothing heavy: ``import quadstep.errors`` costs no jax.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping


class QuadstepError(Exception):
    """Base of every error quadstep raises on purpose (bad input, a run that cannot go on)."""


class ConfigError(QuadstepError, ValueError):
    """A config key or value is wrong (``quadstep.config``)."""


class WorldError(QuadstepError, ValueError):
    """The MJCF world cannot be built from the config (``quadstep.model.world``)."""


class CheckpointError(QuadstepError, ValueError):
    """A checkpoint cannot be used: corrupt, truncated, of another config or version."""


class RunError(QuadstepError, ValueError):
    """A run directory, a genome file or an argument cannot be used as asked."""


class VideoError(QuadstepError, RuntimeError):
    """No video can be rendered (no OpenGL context, no encoder)."""


class TensorBoardMissing(QuadstepError, RuntimeError):
    """TensorBoard logging was asked for, but the ``tensorboard`` extra is not installed."""


class DeviceError(QuadstepError, RuntimeError):
    """The devices cannot be set up as asked (e.g. after jax was imported)."""


class BenchError(QuadstepError, ValueError):
    """A benchmark setting cannot be measured (``quadstep.perf``, ``python -m quadstep.bench``)."""


class Interrupted(QuadstepError):
    """SIGINT or SIGTERM stopped a training run between blocks, after a checkpoint was written.

    Attributes: out (the run directory), generation (the next one to run), total
    (ga.generations), signum; ``exit_code`` is 128 + signum, as a shell reports it.
    """

    def __init__(self, out: str | os.PathLike, generation: int, total: int, signum: int):
        self.out, self.generation, self.total, self.signum = out, generation, total, signum
        super().__init__(
            f"interrupted at generation {generation}/{total}, checkpoint written; "
            f"continue it with resume={out}"
        )

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def one_line(text: str) -> str:
    """A message of several lines (MuJoCo's XML errors) as one, the lines joined by '; '."""
    msg = ""
    for line in filter(None, (part.strip() for part in text.splitlines())):
        msg += ("" if not msg else " " if msg.endswith(":") else "; ") + line
    return msg


def cli_message(error: BaseException, flags: Mapping[str, str]) -> str:
    """The error's message for a command line: one line, ``name=`` arguments as their flags.

    Args:
      error: the exception.
      flags: Python argument name -> flag, e.g. ``{"out": "--out", "n_devices": "--devices"}``.
    """
    msg = one_line(str(error))
    for name, flag in flags.items():
        arg = rf"(?<![\w.-]){re.escape(name)}="
        msg = re.sub(arg + r"True\b", flag, msg)  # overwrite=True -> --overwrite
        msg = re.sub(arg + r"(?=[\s,;)]|$)", flag, msg)  # "choose another out=" -> "... --out"
        msg = re.sub(arg, f"{flag} ", msg)  # out=runs/x -> --out runs/x
    return msg
