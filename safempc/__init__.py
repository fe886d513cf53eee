"""safempc: safe learning-based model predictive control.

Users write ``import safempc as sm``; the common path needs nothing else: the plants and
priors, the GP residual model, the backup, the configuration, the controller, the
closed-loop simulator, and the geometry underneath.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from safempc import _checkout

_checkout.install(Path(__file__).resolve().parent)  # before the leaves are imported

from safempc.models.cartpole import CartPole, CartPoleParameters
from safempc.models.dynamics import LinearModel, NonlinearModel, PriorModel
from safempc.models.gp import (LIPSCHITZ_METRICS, GPHyperparameters, GPResidualModel,
                               residual_data)
from safempc.models.guaranteed_residual import GuaranteedResidual, GuaranteedTerms
from safempc.models.noise import NoiseBound, gaussian_noise_bound
from safempc.models.ode_plant import ODEPlant
from safempc.models.pendulum import InvertedPendulum, PendulumParameters
from safempc.models.plant import Plant
from safempc.models.residual import LipschitzConstants, ResidualModel
from safempc.models.transitions import policy_transitions, random_transitions
from safempc.backup import LQRBackup
from safempc.cautious import CautiousMPC, CautiousPredictor
from safempc.certificate import SafeSetCertificate, certify_safe_set, largest_level_inside
from safempc.certificate_kstep import certify_recurrent_set
from safempc.config import (TUBES, CautiousMPCConfig, MPCConfig, PerformanceTrajectory,
                            SafeMPCConfig, TrackingCost)
from safempc.controller import SafeMPC, TubeMPC, default_gain
from safempc.gains import GainDesign, design_tube_gains, tube_usage
from safempc.eigen_bounds import EIGENVALUE_BOUNDS, lambda_max_upper_bound
from safempc.ellipsoid import Ellipsoid
from safempc.exceptions import (
    DimensionError,
    NonFiniteError,
    NotFittedError,
    ParameterError,
    PlanningError,
    SafeMPCError,
)
from safempc.objectives import TrajectorySymbols
from safempc.plan import InputSource, Plan, StepInfo
from safempc.plotting import plot_polytope, plot_tube, zonotope_outline
from safempc.polytope import Polytope
from safempc.predictor import EllipsoidalPredictor
from safempc.recipe import LearnedSetup, SetupRecipe
from safempc.safety_filter import FilterInfo, FilterSource, SafetyFilter
from safempc.safe_set import (NoiseExitReport, SafeSetReport, largest_noise_robust_scale,
                              largest_verified_scale, noise_exit_shares, verify_safe_set)
from safempc.simulation import SimulationRecord, simulate
from safempc.terminal_invariance import TerminalInvariance
from safempc.tightening import TubeConstraints
from safempc.zonotope import Zonotope
from safempc.zonotope_predictor import ZonotopePredictor
from safempc.zonotope_tightening import ZonotopeTubeConstraints
from safempc.solvers import IpoptOptions, SQPOptions

try:
    __version__ = version("safempc")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = [
    "__version__",
    # plants, priors, residual model
    "Plant", "ODEPlant", "InvertedPendulum", "PendulumParameters", "CartPole",
    "CartPoleParameters",
    "PriorModel", "LinearModel", "NonlinearModel",
    "GPResidualModel", "GPHyperparameters", "residual_data", "LIPSCHITZ_METRICS",
    "random_transitions",
    "policy_transitions",
    "ResidualModel", "LipschitzConstants", "GuaranteedResidual", "GuaranteedTerms",
    "SetupRecipe", "LearnedSetup",
    # controllers
    "MPCConfig", "SafeMPCConfig", "CautiousMPCConfig", "TrackingCost", "PerformanceTrajectory",
    "TerminalInvariance", "TUBES",
    "TubeMPC", "SafeMPC", "CautiousMPC", "CautiousPredictor", "LQRBackup", "default_gain",
    "design_tube_gains", "GainDesign", "tube_usage",
    "IpoptOptions", "SQPOptions", "TrajectorySymbols",
    "Plan", "StepInfo", "InputSource",
    "SafetyFilter", "FilterInfo", "FilterSource",
    # simulation and safe sets
    "simulate", "SimulationRecord", "verify_safe_set", "SafeSetReport",
    "certify_safe_set", "SafeSetCertificate", "largest_level_inside", "certify_recurrent_set",
    "largest_verified_scale", "noise_exit_shares", "NoiseExitReport",
    "largest_noise_robust_scale", "gaussian_noise_bound", "NoiseBound",
    # geometry
    "Polytope", "Ellipsoid", "EllipsoidalPredictor", "TubeConstraints",
    "Zonotope", "ZonotopePredictor", "ZonotopeTubeConstraints",
    "lambda_max_upper_bound", "EIGENVALUE_BOUNDS", "plot_tube",
    "plot_polytope", "zonotope_outline",
    # errors
    "SafeMPCError", "DimensionError", "NonFiniteError", "ParameterError",
    "NotFittedError", "PlanningError",
]
