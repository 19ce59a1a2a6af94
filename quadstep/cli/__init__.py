"""The command lines: argparse and ``main`` only, each over a library function.  Shared
options and the error/exit handling are in ``common``."""
