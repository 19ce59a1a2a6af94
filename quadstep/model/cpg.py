"""Matsuoka's mutually inhibiting neural oscillators (the paper's eqs 1-5).

One CPG is two neurons k in {1, 2}.  For neuron k of CPG i, k' the other one:

    tau  dx_ki/dt = -x_ki - a y_k'i - b_i v_ki + u + Feed_ki + sum_j w_ij y_kj   (1)
    tau' dv_ki/dt = -v_ki + y_ki                                                  (2)
    y_ki = max(0, x_ki)                                                           (3)

integrated with explicit Euler (``substeps`` steps of ``dt / substeps`` per call;
tau / (dt / substeps) = 20 at the defaults, far inside Euler's stable range).

There are 8 CPGs, indexed by ``quadstep.constants``: 0-3 drive joint 1 of legs
FL, FR, HL, HR (the swing), 4-7 drive joints 2 and 3 of the same legs (the lift).
Target angles come from the difference of a CPG's two outputs (eqs 4-5):

    theta_j1  = 50 deg * (y_1m - y_2m)     swing CPG m = leg
    theta_j23 = 60 deg * (y_1n - y_2n)     lift  CPG n = 4 + leg

Feed enters both neurons alike, so it scales the amplitude and leaves the
oscillation centred on zero; b sets the period (adaptation).  Matsuoka's
oscillation condition 1 + tau/tau' < a < 1 + b must hold for every b the ANN can
make (eq 8: b in [1, 8]); with the defaults 1.5 < 1.8 < 2 <= 1 + b.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadstep import constants as C

N_CPG = 8


@dataclass(frozen=True)
class CPGConfig:
    """Constants of the oscillator network (the paper leaves them all open).

    Attributes:
      tau: time constant of x (s).
      tau_prime: time constant of the adaptation v (s).
      a: mutual inhibition between a CPG's two neurons.
      u: tonic input.
      w_ring: weight from a swing CPG to the next one in the crawl order
        (negative: inhibition).  The order is ``constants.CRAWL_ORDER``.
      w_cross: weight between swing CPGs half a cycle apart in the crawl order.
      w_lift: weight from the swing CPG a quarter cycle ahead to a leg's lift
        CPG (excitatory) and, negated, from the one a quarter cycle behind.
      w_lift_cross: weight from the swing CPG half a cycle away to a leg's lift
        CPG.  It turns the lift's drive back by 45 deg, which the lift CPG's
        own lag (about 45 deg) brings to the quarter-cycle lead wanted.
      substeps: Euler steps per control step.
      amp_j1_deg, amp_j23_deg: the gains of eqs (4) and (5), degrees.
      swing_feed, lift_feed: how Feed_i enters CPG i's two neurons, for the
        swing (0-3) and the lift (4-7) CPGs: "same" (+Feed into both: scales the
        amplitude) or "opposite" (+Feed into neuron 1, -Feed into neuron 2:
        shifts how much of the cycle y1 - y2 spends positive).
    """

    tau: float = 0.1
    tau_prime: float = 0.2
    a: float = 1.8
    u: float = 2.0
    w_ring: float = -1.0
    w_cross: float = -1.0
    w_lift: float = 1.0
    w_lift_cross: float = 2.0
    substeps: int = 2
    amp_j1_deg: float = 50.0
    amp_j23_deg: float = 60.0
    swing_feed: str = "same"
    lift_feed: str = "same"

    def check(self, b_min: float = 1.0) -> None:
        """Raise ValueError unless Matsuoka's oscillation condition holds for b >= b_min."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"cpg.{f.name}={value} must be a finite number")
        if self.tau <= 0 or self.tau_prime <= 0 or self.substeps < 1:
            raise ValueError("cpg.tau and cpg.tau_prime must be > 0 and cpg.substeps >= 1.")
        lo = 1.0 + self.tau / self.tau_prime
        hi = 1.0 + b_min
        if not (lo < self.a < hi):
            raise ValueError(
                f"cpg.a={self.a} breaks Matsuoka's oscillation condition "
                f"1 + tau/tau' = {lo:g} < a < 1 + b_min = {hi:g}; "
                f"choose a in ({lo:g}, {hi:g}) or change tau/tau_prime."
            )
        for name in ("swing_feed", "lift_feed"):
            if getattr(self, name) not in ("same", "opposite"):
                raise ValueError(f"cpg.{name}={getattr(self, name)!r}: choose 'same' or 'opposite'")


class CPGState(NamedTuple):
    """Internal states of the 8 CPGs: x, v each (8, 2) (CPG, neuron)."""

    x: jax.Array
    v: jax.Array


def coupling_matrix(cfg: CPGConfig) -> np.ndarray:
    """W (8, 8): W[i, j] is the weight of CPG j's output into CPG i (same neuron).

    Swing CPGs form a ring in the crawl order: each is inhibited by the one a
    quarter cycle ahead of it (w_ring) and by the one half a cycle away (w_cross).
    A one-way ring alone settles into a trot about as often as into a crawl; the
    half-cycle inhibition makes the trot (where those two would be in phase)
    unstable, leaving the 90-degree travelling wave.  Each leg's lift CPG is
    driven one-way by the swing CPGs (+w_lift from the one a quarter cycle ahead,
    -w_lift from the one a quarter cycle behind, +w_lift_cross from the one half
    a cycle away), so lift leads its own leg's swing by a quarter cycle: the
    foot is highest in mid forward swing.  The lift CPGs do not feed back.
    """
    w = np.zeros((N_CPG, N_CPG))
    order = C.CRAWL_ORDER
    n = len(order)
    for pos, leg in enumerate(order):
        ahead = order[(pos - 1) % n]
        behind = order[(pos + 1) % n]
        # inhibition from the CPG *behind* makes a CPG lead it by a quarter cycle
        opposite = order[(pos + 2) % n]
        w[leg, behind] += cfg.w_ring
        w[leg, opposite] += cfg.w_cross
        w[4 + leg, ahead] += cfg.w_lift
        w[4 + leg, behind] -= cfg.w_lift
        w[4 + leg, opposite] += cfg.w_lift_cross
    return w


def _neuron_matrix(cfg: CPGConfig) -> np.ndarray:
    """M (16, 16) over the neurons flattened as 2 i + k: (y.reshape(16) @ M)[2 i + k] is
    sum_j W[i, j] y_kj - a y_k'i, the coupling and the mutual inhibition of eq (1)."""
    w = coupling_matrix(cfg)
    m = np.zeros((N_CPG, 2, N_CPG, 2))
    for k in range(2):
        m[:, k, :, k] = w.T  # from neuron k of CPG j to neuron k of CPG i
    for i in range(N_CPG):
        m[i, 0, i, 1] -= cfg.a
        m[i, 1, i, 0] -= cfg.a
    return m.reshape(2 * N_CPG, 2 * N_CPG)


def feed_signs(cfg: CPGConfig) -> np.ndarray:
    """Sign of Feed_i in neuron 2 of each CPG (8,): +1 "same", -1 "opposite"."""
    swing = 1.0 if cfg.swing_feed == "same" else -1.0
    lift = 1.0 if cfg.lift_feed == "same" else -1.0
    return np.array([swing] * 4 + [lift] * 4)


def init(key: jax.Array, scale: float = 0.5) -> CPGState:
    """A random start: x uniform in [0, scale), v = 0.  Returns (8, 2) arrays."""
    x = jax.random.uniform(key, (N_CPG, 2), minval=0.0, maxval=scale)
    return CPGState(x=x, v=jnp.zeros((N_CPG, 2)))


def output(state: CPGState) -> jax.Array:
    """Eq (3): y = max(0, x), (..., 8, 2)."""
    return jnp.maximum(state.x, 0.0)


def step(
    cfg: CPGConfig,
    state: CPGState,
    feed: jax.Array,
    b: jax.Array,
    dt: float,
) -> CPGState:
    """Advance the network by dt seconds (eqs 1-3, explicit Euler).

    Every array may carry leading batch axes (...), the same on all of them.

    Args:
      cfg: the network constants.
      state: current state, x and v (..., 8, 2).
      feed: Feed_i, (..., 8), into neuron 1 of CPG i, and into neuron 2 with the
        sign ``feed_signs`` gives.
      b: self-inhibition b_i, (..., 8).
      dt: control period (s), split into cfg.substeps Euler steps.

    Returns:
      The new state.
    """
    dtype = state.x.dtype
    m = jnp.asarray(_neuron_matrix(cfg), dtype=dtype)
    h = dt / cfg.substeps
    sign2 = jnp.asarray(feed_signs(cfg), dtype=dtype)
    feed2 = jnp.stack([feed, sign2 * feed], axis=-1)  # (..., 8, 2): Feed_1i, Feed_2i
    drive0 = cfg.u + feed2
    b2 = jnp.stack([b, b], axis=-1)  # (..., 8, 2): a contiguous b per neuron
    x, v = state.x, state.v
    for _ in range(cfg.substeps):  # unrolled: substeps is small (2 by default)
        y = jnp.maximum(x, 0.0)
        # sum_j w_ij y_kj - a y_k'i as one matrix product over the 16 neurons: one call for a batch
        inputs = (y.reshape(-1, 2 * N_CPG) @ m).reshape(y.shape)
        drive = drive0 + inputs - b2 * v
        x, v = x + (h / cfg.tau) * (drive - x), v + (h / cfg.tau_prime) * (y - v)
    return CPGState(x, v)


def targets(cfg: CPGConfig, state: CPGState) -> jax.Array:
    """Eqs (4)-(5): joint target angles (rad), (..., 12) in actuator order.

    Actuator order is leg-major (FL j1 j2 j3, FR j1 j2 j3, ...), as in the MJCF.
    """
    y = output(state)
    diff = y[..., 0] - y[..., 1]
    swing = math.radians(cfg.amp_j1_deg) * diff[..., :4]
    lift = math.radians(cfg.amp_j23_deg) * diff[..., 4:]
    return jnp.stack([swing, lift, lift], axis=-1).reshape(diff.shape[:-1] + (12,))
