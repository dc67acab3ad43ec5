"""The host side: the population program, the one driver, checkpoints, the run directory, memory checks."""
