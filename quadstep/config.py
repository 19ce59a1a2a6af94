"""The run configuration: one frozen dataclass per component, nested in Config.

``default_config()`` gives defaults that work on a 2-core CPU machine.  Fields
are addressed by dotted paths (``ga.population``, ``world.step_height_ratio``);
``override(cfg, ["ga.population=64", ...])`` returns a new config and names the
valid keys (and the nearest one) when a key is wrong.  ``to_dict``/``from_dict``
round-trip through JSON; every run saves its resolved config as config.json.

Every value is checked against its field's type (``check_value``): no float field takes
NaN or +-infinity (none has a meaning for them), no integer field a bool or a value
beyond int32 (``INT_MAX``: what the compiled code counts in); ``validate`` checks that
and each section's own limits, so a config that passes it can make a run.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import textwrap
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from quadstep.errors import ConfigError
from quadstep.evolve import curriculum as curriculum_mod
from quadstep.evolve.curriculum import CurriculumConfig
from quadstep.evolve.strategies import GAS, STRATEGIES, GAConfig, make_strategy
from quadstep.model import world as world_mod
from quadstep.model.ann import ANNConfig
from quadstep.model.cpg import CPGConfig
from quadstep.model.fitness import FitnessConfig
from quadstep.model.rollout import RolloutConfig
from quadstep.model.success import SuccessConfig
from quadstep.model.world import WorldConfig
from quadstep.viz.video import VideoConfig


@dataclass(frozen=True)
class Config:
    world: WorldConfig = field(default_factory=WorldConfig)
    cpg: CPGConfig = field(default_factory=CPGConfig)
    ann: ANNConfig = field(default_factory=ANNConfig)
    fitness: FitnessConfig = field(default_factory=FitnessConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    ga: GAConfig = field(default_factory=GAConfig)
    success: SuccessConfig = field(default_factory=SuccessConfig)
    video: VideoConfig = field(default_factory=VideoConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)

    def replace(self, updates: dict[str, Any] | None = None, /, **dotted: Any) -> Config:
        """A copy with dotted-key updates: ``cfg.replace(**{"ga.population": 64})`` or
        ``cfg.replace({"ga.population": 64})``; values are coerced to each field's type
        (ConfigError for an unknown key or a wrong type)."""
        return replace(self, {**(updates or {}), **dotted})

    def override(self, assignments: list[str]) -> Config:
        """A copy with 'section.field=value' strings applied, as ``--set`` does."""
        return override(self, assignments)


_DEFAULT = Config()


def default_config() -> Config:
    """The defaults: they reproduce the paper on a 2-core CPU in about 11 minutes a seed."""
    return Config()


def to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    return dataclasses.asdict(cfg)


def keys(cfg: Config | None = None) -> list[str]:
    """Every dotted key, e.g. 'ga.population'."""
    cfg = cfg or Config()
    return [
        f"{sec.name}.{f.name}"
        for sec in dataclasses.fields(cfg)
        for f in dataclasses.fields(getattr(cfg, sec.name))
    ]


def _unknown(key: str, cfg: Config) -> ConfigError:
    if key in REMOVED:
        return ConfigError(f"config key {key!r} no longer exists: {REMOVED[key]}")
    valid = keys(cfg)
    near = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
    hint = f" Did you mean {near[0]!r}?" if near else ""
    return ConfigError(f"unknown config key {key!r}.{hint} Valid keys: {', '.join(valid)}")


_KIND = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}

INT_MAX = 2**31 - 1
"""The largest value of an integer field: counts (population, generations, starts,
steps) are int32 inside the compiled code, and MuJoCo's options are C ints."""

FLOAT32_MAX = 3.4028234663852886e38
"""The largest finite float32: a float field's value must stay within it (the compiled
generation and MJX compute in float32, where a larger one is infinity)."""

_SHOW = 60
"""Characters of a value that a message shows (a pasted megabyte stays one short line)."""


def _show(value: Any) -> str:
    try:
        text = repr(value)
    except ValueError:  # an int of more digits than Python will print
        text = f"<an integer of about {value.bit_length() * 0.30103:.0f} digits>"
    return text if len(text) <= _SHOW else text[: _SHOW - 3] + "..."


def _kind(key: str) -> type:
    """The type of a field (from the defaults: a config built by hand may hold an int in a float field)."""
    sec, _, name = key.partition(".")
    return type(getattr(getattr(_DEFAULT, sec), name))


def check_value(key: str, value: Any, kind: type | None = None) -> None:
    """Raise ConfigError unless value is of the field's type (an int for a float field is
    fine) and usable: a float finite and within float32's range, an int within +-INT_MAX.

    No float field can take NaN or +-inf: every one is a length, a time, an angle, a
    weight or a rate that the physics, the controller or the video computes with
    (NaN also never equals itself, so a run with one could never be resumed).
    """
    kind = kind or _kind(key)
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise ConfigError(f"{key}={_show(value)}: expected {_KIND.get(kind, kind.__name__)}")
    if kind is float and not math.isfinite(value):
        raise ConfigError(f"{key}={_show(value)}: must be a finite number (not NaN or infinity)")
    if kind is float and abs(value) > FLOAT32_MAX:
        raise ConfigError(
            f"{key}={_show(value)}: beyond float32's range (+-{FLOAT32_MAX:.4g}), which the engines "
            "compute in; give a smaller number"
        )
    if kind is int and not -INT_MAX - 1 <= value <= INT_MAX:
        raise ConfigError(
            f"{key}={_show(value)}: out of range; an integer field must be within +-{INT_MAX} (2**31 - 1)"
        )


def _coerce(key: str, value: Any) -> Any:
    kind = _kind(key)
    if isinstance(value, str) and kind is not str:
        text = value.strip()
        if kind is bool:
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ConfigError(f"{key}={_show(value)}: expected true or false")
        try:
            value = json.loads(text)
        except (ValueError, RecursionError):  # not JSON; an int of > 4300 digits; [[[[...
            try:  # what Python reads as a number: .5, 1_000, inf, nan (refused below)
                value = kind(text) if kind in (int, float) else None
            except ValueError:
                value = None
            if value is None:
                raise ConfigError(f"{key}={_show(text)}: expected {_KIND[kind]}") from None
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        try:
            value = float(value)
        except OverflowError:
            raise ConfigError(f"{key}={_show(value)}: must be a finite number") from None
    if kind is int and isinstance(value, float) and value.is_integer():
        value = int(value)
    check_value(key, value, kind)
    return value


def replace(cfg: Config, updates: dict[str, Any]) -> Config:
    """A copy of cfg with dotted-key updates applied (values coerced to the field's type)."""
    sections: dict[str, dict[str, Any]] = {}
    for key, value in updates.items():
        sec, _, name = key.partition(".")
        if (
            not name
            or not hasattr(cfg, sec)
            or name not in {f.name for f in dataclasses.fields(getattr(cfg, sec))}
        ):
            raise _unknown(key, cfg)
        sections.setdefault(sec, {})[name] = _coerce(key, value)
    return dataclasses.replace(
        cfg, **{s: dataclasses.replace(getattr(cfg, s), **kv) for s, kv in sections.items()}
    )


def override(cfg: Config, assignments: list[str]) -> Config:
    """Apply 'section.field=value' strings."""
    updates = {}
    for a in assignments:
        key, eq, value = a.partition("=")
        if not eq:
            raise ConfigError(f"override {a!r} is not KEY=VALUE (e.g. ga.population=64)")
        updates[key.strip()] = value
    return replace(cfg, updates)


def from_dict(d: dict[str, Any], base: Config | None = None) -> Config:
    """Config from a nested dict (as to_dict/config.json writes); unknown keys are errors."""
    if not isinstance(d, dict):
        raise ConfigError(
            f'a config must be a mapping of sections ({{"ga": {{"population": 64}}, ...}}), '
            f"not {_json_kind(d)}"
        )
    flat = {}
    for sec, fields in d.items():
        if not isinstance(fields, dict):
            raise ConfigError(
                f'config section {sec!r} must be a mapping of fields ({{"field": value, ...}}), '
                f"not {_json_kind(fields)}"
            )
        for name, value in fields.items():
            flat[f"{sec}.{name}"] = value
    return replace(base or Config(), flat)


def _json_kind(value: Any) -> str:
    """What a JSON value is, in words."""
    kinds = {list: "a list", str: "a string", bool: "true/false", type(None): "null", dict: "a mapping"}
    kind = kinds.get(type(value), "a number" if isinstance(value, int | float) else type(value).__name__)
    return f"{kind} ({_show(value)})"


def load(path: str | Path) -> Config:
    """The config in a JSON file (as ``save`` and every run's config.json write it)."""
    return from_dict(_read(path))


def _read(path: str | Path) -> Any:
    """A config file's JSON; ConfigError saying what is wrong with the file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
        d = json.loads(text)
    except FileNotFoundError:
        raise ConfigError(f"config file {p} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(
            f"config file {p} is a directory; name a JSON file (e.g. a run's config.json)"
        ) from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"config file {p} is not UTF-8 text (byte {e.start}); it must be JSON") from None
    except OSError as e:
        raise ConfigError(f"config file {p} cannot be read: {e.strerror or e}") from None
    except json.JSONDecodeError as e:
        what = "is empty" if not text.strip() else f"is not valid JSON: {e}"
        raise ConfigError(f"config file {p} {what}") from None
    except RecursionError:
        raise ConfigError(f"config file {p} is JSON nested too deeply to read") from None
    except ValueError:  # what json.loads raises for an integer of more than 4300 digits
        raise ConfigError(f"config file {p} holds a number too long to read (over 4300 digits)") from None
    return d


ADDED_LATER = {
    "ga.until_success": False,
    "ga.confirm_starts": 0,
    "ga.check_first_starts": 0,
    "success.robust_starts": 0,
}
"""Fields added after runs were first saved, with the value that means what a run's
config.json without them ran (every generation; no confirmation starts; every validation
start at once; no larger held-out set): ``load_saved`` fills them in."""

REMOVED = {
    "rollout.native_controller": "the native engine runs the model's step in MuJoCo's threads for every "
    "option; drop the key",
}
"""Fields that no longer exist, and why: a config that sets one is refused with the reason;
a run's saved config that has one (it was made before) is read without it."""


def load_saved(path: str | Path) -> Config:
    """A run's config.json (``load``), a field it lacks from ``ADDED_LATER`` taking the value
    that run was made with, not today's default."""
    return from_saved_dict(_read(path))


def from_saved_dict(d: dict[str, Any]) -> Config:
    """``from_dict`` of a config a run saved (a checkpoint's), as ``load_saved`` reads one."""
    if not isinstance(d, dict):
        return from_dict(d)  # its own clear error
    kept = {
        sec: {k: v for k, v in fields.items() if f"{sec}.{k}" not in REMOVED}
        if isinstance(fields, dict)
        else fields
        for sec, fields in d.items()
    }
    return _made_with(from_dict(kept), kept)


def _made_with(cfg: Config, d: dict[str, Any]) -> Config:
    """cfg (read from the saved dict d) with the fields d lacks as the run was made."""
    missing = {k: v for k, v in ADDED_LATER.items() if k.split(".")[1] not in (d.get(k.split(".")[0]) or {})}
    return replace(cfg, missing) if missing else cfg


def save(cfg: Config, path: str | Path) -> None:
    Path(path).write_text(json.dumps(to_dict(cfg), indent=2) + "\n")


def check_values(cfg: Config) -> None:
    """Raise ConfigError unless every section is its dataclass and every field holds a value
    of its type that can be computed with (``check_value``): what ``replace`` ensures, for a
    config built by hand (``dataclasses.replace``, the constructors)."""
    if not isinstance(cfg, Config):
        raise ConfigError(f"expected a quadstep Config, not {type(cfg).__name__}")
    for sec in dataclasses.fields(_DEFAULT):
        section, kind = getattr(cfg, sec.name), type(getattr(_DEFAULT, sec.name))
        if not isinstance(section, kind):
            raise ConfigError(
                f"config section {sec.name} is a {type(section).__name__}, not a {kind.__name__}"
            )
        for f in dataclasses.fields(section):
            check_value(f"{sec.name}.{f.name}", getattr(section, f.name))


def _check_drawn_terrain(cfg: Config) -> None:
    """With ``rollout.random_terrain``, every terrain the ranges can draw must make a world
    (the ranges themselves checked first, by ``rollout.check``)."""
    r = cfg.rollout
    if not r.random_terrain:
        return
    if r.height_max > world_mod.REACH_RATIO:
        warnings.warn(
            f"rollout.height_max={r.height_max}: drawn steps (or stairs) higher than "
            f"{world_mod.REACH_RATIO:g} x leg B are above the hips; the legs cannot reach their top",
            stacklevel=3,
        )
    for ratio in (r.height_min, r.height_max):
        for x in (cfg.world.step_x - r.step_x_noise, cfg.world.step_x + r.step_x_noise):
            try:
                world_mod.check(dataclasses.replace(cfg.world, step_height_ratio=ratio, step_x=x))
            except ValueError as e:
                raise ConfigError(
                    f"rollout.random_terrain draws a terrain (height ratio {ratio:g}, face at x = {x:g} m) "
                    f"that makes no world: {e} Narrow rollout.height_min/height_max or "
                    "rollout.step_x_noise, or move world.step_x / world.goal_x."
                ) from None


def _check_stages(cfg: Config) -> None:
    """Every stage of a curriculum must make a world (the last, cfg's own, is checked above)."""
    for stage in range(curriculum_mod.n_stages(cfg) - 1):
        sc = curriculum_mod.stage_config(cfg, stage)
        try:
            world_mod.check(sc.world)
            sc.rollout.check()
            _check_drawn_terrain(sc)
        except (ValueError, ConfigError) as e:
            value = curriculum_mod.values(cfg)[stage]
            raise ConfigError(
                f"curriculum stage {stage} ({cfg.curriculum.key}={value!r}) makes no run: {e} "
                "Change curriculum.stages."
            ) from None


def validate(cfg: Config) -> None:
    """Raise ConfigError for any value that cannot make a run."""
    check_values(cfg)
    try:
        world_mod.check(cfg.world)
        cfg.cpg.check(b_min=1.0)
        cfg.fitness.check()
        cfg.rollout.check()
        _check_drawn_terrain(cfg)
        cfg.video.check()
        cfg.ann.check()
        cfg.curriculum.check(cfg)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    _check_stages(cfg)
    steps = cfg.rollout.episode_seconds / cfg.world.timestep
    if steps > INT_MAX:
        raise ConfigError(
            f"rollout.episode_seconds={cfg.rollout.episode_seconds} / world.timestep={cfg.world.timestep} "
            f"is {steps:.3g} steps an episode: must be <= {INT_MAX} (steps are counted in int32)"
        )
    ga = cfg.ga
    if ga.population < 2:
        raise ConfigError(f"ga.population={ga.population} must be >= 2")
    if ga.population * cfg.rollout.n_starts > INT_MAX:
        raise ConfigError(
            f"ga.population={ga.population} x rollout.n_starts={cfg.rollout.n_starts} episodes a "
            f"generation: must be <= {INT_MAX} (they are indexed in int32)"
        )
    if ga.generations < 1:
        raise ConfigError(f"ga.generations={ga.generations} must be >= 1")
    if ga.generations_per_call < 1:
        raise ConfigError(f"ga.generations_per_call={ga.generations_per_call} must be >= 1")
    if ga.strategy in GAS and not 0 <= ga.elites < ga.population:
        raise ConfigError(f"ga.elites={ga.elites} must be in [0, ga.population={ga.population})")
    if ga.tournament < 1:
        raise ConfigError(f"ga.tournament={ga.tournament} must be >= 1")
    if not 0 <= ga.crossover_rate <= 1:
        raise ConfigError(f"ga.crossover_rate={ga.crossover_rate} must be in [0, 1]")
    if not ga.mutation_std > 0:
        raise ConfigError(f"ga.mutation_std={ga.mutation_std} must be > 0")
    if not ga.learning_rate > 0:
        raise ConfigError(f"ga.learning_rate={ga.learning_rate} must be > 0")
    if ga.strategy not in STRATEGIES:
        near = difflib.get_close_matches(ga.strategy, STRATEGIES, n=1)
        hint = f" Did you mean {near[0]!r}?" if near else ""
        raise ConfigError(f"unknown strategy {ga.strategy!r}.{hint} Valid: {', '.join(STRATEGIES)}")
    if cfg.success.heldout_starts < 1 or not 0 < cfg.success.rate <= 1:
        raise ConfigError("success.heldout_starts must be >= 1 and success.rate in (0, 1]")
    if min(ga.champion_candidates, ga.champion_starts, ga.confirm_starts, ga.check_first_starts) < 0:
        raise ConfigError(
            "ga.champion_candidates, ga.champion_starts, ga.confirm_starts and ga.check_first_starts must be >= 0"
        )
    if not cfg.success.rate <= cfg.ga.stop_rate <= 1:
        raise ConfigError(
            f"ga.stop_rate={cfg.ga.stop_rate} must be in [success.rate={cfg.success.rate}, 1]: a run "
            "stops at a validation success at least as high as the one it is judged by"
        )
    if cfg.ga.until_success and cfg.ga.champion_starts < 1:
        raise ConfigError(
            "ga.until_success=true judges candidates on the validation starts: set "
            "ga.champion_starts >= 1, or ga.until_success=false"
        )
    try:  # the strategy's own constraints (e.g. open_es needs an even population)
        make_strategy(ga, cfg.ann.n_genes)
    except ValueError as e:
        raise ConfigError(f"ga.population={ga.population}: {e}") from None


# ----------------------------------------------------------------------------- identity

EXTENSIBLE = ("ga.generations",)
"""Config keys that extend a run when a resume changes them: a run's first g generations do not depend on
how many follow (every generation's keys come from the seed and its index), so
``--resume RUN --generations N`` extends a run to N, bit for bit as if it had
been started with N."""

STOP_FIELDS = ("ga.until_success", "ga.stop_rate", "ga.confirm_starts", "ga.check_first_starts")
"""Config keys of the stop at success, which a resumed run may change too: they decide when
a run ends and which candidate the end chooses (``ga.check_first_starts`` only what the
check costs), never what a generation does (the check only reads the state), so ``--resume RUN --no-until-success`` (or a higher
``ga.stop_rate``) continues a run that stopped, bit for bit as a run that had not stopped
would have gone on.  A stop is kept only if the checkpoint's rows reached both the old
and the new bar; a stop turned on or made easier applies from the resumed generation on."""

RESUMABLE = (*EXTENSIBLE, *STOP_FIELDS)
"""Every config key a resumed run may change (``EXTENSIBLE`` and ``STOP_FIELDS``)."""


def digest(cfg_dict: dict[str, Any]) -> str:
    """sha256 of a config dict's canonical JSON (sorted keys): same config, same digest."""
    text = json.dumps(cfg_dict, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def diff(a: dict[str, Any], b: dict[str, Any], ignore: tuple[str, ...] = ()) -> list[str]:
    """'key: A != B' for every dotted key whose value differs (or is missing) between two
    config dicts (``to_dict``), except the ``ignore`` keys."""
    fa, fb = _flat(a), _flat(b)
    missing = object()
    diffs = []
    for k in sorted((fa.keys() | fb.keys()) - set(ignore)):
        va, vb = fa.get(k, missing), fb.get(k, missing)
        if va != vb:
            show = lambda v: "(absent)" if v is missing else json.dumps(v)  # noqa: E731
            diffs.append(f"{k}: {show(va)} != {show(vb)}")
    return diffs


def describe(cfg: Any, default: Any = None, width: int = 100) -> str:
    """The resolved config, one line per section; fields that differ from ``default`` get a *."""
    default = default or default_config()
    lines = ["config (* differs from the default):"]
    for sec in dataclasses.fields(cfg):
        ours, theirs = getattr(cfg, sec.name), getattr(default, sec.name)
        parts = []
        for f in dataclasses.fields(ours):
            v = getattr(ours, f.name)
            mark = "*" if v != getattr(theirs, f.name) else ""
            parts.append(f"{mark}{f.name}={json.dumps(v)}")
        lines.append(
            textwrap.fill(
                " ".join(parts), width=width, initial_indent=f"  {sec.name}: ", subsequent_indent=" " * 6
            )
        )
    return "\n".join(lines)
