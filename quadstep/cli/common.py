"""What the command lines share: the help format, the config and cache options, the error line.

Each ``python -m quadstep.<command>`` module is argparse and ``main`` only; the
options several of them take are defined here once, and so is the way a
``QuadstepError`` becomes one ``error:`` line on stderr with exit code 2.
Imports no jax (``--help`` stays fast, and the CPU device count can still be set).
"""

from __future__ import annotations

import _thread
import argparse
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, NoReturn

from quadstep import constants as C
from quadstep import devices
from quadstep.errors import QuadstepError, cli_message, one_line
from quadstep.runs import progress

USAGE_EXIT = 2
"""Exit code of a command given bad input (argparse's own)."""

SEED_MAX = C.SEED_MAX


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser, but a bad command line is one ``error:`` line (exit 2), as bad
    input is everywhere else, not a usage block."""

    def error(self, message: str) -> NoReturn:  # type: ignore[override]
        self.exit(USAGE_EXIT, f"error: {one_line(message)} (see {self.prog} --help)\n")


def seed(text: str) -> int:
    """argparse type of --seed: an integer in [0, SEED_MAX]."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(
            f"{text} is out of range: a seed is an integer from 0 to {SEED_MAX} (2**32 - 1)"
        )
    return value


def count(text: str) -> int:
    """argparse type of a count that may be 0 (e.g. --devices, 0: all): an integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text} must be >= 0")
    return value


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """--help shows each option's default, unless its help already names it or it has none."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default is argparse.SUPPRESS:
            return text
        if isinstance(action, argparse._StoreTrueAction):
            return text + " (default: off)"
        if action.default is None or action.default == []:
            return text
        return super()._get_help_string(action) or text


def parser(prog: str, description: str, epilog: str | None = None) -> argparse.ArgumentParser:
    """An ArgumentParser with quadstep's help format."""
    return ArgumentParser(prog=prog, description=description, epilog=epilog, formatter_class=HelpFormatter)


def add_set_option(p: argparse.ArgumentParser, example: str = "rollout.n_starts=8") -> None:
    """--set KEY=VALUE (repeatable): a config field, as ``Config.override`` reads it."""
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override a config field, e.g. --set {example} (repeatable)",
    )


def add_config_options(p: argparse.ArgumentParser, *, config_help: str | None = None) -> None:
    """--config FILE and --set KEY=VALUE, as ``resolve_config`` reads them."""
    p.add_argument(
        "--config",
        default=None,
        help=config_help
        or "JSON config file to start from (e.g. a run's config.json; default: the built-in defaults, "
        "which python -m quadstep.train --list-keys prints); the flags and --set apply on top",
    )
    add_set_option(p)


def add_cache_option(p: argparse.ArgumentParser) -> None:
    """--cache-dir DIR: JAX's persistent compilation cache ('' disables it)."""
    p.add_argument(
        "--cache-dir",
        default=None,
        help="persistent compilation cache (default ~/.cache/quadstep/jax, or $QUADSTEP_CACHE_DIR; "
        "'' disables)",
    )


def resolve_config(args: argparse.Namespace, base: Any = None, flags: Mapping[str, Any] | None = None) -> Any:
    """The config of a command line: --config (or ``base``, or the defaults), then the
    command's own flags (``flags``: dotted key -> value, None for not given), then --set.
    Raises ConfigError."""
    from quadstep import config as config_mod  # here: jax loads after the devices are set

    cfg = config_mod.load(args.config) if getattr(args, "config", None) else base
    cfg = cfg if cfg is not None else config_mod.default_config()
    cfg = config_mod.replace(cfg, {k: v for k, v in (flags or {}).items() if v is not None})
    cfg = config_mod.override(cfg, list(getattr(args, "overrides", [])))
    config_mod.validate(cfg)
    return cfg


def enable_cache(args: argparse.Namespace) -> None:
    """Turn on the compilation cache that --cache-dir names (``devices.enable_compilation_cache``)."""
    devices.enable_compilation_cache(args.cache_dir)


_stopped_by = [signal.SIGINT]
_RETRY_S = 0.25
"""Seconds between raises of a stop that has not arrived yet (see ``stop_on_signals``)."""
_REPEAT = signal.SIGALRM
"""The signal whose Python handler raises a pending stop again.  No OS signal is sent: a
thread calls ``_thread.interrupt_main(_REPEAT)``, which does nothing once Python has put the
default handlers back (at exit), where an OS timer's SIGALRM would kill the process."""
_pending: list[threading.Event] = []
"""The pending stop's "arrived" event, while one is pending (set by ``stop_code``)."""


def _repeat(arrived: threading.Event) -> None:
    while not arrived.wait(_RETRY_S):
        _thread.interrupt_main(_REPEAT)


def process_start() -> float:
    """``time.time()`` when this process began (Linux: /proc/self/stat; elsewhere, now):
    what a command's "time from its start" counts from, the interpreter's start-up included."""
    try:
        with open("/proc/self/stat") as fh:
            ticks = int(fh.read().rsplit(")", 1)[1].split()[19])  # field 22, starttime
        with open("/proc/uptime") as fh:
            uptime = float(fh.read().split()[0])
        return time.time() - (uptime - ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return time.time()


def stop_on_signals() -> None:
    """From here on SIGINT and SIGTERM stop the command with KeyboardInterrupt in the main
    thread, so that every phase (start-up, compiling, the final evaluation) ends cleanly;
    ``stop_code()`` is then 128 + the signal (130 for SIGINT, 143 for SIGTERM).

    Python ignores an exception raised while it runs a gc callback or a ``__del__`` (jax
    registers a gc callback, and a signal during start-up often lands in it), so the stop is
    raised again every ``_RETRY_S`` s until ``stop_code()`` says it arrived, and the
    swallowed one is not printed as a traceback.  The repeats come from a daemon thread, not
    an OS timer (see ``_REPEAT``)."""

    def stop(signum: int, frame: object) -> None:
        _stopped_by[0] = signum
        if not _pending:
            _pending.append(threading.Event())
            threading.Thread(target=_repeat, args=(_pending[0],), daemon=True).start()
        raise KeyboardInterrupt

    def again(signum: int, frame: object) -> None:
        # not while one is handled or unwinds, nor once it arrived
        if _pending and not isinstance(sys.exception(), KeyboardInterrupt):
            raise KeyboardInterrupt

    def unraisable(u: Any, report: Callable[[Any], None] = sys.unraisablehook) -> None:
        if u.exc_type is not KeyboardInterrupt:
            report(u)

    sys.unraisablehook = unraisable
    signal.signal(_REPEAT, again)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, stop)


RESUMABLE = "interrupted; run the same command again to continue"
"""What a command that keeps its finished work (a study, a reproduction) says when stopped."""


def run_main(
    body: Callable[[list[str] | None], int],
    argv: list[str] | None,
    *,
    interrupted: str = "interrupted",
    io_hint: str = "",
) -> int:
    """A command's ``main``: ``stop_on_signals()`` first (a SIGTERM while jax imports stops
    cleanly too), then ``body(argv)``'s exit code.  A stop prints ``interrupted`` and returns
    ``stop_code()``; an OSError no layer below turned into an error line (a full disk while
    writing the plots or the video) prints ``io_error(e, io_hint)`` and returns 1, as running
    out of memory does, with what to lower; anything else is a bug and raises."""
    stop_on_signals()
    try:
        return body(argv)
    except BaseException as e:
        if is_stop(e):  # first: an OSError that a stop caused is the stop
            print(interrupted, file=sys.stderr)
            return stop_code()
        if isinstance(e, OSError):
            return io_error(e, io_hint)
        if isinstance(e, MemoryError) or "RESOURCE_EXHAUSTED" in str(e)[:200]:
            print(
                f"error: out of memory ({one_line(str(e)) or 'MemoryError'}); lower ga.population, "
                f"rollout.n_starts or the start sets{'; ' + io_hint if io_hint else ''}",
                file=sys.stderr,
            )
            return 1
        raise


def is_stop(e: BaseException) -> bool:
    """Whether ``e``, caught by a command's ``main``, is a stop (``stop_on_signals``): its
    KeyboardInterrupt, or any Exception (not SystemExit) while a stop has come and not been caught.
    A stop that lands while a C extension initialises comes out as that import's error
    ("ImportError: initialization failed", measured with mujoco's): the command still ends
    as stopped (``stop_code()``)."""
    return isinstance(e, KeyboardInterrupt) or (isinstance(e, Exception) and bool(_pending))


def stop_code() -> int:
    """The exit code of a command stopped by a signal: 128 + its number.  Call it where the
    stop is caught: it ends the repeats of ``stop_on_signals``."""
    if _pending:
        _pending.pop().set()
    return 128 + _stopped_by[0]


def exit_process(code: int) -> NoReturn:
    """End the command with ``code``.  A command stopped by a signal (code > 128) ends with
    ``os._exit`` once its output is flushed: CPython remembers a KeyboardInterrupt raised
    while some library ran code through ``PyRun_*`` (as start-up can) even after it was
    caught, and would otherwise end the process with SIGINT instead of the code."""
    if code > 128:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def io_error(e: OSError, hint: str = "") -> int:
    """Print ``error: <what the OS said> (<file>)[; hint]`` (a full disk, a file that cannot be
    written) and return exit code 1."""
    where = f" ({e.filename})" if getattr(e, "filename", None) else ""
    print(f"error: {e.strerror or e}{where}{'; ' + hint if hint else ''}", file=sys.stderr)
    return 1


def print_lines(lines: list[str]) -> None:
    """Print lines to stdout; a reader that stops early (``| head``) just gets fewer."""
    try:
        print("\n".join(lines), flush=True)
    except BrokenPipeError:
        progress.reader_gone(sys.stdout)


def error(e: BaseException, flags: Mapping[str, str] | None = None) -> int:
    """Print ``error: <one line>`` (Python argument names as ``flags``) and return exit code 2."""
    print(f"error: {cli_message(e, flags or {})}", file=sys.stderr)
    return USAGE_EXIT


__all__ = [
    "RESUMABLE",
    "SEED_MAX",
    "USAGE_EXIT",
    "ArgumentParser",
    "HelpFormatter",
    "QuadstepError",
    "add_cache_option",
    "add_config_options",
    "add_set_option",
    "count",
    "enable_cache",
    "error",
    "io_error",
    "stop_code",
    "is_stop",
    "exit_process",
    "stop_on_signals",
    "parser",
    "resolve_config",
    "run_main",
    "seed",
]
