"""The 7-16-16 sigmoid network that sets every CPG's Feed and b (eqs 6-8).

Layers: 7 inputs -> 16 hidden -> 16 outputs, each hidden and output unit

    f(s) = 1 / (1 + exp(-s / T)),   T = 0.2                                  (6)

of the weighted sum s of its inputs plus a bias.  Outputs in pairs set CPG i
(order of ``quadstep.model.cpg``):

    Feed_i = 3 O_2i - 1.5        (7)        b_i = 7 O_2i+1 + 1        (8)

The genome is the flat vector of all weights and biases (the paper evolves "the
connection weights"; biases are connection weights from a constant unit, and we
keep them in the genome so that the GA can move each output's resting value):

    [W1 (7, 16) row-major | b1 (16,) | W2 (16, 16) row-major | b2 (16,)]  = 400 genes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

N_IN = 7
"""The paper's inputs: goal distance, goal angle, step distance, the four joint-1 angles."""
N_OUT = 16

OPTIONAL_INPUTS = {"pitch": 1, "contacts": 4, "ground_ahead": 1}
"""Inputs ``ann.inputs`` may add after the paper's seven (name: how many), in this order
(``quadstep.model.controller.sense``): the torso's pitch, each foot touching the ground,
and the height of the ground ahead."""


@dataclass(frozen=True)
class ANNConfig:
    """Network shape and the genome prior.

    Attributes:
      hidden: hidden units (the paper: 16).
      temperature: T of eq (6).
      init_std: std of the Gaussian around the prior mean that the first
        population is drawn from (and the scale of random genomes).
      prior_feed, prior_b: Feed and b that the prior mean's output biases give
        when the hidden layer is silent; a creature that walks from generation 0
        (the prototype's finding) instead of one that must first discover rhythm.
      angle_scale_deg: goal angle that reads +-1 at the input (deg).
      step_scale: step distance that reads +-1 at the input (m).
      inputs: optional inputs after the paper's seven, comma-separated names of
        ``OPTIONAL_INPUTS`` ("" for the paper's network; e.g. "pitch,ground_ahead").
      pitch_scale_deg: torso pitch that reads +-1 (deg).
      ahead: how far ahead of the torso, along its heading, "ground_ahead" looks (m).
    """

    hidden: int = 16
    temperature: float = 0.2
    init_std: float = 0.1
    prior_feed: float = -1.0
    prior_b: float = 4.5
    angle_scale_deg: float = 90.0
    step_scale: float = 0.5
    inputs: str = ""
    pitch_scale_deg: float = 30.0
    ahead: float = 0.3

    @property
    def input_names(self) -> list[str]:
        """The names ``inputs`` lists, as written (stripped; empty ones dropped)."""
        return [n.strip() for n in self.inputs.split(",") if n.strip()]

    @property
    def extra_inputs(self) -> tuple[str, ...]:
        """The optional inputs, in ``OPTIONAL_INPUTS``'s order."""
        names = set(self.input_names)
        return tuple(n for n in OPTIONAL_INPUTS if n in names)

    @property
    def n_in(self) -> int:
        """Inputs: the paper's seven and the optional ones."""
        return N_IN + sum(OPTIONAL_INPUTS[n] for n in self.extra_inputs)

    @property
    def n_genes(self) -> int:
        return self.n_in * self.hidden + self.hidden + self.hidden * N_OUT + N_OUT

    def check(self) -> None:
        """Raise ValueError for a network or prior that cannot be built."""
        for name in ("temperature", "init_std", "prior_feed", "prior_b", "angle_scale_deg", "step_scale"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"ann.{name}={getattr(self, name)} must be a finite number")
        if not (self.angle_scale_deg > 0 and self.step_scale > 0):
            raise ValueError("ann.angle_scale_deg and ann.step_scale must be > 0 (input scales)")
        if self.hidden < 1:
            raise ValueError(f"ann.hidden={self.hidden} must be >= 1")
        if not self.temperature > 0:
            raise ValueError(f"ann.temperature={self.temperature} must be > 0")
        if self.init_std < 0:
            raise ValueError(f"ann.init_std={self.init_std} must be >= 0")
        unknown = [n for n in self.input_names if n not in OPTIONAL_INPUTS]
        if unknown:
            raise ValueError(
                f"ann.inputs={self.inputs!r}: unknown input {unknown[0]!r}; choose from "
                f"{', '.join(OPTIONAL_INPUTS)} (comma-separated), or '' for the paper's seven"
            )
        for name in ("pitch_scale_deg", "ahead"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"ann.{name}={getattr(self, name)} must be a number > 0")
        _prior_outputs(self)


class ANNParams(NamedTuple):
    """Weights: w1 (I, H), b1 (H,), w2 (H, 16), b2 (16,); I = ``ANNConfig.n_in`` (7: the paper's)."""

    w1: jax.Array
    b1: jax.Array
    w2: jax.Array
    b2: jax.Array


def unflatten(cfg: ANNConfig, genome: jax.Array) -> ANNParams:
    """Split a genome (n_genes,) into the layer weights."""
    h, n_in = cfg.hidden, cfg.n_in
    if genome.shape[-1] != cfg.n_genes:
        raise ValueError(
            f"genome has {genome.shape[-1]} genes but a {n_in}-{h}-16 network needs "
            f"{cfg.n_genes}; was it saved with another ann.hidden or ann.inputs?"
        )
    sizes = (n_in * h, h, h * N_OUT, N_OUT)
    offsets = [0]
    for s in sizes:
        offsets.append(offsets[-1] + s)
    w1, b1, w2, b2 = (genome[..., a:b] for a, b in zip(offsets[:-1], offsets[1:], strict=False))
    return ANNParams(
        w1.reshape(genome.shape[:-1] + (n_in, h)),
        b1,
        w2.reshape(genome.shape[:-1] + (h, N_OUT)),
        b2,
    )


def flatten(params: ANNParams) -> jax.Array:
    """Inverse of unflatten: (n_genes,)."""
    lead = params.b2.shape[:-1]
    return jnp.concatenate([p.reshape(lead + (-1,)) for p in params], axis=-1)


def sigmoid(cfg: ANNConfig, s: jax.Array) -> jax.Array:
    """Eq (6), elementwise."""
    return jax.nn.sigmoid(s / cfg.temperature)


def forward(cfg: ANNConfig, params: ANNParams, inputs: jax.Array) -> jax.Array:
    """Outputs O (..., 16) in (0, 1) from the scaled inputs (..., I), params as ``unflatten``
    gives them."""
    hidden = sigmoid(cfg, inputs @ params.w1 + params.b1)
    return sigmoid(cfg, hidden @ params.w2 + params.b2)


def cpg_params(outputs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eqs (7)-(8): Feed (8,) in [-1.5, 1.5] and b (8,) in [1, 8]."""
    feed = 3.0 * outputs[..., 0::2] - 1.5
    b = 7.0 * outputs[..., 1::2] + 1.0
    return feed, b


def _logit(cfg: ANNConfig, o: float) -> float:
    return cfg.temperature * math.log(o / (1.0 - o))


def _prior_outputs(cfg: ANNConfig) -> tuple[float, float]:
    """The output unit values (O_feed, O_b) in (0, 1) that give prior_feed and prior_b."""
    o_feed = (cfg.prior_feed + 1.5) / 3.0
    o_b = (cfg.prior_b - 1.0) / 7.0
    for name, o in (("prior_feed", o_feed), ("prior_b", o_b)):
        if not 0.0 < o < 1.0:
            raise ValueError(
                f"ann.{name}={getattr(cfg, name)} is outside what eqs (7)-(8) can produce "
                "(Feed in (-1.5, 1.5), b in (1, 8)); pick a value inside."
            )
    return o_feed, o_b


def prior_mean(cfg: ANNConfig) -> jax.Array:
    """The genome prior's mean (n_genes,): zero weights, output biases giving
    Feed = prior_feed and b = prior_b on every CPG."""
    o_feed, o_b = _prior_outputs(cfg)
    # The hidden layer of a zero-weight net outputs 0.5 everywhere, but with
    # zero hidden->output weights that does not reach the outputs.
    b2 = jnp.tile(jnp.array([_logit(cfg, o_feed), _logit(cfg, o_b)]), N_OUT // 2)
    h = cfg.hidden
    return flatten(ANNParams(jnp.zeros((cfg.n_in, h)), jnp.zeros(h), jnp.zeros((h, N_OUT)), b2))


def sample(cfg: ANNConfig, key: jax.Array, n: int) -> jax.Array:
    """n genomes from the prior: prior_mean + init_std * N(0, 1), (n, n_genes)."""
    noise = jax.random.normal(key, (n, cfg.n_genes))
    return prior_mean(cfg) + cfg.init_std * noise
