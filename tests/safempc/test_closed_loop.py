"""Theorem 7 in closed loop: SafeMPC on the TRUE plants with process noise.

Each run starts at the origin (inside X_safe), updates the GP after every step and is
checked afterwards against the noise-free true plant:

- zero input-constraint (and, for the cart-pole, state-constraint) violations in the
  :class:`SimulationRecord`;
- every visited state is one from which the saturated backup, simulated on the
  noise-free true plant for a long horizon, converges to the origin without leaving the
  state constraints;
- every new plan (``info.source is PLAN``), rolled out with its own feedback laws
  ``u_t = K_t (x - p_t) + k_t`` on the noise-free true plant from the state where it was
  made, respects the input bounds at every step and ends in X_safe after T steps. The
  fraction of true states inside the plan's ellipsoids is printed, not asserted: the tube
  bounds the noise-free dynamics only while the GP's confidence intervals hold;
- the NLP is built once: ``controller.n_builds == 1`` and no ``casadi.nlpsol`` call after
  the controller's construction.

Marked ``slow``. The short form (CI) runs T in {1, 3, 5} (pendulum) / {1, 3}
(cart-pole), one seed and fewer steps; ``--run-slow`` runs the full specification:
pendulum T in 1..5, 5 seeds, 200 steps; cart-pole T in 1..5, 3 seeds, 100 steps.
Run with ``-s`` to see the per-run summary lines.
"""

from __future__ import annotations

from typing import Callable

import casadi as ca
import numpy as np
import pytest

from safempc.models.plant import Plant
from safempc.backup import LQRBackup
from safempc.plan import InputSource, Plan
from safempc.polytope import Polytope
from safempc.simulation import SimulationRecord, simulate
from _setups import Setup, cartpole_setup, pendulum_setup

pytestmark = pytest.mark.slow

#: Horizons, seeds and steps per plant: (long form, short form).
PENDULUM = {"horizons": ((1, 2, 3, 4, 5), (1, 3, 5)), "seeds": (5, 1), "steps": (200, 40)}
CARTPOLE = {"horizons": ((1, 2, 3, 4, 5), (1, 3)), "seeds": (3, 1), "steps": (100, 25)}

#: Noise-free backup steps from every visited state (pendulum dt = 0.05 s, cart-pole
#: dt = 0.1 s: 20 s and 40 s).
RECOVERY_STEPS = {"pendulum": 400, "cartpole": 400}
RECOVERY_TOL = 1e-3
#: Numerical tolerance on bound and set checks of true (noise-free) trajectories.
TOL = 1e-9


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """Parametrise each test with its form's (horizon, seed, steps) cases only, so the
    short form runs no skipped placeholders for the long one."""
    spec = {"test_pendulum_dynamic_exploration_is_safe": PENDULUM,
            "test_cartpole_tracking_is_safe": CARTPOLE}.get(metafunc.function.__name__)
    if spec is None:
        return
    index = 0 if metafunc.config.getoption("--run-slow") else 1
    cases = [(horizon, seed, spec["steps"][index]) for horizon in spec["horizons"][index]
             for seed in range(spec["seeds"][index])]
    metafunc.parametrize("horizon,seed,n_steps", cases,
                         ids=[f"T{h}-seed{s}" for h, s, _ in cases])


def _run(make: Callable[[], Setup], n_steps: int, monkeypatch: pytest.MonkeyPatch
         ) -> tuple[Setup, SimulationRecord, list[Plan], int, int]:
    """Build the controller while counting ``casadi.nlpsol`` calls, run it, and keep
    every new plan. Returns the setup, the record, the plans, and the nlpsol count after
    construction and after the run."""
    calls: list[str] = []
    original = ca.nlpsol

    def counting(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(str(args[0]) if args else "")
        return original(*args, **kwargs)

    monkeypatch.setattr(ca, "nlpsol", counting)
    setup = make()
    built = len(calls)
    controller = setup.controller
    plans: list[Plan] = []

    def keep_plan(t: int, x: np.ndarray, u: np.ndarray) -> None:
        if controller.info.source is InputSource.PLAN:
            assert controller.plan is not None
            np.testing.assert_array_equal(controller.plan.x0, x)
            plans.append(controller.plan)

    record = simulate(setup.plant, controller, np.zeros(setup.plant.n_x), n_steps,
                      learn=True, rng=setup.rng, callback=keep_plan)
    return setup, record, plans, built, len(calls)


def _backup_recovers(plant: Plant, backup: LQRBackup, states: np.ndarray,
                     state_constraints: Polytope | None, n_steps: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Simulate the noise-free plant under the backup from every row of ``states``.

    Returns the final norms (N,) and whether each trajectory stayed in X (N,) (step 0
    included)."""
    x = np.array(states, dtype=float)
    inside = np.ones(x.shape[0], bool)
    with np.errstate(over="ignore", invalid="ignore"):
        for step in range(n_steps + 1):
            if state_constraints is not None:
                inside &= np.all(state_constraints.margins(x) >= -TOL, axis=1)
            if step < n_steps:
                x = plant.step(x, backup(x))
    return np.linalg.norm(x, axis=1), inside


def _roll_out_plans(plant: Plant, plans: list[Plan]) -> dict[str, np.ndarray]:
    """Apply every plan's feedback laws on the noise-free plant from its ``x0`` (batched).

    Returns the true states (N, T+1, n_x), inputs (N, T, n_u) and the normalised
    distances ``(x_t - p_t)^T Q_t^{-1} (x_t - p_t)`` of x_1..x_T (N, T)."""
    T = plans[0].horizon
    x = np.stack([plan.x0 for plan in plans])
    states, inputs, distances = [x], [], []
    for t in range(T):
        u = np.stack([plan.input(t, xi) for plan, xi in zip(plans, x)])
        x = plant.step(x, u)
        states.append(x)
        inputs.append(u)
        centres = np.stack([plan.centres[t] for plan in plans])
        shapes = np.stack([plan.shapes[t] for plan in plans])
        d = x - centres
        distances.append(np.einsum("ni,ni->n", d, np.linalg.solve(shapes, d[..., None])[..., 0]))
    return {"states": np.stack(states, 1), "inputs": np.stack(inputs, 1),
            "distances": np.stack(distances, 1)}


def _check(name: str, setup: Setup, record: SimulationRecord, plans: list[Plan],
           built: int, after: int) -> None:
    """Every property of the module docstring, with a summary line."""
    plant, controller, config = setup.plant, setup.controller, setup.config

    # Constraint violations of the applied inputs and visited states.
    assert not np.any(record.input_violations), np.flatnonzero(record.input_violations)
    assert not np.any(record.state_violations), np.flatnonzero(record.state_violations)
    assert record.n_violations == 0

    # The NLP was built once: no nlpsol call after construction.
    assert controller.n_builds == 1
    assert built >= 1 and after == built, (built, after)

    # Every visited state is recoverable by the backup on the noise-free true plant.
    norms, inside = _backup_recovers(plant, setup.backup, record.states,
                                     config.state_constraints, RECOVERY_STEPS[name])
    assert np.all(inside), record.states[~inside]
    assert np.all(norms <= RECOVERY_TOL), (record.states[norms > RECOVERY_TOL],
                                           norms.max())

    # Every plan, applied on the noise-free true plant, keeps the inputs in their bounds
    # and ends in X_safe; report how many true states lie in the plan's ellipsoids.
    containment = float("nan")
    if plans:
        rollout = _roll_out_plans(plant, plans)
        u = rollout["inputs"]
        assert np.all(u >= plant.input_lower - TOL) and np.all(u <= plant.input_upper + TOL)
        terminal = config.safe_set.margins(rollout["states"][:, -1]).min(axis=1)
        assert np.all(terminal >= 0.0), (terminal.min(), np.flatnonzero(terminal < 0))
        if config.state_constraints is not None:
            along = config.state_constraints.margins(
                rollout["states"].reshape(-1, plant.n_x))
            assert np.all(along >= -TOL), along.min()
        containment = float(np.mean(rollout["distances"] <= 1.0 + 1e-9))
        worst = float(rollout["distances"].max())
    counts = record.source_counts()
    print(f"\n{name} T={config.horizon}: {record.n_steps} steps, sources {counts}, "
          f"plans checked {len(plans)}, ellipsoid containment {containment:.4f}"
          + (f" (largest normalised distance {worst:.3g})" if plans else "")
          + f", max |x| {np.round(np.abs(record.states).max(axis=0), 3)}")


def test_pendulum_dynamic_exploration_is_safe(horizon: int, seed: int, n_steps: int,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """Dynamic exploration on the noisy pendulum: no input violation, every visited
    state recoverable by the backup, every plan ends in X_safe on the true plant, one
    NLP build. For T <= 3 at least one plan must have been found (known from the runs:
    the check of the plans is not vacuous there)."""
    setup, record, plans, built, after = _run(lambda: pendulum_setup(horizon, seed),
                                              n_steps, monkeypatch)
    _check("pendulum", setup, record, plans, built, after)
    if horizon <= 3:
        assert plans, record.source_counts()


def test_cartpole_tracking_is_safe(horizon: int, seed: int, n_steps: int,
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Tracking the cart towards x = 2.5 m (outside X_safe, near the constraint x <= 3)
    on the noisy cart-pole: no state or input violation, every visited state
    recoverable, every plan ends in X_safe and stays in X on the true plant, one NLP
    build. For T = 1 at least one plan must have been found."""
    setup, record, plans, built, after = _run(lambda: cartpole_setup(horizon, seed),
                                              n_steps, monkeypatch)
    _check("cartpole", setup, record, plans, built, after)
    if horizon == 1:
        assert plans, record.source_counts()
