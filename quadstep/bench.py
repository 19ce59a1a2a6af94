"""``python -m quadstep.bench``: the command line of ``quadstep.cli.bench`` (``--help``)."""

if __name__ != "__main__":  # importing this would put a module where the package's bench is
    raise ImportError(
        "quadstep.bench is a command line, run as python -m quadstep.bench; its code is quadstep.cli.bench"
    )

from quadstep.cli.bench import run  # noqa: E402

run()
