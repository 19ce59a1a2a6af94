"""One run over several processes (and hosts) with ``jax.distributed``.

Every process runs the same program (SPMD): the generation's episodes are split over the
global mesh of every process's devices (``devices.batch_shardings``), the strategy step is
computed, replicated, on each, and only process 0 (``is_main``) touches the run directory.
What the host decides between blocks (the stop at success, a caught signal, where a resumed
run begins) is decided once and shared through the coordination service's key-value store
(``share``, ``any_of``), so that every process takes the same branch.

A process that dies leaves the others waiting inside a collective. ``Watchdog`` is the
bound on that wait: each process bumps a heartbeat counter in the store every
``HEARTBEAT_S`` seconds; a peer whose counter has not moved for ``Cluster.timeout_s``
seconds (or that reported a failure, or a store that stopped answering: the coordinator
died) ends this process with one error line and ``PEER_LOST_EXIT``, after which the run
resumes from its last checkpoint (checkpoints are written whole or not at all,
``runs.atomic``). JAX's own heartbeat (which aborts with a stack trace) is set well past it.

On CPU the collectives run over gloo; on GPU over NCCL (JAX's default). Under Slurm (``srun``)
or Open MPI (``mpirun``) ``Cluster.detect`` finds the layout, and JAX finds the coordinator.
"""

from __future__ import annotations

import json
import os
import shlex
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from quadstep.errors import DeviceError, QuadstepError, RunError

HEARTBEAT_S = 1.0
"""Seconds between a process's heartbeats."""
PEER_LOST_EXIT = 3
JOIN_FACTOR = 5
"""A run's processes must all have joined within this many peer timeouts."""
"""Exit code of a process stopped because another process of its run was lost."""
_PREFIX = "quadstep/"


@dataclass(frozen=True)
class Cluster:
    """How this process joins a multi-process run.

    Attributes:
      num_processes: processes in the run (None: detected, or 1).
      process_id: this process's index, 0 .. num_processes - 1 (0 writes the run directory).
      coordinator: HOST:PORT of process 0's coordination service (every process gives the same).
      timeout_s: seconds without a peer's heartbeat after which this process stops.
      init_timeout_s: seconds to wait for every process to join (default: ``JOIN_FACTOR`` x
        timeout_s).
    """

    num_processes: int | None = None
    process_id: int | None = None
    coordinator: str | None = None
    timeout_s: float = 20.0
    init_timeout_s: float | None = None

    @property
    def join_timeout_s(self) -> float:
        """Seconds to wait for every process to join: ``init_timeout_s``, by default
        ``JOIN_FACTOR`` x ``timeout_s``."""
        return JOIN_FACTOR * self.timeout_s if self.init_timeout_s is None else self.init_timeout_s

    @staticmethod
    def detect(timeout_s: float = 20.0) -> Cluster | None:
        """The layout a cluster launcher set (``srun`` under Slurm, ``mpirun`` of Open MPI), or
        None for a single process. JAX reads the rest (the coordinator) itself."""
        for size, rank in (
            ("SLURM_NTASKS", "SLURM_PROCID"),
            ("OMPI_COMM_WORLD_SIZE", "OMPI_COMM_WORLD_RANK"),
        ):
            n = os.environ.get(size)
            if n and n.isdigit() and int(n) > 1 and os.environ.get(rank, "").isdigit():
                if size == "SLURM_NTASKS" and "SLURM_STEP_ID" not in os.environ:
                    continue  # an sbatch script itself, not a task that srun started
                return Cluster(num_processes=int(n), process_id=int(os.environ[rank]), timeout_s=timeout_s)
        return None

    def check(self) -> None:
        """RunError naming the argument to fix."""
        n, i, c = self.num_processes, self.process_id, self.coordinator
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise RunError(f"num_processes={n!r}: give a whole number of processes >= 1")
        if i is not None and (isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < (n or 1)):
            raise RunError(
                f"process_id={i!r}: give this process's index, 0 to num_processes - 1 ({(n or 1) - 1})"
            )
        if c is not None:
            host, _, port = c.rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise RunError(f"coordinator={c!r}: give HOST:PORT of process 0 (e.g. 10.0.0.1:12355)")
        if not 2 * HEARTBEAT_S < self.timeout_s < 24 * 3600:  # NaN and inf too
            raise RunError(
                f"timeout_s={self.timeout_s}: give seconds above {2 * HEARTBEAT_S} (two heartbeats)"
            )


_state: dict[str, Any] = {}


def initialize(cluster: Cluster | None = None, detect: bool = False) -> bool:
    """Join the run's processes (``jax.distributed.initialize``) and start the watchdog.

    cluster: the layout; None: the one already joined, else (with detect) the one
    ``Cluster.detect()`` finds, else a single process. Returns whether this is a multi-process
    run. Call it before anything runs on a device; a second call with the same layout, or
    with None, is a no-op. Raises RunError for a bad layout, DeviceError when JAX has already
    started.
    """
    if cluster is None and _state.get("cluster") is not None:
        return True
    if cluster is None and detect:
        cluster = Cluster.detect()
    if cluster is None or (cluster.num_processes or 1) == 1 and cluster.coordinator is None:
        return process_count() > 1
    cluster.check()
    if _state.get("cluster") is not None:
        if _state["cluster"] != cluster:
            raise RunError(
                f"this process already joined {_state['cluster']}; start a new process for {cluster}"
            )
        return True
    import jax
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise DeviceError(
            "a multi-process run must join its processes before JAX starts its devices (importing "
            "evosax or quadstep.default_config() does): call quadstep.distributed.initialize("
            "Cluster(...)) first thing in the program"
        )
    if cluster.coordinator is not None:
        _reach(cluster)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # JAX aborts with a stack trace when the others do not join in time: this timer speaks first
    wait = cluster.join_timeout_s
    guard = threading.Timer(wait, _not_joined, args=(cluster, wait))
    guard.daemon = True
    guard.start()
    jax.distributed.initialize(
        cluster.coordinator,
        cluster.num_processes,
        cluster.process_id,
        initialization_timeout=int(wait + 30),
        # likewise when it misses heartbeats: let the watchdog speak first
        heartbeat_timeout_seconds=int(3 * cluster.timeout_s + 30),
    )
    guard.cancel()
    # a jit without inputs (mjx.make_data) would place its output on process 0's device
    jax.config.update("jax_default_device", jax.local_devices()[0])
    _state["cluster"] = cluster
    _state["watchdog"] = Watchdog(cluster.timeout_s)
    # the hosts, once, here: every process joins alike, whatever it is later given (an engine
    # that differs must reach agree(), not wait in a gather the others never make)
    _state["hosts"] = gather("host", socket.gethostname())
    return True


def note_run_dir(out: str | Path) -> None:
    """The run directory, for the resume command a lost peer's message gives."""
    _state["out"] = str(out)


def _not_joined(cluster: Cluster, wait: float) -> None:
    print(
        f"error: the run's {cluster.num_processes} processes did not all join within {wait:.0f} s "
        f"(--peer-timeout x {JOIN_FACTOR}); start every process, each with its own --process-id and "
        f"the same --coordinator {cluster.coordinator or ''}".rstrip(),
        file=sys.stderr,
        flush=True,
    )
    os._exit(PEER_LOST_EXIT)


def _reach(cluster: Cluster) -> None:
    """RunError, in one line, for what would otherwise end in JAX's abort and stack trace: a
    coordinator host that does not resolve, process 0's port taken on its host, or (any other
    process) no coordinator answering within ``join_timeout_s``."""
    host, _, port = cluster.coordinator.rpartition(":")
    host, port = host.strip("[]"), int(port)
    try:
        socket.getaddrinfo(host, port)
    except OSError as e:
        raise RunError(f"coordinator {cluster.coordinator}: host {host!r} does not resolve ({e})") from None
    if cluster.process_id == 0:  # the coordinator serves on every interface of this host
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("", port))
            except OSError as e:
                raise RunError(
                    f"process 0 cannot serve the coordinator {cluster.coordinator}: port {port} on this "
                    f"host is taken ({e.strerror}); give every process a free port"
                ) from None
        return
    deadline = time.monotonic() + cluster.join_timeout_s
    while True:
        try:
            socket.create_connection((host, port), timeout=2).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise RunError(
                    f"process {cluster.process_id}: no coordinator answered at {cluster.coordinator} "
                    f"within {cluster.join_timeout_s:g} s; start process 0 with the same coordinator, "
                    "on the host it names"
                ) from None
            time.sleep(0.5)


def process_count() -> int:
    """Processes in the run (1 before ``initialize``, and for a single process)."""
    if "cluster" not in _state:
        return 1
    import jax

    return jax.process_count()


def process_index() -> int:
    if "cluster" not in _state:
        return 0
    import jax

    return jax.process_index()


def is_main() -> bool:
    """Whether this process writes the run directory (process 0)."""
    return process_index() == 0


def layout() -> dict[str, Any]:
    """run.json's record of the run's processes: their count, and per process its host and
    devices."""
    import jax

    n = process_count()
    hosts = _state["hosts"] if n > 1 else [socket.gethostname()]
    return {
        "processes": n,
        "per_process": [
            {"process": p, "host": hosts[p], "devices": [str(d) for d in jax.local_devices(process_index=p)]}
            for p in range(n)
        ],
    }


def local_processes() -> int:
    """Processes of the run on this host (they share its cores)."""
    if process_count() == 1:
        return 1
    return _state["hosts"].count(socket.gethostname())


# the key-value store: every process calls these in the same order, with the same names


def _client():
    from jax._src import distributed

    client = distributed.global_state.client
    if client is None:
        raise RunError("the run's processes are not joined: call quadstep.distributed.initialize() first")
    return client


def _wait_ms() -> int:
    return int(1000 * 24 * 3600)  # the watchdog, not this, bounds a wait for a lost process


def _counter(name: str) -> str:
    """A name made unique per call (the store keeps every key for the run's life)."""
    n = _state.setdefault("calls", {}).get(name, 0)
    _state["calls"][name] = n + 1
    return f"{_PREFIX}{name}/{n}"


def share(name: str, value: Any) -> Any:
    """Process 0's ``value`` (JSON), on every process; the others' ``value`` is ignored."""
    if process_count() == 1:
        return value
    key = _counter(name)
    if is_main():
        _client().key_value_set(key, json.dumps(value))
        return value
    return json.loads(_client().blocking_key_value_get(key, _wait_ms()))


def gather(name: str, value: Any) -> list[Any]:
    """Every process's ``value`` (JSON), in process order, on every process."""
    if process_count() == 1:
        return [value]
    key = _counter(name)
    c = _client()
    c.key_value_set(f"{key}/{process_index()}", json.dumps(value))
    return [json.loads(c.blocking_key_value_get(f"{key}/{p}", _wait_ms())) for p in range(process_count())]


def any_of(name: str, flag: bool) -> bool:
    """Whether ``flag`` holds on any process."""
    return any(gather(name, bool(flag)))


def agree(what: dict[str, Any]) -> None:
    """RunError on every process unless every process gives the same ``what`` (the config,
    seed, versions, engine and layout of the run), naming what differs; call it before the
    first generation, so that a mismatch writes nothing."""
    if process_count() == 1:
        return
    every = gather("agree", what)
    for p, theirs in enumerate(every):
        keys = sorted(set(every[0]) | set(theirs))  # a field only one of them has differs too
        diff = [
            f"{k}: {every[0].get(k)!r} != {theirs.get(k)!r}" for k in keys if every[0].get(k) != theirs.get(k)
        ]
        if diff:
            raise RunError(
                f"process {p} was started with another run than process 0 (process 0 != {p}): "
                f"{'; '.join(diff)[:600]}; start every process with the same command and software"
            )


def finished() -> None:
    """Tell the others that this process ended normally: the watchdog stops waiting for it."""
    w = _state.get("watchdog")
    if w is not None:
        w.stop(done=True)


def failed(error: BaseException) -> None:
    """Tell the others that this process failed (they stop at once, naming it).

    An error from outside quadstep (a collective that lost its peer raises one at once) first
    waits out the heartbeat timeout: if a peer is lost, the watchdog ends this process with
    that as its one error line, instead of a stack trace of its symptom."""
    w = _state.get("watchdog")
    if w is None:
        return
    if not isinstance(error, QuadstepError | KeyboardInterrupt):
        w.wait_for_lost_peer()
    w.stop(done=False, error=f"{type(error).__name__}: {error}")


class Watchdog:
    """A heartbeat in the store, and a thread that ends this process when a peer is lost
    (see the module docstring)."""

    def __init__(self, timeout_s: float):
        self.timeout_s = timeout_s
        self.me, self.n = process_index(), process_count()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="quadstep-watchdog", daemon=True)
        self._thread.start()

    def stop(self, done: bool, error: str | None = None) -> None:
        if self._stop.is_set():  # the first word stands: a refusal every process made is no failure
            return
        try:
            if error is not None:
                _client().key_value_set(f"{_PREFIX}failed/{self.me}", error[:400])
            elif done:
                _client().key_value_set(f"{_PREFIX}done/{self.me}", "1")
        except Exception:  # noqa: BLE001  the coordinator is gone: the peers' own watchdogs see it
            pass
        self._stop.set()

    def wait_for_lost_peer(self) -> None:
        """Sleep while the watchdog could still find a lost peer (it ends the process if so)."""
        if not self._stop.is_set():
            time.sleep(self.timeout_s + 3 * HEARTBEAT_S)

    def _run(self) -> None:
        c = _client()
        beat, seen = 0, {p: (None, time.monotonic()) for p in range(self.n) if p != self.me}
        while not self._stop.wait(HEARTBEAT_S):
            try:
                beat += 1
                c.key_value_set(f"{_PREFIX}beat/{self.me}", str(beat), allow_overwrite=True)
                for p, (last, when) in list(seen.items()):
                    if _try(c, f"{_PREFIX}done/{p}"):
                        del seen[p]
                        continue
                    err = _try(c, f"{_PREFIX}failed/{p}")
                    if err:
                        self._lost(f"process {p} of {self.n} failed ({err})")
                    now = _try(c, f"{_PREFIX}beat/{p}")
                    if now != last:
                        seen[p] = (now, time.monotonic())
                    elif time.monotonic() - when > self.timeout_s:
                        self._lost(f"process {p} of {self.n} sent no heartbeat for {self.timeout_s:.0f} s")
            except Exception as e:  # noqa: BLE001  the store itself is gone: process 0 died
                if self._stop.is_set():
                    return
                self._lost(f"the coordinator (process 0) stopped answering ({type(e).__name__})")

    def _lost(self, why: str) -> None:
        if self._stop.is_set():
            return
        print(
            f"error: {why}; process {self.me} stops too (nothing is half-written); once every process "
            f"can run, start them all again with --resume {shlex.quote(_state.get('out', 'RUN_DIR'))}",
            file=sys.stderr,
            flush=True,
        )
        os._exit(PEER_LOST_EXIT)


def _try(client, key: str) -> str | None:
    """The store's value of key, or None while it has none (a lost store shows first in the
    heartbeat's own write, which raises)."""
    try:
        return client.key_value_try_get(key)
    except Exception:  # noqa: BLE001  NOT_FOUND
        return None
