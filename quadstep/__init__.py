"""quadstep: a four-legged creature learns, by evolution, to walk to a goal over a step.

CPG (Matsuoka oscillators) + ANN (7-16-16 sigmoid) + GA (evosax), simulated in
MuJoCo MJX; a whole generation is one compiled call.  The public API::

    import quadstep as qs

    cfg = qs.default_config().replace(**{"ga.population": 32})   # a frozen qs.Config
    run = qs.train(cfg, seed=0, out="runs/demo")                 # progress shown; a qs.Run
    run.summary, run.metrics, run.best_genome                     # read from the run directory
    ep = run.episode(start=0, engine="native")                    # one recorded qs.Episode
    ep.plot_path(); ep.video("walk.mp4")
    run = qs.load("runs/demo")                                    # any finished or interrupted run

Importing quadstep is cheap and imports no jax: the names above load on first
use.  Before jax loads, XLA must be told how many CPU devices to make (one per
core, so that a generation is sharded over every core): ``qs.configure_devices()``
does it, and the first use of a name that needs jax calls it if jax is not loaded
yet.  ``qs.enable_compilation_cache()`` keeps compiled code on disk
(~/.cache/quadstep/jax), as the command lines do.  Every error raised on purpose
is a ``qs.QuadstepError``.

On Linux without a display, MUJOCO_GL defaults to ``egl`` (offscreen rendering,
Mesa's EGL on CPUs) for videos; it must be set before mujoco is imported, and
importing quadstep first does that.  An explicit MUJOCO_GL is left alone, unless it
is a value MuJoCo refuses (``MUJOCO_GL=nosuch``: ``import mujoco`` would raise, and
no training could start): then it is taken out of the environment (only rendering
needs it) and a video says what to set instead.

Layers, each importing only those before it: ``quadstep.model`` (the world, the CPGs,
the ANN, the controller, eq 9 and the episode rules: pure JAX functions of one episode),
``quadstep.viz`` (plots, video), ``quadstep.config``, ``quadstep.engines`` (MJX, and
native MuJoCo running the model's step compiled into its threads), ``quadstep.evolve``
(the GA and the compiled generation), ``quadstep.runs`` (the run directory, training,
sweeps, checkpoints, the judgement, episodes, progress), ``quadstep.studies`` (many
runs), ``quadstep.perf`` (benchmarks) and ``quadstep.cli`` (the command lines:
``python -m quadstep.train | evaluate | bench | reproduce | sweep``).
"""

import importlib as _importlib
import os as _os
import sys as _sys

_MUJOCO_GL_OFF = ("disable", "disabled", "off", "false", "0")
_MUJOCO_GL_PLATFORM = {"linux": ("glx", "egl", "osmesa"), "win32": ("wgl",), "darwin": ("cgl",)}
_MUJOCO_GL_VALID = (
    *_MUJOCO_GL_OFF,
    *("enable", "enabled", "on", "true", "1", "glfw", ""),
    *_MUJOCO_GL_PLATFORM.get("linux" if _sys.platform.startswith("linux") else _sys.platform, ()),
)
"""What mujoco (rendering/classic/gl_context.py) accepts as MUJOCO_GL, lower-cased and
stripped; any other value makes ``import mujoco`` raise RuntimeError."""

_bad_mujoco_gl: str | None = None
"""The MUJOCO_GL that was set when quadstep was imported, if MuJoCo would have refused
it, or it is osmesa and no libOSMesa is installed (it was taken out of the environment;
``quadstep.viz.video`` reports it); else None."""


def _osmesa_missing() -> bool:
    """MUJOCO_GL=osmesa without libOSMesa: ``import mujoco`` dies in PyOpenGL (AttributeError,
    which mujoco does not catch).  Looked up only when osmesa is asked for."""
    import ctypes.util

    return ctypes.util.find_library("OSMesa") is None


if "mujoco" not in _sys.modules:
    _gl = _os.environ.get("MUJOCO_GL")
    _gl_norm = None if _gl is None else _gl.lower().strip()
    if _gl is not None and (_gl_norm not in _MUJOCO_GL_VALID or (_gl_norm == "osmesa" and _osmesa_missing())):
        _bad_mujoco_gl = _gl
        del _os.environ["MUJOCO_GL"]
    elif _sys.platform.startswith("linux") and not _os.environ.get("DISPLAY"):
        _os.environ.setdefault("MUJOCO_GL", "egl")

from quadstep.devices import configure_host_devices as configure_devices  # noqa: E402
from quadstep.devices import enable_compilation_cache  # noqa: E402
from quadstep.errors import QuadstepError  # noqa: E402

__version__ = "0.2.0"

_LAZY = {
    "Config": ("quadstep.config", "Config"),
    "default_config": ("quadstep.config", "default_config"),
    "config": ("quadstep.config", None),
    "train": ("quadstep.runs.training", "train"),
    "sweep": ("quadstep.runs.sweeping", "sweep"),
    "load": ("quadstep.runs.run", "load"),
    "Run": ("quadstep.runs.run", "Run"),
    "Episode": ("quadstep.runs.episode", "Episode"),
    "Reporter": ("quadstep.runs.progress", "Reporter"),
    "plots": ("quadstep.viz.plots", None),
    "constants": ("quadstep.constants", None),
}
"""Public name -> (module, attribute; None for the module itself), imported on first use."""

__all__ = ["QuadstepError", "__version__", "configure_devices", "enable_compilation_cache", *_LAZY]


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'quadstep' has no attribute {name!r}")
    if "jax" not in _sys.modules:
        configure_devices()  # one XLA device per core, while it can still be set
    module, attr = _LAZY[name]
    value = _importlib.import_module(module)
    value = value if attr is None else getattr(value, attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
