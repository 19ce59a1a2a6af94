"""The public face: ``import quadstep as qs`` is cheap, every name is documented, one error family."""

import subprocess
import sys
from pathlib import Path

import pytest

import quadstep as qs

ROOT = Path(__file__).resolve().parent.parent


def test_importing_quadstep_imports_no_jax_and_names_load_on_first_use():
    code = (
        "import sys, quadstep as qs\n"
        "assert 'jax' not in sys.modules, 'import quadstep imported jax'\n"
        "assert sorted(qs.__all__) == sorted(set(qs.__all__))\n"
        "cfg = qs.default_config()\n"
        "import os; assert 'xla_force_host_platform_device_count' in os.environ.get('XLA_FLAGS', '')\n"
        "print('ok')\n"
    )
    env = {"PATH": "/usr/bin:/bin", "HOME": str(Path.home())}
    p = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr


@pytest.mark.parametrize("name", sorted(set(qs.__all__) - {"__version__"}))
def test_every_public_name_has_a_docstring(name):
    obj = getattr(qs, name)
    assert (obj.__doc__ or "").strip(), name


def test_the_run_and_episode_methods_are_documented_and_typed():
    import inspect

    for cls in (qs.Run, qs.Episode, qs.Config):
        for attr, member in vars(cls).items():
            if attr.startswith("_"):
                continue
            fn = member.fget if isinstance(member, property) else getattr(member, "func", member)
            if not callable(fn):
                continue
            assert (fn.__doc__ or "").strip(), f"{cls.__name__}.{attr}"
            assert "return" in inspect.get_annotations(fn) or attr == "row", f"{cls.__name__}.{attr}"


def test_config_replace_takes_dotted_keys_and_errors_are_quadstep_errors():
    cfg = qs.default_config().replace(**{"ga.population": 32})
    assert cfg.ga.population == 32 and qs.default_config().ga.population == 64
    assert cfg.override(["ga.elites=4"]).ga.elites == 4
    with pytest.raises(qs.QuadstepError, match="Did you mean 'ga.population'"):
        cfg.replace(**{"ga.populaton": 3})
    with pytest.raises(qs.QuadstepError, match="no such run directory"):
        qs.load(ROOT / "no-such-run")


def test_train_and_sweep_are_plain_functions_and_their_command_lines_are_apart():
    """``qs.train`` and ``qs.sweep`` are the functions; ``python -m quadstep.train`` (and
    sweep) run the command lines in ``quadstep.cli``, and importing those entry points is
    refused with what to import instead (it would put a module where the function is)."""
    import types

    from quadstep.runs import sweeping, training

    assert qs.train is training.train and isinstance(qs.train, types.FunctionType)
    assert qs.sweep is sweeping.sweep and isinstance(qs.sweep, types.FunctionType)
    for name in ("train", "sweep", "evaluate", "bench", "reproduce"):
        with pytest.raises(ImportError, match=f"python -m quadstep.{name}"):
            __import__(f"quadstep.{name}")
    assert qs.train is training.train  # still the function


def test_train_returns_the_run_it_wrote(tiny_run):
    """qs.load reads what the command line wrote: typed fields, no jax arrays."""
    import numpy as np

    run = qs.load(tiny_run[0])
    assert run.finished and run.seed == 3
    assert run.best_genome.shape == (run.cfg.ann.n_genes,) and run.best_genome.dtype == np.float32
    assert [r["generation"] for r in run.metrics] == list(range(run.cfg.ga.generations))
    assert run.summary["heldout"]["starts"] == run.cfg.success.heldout_starts
    assert run.best.fitness == run.summary["best_fitness"]
    assert run.best.generation in [g for g, _, _ in run.history]  # the champion was a best-so-far record


def test_no_library_module_imports_a_command_line():
    """Command lines are argparse and main only; nothing else in the package imports them."""
    import re

    clis = ("train", "evaluate", "bench", "reproduce")
    pattern = re.compile(rf"^\s*(?:from quadstep import .*\b({'|'.join(clis)})\b|"
                         rf"(?:from|import) quadstep\.({'|'.join(clis)})\b)", re.M)  # fmt: skip
    pkg = ROOT / "quadstep"
    offenders = [
        str(p.relative_to(ROOT))
        for p in pkg.rglob("*.py")
        if p.parent != pkg or p.stem not in clis
        if pattern.search(p.read_text())
    ]
    assert not offenders, offenders
