"""``python -m quadstep.sweep``: the command line of ``quadstep.cli.sweep`` (``--help``). The function is ``quadstep.sweep``."""

if __name__ != "__main__":  # importing this would put a module where the package's sweep is
    raise ImportError(
        "quadstep.sweep is a command line, run as python -m quadstep.sweep; "
        "import the function with from quadstep import sweep"
    )

from quadstep.cli.sweep import run  # noqa: E402

run()
