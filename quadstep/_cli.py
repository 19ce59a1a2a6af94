"""What the command lines share: the help format, the config and cache options, the error line.

Each ``python -m quadstep.<command>`` module is argparse and ``main`` only; the
options several of them take are defined here once, and so is the way a
``QuadstepError`` becomes one ``error:`` line on stderr with exit code 2.
Imports no jax (``--help`` stays fast, and the CPU device count can still be set).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from typing import Any

from quadstep.errors import QuadstepError, cli_message

USAGE_EXIT = 2
"""Exit code of a command given bad input (argparse's own)."""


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
    return argparse.ArgumentParser(
        prog=prog, description=description, epilog=epilog, formatter_class=HelpFormatter
    )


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
    from quadstep.core import config as config_mod

    cfg = config_mod.load(args.config) if getattr(args, "config", None) else base
    cfg = cfg if cfg is not None else config_mod.default_config()
    cfg = config_mod.replace(cfg, {k: v for k, v in (flags or {}).items() if v is not None})
    cfg = config_mod.override(cfg, list(getattr(args, "overrides", [])))
    config_mod.validate(cfg)
    return cfg


def enable_cache(args: argparse.Namespace) -> None:
    """Turn on the compilation cache that --cache-dir names (``devices.enable_compilation_cache``)."""
    from quadstep import devices

    devices.enable_compilation_cache(args.cache_dir)


def error(e: BaseException, flags: Mapping[str, str] | None = None) -> int:
    """Print ``error: <one line>`` (Python argument names as ``flags``) and return exit code 2."""
    print(f"error: {cli_message(e, flags or {})}", file=sys.stderr)
    return USAGE_EXIT


__all__ = [
    "USAGE_EXIT",
    "HelpFormatter",
    "QuadstepError",
    "add_cache_option",
    "add_config_options",
    "add_set_option",
    "enable_cache",
    "error",
    "parser",
    "resolve_config",
]
