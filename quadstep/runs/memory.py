"""The memory a run will need, estimated before anything is allocated or written
(``memory_needs``, ``check_memory``), and XLA's own account of a compiled program
(``check_compiled``): a config too large for the machine is one clear error, never an
out-of-memory crash half-way through a run."""

from __future__ import annotations

from typing import Any

import jax
import mujoco

from quadstep import _mjx, devices
from quadstep.engines import mjx as mjx_engine
from quadstep.errors import RunError
from quadstep.model import rollout


def recording_bytes(cfg: Any, world: Any) -> int:
    """Bytes one recorded episode's trajectory holds (every step's state, sensors and controller)."""
    m = world.model
    return rollout.n_steps(cfg) * 4 * (m.nq + m.nv + m.nu + m.nsensordata + 3 * m.nsite + TRAJECTORY_EXTRA)


def check_recording(cfg: Any, world: Any, what: str) -> None:
    """RunError if recording one episode of cfg (``what``: the argument that set its length)
    cannot fit in this machine's memory."""
    need, have = 2 * recording_bytes(cfg, world), devices.memory_bytes()
    if need > 0.8 * have:
        raise RunError(
            f"{what}: an episode of {rollout.n_steps(cfg)} steps records about {need / 2**30:.1f} GiB, "
            f"this machine has {have / 2**30:.1f} GiB; give a shorter episode"
        )


_EPISODE_BYTES: dict[int, tuple[Any, int, int]] = {}  # id(model) -> (model, native, MJX)


def episode_bytes(world: Any) -> tuple[int, int]:
    """(native, MJX) bytes of one episode's physics state in this world; measured once per
    compiled model (MJX's by making its ``mjx.Data``), since a sweep checks every run's."""
    m = world.model
    hit = _EPISODE_BYTES.get(id(m))
    if hit is None or hit[0] is not m:  # the model kept with its id: an id is reused only once it is gone
        full = mujoco.mjtState.mjSTATE_FULLPHYSICS
        native = 8 * (mujoco.mj_stateSize(m, full) + m.nsensordata + 3 * m.nsite + m.nu)
        data = _mjx.make_data(m)
        mjx = sum(x.nbytes for x in jax.tree.leaves(data) if hasattr(x, "nbytes"))
        hit = _EPISODE_BYTES[id(m)] = (m, native, mjx)
    return hit[1], hit[2]


def memory_needs(cfg: Any, world: Any, engine: str) -> dict[str, int]:
    """Bytes each part of a run holds at its peak (an estimate, before anything is allocated):
    the generation (every episode's physics state a few times over, the population's genomes,
    the block's per-generation outputs), the end's MJX recording (every start set's episodes
    and their steps) and the native check of the champion candidates."""
    native_episode, mjx_episode = episode_bytes(world)
    per_episode = native_episode if engine == "native" else mjx_episode
    P, K, G = cfg.ga.population, cfg.rollout.n_starts, cfg.ann.n_genes
    starts = mjx_engine.default_starts(cfg)  # the recording serves every start set
    candidates = 1 + cfg.ga.champion_candidates
    return {
        "generation": EPISODE_COPIES * per_episode * P * K + GENOME_COPIES * 4 * P * G,
        "block": cfg.ga.block * (4 * G + 8 * P + 512),
        "recording": starts * (EPISODE_COPIES * mjx_episode + recording_bytes(cfg, world)),
        "check": candidates * max(cfg.ga.champion_starts, cfg.ga.confirm_starts) * native_episode,
        "robust": cfg.success.robust_starts * EPISODE_COPIES * mjx_episode,
    }


def check_memory(cfg: Any, world: Any, engine: str) -> None:
    """RunError if a run of cfg cannot fit in this machine's memory (``memory_needs``),
    before anything is allocated or written; the message names the sizes to lower."""
    need = memory_needs(cfg, world, engine)
    total = need["generation"] + need["block"] + max(need["recording"], need["check"], need["robust"])
    have = devices.memory_bytes()
    if total <= 0.8 * have:
        return
    gib = lambda n: f"{n / 2**30:.1f} GiB"  # noqa: E731
    parts = {
        "generation": f"ga.population={cfg.ga.population} x rollout.n_starts={cfg.rollout.n_starts} episodes",
        "block": f"ga.generations_per_call={cfg.ga.generations_per_call}",
        "recording": f"the largest start set ({mjx_engine.default_starts(cfg)} starts of "
        f"success.heldout_starts, ga.champion_starts, ga.confirm_starts) x {rollout.n_steps(cfg)} steps",
        "robust": f"success.robust_starts={cfg.success.robust_starts}",
        "check": f"(1 + ga.champion_candidates) x ga.champion_starts or ga.confirm_starts "
        f"= {(1 + cfg.ga.champion_candidates) * max(cfg.ga.champion_starts, cfg.ga.confirm_starts)} episodes",
    }
    biggest = max(need, key=need.get)
    raise RunError(
        f"a run of this config needs about {gib(total)} of memory, this machine has {gib(have)}; "
        f"most of it ({gib(need[biggest])}) for {parts[biggest]}: lower that"
    )


def check_compiled(compiled: Any, what: str) -> None:
    """RunError if XLA's own account of a compiled program's memory (arguments, outputs and
    temporaries) exceeds this machine's: the estimate's check, where XLA can say."""
    try:
        stats = compiled.memory_analysis()
        need = stats.argument_size_in_bytes + stats.output_size_in_bytes + stats.temp_size_in_bytes
    except (AttributeError, NotImplementedError, RuntimeError):  # a backend that cannot say
        return
    have = devices.memory_bytes()
    if need > 0.8 * have:
        raise RunError(
            f"{what} compiled to a program that needs {need / 2**30:.1f} GiB of memory, this machine "
            f"has {have / 2**30:.1f} GiB; lower ga.population, rollout.n_starts or ga.generations_per_call"
        )


EPISODE_COPIES = 8
"""Copies of an episode's ``mjx.Data`` a compiled generation holds at once (the scan's carry in
and out, the step's temporaries, the unstable-step select): for the memory estimate."""
GENOME_COPIES = 8
"""Copies of the population's genomes (strategy state, asked, parents, children): likewise."""
TRAJECTORY_EXTRA = 48
"""Floats a recorded step holds beyond the model's state and sensors (CPG, ANN, rules)."""
