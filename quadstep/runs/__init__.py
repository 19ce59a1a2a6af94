"""Runs: the run directory, the lifecycle train and sweep drive, checkpoints, the champion and
the paper's judgement, recorded episodes, progress."""
