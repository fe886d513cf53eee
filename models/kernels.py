"""The kernels of the GP residual model: hyperparameters, and the same kernel in NumPy,
CasADi and GPyTorch (the last for fitting the hyperparameters by marginal likelihood).

Two stationary kernels with one lengthscale per input (ARD), each optionally summed with a
linear kernel:

- squared exponential ``"rbf"``: ``k(r) = s2 * exp(-r^2 / 2)``;
- Matern-5/2 ``"matern52"``: ``k(r) = s2 * (1 + sqrt5 r + 5/3 r^2) exp(-sqrt5 r)``;
- linear: ``k(a, b) = v * a^T b`` (no offset; as GPyTorch's ``LinearKernel``);

with ``r^2 = sum_d ((a_d - b_d) / l_d)^2``. The distance ``r`` is evaluated as
``sqrt(r^2 + DISTANCE_EPS)`` everywhere (NumPy and CasADi alike, so the two agree exactly):
without it, the derivative of ``sqrt`` at a training input is ``0 / 0``. The shift changes a
Matern kernel value by at most ``5/6 * s2 * DISTANCE_EPS``.

The closed-form gradient used by the fused CasADi export is
``d k(z, Z_i) / d z = w_i * (Z_i - z) / l^2`` (elementwise in the input dimensions) with the
weight ``w_i = k_i`` for the RBF kernel and ``w_i = 5/3 s2 (1 + sqrt5 r_i) exp(-sqrt5 r_i)``
for Matern-5/2 (no division by ``r``); the linear kernel adds ``v * Z_i``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Iterator, Literal, Optional

import casadi as ca
import gpytorch
import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from ._validation import as_array, as_vector
from .exceptions import DimensionError, ParameterError

__all__ = ["KernelName", "KERNELS", "DISTANCE_EPS", "GPHyperparameters", "kernel_matrix",
           "kernel_columns", "kernel_diagonal", "casadi_kernel_terms", "gpytorch_model",
           "learn_hyperparameters"]

KernelName = Literal["rbf", "matern52"]
KERNELS: tuple[str, ...] = ("rbf", "matern52")

#: Added to the squared scaled distance before every ``sqrt`` (keeps derivatives finite).
DISTANCE_EPS = 1e-16

_SQRT5 = float(np.sqrt(5.0))


@dataclass(frozen=True)
class GPHyperparameters:
    """Hyperparameters of the independent per-output GPs (one row per output).

    Variances are on the **standardised** target scale ``(y - target_mean) / target_scale``;
    in target units they are multiplied by ``target_scale**2``. Lengthscales are in the
    units of the (mapped) inputs. To state everything in physical units with a zero prior
    mean, pass ``target_mean = 0`` and ``target_scale = 1``.

    Parameters
    ----------
    lengthscales : array_like, shape (n_outputs, n_features)
        ARD lengthscales of the stationary kernel, > 0.
    signal_variance : array_like, shape (n_outputs,)
        Variance of the stationary kernel, > 0.
    noise_variance : array_like, shape (n_outputs,)
        Observation-noise variance, > 0 (and at least the model's noise lower bound).
    linear_variance : array_like, shape (n_outputs,), optional
        Variance of the linear kernel, >= 0; all zero (the default) without linear part.
    target_mean, target_scale : array_like, shape (n_outputs,), optional
        The target standardisation. ``None`` (the default) means: computed from the
        targets at ``fit`` (per output mean and standard deviation).
    """

    lengthscales: NDArray[np.float64]
    signal_variance: NDArray[np.float64]
    noise_variance: NDArray[np.float64]
    linear_variance: Optional[NDArray[np.float64]] = None
    target_mean: Optional[NDArray[np.float64]] = None
    target_scale: Optional[NDArray[np.float64]] = None

    def __post_init__(self) -> None:
        lengthscales = as_array(np.atleast_2d(np.asarray(self.lengthscales, dtype=float)),
                                "lengthscales", ndim=2)
        n_out = lengthscales.shape[0]
        fields = {"lengthscales": lengthscales}
        fields["signal_variance"] = as_vector(self.signal_variance, "signal_variance", n_out)
        fields["noise_variance"] = as_vector(self.noise_variance, "noise_variance", n_out)
        linear = np.zeros(n_out) if self.linear_variance is None else self.linear_variance
        fields["linear_variance"] = as_vector(linear, "linear_variance", n_out)
        for name in ("lengthscales", "signal_variance", "noise_variance"):
            if not np.all(fields[name] > 0):
                raise ParameterError(f"{name} must be positive, got {fields[name]}")
        if np.any(fields["linear_variance"] < 0):
            raise ParameterError("linear_variance must be non-negative")
        for name in ("target_mean", "target_scale"):
            value = getattr(self, name)
            fields[name] = None if value is None else as_vector(value, name, n_out)
        if fields["target_scale"] is not None and not np.all(fields["target_scale"] > 0):
            raise ParameterError("target_scale must be positive")
        for name, value in fields.items():
            if value is not None:
                value = np.array(value, dtype=np.float64)
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def n_outputs(self) -> int:
        """Number of outputs."""
        return int(self.lengthscales.shape[0])

    @property
    def n_features(self) -> int:
        """Width of the (mapped) kernel inputs."""
        return int(self.lengthscales.shape[1])

    @property
    def has_scaling(self) -> bool:
        """Whether the target standardisation is fixed (both fields given)."""
        return self.target_mean is not None and self.target_scale is not None

    def check(self, n_outputs: int, n_features: int, linear: bool,
              noise_lower_bound: float) -> None:
        """Raise unless these hyperparameters fit a model of the given structure."""
        if self.lengthscales.shape != (n_outputs, n_features):
            raise DimensionError(f"hyperparameters.lengthscales must have shape "
                                 f"({n_outputs}, {n_features}), got {self.lengthscales.shape}")
        if not linear and np.any(self.linear_variance != 0):
            raise ParameterError("hyperparameters.linear_variance must be zero when the "
                                 "model has no linear kernel (linear=False)")
        if np.any(self.noise_variance < noise_lower_bound):
            raise ParameterError(f"hyperparameters.noise_variance must be >= the noise lower "
                                 f"bound {noise_lower_bound:g}, got {self.noise_variance}")

    def output(self, j: int) -> tuple[NDArray[np.float64], float, float, float]:
        """``(lengthscales, signal_variance, linear_variance, noise_variance)`` of output j."""
        return (self.lengthscales[j], float(self.signal_variance[j]),
                float(self.linear_variance[j]), float(self.noise_variance[j]))


def _stationary(kind: str, r2: NDArray[np.float64],
                signal_variance: float | NDArray[np.float64]) -> NDArray[np.float64]:
    if kind == "rbf":
        return signal_variance * np.exp(-0.5 * r2)
    r = np.sqrt(r2 + DISTANCE_EPS)
    return signal_variance * (1.0 + _SQRT5 * r + 5.0 / 3.0 * r2) * np.exp(-_SQRT5 * r)


def kernel_matrix(kind: str, A: NDArray[np.float64], B: NDArray[np.float64],
                  lengthscales: ArrayLike, signal_variance: float,
                  linear_variance: float = 0.0) -> NDArray[np.float64]:
    """Kernel matrix between two sets of (mapped) inputs.

    Parameters
    ----------
    kind : {"rbf", "matern52"}
    A : ndarray, shape (N, d)
    B : ndarray, shape (M, d)
    lengthscales : array_like, shape (d,)
    signal_variance, linear_variance : float

    Returns
    -------
    ndarray, shape (N, M)
    """
    ls = np.asarray(lengthscales, dtype=np.float64)
    As, Bs = A / ls, B / ls
    r2 = (np.sum(As**2, axis=1)[:, None] + np.sum(Bs**2, axis=1)[None, :]
          - 2.0 * As @ Bs.T)
    # The expansion above loses accuracy for close points; recompute exactly where small.
    close = r2 < 1e-4
    if np.any(close):
        rows, cols = np.nonzero(close)
        r2[rows, cols] = np.sum((As[rows] - Bs[cols]) ** 2, axis=1)
    K = _stationary(kind, np.maximum(r2, 0.0), signal_variance)
    if linear_variance:
        K = K + linear_variance * (A @ B.T)
    return K


def kernel_columns(kind: str, inputs: NDArray[np.float64], point: NDArray[np.float64],
                   hyperparameters: "GPHyperparameters") -> NDArray[np.float64]:
    """``k_j(inputs_i, point)`` for every output ``j`` at once (exact differences).

    Parameters
    ----------
    kind : {"rbf", "matern52"}
    inputs : ndarray, shape (N, d)
    point : ndarray, shape (d,)
    hyperparameters : GPHyperparameters

    Returns
    -------
    ndarray, shape (n_outputs, N)
    """
    scaled = (inputs[None, :, :] - point[None, None, :]) / hyperparameters.lengthscales[:, None, :]
    r2 = np.sum(scaled**2, axis=2)
    K = _stationary(kind, r2, hyperparameters.signal_variance[:, None])
    return K + hyperparameters.linear_variance[:, None] * (inputs @ point)[None, :]


def kernel_diagonal(kind: str, A: NDArray[np.float64], signal_variance: float,
                    linear_variance: float = 0.0) -> NDArray[np.float64]:
    """``k(a, a)`` for every row of ``A``, shape (N,) (same ``DISTANCE_EPS`` as the rest)."""
    diag = np.full(A.shape[0], _stationary(kind, np.zeros(1), signal_variance)[0])
    if linear_variance:
        diag = diag + linear_variance * np.sum(A**2, axis=1)
    return diag


def casadi_kernel_terms(kind: str, z: ca.MX, inputs: ca.MX, lengthscales: ca.MX,
                        signal_variance: ca.MX) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX]:
    """The stationary kernel vector at ``z`` and the pieces of its closed-form gradient.

    Parameters
    ----------
    kind : {"rbf", "matern52"}
    z : MX, shape (d, 1)
        The (mapped) query input.
    inputs : MX, shape (d, m)
        Training inputs, one per column.
    lengthscales : MX, shape (d, 1)
    signal_variance : MX, shape (1, 1)

    Returns
    -------
    k : MX, shape (m, 1)
        ``k(z, Z_i)``.
    weight : MX, shape (m, 1)
        ``w_i`` with ``d k_i / d z = w_i * (Z_i - z) / l^2``.
    diff : MX, shape (d, m)
        ``Z_i - z`` per column.
    k_zz : MX, shape (1, 1)
        ``k(z, z)`` of the stationary part.
    """
    m = inputs.shape[1]
    diff = inputs - ca.repmat(z, 1, m)
    scaled = diff / ca.repmat(lengthscales, 1, m)
    r2 = ca.sum1(scaled * scaled).T
    if kind == "rbf":
        k = signal_variance * ca.exp(-0.5 * r2)
        return k, k, diff, signal_variance
    r = ca.sqrt(r2 + DISTANCE_EPS)
    decay = ca.exp(-_SQRT5 * r)
    k = signal_variance * (1.0 + _SQRT5 * r + 5.0 / 3.0 * r2) * decay
    weight = (5.0 / 3.0) * signal_variance * (1.0 + _SQRT5 * r) * decay
    r0 = float(np.sqrt(DISTANCE_EPS))
    k_zz = signal_variance * (1.0 + _SQRT5 * r0) * float(np.exp(-_SQRT5 * r0))
    return k, weight, diff, k_zz


# ------------------------------------------------------------ GPyTorch counterpart
_DTYPE = torch.float64


def gpytorch_model(inputs: NDArray[np.float64], targets: NDArray[np.float64], kernel: str,
                   linear: bool, noise_lower_bound: float,
                   values: Optional[tuple[NDArray[np.float64], float, float, float]] = None,
                   lengthscale_lower: Optional[NDArray[np.float64]] = None,
                   lengthscale_prior: Optional[tuple[NDArray[np.float64],
                                                     NDArray[np.float64]]] = None
                   ) -> tuple[gpytorch.models.ExactGP, gpytorch.likelihoods.GaussianLikelihood]:
    """A float64 GPyTorch exact GP of one output with this module's kernel structure.

    Parameters
    ----------
    inputs : ndarray, shape (N, d)
        Mapped training inputs.
    targets : ndarray, shape (N,)
        Standardised targets.
    kernel : {"rbf", "matern52"}
    linear : bool
    noise_lower_bound : float
    values : tuple, optional
        ``(lengthscales, signal_variance, linear_variance, noise_variance)`` to set; default
        a data-based initialisation for fitting.
    lengthscale_lower : ndarray, shape (d,), optional
        A GPyTorch ``GreaterThan`` constraint on the lengthscales (every fitted lengthscale
        stays above it); initial lengthscales are raised to at least twice the bound.
    lengthscale_prior : (ndarray, ndarray), optional
        ``(concentration, rate)``, shape (d,) each: a Gamma prior on each lengthscale, added
        to the marginal likelihood (a MAP fit).

    Returns
    -------
    model, likelihood
        In training mode.
    """
    x = torch.as_tensor(inputs, dtype=_DTYPE)
    y = torch.as_tensor(targets, dtype=_DTYPE)
    d = inputs.shape[1]
    options: dict = {}
    if lengthscale_lower is not None:
        lower = torch.as_tensor(np.asarray(lengthscale_lower, float).reshape(1, d),
                                dtype=_DTYPE)
        options["lengthscale_constraint"] = gpytorch.constraints.GreaterThan(lower)
    if lengthscale_prior is not None:
        concentration, rate = (torch.as_tensor(np.asarray(v, float).reshape(1, d),
                                               dtype=_DTYPE) for v in lengthscale_prior)
        options["lengthscale_prior"] = gpytorch.priors.GammaPrior(concentration, rate)
    base = (gpytorch.kernels.RBFKernel(ard_num_dims=d, **options) if kernel == "rbf"
            else gpytorch.kernels.MaternKernel(nu=2.5, ard_num_dims=d, **options))
    scaled = gpytorch.kernels.ScaleKernel(base)
    covar = scaled + gpytorch.kernels.LinearKernel() if linear else scaled
    if values is None:
        spread = np.std(inputs, axis=0)
        values = (np.where(spread > 0, spread, 1.0), 1.0,
                  0.1 / max(float(np.mean(np.sum(inputs**2, axis=1))), 1e-12),
                  max(1e-2, 10.0 * noise_lower_bound))
    lengthscales, signal, lin, noise = values
    if lengthscale_lower is not None:
        lengthscales = np.maximum(lengthscales, 2.0 * np.asarray(lengthscale_lower, float))
    bound = min(noise_lower_bound, 0.5 * noise)
    likelihood = gpytorch.likelihoods.GaussianLikelihood(
        noise_constraint=gpytorch.constraints.GreaterThan(bound)).to(_DTYPE)
    model = _ExactGP(x, y, likelihood, covar).to(_DTYPE)
    base.lengthscale = torch.tensor(np.array(lengthscales), dtype=_DTYPE).reshape(1, d)
    scaled.outputscale = torch.as_tensor(signal, dtype=_DTYPE)
    if linear:
        covar.kernels[1].variance = torch.as_tensor(max(lin, 1e-12), dtype=_DTYPE)
    likelihood.noise = torch.as_tensor([noise], dtype=_DTYPE)
    return model, likelihood


_SMALL = 1000
"""Up to this many points, fitting runs on one torch thread (~10x faster here at N = 30)."""


@contextlib.contextmanager
def _torch_threads(count: int) -> Iterator[None]:
    """Temporarily set torch's intra-op thread count (restored on exit)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


class _ExactGP(gpytorch.models.ExactGP):
    def __init__(self, x: torch.Tensor, y: torch.Tensor,
                 likelihood: gpytorch.likelihoods.GaussianLikelihood,
                 covar: gpytorch.kernels.Kernel):
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = covar

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                         self.covar_module(x))


def learn_hyperparameters(inputs: NDArray[np.float64], targets: NDArray[np.float64], kernel: str,
                  linear: bool, noise_lower_bound: float, optimizer: str, n_iterations: int,
                  learning_rate: float,
                  lengthscale_lower: Optional[NDArray[np.float64]] = None,
                  lengthscale_prior: Optional[tuple[NDArray[np.float64],
                                                    NDArray[np.float64]]] = None
                  ) -> tuple[NDArray[np.float64], float, float, float]:
    """Maximise GPyTorch's exact marginal likelihood of one output (deterministic).

    Parameters
    ----------
    inputs : ndarray, shape (N, d)
    targets : ndarray, shape (N,)
        Standardised targets.
    kernel, linear, noise_lower_bound
        As in :func:`gpytorch_model`.
    optimizer : {"adam", "lbfgs"}
    n_iterations : int
        Adam steps, or L-BFGS ``max_iter`` (strong Wolfe line search).
    learning_rate : float
    lengthscale_lower, lengthscale_prior : optional
        As in :func:`gpytorch_model` (a constraint, a MAP prior).

    Returns
    -------
    tuple
        ``(lengthscales (d,), signal_variance, linear_variance, noise_variance)``.
    """
    best: tuple[float, tuple] | None = None
    failures: list[str] = []
    spread = np.std(inputs, axis=0)
    lengthscales = np.where(spread > 0, spread, 1.0)
    linear_init = 0.1 / max(float(np.mean(np.sum(inputs**2, axis=1))), 1e-12)
    # The marginal likelihood of noise-dominated outputs has a second, over-fitting optimum
    # (short lengthscales, small noise) that a small initial noise runs into; start from a
    # few noise levels and keep the best optimum.
    for noise in NOISE_INITIALISATIONS:
        values = (lengthscales, 1.0, linear_init, max(noise, 10.0 * noise_lower_bound))
        model, likelihood = gpytorch_model(inputs, targets, kernel, linear,
                                           noise_lower_bound, values, lengthscale_lower,
                                           lengthscale_prior)
        try:
            final_loss = _maximise(model, likelihood, optimizer, n_iterations, learning_rate,
                                   inputs.shape[0])
        except (RuntimeError, ValueError) as error:  # NaN or not-PD covariance on the way
            failures.append(f"noise init {noise}: {error}")
            continue
        found = _read(model, likelihood, linear)
        if not (np.isfinite(final_loss) and all(np.all(np.isfinite(v)) for v in found)):
            failures.append(f"noise init {noise}: non-finite result")
        elif best is None or final_loss < best[0]:
            best = (final_loss, found)
    if best is None:
        raise ParameterError("every marginal-likelihood fit failed (try a smaller "
                             "learning_rate or optimizer='adam'): " + "; ".join(failures))
    return best[1]


#: Initial noise variances (standardised scale) of the restarts of
#: :func:`learn_hyperparameters`.
NOISE_INITIALISATIONS = (0.01, 0.1, 0.5)


def _maximise(model: "_ExactGP", likelihood: gpytorch.likelihoods.GaussianLikelihood,
              optimizer: str, n_iterations: int, learning_rate: float, n_points: int) -> float:
    """Run the optimiser on the negative exact marginal log likelihood; its final value."""
    model.train()
    likelihood.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
    x, y = model.train_inputs[0], model.train_targets

    def loss() -> torch.Tensor:
        return -mll(model(x), y)

    with _torch_threads(1 if n_points <= _SMALL else torch.get_num_threads()), \
            gpytorch.settings.max_cholesky_size(10**9), \
            gpytorch.settings.fast_computations(False, False, False):
        if optimizer == "adam":
            adam = torch.optim.Adam(model.parameters(), lr=learning_rate)
            for _ in range(n_iterations):
                adam.zero_grad()
                value = loss()
                value.backward()
                adam.step()
        else:
            lbfgs = torch.optim.LBFGS(model.parameters(), lr=learning_rate,
                                      max_iter=n_iterations, line_search_fn="strong_wolfe")

            def closure() -> torch.Tensor:
                lbfgs.zero_grad()
                value = loss()
                value.backward()
                return value

            lbfgs.step(closure)
        with torch.no_grad():
            return float(loss())


def _read(model: "_ExactGP", likelihood: gpytorch.likelihoods.GaussianLikelihood,
          linear: bool) -> tuple[NDArray[np.float64], float, float, float]:
    covar = model.covar_module
    scaled = covar.kernels[0] if linear else covar
    with torch.no_grad():
        lin = float(covar.kernels[1].variance) if linear else 0.0
        return (scaled.base_kernel.lengthscale.reshape(-1).numpy().copy(),
                float(scaled.outputscale), lin, float(likelihood.noise))
