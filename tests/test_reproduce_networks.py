"""The main job's Fig. 10 networks, at the size `jaxsbw reproduce` trains them."""

import warnings

import numpy as np
import pytest

from jaxsbw import ConvergenceWarning
from jaxsbw._report.reproduction import NETWORK_GOAL_RELATIVE_MSE, train_surface_networks


@pytest.mark.slow
def test_the_main_jobs_networks_reach_their_goal_without_a_warning():
    """At the full size (12 scenarios of 3 s, at most 400 LM steps) every surface's network stops
    on its goal, so `jaxsbw reproduce` prints no ConvergenceWarning, and the held-out error is of
    the order of the goal (an RMS residual of about 1e-8 of the currents' spread), not above."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        nets = train_surface_networks(n_scenarios=12, t1=3.0, max_steps=400, seed=0, log=lambda *_: None)
    for surface, net in nets.items():
        assert net["stop_reason"] == "target", (surface, net["stop_reason"])
        assert net["steps"] < 400, (surface, net["steps"])
        assert net["goal_mse_A2"] == pytest.approx(NETWORK_GOAL_RELATIVE_MSE * net["target_std_A"] ** 2, rel=0.5)
        # held out: within a few times the training goal (the draws are whole scenarios)
        assert net["test_mse_A2"] < 10 * net["goal_mse_A2"], (surface, net["test_mse_A2"], net["goal_mse_A2"])
        assert np.isfinite(net["test_mse_A2"])
