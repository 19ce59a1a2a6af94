"""Studies over many runs: the paper's reproduction over seeds."""
