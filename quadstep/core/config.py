"""The run configuration: one frozen dataclass per component, nested in Config.

``default_config()`` gives defaults that work on a 2-core CPU machine.  Fields
are addressed by dotted paths (``ga.population``, ``world.step_height_ratio``);
``override(cfg, ["ga.population=64", ...])`` returns a new config and names the
valid keys (and the nearest one) when a key is wrong.  ``to_dict``/``from_dict``
round-trip through JSON; every run saves its resolved config as config.json.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from quadstep.core.ann import ANNConfig
from quadstep.core.cpg import CPGConfig
from quadstep.core.evolve import GAConfig
from quadstep.core.fitness import FitnessConfig
from quadstep.core.rollout import RolloutConfig
from quadstep.core.success import SuccessConfig
from quadstep.core.world import WorldConfig
from quadstep.errors import ConfigError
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

    def replace(self, updates: dict[str, Any] | None = None, /, **dotted: Any) -> Config:
        """A copy with dotted-key updates: ``cfg.replace(**{"ga.population": 64})`` or
        ``cfg.replace({"ga.population": 64})``; values are coerced to each field's type
        (ConfigError for an unknown key or a wrong type)."""
        return replace(self, {**(updates or {}), **dotted})

    def override(self, assignments: list[str]) -> Config:
        """A copy with 'section.field=value' strings applied, as ``--set`` does."""
        return override(self, assignments)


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
    valid = keys(cfg)
    near = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
    hint = f" Did you mean {near[0]!r}?" if near else ""
    return ConfigError(f"unknown config key {key!r}.{hint} Valid keys: {', '.join(valid)}")


_KIND = {int: "an integer", float: "a number", str: "a string"}


def _coerce(key: str, value: Any, current: Any) -> Any:
    kind = type(current)
    if isinstance(value, str) and kind is not str:
        text = value.strip()
        if kind is bool:
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ConfigError(f"{key}={value!r}: expected true or false")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            raise ConfigError(f"{key}={value!r}: expected {_KIND.get(kind, kind.__name__)}") from None
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind is bool and not isinstance(value, bool):
        raise ConfigError(f"{key}={value!r}: expected true or false")
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigError(f"{key}={value!r}: expected an integer")
    if not isinstance(value, kind):
        raise ConfigError(f"{key}={value!r}: expected {_KIND.get(kind, kind.__name__)}")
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
        sections.setdefault(sec, {})[name] = _coerce(key, value, getattr(getattr(cfg, sec), name))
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
    flat = {}
    for sec, fields in d.items():
        if not isinstance(fields, dict):
            raise ConfigError(f"config section {sec!r} must be a mapping of fields")
        for name, value in fields.items():
            flat[f"{sec}.{name}"] = value
    return replace(base or Config(), flat)


def load(path: str | Path) -> Config:
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {p} does not exist") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"config file {p} is not valid JSON: {e}") from None
    return from_dict(d)


def save(cfg: Config, path: str | Path) -> None:
    Path(path).write_text(json.dumps(to_dict(cfg), indent=2) + "\n")


def validate(cfg: Config) -> None:
    """Raise ConfigError for any value that cannot make a run."""
    from quadstep.core import world as world_mod
    from quadstep.core.evolve import STRATEGIES, make_strategy

    try:
        world_mod.check(cfg.world)
        cfg.cpg.check(b_min=1.0)
        cfg.fitness.check()
        cfg.rollout.check()
        cfg.video.check()
    except ValueError as e:
        raise ConfigError(str(e)) from None
    ga = cfg.ga
    if ga.population < 2:
        raise ConfigError(f"ga.population={ga.population} must be >= 2")
    if ga.generations < 1:
        raise ConfigError(f"ga.generations={ga.generations} must be >= 1")
    if ga.generations_per_call < 1:
        raise ConfigError(f"ga.generations_per_call={ga.generations_per_call} must be >= 1")
    if ga.strategy == "elitist_ga" and not 0 <= ga.elites < ga.population:
        raise ConfigError(f"ga.elites={ga.elites} must be in [0, ga.population={ga.population})")
    if ga.tournament < 1:
        raise ConfigError(f"ga.tournament={ga.tournament} must be >= 1")
    if not 0 <= ga.crossover_rate <= 1:
        raise ConfigError(f"ga.crossover_rate={ga.crossover_rate} must be in [0, 1]")
    if not ga.mutation_std > 0:
        raise ConfigError(f"ga.mutation_std={ga.mutation_std} must be > 0")
    if ga.strategy not in STRATEGIES:
        near = difflib.get_close_matches(ga.strategy, STRATEGIES, n=1)
        hint = f" Did you mean {near[0]!r}?" if near else ""
        raise ConfigError(f"unknown strategy {ga.strategy!r}.{hint} Valid: {', '.join(STRATEGIES)}")
    if cfg.success.heldout_starts < 1 or not 0 < cfg.success.rate <= 1:
        raise ConfigError("success.heldout_starts must be >= 1 and success.rate in (0, 1]")
    if cfg.ga.champion_candidates < 0 or cfg.ga.champion_starts < 0:
        raise ConfigError("ga.champion_candidates and ga.champion_starts must be >= 0")
    if not (cfg.ann.angle_scale_deg > 0 and cfg.ann.step_scale > 0):
        raise ConfigError("ann.angle_scale_deg and ann.step_scale must be > 0 (input scales)")
    if cfg.ann.hidden < 1:
        raise ConfigError(f"ann.hidden={cfg.ann.hidden} must be >= 1")
    if not cfg.ann.temperature > 0:
        raise ConfigError(f"ann.temperature={cfg.ann.temperature} must be > 0")
    try:  # the strategy's own constraints (e.g. open_es needs an even population)
        make_strategy(ga, cfg.ann.n_genes)
    except ValueError as e:
        raise ConfigError(f"ga.population={ga.population}: {e}") from None


# ----------------------------------------------------------------------------- identity

EXTENSIBLE = ("ga.generations",)
"""Config keys a resumed run may change: a run's first g generations do not depend on
how many follow (every generation's keys come from the seed and its index), so
``--resume RUN --generations N`` extends a run to N, bit for bit as if it had
been started with N."""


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
