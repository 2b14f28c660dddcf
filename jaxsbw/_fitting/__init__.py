"""Fitting through the simulator: the optimiser driver, scale-factor fits, feel tuning, system identification, datasets and network training."""
