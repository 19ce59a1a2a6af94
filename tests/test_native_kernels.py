"""The native engine's compiled kernels against their JAX source, step by step.

Every kernel of ``native_kernels`` is generated from a JAX function (the callback's step,
a contact's reading, the host's rules); here each is run on the same rows as that function
(jitted, float64) and must give the same rows.  Discrete slots (flags, step indices) agree
exactly; floats to 1e-9 (relative and absolute): the two evaluate the same float64
operations, but XLA's and the C library's tanh, exp and atan2 differ by an ulp or two and
sums of products are added in other orders, and the CPGs' Euler steps carry such
differences on over the steps of a sequence.

The rows are driven as MuJoCo's callback drives them (the state a step reports is read by
the next one), with random genomes and terrains, through every branch of the rules: an
arrival, a fall, a blow-up, and a fall or a blow-up after the arrival, with
``at_goal="end"`` and ``"continue"``, and a terrain drawn per episode with the optional
ANN inputs (pitch, contacts, the ground ahead) that read it.
"""

import zlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from quadstep import config
from quadstep import constants as C
from quadstep.engines import native_kernels as nk
from quadstep.model import ann, cpg, rules, terrain

TOL = dict(rtol=1e-9, atol=1e-9)
T = 120


@pytest.fixture(scope="module")
def variants(tiny_world, tiny_cfg):
    """name -> (cfg, kernels, the step's JAX source jitted in float64)."""
    cfgs = {
        "end": tiny_cfg,
        "continue": config.replace(tiny_cfg, {"fitness.at_goal": "continue"}),
        # a terrain drawn per episode, and the optional inputs that read it
        "drawn": config.replace(
            tiny_cfg, {"rollout.random_terrain": True, "ann.inputs": "pitch,contacts,ground_ahead"}
        ),
    }
    out = {}
    for name, cfg in cfgs.items():
        k = nk.build(tiny_world, cfg)
        with jax.enable_x64(True):
            source = jax.jit(nk._native_step(k.spec))
        out[name] = (cfg, k, source)
    return out


def _inputs(world, spec, i, up_z=1.0, blown=False):
    """What the physics reports at callback i of a walk along x: sensordata, site_xpos, qpos, qvel."""
    x = world.start_pos[0] + 1.2 * i / T
    pos = np.array([x, 0.01 * np.sin(i), world.start_pos[2]])
    sd = np.zeros(world.model.nsensordata)
    sd[world.sensor[C.SENSOR_POS]] = pos
    sd[world.sensor[C.SENSOR_HEADING]] = [np.cos(0.05 * i), np.sin(0.05 * i), 0.02]
    sd[world.sensor[C.SENSOR_UP].start + 2] = up_z
    sd[world.sensor[C.SENSOR_GOAL]] = world.goal - pos
    sd[world.sensor[C.SENSOR_STEP].start] = x - world.cfg.step_x
    sd[list(world.j1_sensors)] = 0.3 * np.sin(0.2 * i + np.arange(4))
    site = np.zeros((world.model.nsite, 3))
    site[list(spec.model.foot_sites)] = pos + np.array(
        [[0.15, 0.1, -0.2], [0.17, -0.1, -0.2], [-0.15, 0.1, -0.2], [-0.13, -0.1, -0.2]]
    )
    qpos, qvel = np.zeros(world.model.nq), np.zeros(world.model.nv)
    qpos[:3] = pos
    qvel[0] = 1e3 if blown else 0.1
    return sd, site.reshape(-1), qpos, qvel


SCRIPTS = {
    "walk": {},
    "fall": {"fall": 40},
    "blow-up": {"blow": 50},
    "fall-after-arrival": {"fall": 110},
    "blow-up-after-arrival": {"blow": 112},
}
"""How a sequence goes: the step it tips over from (up_z 0.2), the step its physics blows up at."""


@pytest.mark.parametrize("variant", ["end", "continue", "drawn"])
@pytest.mark.parametrize("script", list(SCRIPTS))
def test_the_step_kernel_is_its_source_on_every_branch(variants, tiny_world, variant, script):
    cfg, k, source = variants[variant]
    spec, plan = k.spec, SCRIPTS[script]
    key = jax.random.key(zlib.crc32(f"{variant}/{script}".encode()))
    genomes = np.asarray(ann.sample(cfg.ann, key, 1), np.float64)
    x = np.asarray(jax.random.uniform(jax.random.fold_in(key, 1), (1, cpg.N_CPG, 2)), np.float64)
    drawn = None
    if variant == "drawn":
        drawn = terrain.TerrainParams(np.array([0.3]), np.array([0.5]))
    row = nk.initial_rows(spec, cpg.CPGState(x, np.zeros_like(x)), genomes, T, drawn)[0]
    ref = row.copy()
    lay = spec.row
    at_feet = nk.leaf_offset(lay, "feet")
    for i in range(T):
        up = 0.2 if i >= plan.get("fall", T) else 1.0
        sd, site, qpos, qvel = _inputs(tiny_world, spec, i, up, blown=i == plan.get("blow", -1))
        feet = np.zeros(12)
        feet[8:] = feet[4:8] = (np.arange(4) <= (i - 60) // 10).astype(float)  # feet onto the top one by one
        row[at_feet : at_feet + 12] = ref[at_feet : at_feet + 12] = feet
        ctrl, rec = np.zeros(spec.nu), np.zeros(spec.record.size)
        k.module.step(k.consts["step"], row, sd, site, qpos, qvel, ctrl, rec)
        with jax.enable_x64(True):
            ref, ref_ctrl, ref_rec = (np.array(a) for a in source(ref, sd, site, qpos, qvel))
        np.testing.assert_allclose(row, ref, **TOL, err_msg=f"row after callback {i}")
        np.testing.assert_allclose(ctrl, ref_ctrl, **TOL, err_msg=f"ctrl at callback {i}")
        np.testing.assert_allclose(rec, ref_rec, **TOL, err_msg=f"record at callback {i}")
    s = jax.tree.map(lambda a: a[0], nk.summaries(k, row[None]))
    with jax.enable_x64(True):
        s_ref = spec.model.summary(lay.unpack(jnp.asarray(ref)).state)
    for f in s._fields:
        np.testing.assert_allclose(np.asarray(getattr(s, f), float), np.asarray(getattr(s_ref, f), float),
                                   rtol=1e-6, err_msg=f)  # fmt: skip
    # the branch each script is for was taken
    expect = {
        "walk": s.reached and not s.fallen and not s.unstable,
        "fall": s.fallen and not s.reached,
        "blow-up": s.unstable and s.fitness == 0,
        "fall-after-arrival": s.reached and (s.fallen == (variant == "continue")),
        "blow-up-after-arrival": s.reached and (s.unstable == (variant == "continue")),
    }[script]
    assert expect, s


def test_an_arrival_earns_the_cap_for_every_step_left(variants, tiny_world):
    """The bug the hand-written kernel once shipped (an arrived gait scored about 300): in the
    compiled kernel the arrival step is credited the cap times the steps left."""
    cfg, k, _ = variants["end"]
    spec = k.spec
    x = np.zeros((1, cpg.N_CPG, 2))
    row = nk.initial_rows(spec, cpg.CPGState(x, x), np.zeros((1, cfg.ann.n_genes)), T)[0]
    rewards = []
    for i in range(T):
        rec = np.zeros(spec.record.size)
        k.module.step(k.consts["step"], row, *_inputs(tiny_world, spec, i), np.zeros(spec.nu), rec)
        rewards.append(float(spec.record.unpack_rows(rec).reward))
    s = jax.tree.map(lambda a: a[0], nk.summaries(k, row[None]))
    t = int(s.steps_to_goal)
    assert s.reached and 0 < t < T
    assert rewards[t] == cfg.fitness.cap * (T - t) and not any(rewards[t + 1 :])
    np.testing.assert_allclose(s.fitness, sum(rewards), rtol=1e-6)


@pytest.fixture(scope="module")
def contact_source(variants):
    out = {}
    for name in ("end", "drawn"):
        _, k, _ = variants[name]
        with jax.enable_x64(True):
            out[name] = jax.jit(nk._contact(k.spec))
    return out


@pytest.mark.parametrize("variant", ["end", "drawn"])
def test_the_contact_kernel_is_its_source(variants, contact_source, tiny_world, variant):
    """Every foot with the floor, each terrain box and another geom, touching or not, below,
    on and above the top's height."""
    cfg, k, _ = variants[variant]
    spec = k.spec
    x = np.zeros((1, cpg.N_CPG, 2))
    drawn = terrain.TerrainParams(np.array([0.4]), np.array([0.55])) if variant == "drawn" else None
    row = nk.initial_rows(spec, cpg.CPGState(x, x), np.zeros((1, cfg.ann.n_genes)), T, drawn)[0]
    at = nk.leaf_offset(spec.row, "contact")
    top = float(spec.model.step_top(None if drawn is None else terrain.TerrainParams(0.4, 0.55)))
    feet = [int(g) for g in tiny_world.foot_geoms]
    floor = int(tiny_world.ids(mujoco.mjtObj.mjOBJ_GEOM, [C.FLOOR_GEOM])[0])
    others = [*map(int, tiny_world.terrain_geoms), floor, -1]
    n = 0
    for g1 in feet + others:
        for g2 in others + feet:
            for dist in (-1e-3, 0.0, 2e-3):
                for z in (top - 0.01, top - 0.001, top + 0.001):
                    row[at : at + 4] = g1, g2, dist, z
                    hit = np.zeros(12)
                    k.module.contact(k.consts["contact"], row, hit)
                    with jax.enable_x64(True):
                        (ref,) = contact_source[variant](row)
                    np.testing.assert_array_equal(hit, np.asarray(ref), err_msg=f"{g1} {g2} {dist} {z}")
                    n += hit.any()
    assert n > 0  # some of them touch


def test_the_host_kernels_are_their_source(variants, tiny_world):
    """running, the host's blow-up mark, the last step's check and the summary, on rows from
    every branch of a few sequences."""
    cfg, k, _ = variants["end"]
    spec, lay, model = k.spec, k.spec.row, k.spec.model
    x = np.zeros((4, cpg.N_CPG, 2))
    rows = nk.initial_rows(spec, cpg.CPGState(x, x), np.zeros((4, cfg.ann.n_genes)), T)
    for i in range(T):  # four episodes: walking, fallen at 30, blown up at 40, still short
        for e in range(4):
            sd, site, qpos, qvel = _inputs(tiny_world, spec, i if e != 3 else i // 3, 0.2 if e == 1 and i >= 30 else 1.0,
                                           blown=e == 2 and i == 40)  # fmt: skip
            k.module.step(
                k.consts["step"], rows[e], sd, site, qpos, qvel, np.zeros(spec.nu), np.zeros(spec.record.size)
            )
    with jax.enable_x64(True):
        running = jax.jit(jax.vmap(lambda r: model.running(lay.unpack(r).state)))(rows)
        marked = jax.jit(jax.vmap(lambda r: lay.pack(lay.unpack(r)._replace(
            state=model.mark_unstable(lay.unpack(r).state, jnp.bool_(True))))))(rows)  # fmt: skip
    got = np.zeros((4, 1))
    k.module.running_rows(k.consts["running"], rows, got)
    np.testing.assert_array_equal(got[:, 0] != 0, np.asarray(running))
    assert list(np.asarray(running)) == [False, False, False, True]
    mine = rows.copy()
    k.module.unstable_rows(k.consts["unstable"], mine, np.ones((4, 1)))
    np.testing.assert_array_equal(mine, np.asarray(marked))
    # the last physics step blew up (every episode ran its T steps): only the one still
    # running is marked, as the source marks it
    last = rows.copy()
    qpos, qvel = np.zeros((4, spec.nq)), np.full((4, spec.nv), 1e3)
    k.module.last_rows(k.consts["last"], last, qpos, qvel)
    with jax.enable_x64(True):
        ref = jax.jit(jax.vmap(lambda r, q, v: lay.pack(lay.unpack(r)._replace(
            state=model.mark_unstable(lay.unpack(r).state, ~rules.sane(q, v))))))(rows, qpos, qvel)  # fmt: skip
    np.testing.assert_array_equal(last, np.asarray(ref))
    changed = (last != rows).any(axis=1)
    assert list(changed) == [False, False, False, True]
