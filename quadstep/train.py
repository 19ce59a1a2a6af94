"""``python -m quadstep.train``: the command line of ``quadstep.cli.train`` (``--help``). The function is ``quadstep.train``."""

if __name__ != "__main__":  # importing this would put a module where the package's train is
    raise ImportError(
        "quadstep.train is a command line, run as python -m quadstep.train; "
        "import the function with from quadstep import train"
    )

from quadstep.cli.train import run  # noqa: E402

run()
