"""Config values that are not numbers, out of range, or of the wrong type or shape: each is a
ConfigError (or, for the world's geometry, a WorldError) naming the dotted key, from
``config.replace``, ``config.load`` and ``config.validate`` alike; no other exception."""

import dataclasses
import json
import math
from pathlib import Path

import pytest

from quadstep import config
from quadstep.errors import ConfigError, QuadstepError, WorldError
from quadstep.model import world
from quadstep.model.ann import ANNConfig
from quadstep.model.cpg import CPGConfig
from quadstep.model.fitness import FitnessConfig
from quadstep.model.rollout import RolloutConfig
from quadstep.viz.video import VideoConfig

DEFAULT = config.default_config()
FLOAT_KEYS = [
    k for k in config.keys() if isinstance(config.to_dict(DEFAULT)[k.split(".")[0]][k.split(".")[1]], float)
]
INT_KEYS = [
    k
    for k in config.keys()
    if type(config.to_dict(DEFAULT)[k.split(".")[0]][k.split(".")[1]]) is int  # not bool
]
NOT_FINITE = [math.nan, math.inf, -math.inf]


def test_every_float_key_is_found():
    assert len(FLOAT_KEYS) > 30 and "world.goal_y" in FLOAT_KEYS and "ga.mutation_std" in FLOAT_KEYS
    assert "ga.population" in INT_KEYS and "video.captions" not in INT_KEYS


@pytest.mark.parametrize("key", FLOAT_KEYS)
def test_no_float_field_takes_nan_or_infinity(key):
    for value in (*NOT_FINITE, "NaN", "nan", "inf", "-Infinity", "1e400"):
        with pytest.raises(ConfigError, match=rf"^{key}=.*finite"):
            config.replace(DEFAULT, {key: value})
    sec, name = key.split(".")
    for value in NOT_FINITE:  # built by hand, past replace: validate still refuses
        cfg = dataclasses.replace(
            DEFAULT, **{sec: dataclasses.replace(getattr(DEFAULT, sec), **{name: value})}
        )
        with pytest.raises(ConfigError, match=rf"^{key}=.*finite"):
            config.validate(cfg)


@pytest.mark.parametrize("key", INT_KEYS)
def test_int_fields_refuse_what_int32_cannot_hold_and_bools(key):
    for value in (2**31, -(2**31) - 1, 10**20, 1e20, "1e20", "3000000000"):
        with pytest.raises(ConfigError, match=rf"^{key}=.*out of range"):
            config.replace(DEFAULT, {key: value})
    for value in (True, "true", [1], {"a": 1}, None, 1.5, math.nan, "1" * 5000, "[" * 100_000):
        with pytest.raises(ConfigError, match=rf"^{key}=.*expected an integer"):
            config.replace(DEFAULT, {key: value})
    sec, name = key.split(".")
    cfg = dataclasses.replace(DEFAULT, **{sec: dataclasses.replace(getattr(DEFAULT, sec), **{name: 2**40})})
    with pytest.raises(ConfigError, match=rf"^{key}=.*out of range"):
        config.validate(cfg)


def test_int32_edge_and_numbers_python_reads_are_taken():
    cfg = config.replace(
        DEFAULT, {"ga.generations": 2**31 - 1, "ga.mutation_std": ".1", "ga.population": "1_024"}
    )
    assert (cfg.ga.generations, cfg.ga.mutation_std, cfg.ga.population) == (2**31 - 1, 0.1, 1024)
    assert config.replace(DEFAULT, {"ga.population": 64.0}).ga.population == 64
    assert config.replace(DEFAULT, {"world.goal_y": 0}).world.goal_y == 0.0
    big = config.replace(DEFAULT, {"rollout.n_starts": 2**30})
    with pytest.raises(ConfigError, match=r"ga.population=64 x rollout.n_starts=1073741824 .* <= 2147483647"):
        config.validate(big)


def test_wrong_types_name_the_key():
    for key, value, what in [
        ("world.goal_y", True, "a number"),
        ("world.goal_y", "north", "a number"),
        ("world.goal_y", [0.0], "a number"),
        ("ga.strategy", 5, "a string"),
        ("world.mjcf", None, "a string"),
        ("video.captions", 1, "true or false"),
        ("video.captions", "maybe", "true or false"),
    ]:
        with pytest.raises(ConfigError, match=rf"^{key}=.*expected {what}"):
            config.replace(DEFAULT, {key: value})
    with pytest.raises(ConfigError, match="section ga is a dict"):
        config.validate(dataclasses.replace(DEFAULT, ga={"population": 8}))


def test_a_hand_built_config_with_an_int_in_a_float_field_is_fine():
    cfg = dataclasses.replace(DEFAULT, rollout=dataclasses.replace(DEFAULT.rollout, episode_seconds=20))
    config.validate(cfg)
    assert config.replace(cfg, {"rollout.episode_seconds": 1.5}).rollout.episode_seconds == 1.5


@pytest.mark.parametrize("aggregate", ["q999", "q-1", "q101", "q", "qq", "q²", "q2.5", "Q25", " q25", "max"])
def test_aggregate_percentile_must_be_0_to_100(aggregate):
    with pytest.raises(ConfigError, match="rollout.aggregate.*0 to 100"):
        config.validate(config.replace(DEFAULT, {"rollout.aggregate": aggregate}))


@pytest.mark.parametrize("aggregate", ["q0", "q25", "q100", "mean", "min"])
def test_aggregate_percentiles_0_to_100_are_taken(aggregate):
    config.validate(config.replace(DEFAULT, {"rollout.aggregate": aggregate}))


def test_episode_steps_must_fit_int32():
    with pytest.raises(ConfigError, match=r"rollout.episode_seconds=15.0 / world.timestep=1e-12 .* steps"):
        config.validate(config.replace(DEFAULT, {"world.timestep": 1e-12}))


@pytest.mark.parametrize(
    "text,msg",
    [
        ("[1, 2]", "must be a mapping of sections.*not a list"),
        ("null", "not null"),
        ('"ga"', "not a string"),
        ("8", "not a number"),
        ('{"ga": 5}', "section 'ga' must be a mapping of fields.*not a number"),
        ('{"ga": [1]}', "section 'ga' must be a mapping.*not a list"),
        ('{"ga": {"population": [1]}}', r"ga.population=\[1\]: expected an integer"),
        ('{"ga": {"population": {"n": 8}}}', "ga.population=.*expected an integer"),
        ('{"ga": {"population": true}}', "ga.population=True: expected an integer"),
        ('{"ga": {"population": 1e20}}', "ga.population=.*out of range"),
        ('{"world": {"goal_y": NaN}}', "world.goal_y=nan: must be a finite number"),
        ('{"ga": {"mutation_std": Infinity}}', "ga.mutation_std=inf: must be a finite number"),
        ('{"world": {"goal_x": -Infinity}}', "world.goal_x=-inf: must be a finite number"),
        ('{"world": {"goal_y": 1e400}}', "world.goal_y=inf: must be a finite number"),
        ("", "is empty"),
        (" \n\t", "is empty"),
        ("{", "is not valid JSON"),
        ('{"ga": {"population": ' + "9" * 5000 + "}}", "a number too long to read"),
        ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ],
)
def test_load_refuses_files_that_are_no_config(tmp_path, text, msg):
    p = tmp_path / "c.json"
    p.write_text(text)
    with pytest.raises(ConfigError, match=msg):
        config.load(p)


def test_load_refuses_bytes_that_are_not_utf8_a_directory_and_an_unreadable_file(tmp_path, monkeypatch):
    p = tmp_path / "latin1.json"
    p.write_bytes(b'{"world": {"mjcf": "\xe9t\xe9"}}')
    with pytest.raises(ConfigError, match="is not UTF-8 text"):
        config.load(p)
    with pytest.raises(ConfigError, match="is a directory"):
        config.load(tmp_path)
    with pytest.raises(ConfigError, match="does not exist"):
        config.load(tmp_path / "missing.json")

    def denied(self, *a, **k):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "read_text", denied)  # chmod 000 does not stop root
    with pytest.raises(ConfigError, match="cannot be read: Permission denied"):
        config.load(p)


def test_load_takes_a_utf8_bom_and_a_saved_config_round_trips(tmp_path):
    p = tmp_path / "bom.json"
    p.write_bytes(b"\xef\xbb\xbf" + json.dumps({"ga": {"population": 64}}).encode())
    assert config.load(p).ga.population == 64
    config.save(DEFAULT, tmp_path / "c.json")
    assert config.load(tmp_path / "c.json") == DEFAULT


def test_messages_stay_short_for_huge_values():
    with pytest.raises(ConfigError) as e:
        config.replace(DEFAULT, {"ga.population": "x" * 10_000})
    assert len(str(e.value)) < 200
    with pytest.raises(ConfigError) as e:
        config.replace(DEFAULT, {"world.goal_y": list(range(10_000))})
    assert len(str(e.value)) < 200


# ----------------------------------------------------------------------------- the sections' own checks


@pytest.mark.parametrize(
    "section,field",
    [
        (CPGConfig, "tau_prime"),
        (CPGConfig, "w_ring"),
        (FitnessConfig, "tilt_limit_deg"),
        (RolloutConfig, "yaw_noise_deg"),
        (VideoConfig, "lead"),
        (ANNConfig, "prior_feed"),
    ],
)
def test_section_checks_refuse_nan_and_infinity(section, field):
    for value in NOT_FINITE:
        with pytest.raises(ValueError, match=f"{field}=.*finite"):
            section(**{field: value}).check()


def test_cpg_check_refuses_tau_prime_0_without_dividing_by_it():
    with pytest.raises(ValueError, match="cpg.tau and cpg.tau_prime must be > 0"):
        CPGConfig(tau_prime=0.0).check()


def test_ann_prior_outside_eqs_7_8_is_a_config_error():
    with pytest.raises(ConfigError, match=r"ann.prior_b=10.0 is outside"):
        config.validate(config.replace(DEFAULT, {"ann.prior_b": 10}))


@pytest.mark.parametrize(
    "kw,msg",
    [
        ({"goal_y": math.nan}, "world.goal_y=nan must be a finite number"),
        ({"step_width": math.inf}, "world.step_width=inf must be a finite number"),
        ({"step_width": 0.0}, "world.step_width=0.0 must be >= 0.001 m"),
        ({"step_width": -1.0}, "world.step_width=-1.0 must be >= 0.001 m"),
        ({"step_depth": 5e-4, "goal_x": 0.6001}, "world.step_depth=0.0005 must be >= 0.001 m"),
        ({"goal_y": 2.0}, r"world.goal_y=2.0 must lie on the step: \|goal_y\| < step_width / 2 = 1.5"),
        ({"goal_y": -1.5}, "world.goal_y=-1.5 must lie on the step"),
        ({"goal_x": 2e6, "step_depth": 3e6}, "world.step_depth=3000000.0 is too far"),
        ({"step_width": 1e300, "goal_y": 0.0}, "world.step_width=1e.300 is too far"),
        ({"goal_radius": 1e4}, "world.goal_radius=10000.0 is too far"),
        ({"step_height_ratio": 1e-300}, "world.step_height_ratio=1e-300 makes a step 2e-301 m high"),
        ({"step_height_ratio": 5e-324}, "makes a step 0 m high"),
        ({"step_height_ratio": 0.004}, r"makes a step 0.0008 m high .* >= 0.001 m"),
        ({"iterations": 2**31}, "world.iterations=2147483648 is out of range"),
        ({"ls_iterations": 10**12}, "world.ls_iterations=1000000000000 is out of range"),
    ],
)
def test_impossible_geometry_is_a_world_error(kw, msg):
    cfg = dataclasses.replace(DEFAULT.world, **kw)
    with pytest.raises(WorldError, match=msg):
        world.load(cfg)


def test_a_scene_without_the_goal_site_is_a_world_error(tmp_path):
    scene = Path(world.mjcf_path(DEFAULT.world))
    for f in scene.parent.glob("*.xml"):
        text = f.read_text()
        keep = [ln for ln in text.splitlines() if 'name="goal"' not in ln]  # the site and its sensor
        (tmp_path / f.name).write_text("\n".join(keep))
    with pytest.raises(WorldError, match="no site named 'goal'"):
        world.load(dataclasses.replace(DEFAULT.world, mjcf=str(tmp_path / scene.name)))


def test_world_errors_reach_the_config_check_as_config_errors():
    with pytest.raises(ConfigError, match="world.step_width"):
        config.validate(config.replace(DEFAULT, {"world.step_width": 0}))
    assert issubclass(WorldError, QuadstepError)
