"""``python -m quadstep.reproduce``: the command line of ``quadstep.cli.reproduce`` (``--help``)."""

if __name__ != "__main__":  # importing this would put a module where the package's reproduce is
    raise ImportError(
        "quadstep.reproduce is a command line, run as python -m quadstep.reproduce; "
        "its code is quadstep.cli.reproduce"
    )

from quadstep.cli.reproduce import run  # noqa: E402

run()
