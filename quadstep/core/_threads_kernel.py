"""The control callback of ``native_threads``, compiled with numba.

One call is one control step of one simulation, in the order of the other engines'
loops (``native_rollout``): the check of the physics step just taken
(``native_rollout.physics_step``: ``rollout.sane`` and MuJoCo's reset), the episode rules
(``rollout.EpisodeRules.update``), then the controller (``controller.step``) on the
sensors of the step before, whose targets ``mj_step`` then applies.  Each function names
the one it mirrors; the tests run both engines side by side.

The compiled code is cached on disk (numba's cache, keyed by the constants), so a new
process loads it instead of compiling it again.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import carray, cfunc, njit, types
from numba.extending import intrinsic

from quadstep.core.native_threads import (  # userdata's slots
    ALIVE,
    CROSSED,
    FACE,
    FIT,
    LAST,
    LIVE,
    MAGIC,
    MIN,
    OBS,
    REACHED,
    STEP,
    TIME,
    TO_GOAL,
    UNSTABLE,
)


def _pointer_to(dtype: Any) -> Any:
    """An intrinsic that casts an address (int64) to a pointer to ``dtype``."""

    @intrinsic
    def cast(typingctx: Any, addr: Any) -> Any:
        sig = types.CPointer(dtype)(types.int64)

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            return builder.inttoptr(args[0], context.get_value_type(types.CPointer(dtype)))

        return sig, codegen

    return cast


_f64 = _pointer_to(types.float64)
_i64 = _pointer_to(types.int64)


@njit(cache=True)
def _array(d: int, offset: int, n: int) -> Any:
    """The float64 array of n whose pointer sits at ``offset`` in the mjData at d."""
    return carray(_f64(_i64(d + offset)[0]), (n,))


@njit(cache=True)
def _sane(t: float, ud: Any, qpos: Any, qvel: Any, dt: float, limits: Any) -> bool:
    """``native_rollout.physics_step``'s check of the step just taken: time went on (MuJoCo
    resets a diverging simulation) and ``rollout.sane`` (limits: MAX_SPEED, MAX_EXTENT)."""
    ok = t >= ud[TIME] + 0.5 * dt
    for j in range(qvel.size):
        ok = ok and abs(qvel[j]) < limits[0]  # NaN fails too
    for j in range(qpos.size):
        ok = ok and math.isfinite(qpos[j])
    for j in range(3):
        ok = ok and abs(qpos[j]) < limits[1]
    return ok


@njit(cache=True)
def _store(ud: Any, sd: Any, site: Any, sens: Any, feet: Any) -> None:
    """This state's sensors into OBS (read by the next control step)."""
    for j in range(12):
        ud[OBS + j] = sd[sens[j]]
    for leg in range(4):
        ud[OBS + 12 + leg] = site[3 * feet[leg]]


@njit(cache=True)
def _rules(ud: Any, i: int, rk: Any) -> None:
    """``rollout.EpisodeRules.update`` of a running episode, on the sensors in OBS.

    rk: goal x, goal y, radius, foot radius, min up z, distance unit, min denominator,
    cap, end_at_goal (1.0 or 0.0)."""
    up_z, px, py, hx, hy = ud[OBS + 7], ud[OBS + 8], ud[OBS + 9], ud[OBS + 10], ud[OBS + 11]
    tx, ty = rk[0] - px, rk[1] - py
    dist = math.hypot(tx, ty)
    den = math.hypot(hx, hy) * dist
    cos_a = (hx * tx + hy * ty) / den if den > 1e-9 else 1.0  # fitness.heading_cos
    if ud[UNSTABLE] != 0.0 or up_z < rk[4]:
        ud[ALIVE] = 0.0
        return
    r = 1.0 / max(dist / rk[5] - cos_a, rk[6])  # fitness.step_reward
    if dist < rk[2] and ud[REACHED] == 0.0:
        ud[REACHED] = 1.0
        ud[TO_GOAL] = i
    if ud[REACHED] != 0.0 and rk[8] != 0.0:
        r = rk[7]
    for leg in range(4):
        if ud[OBS + 12 + leg] > ud[FACE] + rk[3]:
            ud[CROSSED + leg] = 1.0
    ud[LAST] = dist
    ud[MIN] = min(ud[MIN], dist)
    ud[FIT] += r


@njit(cache=True)
def _controller(ud: Any, lay: Any, ak: Any, ck: Any, neuron: Any, sign2: Any) -> None:
    """``controller.step``'s ANN and CPGs on the sensors in OBS: ``ann_inputs``,
    ``ann.forward``, ``ann.cpg_params``, ``cpg.step`` (x and v in userdata, updated).

    lay: x, v, scratch, params slots, n_in, hidden.  ak: start distance, angle scale
    (rad), step scale, sigmoid gain 0.5 / T, the 4 joint-1 limits.  ck: h / tau,
    h / tau', u, substeps.  neuron (16, 16): ``cpg._neuron_matrix``; sign2 (8,)."""
    lx, lv, lsc, lpar, n_in, hid = lay[0], lay[1], lay[2], lay[3], lay[4], lay[5]
    w1, b1 = lpar, lpar + n_in * hid
    w2 = b1 + hid
    b2, out, y = w2 + hid * 16, lsc + hid, lsc + hid + 16
    gx, gy, gain = ud[OBS], ud[OBS + 1], ak[3]
    ud[lsc] = min(max(math.hypot(gx, gy) / ak[0], 0.0), 1.0)  # the inputs, in the y slots for now
    ud[lsc + 1] = min(max(math.atan2(gy, gx) / ak[1], -1.0), 1.0)
    ud[lsc + 2] = min(max(-ud[OBS + 2] / ak[2], -1.0), 1.0)
    for leg in range(4):
        ud[lsc + 3 + leg] = ud[OBS + 3 + leg] / ak[4 + leg]
    for j in range(n_in):
        ud[y + j] = ud[lsc + j]
    for h in range(hid):
        s = ud[b1 + h]
        for j in range(n_in):
            s += ud[y + j] * ud[w1 + j * hid + h]
        ud[lsc + h] = 0.5 + 0.5 * math.tanh(gain * s)
    for o in range(16):
        s = ud[b2 + o]
        for h in range(hid):
            s += ud[lsc + h] * ud[w2 + h * 16 + o]
        ud[out + o] = 0.5 + 0.5 * math.tanh(gain * s)
    for _ in range(int(ck[3])):
        for n in range(16):
            ud[y + n] = max(ud[lx + n], 0.0)
        for c in range(8):
            feed = 3.0 * ud[out + 2 * c] - 1.5
            b = 7.0 * ud[out + 2 * c + 1] + 1.0
            for kk in range(2):
                n = 2 * c + kk
                s = 0.0
                for j in range(16):
                    s += ud[y + j] * neuron[j, n]
                drive = ck[2] + (feed if kk == 0 else sign2[c] * feed) + s - b * ud[lv + n]
                ud[lx + n] += ck[0] * (drive - ud[lx + n])
        for n in range(16):
            ud[lv + n] += ck[1] * (ud[y + n] - ud[lv + n])


@njit(cache=True)
def _targets(ud: Any, lx: int, ctrl: Any, amp: Any, lo: Any, hi: Any) -> None:
    """``cpg.targets`` clipped to the actuator ranges (``controller.step``) into ctrl."""
    for leg in range(4):
        swing = amp[0] * (max(ud[lx + 2 * leg], 0.0) - max(ud[lx + 2 * leg + 1], 0.0))
        lift = amp[1] * (max(ud[lx + 8 + 2 * leg], 0.0) - max(ud[lx + 8 + 2 * leg + 1], 0.0))
        for j in range(3):
            a = 3 * leg + j
            ctrl[a] = min(max(swing if j == 0 else lift, lo[a]), hi[a])


def compile(k: Any) -> Any:  # noqa: A001 - numba's word
    """A numba ``cfunc`` ``void(mjModel*, mjData*)`` for the constants ``k``
    (``native_threads._Constants``); its ``.ctypes`` goes to ``mujoco.set_mjcb_control``."""
    o_qpos, o_qvel, o_ctrl, o_sens, o_site, o_ud, o_time = k.off
    nq, nv, nu, nud, dt = k.nq, k.nv, k.nu, k.nud, k.dt
    n_sens, n_site = max(k.sens) + 1, 3 * (max(k.feet) + 1)
    sens, feet = np.array(k.sens, np.int64), np.array(k.feet, np.int64)
    lay = np.array([k.lay.x, k.lay.v, k.lay.scratch, k.lay.params, k.n_in, k.hidden], np.int64)
    lx = k.lay.x
    ak = np.array(k.ann + k.j1_limit)
    ck = np.array(k.cpg[:3] + (k.substeps,), np.float64)
    amp = np.array(k.cpg[3:])
    neuron, sign2 = np.array(k.neuron).reshape(16, 16), np.array(k.sign2)
    lo, hi, rk, limits = np.array(k.lo), np.array(k.hi), np.array(k.rules), np.array(k.sane)
    end_at_goal = k.rules[8] != 0.0

    @cfunc(types.void(types.int64, types.int64), nopython=True, cache=True)
    def control(m: int, d: int) -> None:  # pragma: no cover - runs inside MuJoCo
        ud = _array(d, o_ud, nud)
        if ud[MAGIC] != LIVE or ud[ALIVE] == 0.0 or (end_at_goal and ud[REACHED] != 0.0):
            return  # reset by MuJoCo, or not running: the rules no longer read its physics
        t = _f64(d + o_time)[0]
        i = int(ud[STEP])
        if i > 0 and not _sane(t, ud, _array(d, o_qpos, nq), _array(d, o_qvel, nv), dt, limits):
            ud[UNSTABLE] = 1.0  # rollout.EpisodeRules.mark_unstable (it was running)
        sd, site = _array(d, o_sens, n_sens), _array(d, o_site, n_site)
        if i == 0:  # the step before's sensors, at the start this state's (as after mj_forward)
            _store(ud, sd, site, sens, feet)
        _rules(ud, i, rk)
        ud[STEP], ud[TIME] = i + 1, t
        # the controller on the same sensors (for an episode that has just ended too: its
        # physics no longer counts); then this state's sensors for step i + 1
        _controller(ud, lay, ak, ck, neuron, sign2)
        _store(ud, sd, site, sens, feet)
        _targets(ud, lx, _array(d, o_ctrl, nu), amp, lo, hi)

    return control
