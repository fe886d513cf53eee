"""Per-step gains designed for the tube (``safempc.design_tube_gains``): known answers on a
scalar system, never worse than the start, ``K_0`` kept, both tubes, the designed gains
in a SafeMPC whose plans re-check, and bad input.

That any fixed gains keep the tube sound is tested where the tube is: the Monte-Carlo
suites draw random, LQR and zero gains (``test_zonotope_soundness.py``,
``test_soundness.py``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import safempc as sm
from safempc.models.dynamics import LinearModel
from safempc.models.residual import LipschitzConstants
from safempc.plan import InputSource
from _residuals import ConstantResidual
from _setups import pendulum_setup

BETA, STD = 2.0, 0.05
SIGMA = BETA * STD  # the first set's half-width


def _scalar(a: float, tube: str = "zonotope") -> sm.ZonotopePredictor | sm.EllipsoidalPredictor:
    """``x+ = a x + u`` with a residual of constant std and zero constants: the zonotope
    tube is exact, ``G_1 = [s]``, ``G_{t+1} = [(a + K_t) G_t, s]`` with ``s = beta std``."""
    cls = sm.ZonotopePredictor if tube == "zonotope" else sm.EllipsoidalPredictor
    return cls(LinearModel(np.array([[a]]), np.array([[1.0]])), ConstantResidual(1, 1, STD),
               LipschitzConstants.zeros(1), BETA)


UNIT = sm.Polytope.from_box([-1.0], [1.0])


@pytest.mark.parametrize("horizon", [2, 3, 5])
def test_without_input_constraints_the_design_is_deadbeat(horizon: int) -> None:
    """Only the terminal set: its usage is ``s (1 + |a + K_{T-1}| (1 + |a + K_{T-2}| (...)))``,
    smallest, ``s`` alone, when the last gain is deadbeat (``K_{T-1} = -a``; the earlier
    ones then do not matter)."""
    a = 1.5
    start = np.full((horizon, 1, 1), -0.5)
    design = sm.design_tube_gains(_scalar(a), horizon, UNIT, start, state=[0.0])
    assert design.gains[-1, 0, 0] == pytest.approx(-a, abs=1e-3)
    assert design.gains[0, 0, 0] == -0.5  # K_0 acts on nothing: kept
    assert design.usage == pytest.approx(SIGMA, rel=1e-3)
    expected_start = SIGMA * sum(abs(a - 0.5) ** i for i in range(horizon))
    assert design.initial_usage == pytest.approx(expected_start, rel=1e-6)
    assert design.binding == f"terminal set[{0}] at step {horizon}" or \
        design.binding == f"terminal set[{1}] at step {horizon}"


def test_input_constraints_trade_against_the_terminal_set_by_known_answer() -> None:
    """T = 2, ``a = 2``, ``|u| <= 1``: input usage ``|K| s``, terminal usage
    ``(|a + K| + 1) s``; for ``-a <= K <= 0`` they cross at ``|K| = (a + 1) / 2 = 1.5``,
    where both are ``1.5 s``: the minimax. (The two slopes have equal size, so the smooth
    maximum's minimiser is the crossing itself.)"""
    design = sm.design_tube_gains(_scalar(2.0), 2, UNIT, np.zeros((1, 1)), state=[0.0],
                                  input_constraints=UNIT)
    assert design.gains[1, 0, 0] == pytest.approx(-1.5, abs=1e-4)
    assert design.usage == pytest.approx(1.5 * SIGMA, rel=1e-4)
    usages, labels = sm.tube_usage(_scalar(2.0), design.gains, UNIT, state=[0.0],
                                   input_constraints=UNIT)
    by_label = dict(zip(labels, usages))
    assert by_label["input constraints[0] at step 1"] == pytest.approx(1.5 * SIGMA, rel=1e-4)
    assert by_label["terminal set[0] at step 2"] == pytest.approx(1.5 * SIGMA, rel=1e-4)


def test_usage_is_relative_to_the_slack_at_the_reference() -> None:
    """Off centre, the slack of the nearer face is smaller: reference 0.5 in [-1, 1]
    gives the rows slacks 0.5 and 1.5, so usages ``G / 0.5`` and ``G / 1.5``."""
    gains = np.zeros((1, 1, 1))
    usages, labels = sm.tube_usage(_scalar(0.9), gains, UNIT, state=[0.5])
    np.testing.assert_allclose(sorted(usages), sorted([SIGMA / 0.5, SIGMA / 1.5]),
                               rtol=1e-8)
    assert len(labels) == 2


@pytest.mark.parametrize("tube", ["zonotope", "ellipsoid"])
def test_the_design_never_ends_worse_than_it_starts(tube: str) -> None:
    """On the pendulum's learned tube, both kinds: the designed usage is at most the
    LQR's, the usages recomputed from the returned gains agree with the report, and the
    input constraints are in the rows."""
    setup = pendulum_setup(horizon=4)
    config = dataclasses.replace(setup.config, tube=tube)
    controller = sm.SafeMPC(config, setup.controller.prior, setup.gp, setup.backup)
    kwargs = dict(state=np.zeros(2), state_constraints=config.state_constraints,
                  input_constraints=config.input_constraints)
    design = sm.design_tube_gains(controller.predictor, 4, config.safe_set, controller.gains,
                                  max_iter=50, **kwargs)
    assert design.usage <= design.initial_usage
    usages, labels = sm.tube_usage(controller.predictor, design.gains, config.safe_set,
                                   **kwargs)
    assert usages.max() == pytest.approx(design.usage, rel=1e-12)
    assert labels[int(np.argmax(usages))] == design.binding
    assert any(label.startswith("input constraints") for label in labels)
    np.testing.assert_array_equal(design.gains[0], controller.gains[0])


def test_designed_gains_plan_in_safempc_and_the_plan_rechecks() -> None:
    """The design's gains go into ``feedback_gains``; the controller plans with them, its
    plan carries them, and the plan's exact margins are >= 0."""
    setup = pendulum_setup(horizon=3)
    config = dataclasses.replace(setup.config, tube="zonotope")
    base = sm.SafeMPC(config, setup.controller.prior, setup.gp, setup.backup)
    design = sm.design_tube_gains(base.predictor, 3, config.safe_set, base.gains,
                                  input_constraints=config.input_constraints, max_iter=50)
    controller = sm.SafeMPC(dataclasses.replace(config, feedback_gains=design.gains),
                            setup.controller.prior, setup.gp, setup.backup)
    controller.step(np.zeros(2))
    assert controller.info.source is InputSource.PLAN
    np.testing.assert_array_equal(controller.plan.gains, design.gains)
    assert controller.plan.min_margin >= 0.0


def test_a_horizon_of_one_has_nothing_to_design() -> None:
    design = sm.design_tube_gains(_scalar(1.2), 1, UNIT, np.array([[-0.3]]), state=[0.0])
    assert design.iterations == 0 and design.usage == design.initial_usage
    assert design.gains.shape == (1, 1, 1) and design.gains[0, 0, 0] == -0.3


@pytest.mark.parametrize("kwargs, match", [
    (dict(initial_gains=np.zeros((2, 1, 1))), "initial_gains must have shape"),
    (dict(initial_gains=np.full((1, 1), np.nan)), "initial_gains must be finite"),
    (dict(state=[5.0]), "reference lies on or outside the terminal set"),
    (dict(state=[0.0, 0.0]), "state"),
    (dict(sharpness=0.0), "sharpness"),
    (dict(max_iter=0), "max_iter"),
    (dict(horizon=2.5), "horizon"),
    (dict(terminal_set=sm.Polytope.from_box([-1, -1], [1, 1])), "terminal_set has dimension"),
    (dict(input_constraints="box"), "input_constraints must be a Polytope"),
])
def test_bad_input_is_a_typed_error_naming_the_argument(kwargs, match) -> None:
    arguments = dict(predictor=_scalar(1.2), horizon=3, terminal_set=UNIT,
                     initial_gains=np.zeros((1, 1)), state=[0.0])
    arguments.update(kwargs)
    with pytest.raises((sm.ParameterError, sm.DimensionError, sm.NonFiniteError), match=match):
        sm.design_tube_gains(**arguments)


def test_set_gains_changes_the_next_plan_without_a_rebuild() -> None:
    """``TubeMPC.set_gains``: the next plan carries the new gains, the NLP is not rebuilt,
    one gain is repeated over the horizon, and a wrong shape names ``gains``."""
    setup = pendulum_setup(horizon=3)
    controller = setup.controller
    new = 0.5 * controller.gains[0]
    controller.set_gains(new)
    controller.step(np.zeros(2))
    assert controller.n_builds == 1
    assert controller.info.source is InputSource.PLAN
    np.testing.assert_array_equal(controller.plan.gains, np.repeat(new[None], 3, axis=0))
    with pytest.raises(sm.DimensionError, match="gains must have shape"):
        controller.set_gains(np.zeros((2, 1, 2)))
    with pytest.raises(sm.NonFiniteError, match="gains"):
        controller.set_gains(np.full((1, 2), np.inf))


def test_the_default_reference_is_the_vertex_mean_not_an_end_of_the_set() -> None:
    """An elongated box [-10, 2] x [-1, 1]: its vertex mean (-4, 0) is the reference by
    default (usages from there), where a Chebyshev centre may sit anywhere on the long
    axis."""
    from safempc.gains import reference_state
    box = sm.Polytope.from_box([-10.0, -1.0], [2.0, 1.0])
    np.testing.assert_allclose(reference_state(box), [-4.0, 0.0], atol=1e-12)
    predictor = sm.ZonotopePredictor(
        LinearModel(np.eye(2), np.array([[0.0], [1.0]])), ConstantResidual(2, 1, STD),
        LipschitzConstants.zeros(2), BETA)
    gains = np.zeros((1, 1, 2))
    default, _ = sm.tube_usage(predictor, gains, box)
    explicit, _ = sm.tube_usage(predictor, gains, box, state=[-4.0, 0.0])
    np.testing.assert_array_equal(default, explicit)
