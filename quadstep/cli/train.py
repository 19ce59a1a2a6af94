"""``python -m quadstep.train``: evolve a gait, write a run directory.

The command line of ``quadstep.train`` (``quadstep.runs.training.train``); what a run
directory holds: ``quadstep.runs.rundir``.  Bad input (a config key or value, an MJCF
that does not parse, an output directory that holds a run, a checkpoint that is
corrupt or of another config or version) is reported in one line on stderr with
exit code 2, before anything is written.  Checkpoints are written every
``--checkpoint-every`` generations; ``--resume RUN_DIR`` continues a killed run bit
for bit; Ctrl-C (SIGINT) or SIGTERM finishes the block in flight, checkpoints,
prints how to resume and exits 130 (143).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from quadstep import devices, distributed
from quadstep.cli import common as _cli
from quadstep.errors import Interrupted, QuadstepError, RunError
from quadstep.runs import progress

FLAGS = {
    "out": "--out",
    "resume": "--resume",
    "overwrite": "--overwrite",
    "checkpoint_every": "--checkpoint-every",
    "n_devices": "--devices",
    "seed": "--seed",
    "cache_dir": "--cache-dir",
    "num_processes": "--num-processes",
    "process_id": "--process-id",
    "coordinator": "--coordinator",
    "timeout_s": "--peer-timeout",
    "init_from": "--init-from",
}
"""train()'s arguments as this command's flags (for its error messages)."""


def build_parser() -> argparse.ArgumentParser:
    # here: the defaults for --help; jax loads after the devices are set
    from quadstep.config import default_config

    d = default_config()
    p = _cli.parser(
        "python -m quadstep.train",
        "Evolve a CPG+ANN gait that walks the quadruped over the step to the goal.",
        epilog="Any config field can be set with --set SECTION.FIELD=VALUE (repeatable); "
        "--list-keys prints them all with their defaults.",
    )
    p.add_argument(
        "--population",
        type=int,
        default=None,
        help=f"genomes per generation (ga.population; default {d.ga.population})",
    )
    p.add_argument(
        "--generations",
        type=int,
        default=None,
        help=f"generations (ga.generations; default {d.ga.generations})",
    )
    p.add_argument(
        "--seed",
        type=_cli.seed,
        default=None,
        help="seed of every random draw in the run, 0 to 2**32 - 1 (default 0)",
    )
    p.add_argument(
        "--strategy",
        default=None,
        help=f"ga.strategy: averaging_ga, elitist_ga, simple_ga, cma_es, ... (default {d.ga.strategy})",
    )
    p.add_argument(
        "--engine",
        choices=["auto", "mjx", "native"],
        default=None,
        help="rollout.engine: what runs the episodes; native (mujoco.batch, the model's step in "
        "MuJoCo's threads) or "
        f"mjx (the compiled MJX scan); auto: native on CPU, mjx on GPU (default {d.rollout.engine})",
    )
    p.add_argument(
        "--until-success",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="ga.until_success: after every block, judge the best candidates on the validation "
        "starts and stop once one succeeds (--generations is then the most it runs); "
        f"--no-until-success runs every generation (default {str(d.ga.until_success).lower()})",
    )
    p.add_argument("--out", default=None, help="run directory (default: runs/seed<SEED>-<time>)")
    _cli.add_config_options(p)
    p.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    p.add_argument(
        "--resume",
        metavar="RUN_DIR",
        default=None,
        help="continue the run in RUN_DIR from its newest checkpoint (its own config and seed); "
        "with --generations N, extend it to N generations; with --no-until-success (or another "
        "ga.stop_rate), continue a run that stopped at success",
    )
    p.add_argument(
        "--init-from",
        metavar="RUN_DIR",
        default=None,
        help="a new run that begins from another run's last population (or its champion): a "
        "warm start on a new world or config with the same network (ann)",
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=None,
        metavar="K",
        help="write a checkpoint every K generations (default: every block, ga.generations_per_call)",
    )
    p.add_argument(
        "--devices", type=_cli.count, default=0, help="devices to shard over (0: all; on CPU one per core)"
    )
    g = p.add_argument_group(
        "several processes (jax.distributed; under srun or mpirun they are detected: give none)",
        "every process runs this same command, each with its own --process-id; process 0 writes --out",
    )
    g.add_argument(
        "--num-processes", type=_cli.count, default=None, metavar="N",
        help="processes in the run (1 alone: one process, even under srun or mpirun)",
    )  # fmt: skip
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process, 0 to N - 1")
    g.add_argument(
        "--coordinator", default=None, metavar="HOST:PORT", help="process 0's host and a free port"
    )
    g.add_argument(
        "--peer-timeout", type=float, default=distributed.Cluster.timeout_s, metavar="S",
        help="stop when another process sends no heartbeat for S seconds, and when the processes have "
        f"not all joined within {distributed.JOIN_FACTOR} x S (default %(default)s)",
    )  # fmt: skip
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots (a resume keeps it)")
    p.add_argument(
        "--no-video",
        action="store_true",
        help="skip best.mp4, the video of the best individual at the end (a resume keeps it)",
    )
    p.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="print nothing but errors (default: a progress bar on a terminal, a line per block otherwise)",
    )
    p.add_argument(
        "--tensorboard",
        nargs="?",
        const="",
        default=None,
        metavar="DIR",
        help="also log every metric to TensorBoard, in DIR (default when given without DIR: "
        "RUN_DIR/tensorboard); needs the extra: uv sync --extra tensorboard",
    )
    _cli.add_cache_option(p)
    p.add_argument(
        "--list-keys", action="store_true", help="print every config key with its default and exit"
    )
    return p


def resolve_config(args: argparse.Namespace, base: Any = None) -> Any:
    """The config of args: --config (or ``base``, or the defaults), then the flags, then --set."""
    flags = {
        "ga.population": args.population,
        "ga.generations": args.generations,
        "ga.strategy": args.strategy,
        "rollout.engine": args.engine,
        "ga.until_success": args.until_success,
    }
    return _cli.resolve_config(args, base, flags)


def _plan(args: argparse.Namespace) -> tuple[Any, int, Path]:
    """(config, seed, run directory) of the command line; --resume reads them from the run."""
    from quadstep.runs import rundir  # here: jax loads after the devices are set

    if not args.resume:
        seed = 0 if args.seed is None else args.seed
        return (
            resolve_config(args),
            seed,
            Path(args.out or f"runs/seed{seed}-{time.strftime('%Y%m%d-%H%M%S')}"),
        )
    if args.overwrite:
        raise RunError("--resume and --overwrite contradict each other; pass one of them")
    if args.out and Path(args.out).resolve() != Path(args.resume).resolve():
        raise RunError("--resume RUN_DIR continues RUN_DIR; drop --out")
    saved = rundir.open_run(args.resume)
    # flags given with --resume must agree with the run's config (train() says what differs)
    return resolve_config(args, base=saved.cfg), saved.seed if args.seed is None else args.seed, saved.dir


def _resume_hint(out: Path) -> str:
    many = " (on every process, with its --num-processes, --process-id and --coordinator)"
    return f"python -m quadstep.train --resume {shlex.quote(str(out))}" + (
        many if distributed.process_count() > 1 else ""
    )


def _early_parser() -> argparse.ArgumentParser:
    """Only the process flags, read before anything imports JAX's devices."""
    p = argparse.ArgumentParser(add_help=False)
    for flag in ("--num-processes", "--process-id"):
        p.add_argument(flag, type=int, default=None)
    p.add_argument("--coordinator", default=None)
    p.add_argument("--peer-timeout", type=float, default=distributed.Cluster.timeout_s)
    return p


def _cluster(args: argparse.Namespace) -> distributed.Cluster | None:
    """The process layout of the flags: none given, the one ``srun`` or ``mpirun`` set (None:
    one process); ``--num-processes 1`` alone, one process whatever launched it."""
    given = (args.num_processes, args.process_id, args.coordinator)
    if all(v is None for v in given):
        return distributed.Cluster.detect(args.peer_timeout)
    if args.num_processes == 1 and args.process_id in (None, 0) and args.coordinator is None:
        return distributed.Cluster(num_processes=1)
    if any(v is None for v in given):
        raise RunError("--num-processes, --process-id and --coordinator go together; give all three")
    c = distributed.Cluster(
        args.num_processes, args.process_id, args.coordinator, timeout_s=args.peer_timeout
    )
    c.check()
    return c


def main(argv: list[str] | None = None) -> int:
    # a stop once training began is handled inside (it prints how to resume); one before the
    # run was set up prints "interrupted", nothing written
    return _cli.run_main(_main, argv)


def _main(argv: list[str] | None) -> int:
    # the time to success counts from the command's start (a call from Python: from here)
    started = _cli.process_start() if argv is None else time.time()
    try:  # first: evosax's import starts JAX's devices, and the processes must join before it
        joined = distributed.initialize(_cluster(_early_parser().parse_known_args(argv)[0]))
    except QuadstepError as e:
        return _cli.error(e, FLAGS)
    args = build_parser().parse_args(argv)
    # here: jax loads after the devices are set, and the processes have joined
    from quadstep import config as config_mod
    from quadstep.runs import rundir, training

    if args.list_keys:
        lines = [
            f"{sec}.{k} = {json.dumps(v)}"
            for sec, fields in config_mod.to_dict(config_mod.default_config()).items()
            for k, v in fields.items()
        ]
        _cli.print_lines(lines)
        return 0
    out = None
    try:
        cluster = _cluster(args)
        cfg, seed, out = _plan(args)
        _cli.enable_cache(args)
        main = not joined or distributed.is_main()
        plots, video = not args.no_plots, not args.no_video
        if args.resume:  # a resume keeps what the run began without
            began = rundir.read_meta(out).get("argv", []) if (out / rundir.RUN).is_file() else []
            plots, video = plots and "--no-plots" not in began, video and "--no-video" not in began
        tb = None if args.tensorboard is None or not main else (args.tensorboard or out / rundir.TENSORBOARD)
        with progress.Reporter("quiet" if args.quiet or not main else "auto", tensorboard=tb) as report:
            report(config_mod.describe(cfg))
            training.train(
                cfg, seed, out, overwrite=args.overwrite, resume=bool(args.resume),
                checkpoint_every=args.checkpoint_every, plots=plots, video=video,
                n_devices=args.devices or None, log=report, init=args.init_from,
                argv=["python", "-m", "quadstep.train", *(sys.argv[1:] if argv is None else argv)],
                started=started, cluster=cluster,
            )  # fmt: skip
            report(rundir.describe(out))
            report(f"watch it walk: python -m quadstep.evaluate {shlex.quote(str(out))}")
    except Interrupted as e:
        print(
            f"interrupted at generation {e.generation}/{e.total}, checkpoint written; "
            f"resume with: {_resume_hint(e.out)}",
            file=sys.stderr,
        )
        return e.exit_code
    except QuadstepError as e:
        distributed.failed(e)  # the other processes stop at once, naming this one
        return _cli.error(e, FLAGS)
    except KeyboardInterrupt:
        resumable = out is not None and (out / rundir.CONFIG).is_file()
        print(f"interrupted{'; resume with: ' + _resume_hint(out) if resumable else ''}", file=sys.stderr)
        return _cli.stop_code()
    except OSError as e:  # a full disk, a directory that went away: what was written stays
        distributed.failed(e)
        resumable = out is not None and (out / rundir.CONFIG).is_file()
        return _cli.io_error(e, f"once fixed, resume with: {_resume_hint(out)}" if resumable else "")
    return 0


def _exit(code: int) -> None:
    """End the command; a multi-process run that failed skips JAX's shutdown, whose barrier
    would wait for processes that are gone (``_cli.exit_process`` otherwise)."""
    if code and distributed.process_count() > 1:
        if distributed.is_main():  # the store dies with process 0: let the others read why first
            time.sleep(2.5 * distributed.HEARTBEAT_S)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    _cli.exit_process(code)


def run() -> None:
    """``python -m quadstep.train``: one XLA device per core (before jax loads), then exit
    with ``main``'s code."""
    devices.configure_host_devices()
    _exit(main())
