"""``python -m quadstep.evaluate``: the command line of ``quadstep.cli.evaluate`` (``--help``)."""

if __name__ != "__main__":  # importing this would put a module where the package's evaluate is
    raise ImportError(
        "quadstep.evaluate is a command line, run as python -m quadstep.evaluate; "
        "its code is quadstep.cli.evaluate"
    )

from quadstep.cli.evaluate import run  # noqa: E402

run()
