"""Closed-loop simulation records: contents, violation flags, save and load."""

from __future__ import annotations

import numpy as np
import pytest

import safempc as sm


class _Constant:
    """A controller that always applies the same input and learns nothing."""

    def __init__(self, u: float) -> None:
        self.u = np.array([u])
        self.updates = 0

    def step(self, x: np.ndarray) -> np.ndarray:
        return self.u

    def update_model(self, x, u, x_next) -> None:
        self.updates += 1


def test_record_holds_the_trajectory_of_the_plant() -> None:
    plant = sm.InvertedPendulum()
    backup = sm.LQRBackup.for_plant(plant)

    class Backup(_Constant):
        def step(self, x):
            return backup(x)

    controller = Backup(0.0)
    record = sm.simulate(plant, controller, [0.1, 0.0], 20, rng=None)
    assert record.states.shape == (21, 2) and record.inputs.shape == (20, 1)
    assert controller.updates == 20
    x = np.array([0.1, 0.0])
    for t in range(20):  # noise-free: the record is the plant's own trajectory
        np.testing.assert_allclose(record.inputs[t], backup(x))
        x = plant.step(x, backup(x))
        np.testing.assert_allclose(record.states[t + 1], x)
    assert record.n_violations == 0
    assert not record.feasible.any()  # no StepInfo: nothing was planned


def test_violations_are_flagged() -> None:
    plant = sm.CartPole(noise_std=(0.0,) * 4)
    record = sm.simulate(plant, _Constant(5.0), np.zeros(4), 30, learn=False)
    assert record.input_violations.all()       # |u| <= 4 violated every step
    assert record.state_violations.any()       # the pole falls past 90 degrees
    assert not record.state_violations[0]
    assert record.n_violations == 30 + int(record.state_violations.sum())


def test_save_and_load_round_trip(tmp_path) -> None:
    plant = sm.InvertedPendulum()
    record = sm.simulate(plant, _Constant(0.2), [0.0, 0.0], 5, learn=False,
                         rng=np.random.default_rng(0), metadata={"note": "test", "T": 3})
    path = record.save(tmp_path / "new" / "dir" / "run")   # parents are created
    assert path.suffix == ".npz" and path.exists()
    assert not list(path.parent.glob("*.tmp.npz"))
    loaded = sm.SimulationRecord.load(path)
    assert loaded.metadata == {"note": "test", "T": 3}
    for name in sm.SimulationRecord._ARRAYS:
        np.testing.assert_array_equal(getattr(loaded, name), getattr(record, name))


def test_bad_arguments() -> None:
    plant = sm.InvertedPendulum()
    with pytest.raises(sm.ParameterError, match="n_steps"):
        sm.simulate(plant, _Constant(0.0), [0.0, 0.0], 0)
    with pytest.raises(sm.DimensionError, match="x0"):
        sm.simulate(plant, _Constant(0.0), [0.0], 3)


def test_violations_count_the_controllers_own_constraints_too() -> None:
    """A controller configured tighter than the plant is judged by its own constraints."""
    from types import SimpleNamespace

    import safempc as sm

    plant = sm.InvertedPendulum()                  # no state constraints of its own

    class Pusher:
        config = SimpleNamespace(
            state_constraints=sm.Polytope.from_box([-0.05, -10.0], [0.05, 10.0]),
            input_constraints=sm.Polytope.from_box([-0.5], [0.5]))

        def step(self, x):
            return np.array([0.8])                # inside the plant's |u| <= 1 only

        def update_model(self, x, u, x_next):
            pass

    record = sm.simulate(plant, Pusher(), np.zeros(2), 10)
    assert np.all(record.input_violations)        # |u| = 0.8 > 0.5
    assert not record.state_violations[0] and np.any(record.state_violations)
    free = sm.simulate(plant, SimpleNamespace(step=lambda x: np.array([0.8]),
                                              update_model=lambda *a: None), np.zeros(2), 10)
    assert free.n_violations == 0                 # the plant's own constraints hold
