"""Bad input found by a new user (issue 21): typed errors that name the argument, and
warnings where the controller keeps running but the user must know."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import safempc as sm
from safempc.exceptions import BackupWarning, OutsideConstraintsWarning


def _pendulum_config(**settings):
    return sm.SafeMPCConfig.for_plant(sm.InvertedPendulum(), horizon=2,
                                      lipschitz=sm.LipschitzConstants.zeros(2), **settings)


@pytest.mark.parametrize("horizon", [2.5, 0, True, "3"])
def test_a_horizon_that_is_not_a_positive_integer_is_refused(horizon) -> None:
    with pytest.raises(sm.ParameterError, match="horizon must be an integer"):
        sm.SafeMPCConfig.for_plant(sm.InvertedPendulum(), horizon=horizon,
                                   lipschitz=sm.LipschitzConstants.zeros(2))
    with pytest.raises(sm.ParameterError, match="horizon must be an integer"):
        sm.PerformanceTrajectory(horizon=horizon)


def test_an_unbounded_safe_set_is_refused() -> None:
    wall = sm.Polytope(np.array([[1.0, 0.0]]), np.array([1.0]), bounded=False)
    with pytest.raises(sm.ParameterError, match="safe_set must be bounded"):
        _pendulum_config(safe_set=wall)


@pytest.fixture(scope="module")
def controller_parts():
    rng = np.random.default_rng(0)
    plant = sm.InvertedPendulum()
    backup = sm.LQRBackup.for_plant(plant)
    learned = sm.SetupRecipe.for_plant(plant, n_hyper=40, hyper_iterations=10,
                                       lipschitz_samples=50).prepare(plant, rng, backup=backup)
    return plant, backup, learned


def test_a_string_state_names_x(controller_parts) -> None:
    plant, backup, learned = controller_parts
    config = sm.SafeMPCConfig.for_plant(plant, horizon=1, lipschitz=learned.lipschitz)
    controller = sm.SafeMPC(config, plant.prior(), learned.gp, backup)
    with pytest.raises(sm.DimensionError, match="x must be a numeric array"):
        controller.step("0, 0")


def test_a_state_outside_the_constraints_is_flagged_and_warned_once(controller_parts) -> None:
    plant, backup, learned = controller_parts
    box = sm.Polytope.from_box([-0.5, -2.0], [0.5, 2.0])
    config = sm.SafeMPCConfig.for_plant(plant, horizon=1, lipschitz=learned.lipschitz,
                                        state_constraints=box)
    controller = sm.SafeMPC(config, plant.prior(), learned.gp, backup)
    with pytest.warns(OutsideConstraintsWarning, match="outside the state constraints"):
        controller.step(np.array([0.7, 0.0]))
    assert controller.info.outside_constraints
    with warnings.catch_warnings():
        warnings.simplefilter("error", OutsideConstraintsWarning)
        controller.step(np.array([0.8, 0.0]))          # flagged again, warned only once
    assert controller.info.outside_constraints
    controller.step(np.zeros(2))
    assert not controller.info.outside_constraints


def test_many_failed_solves_in_a_row_are_counted_and_warned(controller_parts) -> None:
    plant, backup, learned = controller_parts
    options = dataclasses.replace(sm.IpoptOptions(), max_iter=1)   # every solve stops unconverged
    config = sm.SafeMPCConfig.for_plant(plant, horizon=2, lipschitz=learned.lipschitz,
                                        solver=options, failures_before_warning=3,
                                        accept_feasible_iterates=False)
    controller = sm.SafeMPC(config, plant.prior(), learned.gp, backup)
    counts = []
    with pytest.warns(BackupWarning, match="no plan in 3 consecutive steps") as caught:
        for _ in range(5):
            controller.step(np.array([0.05, 0.0]))
            counts.append(controller.info.consecutive_failures)
    assert counts == [1, 2, 3, 4, 5]
    assert len([w for w in caught if issubclass(w.category, BackupWarning)]) == 1
    with pytest.raises(sm.ParameterError, match="failures_before_warning"):
        sm.SafeMPCConfig.for_plant(plant, horizon=2, lipschitz=learned.lipschitz,
                                   failures_before_warning=0)
