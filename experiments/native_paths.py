"""Where the two native code paths part: one run's champion from its held-out starts,
step by step, in ``core.native`` (the controller in JAX) and ``core.native_rollout`` (in
NumPy), both on float64 MuJoCo.

Prints the first controls' difference on the same sensors, whether the two resets leave the
same state, the largest state difference over the episodes at chosen steps, the step at
which each episode's state first differs by more than 1 mm, and the outcomes that differ.

    python experiments/native_paths.py runs/strategies_875/elitist/seed9
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout too

from quadstep import _cli  # noqa: E402
from quadstep.errors import QuadstepError, RunError  # noqa: E402

STEPS = (0, 1, 10, 100, 200, 400, 800, 1200)


def first_controls(run, starts) -> tuple[float, float]:
    """(largest |difference|, share of entries that differ) of the first controls the two
    controllers compute from the same float32 sensors of the held-out starts."""
    import jax
    import jax.numpy as jnp
    import mujoco.batch
    import numpy as np

    from quadstep.core import ann, controller, cpg

    w, cfg, n = run.world, run.cfg, int(starts.qpos.shape[0])
    b = mujoco.batch.Batch(w.model, n, nthread=1)
    b.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
    b.bind("qpos")[:] = np.asarray(starts.qpos, np.float64)
    b.forward()
    sd = b.bind("sensordata").astype(np.float32)
    g = run.best_genome.astype(np.float32)

    def one(params, c, s):
        return controller.step(w, cfg.ann, cfg.cpg, params, c, controller.observe(w, s))[1]

    pj = ann.unflatten(cfg.ann, jnp.asarray(np.repeat(g[None], n, 0)))
    ctrl_j = np.asarray(jax.jit(jax.vmap(one))(pj, jax.tree.map(jnp.asarray, starts.cpg), jnp.asarray(sd)))
    cn = cpg.CPGState(*(np.asarray(a, np.float32)[None].copy() for a in starts.cpg))
    obs = controller.observe(w, sd.reshape(1, n, -1))
    ctrl_n = controller.step(w, cfg.ann, cfg.cpg, ann.batched(cfg.ann, g[None]), cn, obs, np)[1].reshape(
        n, -1
    )
    d = np.abs(ctrl_j - ctrl_n)
    return float(d.max()), float((d > 0).mean())


def resets_agree(run, starts) -> bool:
    """Whether ``Batch.reset()`` and ``reset(stage=NONE)`` then the starts and a forward (the
    two paths' resets) leave the same state, warm start and sensors."""
    import mujoco.batch
    import numpy as np

    out = []
    for kw in ({}, {"stage": mujoco.mjtStage.mjSTAGE_NONE}):
        b = mujoco.batch.Batch(run.world.model, int(starts.qpos.shape[0]), nthread=1)
        b.reset(**kw)
        b.bind("qpos")[:] = np.asarray(starts.qpos, np.float64)
        b.forward()
        out.append([b.bind(f).copy() for f in ("qpos", "qvel", "qacc", "qacc_warmstart", "sensordata")])
    return all(np.array_equal(a, b) for a, b in zip(*out, strict=True))


def trajectories(run, starts):
    """(success (K,) per path, qpos (T, K, nq) per path), recording each physics step."""
    import numpy as np

    from quadstep.core import native, native_rollout, success

    k = int(starts.qpos.shape[0])
    rec: dict[str, list] = {"jax": [], "numpy": []}
    which = {"now": "jax"}
    step = native_rollout.physics_step

    def recording(batch, state, prev, dt, ids=None):
        out = step(batch, state, prev, dt, ids)
        rec[which["now"]].append(state["qpos"].copy())
        return out

    native_rollout.physics_step = recording
    try:
        g = run.best_genome
        sj, _ = native.Native(run.world, run.cfg, k).run(np.repeat(g[None], k, 0), starts)
        which["now"] = "numpy"
        eng = native_rollout.NativeRollout(run.world, run.cfg, 1, k, freeze=False)  # every step recorded
        sn = eng.run(g[None], starts)
    finally:
        native_rollout.physics_step = step
    ok = {"jax": success.episode_success(sj), "numpy": success.episode_success(sn)[0]}
    return ok, {p: np.stack(v) for p, v in rec.items()}


def main(argv: list[str] | None = None) -> int:
    p = _cli.parser("python experiments/native_paths.py", (__doc__ or "").split("\n\n")[0])
    p.add_argument("run", type=Path, help="a run directory (with best.npz)")
    args = p.parse_args(argv)
    import jax
    import numpy as np

    from quadstep.core import evolve
    from quadstep.runs.run import load

    try:
        run = load(args.run)
        if run.best_genome is None:
            raise RunError(f"{args.run} holds no best genome (best.npz): train the run first")
    except QuadstepError as e:
        return _cli.error(e)
    starts = jax.tree.map(np.asarray, evolve.run_starts(run.world, run.cfg, run.seed, "heldout"))
    dmax, share = first_controls(run, starts)
    print(
        f"first controls, JAX vs NumPy on the same sensors: max |difference| {dmax:.2e}, {share:.0%} of entries differ"
    )
    print(
        f"the two resets leave the same state, warm start and sensors: {'yes' if resets_agree(run, starts) else 'NO'}"
    )
    ok, q = trajectories(run, starts)
    d = np.abs(q["jax"] - q["numpy"]).max(axis=2)  # (T, K)
    for t in (t for t in STEPS if t < len(d)):
        print(f"after step {t:5d}: largest |qpos difference| over the episodes {d[t].max():.2e}")
    over = [int(np.argmax(d[:, e] > 1e-3)) if (d[:, e] > 1e-3).any() else None for e in range(d.shape[1])]
    parted = [t for t in over if t is not None]
    print(f"episodes whose states part by more than 1 mm: {len(parted)} of {len(over)}"
          + (f", at steps {min(parted)}-{max(parted)}" if parted else ""))  # fmt: skip
    diff = np.flatnonzero(ok["jax"] != ok["numpy"])
    print(f"successes: JAX path {ok['jax'].sum()}, NumPy path {ok['numpy'].sum()} of {len(ok['jax'])}; "
          f"outcomes that differ: {len(diff)} (starts {diff.tolist()})")  # fmt: skip
    return 0


if __name__ == "__main__":
    _cli.exit_process(main())
