"""Runs: the run directory, training, checkpoints, the final judgement, episodes, progress."""
