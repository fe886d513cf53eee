"""The k-step recurrent safe set certified with zonotope tubes (module certificate_kstep)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import safempc as sm
from safempc.certificate_kstep import certify_recurrent_set, tube_from_point
from safempc.models.exceptions import DimensionError, ParameterError


class Band:
    """A residual with mean 0 and a constant std (a ResidualModel with a CasADi graph)."""

    def __init__(self, n_x: int, n_u: int, std: float) -> None:
        self.n_x, self.n_u, self.std = n_x, n_u, std
        z, theta = ca.MX.sym("z", n_x + n_u), ca.MX.sym("theta", 1)
        self._function = ca.Function("band", [z, theta], [
            ca.DM.zeros(n_x, 1), std * ca.DM.ones(n_x, 1) + 0 * theta,
            ca.DM.zeros(n_x, n_x + n_u)])

    n_inputs = property(lambda self: self.n_x + self.n_u)
    n_outputs = property(lambda self: self.n_x)
    n_parameters = property(lambda self: 1)

    def casadi_function(self) -> ca.Function:
        return self._function

    def parameter_vector(self) -> np.ndarray:
        return np.zeros(1)

    def predict(self, Z):
        Z = np.asarray(Z)
        return np.zeros((len(Z), self.n_x)), np.full((len(Z), self.n_x), self.std ** 2)


#: x+ = N x + e with N = [[0, 2], [0, 0]] nilpotent (B = 0: the backup's gain is 0) and
#: |e_j| <= w. In the 2-norm (P = I) one step doubles x = (0, r); two steps forget x.
N = np.array([[0.0, 2.0], [0.0, 0.0]])
W, BETA = 0.05, 2.0


def nilpotent(std: float = W / BETA):
    prior = sm.LinearModel(N, np.zeros((2, 1)))
    backup = sm.LQRBackup(N, np.zeros((2, 1)), np.eye(2), [[1.0]], [-1.0], [1.0])
    assert np.all(backup.gain == 0.0)
    return prior, Band(2, 1, std), backup


def test_two_steps_forget_the_state_where_one_step_certifies_nothing() -> None:
    """Without constraints the 2-step tube from any box is ``N e_0 + e_1``: the box with
    half-widths (2 w + w, w), whose 2-norm reach is exactly ``w sqrt(10)``. So V(c) is
    2-step recurrent iff ``c >= 10 w^2``, for any box, and no level is positive invariant
    (``x = (0, r)`` maps to ``(2 r, 0)``)."""
    prior, model, backup = nilpotent()
    zeros = sm.LipschitzConstants.zeros(2)
    threshold = 10 * W ** 2
    for k in (2, 3):
        above = certify_recurrent_set(prior, model, backup, BETA, zeros, k, lyapunov=np.eye(2),
                                      max_level=1.01 * threshold, points_per_dim=5)
        assert above.level == pytest.approx(1.01 * threshold) and above.steps == k
        assert above.blocking_point is None
        below = certify_recurrent_set(prior, model, backup, BETA, zeros, k, lyapunov=np.eye(2),
                                      max_level=0.99 * threshold, points_per_dim=5,
                                      max_cells=2000)
        assert below.level == 0.0
    one = certify_recurrent_set(prior, model, backup, BETA, zeros, 1, lyapunov=np.eye(2),
                                max_level=1.0, max_cells=5000)
    assert one.level == 0.0
    assert sm.certify_safe_set(prior, model, backup, BETA, 2.0, lyapunov=np.eye(2),
                               max_level=1.0, max_cells=5000).level == 0.0


def test_the_intermediate_state_constraints_cap_the_level_by_hand() -> None:
    """With ``|x_1| <= b`` checked at step 1: ``x_1 = (2 x_0[1] + e, e)``, so V(c) (a disk of
    radius s) passes iff ``2 s + w <= b``: ``c* = ((b - w) / 2)^2``, below ``c_max = b^2``."""
    prior, model, backup = nilpotent()
    b = 1.0
    X = sm.Polytope(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([b, b]), bounded=False)
    truth = ((b - W) / 2) ** 2
    levels = []
    for budget in (500, 20_000):
        cert = certify_recurrent_set(prior, model, backup, BETA, sm.LipschitzConstants.zeros(2),
                                     2, lyapunov=np.eye(2), state_constraints=X,
                                     max_cells=budget)
        assert cert.c_max == pytest.approx(b ** 2)
        assert cert.level <= truth                      # sound, however coarse
        levels.append(cert.level)
    assert levels[-1] >= 0.98 * truth
    assert abs(abs(cert.blocking_point[1]) - (b - W) / 2) < 0.02
    # One step certifies nothing: x = (0, r) maps to (2 r, 0), outside V(r^2).
    assert certify_recurrent_set(prior, model, backup, BETA, sm.LipschitzConstants.zeros(2),
                                 1, lyapunov=np.eye(2), state_constraints=X,
                                 max_cells=2000).level == 0.0


def test_the_tube_from_a_point_adds_the_band_each_step() -> None:
    prior, model, backup = nilpotent()
    spreads, straddles = tube_from_point(prior, model, backup, BETA,
                                         sm.LipschitzConstants.zeros(2), [0.3, 0.2], 3,
                                         lyapunov=np.eye(2))
    # step 1: the box (w, w); then (3 w, w) for ever (N^2 = 0)
    assert spreads == pytest.approx([W * np.sqrt(2), W * np.sqrt(10), W * np.sqrt(10)])
    assert not straddles.any()


def test_a_straddled_saturation_bound_stops_the_tube() -> None:
    """A scalar saturated backup: a tube whose step-1 box is centred where ``K x`` meets a
    bound cannot be propagated; one well inside the linear range can."""
    prior = sm.LinearModel([[1.2]], [[1.0]])
    backup = sm.LQRBackup([[1.2]], [[1.0]], [[1.0]], [[1.0]], [-0.5], [0.5])
    edge = 0.5 / abs(float(backup.gain[0, 0]))
    _, straddles = tube_from_point(prior, Band(1, 1, 0.01), backup, 2.0,
                                   sm.LipschitzConstants.zeros(1), [(edge + 0.5) / 1.2], 2)
    assert straddles.tolist() == [False, True]
    _, straddles = tube_from_point(prior, Band(1, 1, 0.01), backup, 2.0,
                                   sm.LipschitzConstants.zeros(1), [0.5 * edge], 2)
    assert straddles.tolist() == [False, False]


def test_bad_input_is_named() -> None:
    prior, model, backup = nilpotent()
    zeros = sm.LipschitzConstants.zeros(2)
    with pytest.raises(ParameterError, match="steps"):
        certify_recurrent_set(prior, model, backup, BETA, zeros, 0, max_level=1.0)
    with pytest.raises(ParameterError, match="steps"):
        certify_recurrent_set(prior, model, backup, BETA, zeros, 1.5, max_level=1.0)
    with pytest.raises(ParameterError, match="max_level"):
        certify_recurrent_set(prior, model, backup, BETA, zeros, 2)
    with pytest.raises(ParameterError, match="beta"):
        certify_recurrent_set(prior, model, backup, 0.0, zeros, 2, max_level=1.0)
    with pytest.raises(DimensionError, match="state_constraints"):
        certify_recurrent_set(prior, model, backup, BETA, zeros, 2, max_level=1.0,
                              state_constraints=sm.Polytope(np.array([[1.0], [-1.0]]),
                                                            np.ones(2)))
    pendulum = sm.InvertedPendulum()
    with pytest.raises(DimensionError, match="backup"):
        certify_recurrent_set(pendulum.prior(), Band(2, 1, 0.1),
                              sm.LQRBackup([[1.2]], [[1.0]], [[1.0]], [[1.0]], [-1.0], [1.0]),
                              BETA, zeros, 2, max_level=1.0)


class BandPlant:
    """A true plant inside the band: ``x+ = A x + B u + w tanh(50 x) * sign_pattern``, a
    residual that pushes outward with nearly the full band ``w`` (the worst case)."""

    def __init__(self, A, B, w: float) -> None:
        self.A, self.B, self.w = np.asarray(A, float), np.asarray(B, float), w

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return x @ self.A.T + u @ self.B.T + self.w * np.tanh(50.0 * x)


def monte_carlo(plant: BandPlant, backup: sm.LQRBackup, cert, X: sm.Polytope, k: int,
                n_steps: int = 60, n_samples: int = 4000) -> tuple[float, float]:
    """From seeded samples of V(level) (interior and boundary), the largest ``v / level``
    at the steps ``k, 2k, ...`` and the largest excess over X at any step."""
    rng = np.random.default_rng(3)
    ellipsoid = cert.ellipsoid
    x = np.vstack([ellipsoid.sample_interior(n_samples // 2, rng),
                   ellipsoid.sample_boundary(n_samples // 2, rng)])
    worst_v, worst_x = 0.0, -np.inf
    P = cert.lyapunov
    for t in range(1, n_steps + 1):
        x = plant.step(x, backup(x))
        worst_x = max(worst_x, float(np.max(x @ X.H.T - X.h)))
        if t % k == 0:
            worst_v = max(worst_v, float(np.max(np.einsum("ij,jk,ik->i", x, P, x))
                                         / cert.level))
    return worst_v, worst_x


def test_trajectories_from_the_certified_set_stay_in_x_and_return_every_k_steps() -> None:
    """Seeded Monte-Carlo on a true plant that meets the premises (its residual lies in
    the band, the constants are exact): from V(c) it never leaves X and is back in V(c)
    at every multiple of k; with the worst-case residual it comes close to both."""
    prior, model, backup = nilpotent()
    X = sm.Polytope(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([1.0, 1.0]), bounded=False)
    cert = certify_recurrent_set(prior, model, backup, BETA, sm.LipschitzConstants.zeros(2),
                                 2, lyapunov=np.eye(2), state_constraints=X, max_cells=4000)
    assert cert.level > 0.2
    worst_v, worst_x = monte_carlo(BandPlant(N, np.zeros((2, 1)), W), backup, cert, X, 2)
    assert worst_v <= 1.0 and worst_x <= 0.0
    assert worst_x > -0.05          # the sampled worst case nearly reaches the constraint


def test_a_saturated_scalar_backup_is_certified_soundly() -> None:
    """x+ = 1.2 x + sat(K x) + e: the k-step set holds on the true plant (Monte-Carlo) and
    never exceeds the largest invariant interval (B u_max - w) / (A - 1) by hand."""
    A, B, u_max, w = 1.2, 1.0, 0.5, 0.05
    prior = sm.LinearModel([[A]], [[B]])
    backup = sm.LQRBackup([[A]], [[B]], [[1.0]], [[1.0]], [-u_max], [u_max])
    p = float(backup.cost_to_go[0, 0])
    X = sm.Polytope(np.array([[1.0], [-1.0]]), np.array([3.0, 3.0]))
    plant = BandPlant([[A]], [[B]], w)
    for k in (1, 2, 3):
        cert = certify_recurrent_set(prior, Band(1, 1, w / BETA), backup, BETA,
                                     sm.LipschitzConstants.zeros(1), k, state_constraints=X,
                                     max_cells=3000)
        assert 0 < np.sqrt(cert.level / p) <= (B * u_max - w) / (A - 1.0)
        worst_v, worst_x = monte_carlo(plant, backup, cert, X, k, n_samples=400)
        assert worst_v <= 1.0 and worst_x <= 0.0, (k, worst_v, worst_x)
