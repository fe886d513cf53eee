"""Experiment configurations: frozen dataclasses, overridable from TOML and ``key=value``.

Every experiment has a frozen dataclass whose defaults are the numbers of the full
experiment. :func:`resolve` layers, in this order: the defaults, the experiment's
``--quick`` overrides, a TOML file, then ``key=value`` overrides from the command line.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, TypeVar

import numpy as np

import safempc as sm
from safempc.models.gp import LENGTHSCALE_FLOOR
from safempc.models.noise import NoiseBound, gaussian_noise_bound

__all__ = ["CONSTANTS", "CommonConfig", "ConfigError", "resolve", "parse_assignment",
           "parse_value", "field_kind", "to_dict", "from_dict", "to_toml", "LEGACY_DEFAULTS"]

#: Fields added after runs were first recorded, with the value that reproduces those
#: runs: a run directory whose ``config.toml`` lacks one resumes with this value, not the
#: new default (``experiments.registry.load_config``).
LEGACY_DEFAULTS: dict[str, Any] = {"lengthscale_floor": 0.0, "noise_probability": 0.0,
                                   "tube": "ellipsoid", "constants": "sampled",
                                   "gain_design": False, "accept_feasible_iterates": False,
                                   "safe_set_scale": 1.0, "terminal_invariance_steps": 0,
                                   "terminal_invariance_margin": 0.0}

C = TypeVar("C", bound="CommonConfig")

#: Where a SafeMPC tube takes its remainder constants from (``CommonConfig.constants``).
CONSTANTS = ("sampled", "guaranteed")


class ConfigError(ValueError):
    """An unknown key or a value of the wrong type in an experiment configuration."""


@dataclass(frozen=True)
class CommonConfig:
    """Settings every experiment shares.

    Parameters
    ----------
    horizons : tuple of int
        Safety horizons T; every T is run for every seed.
    seeds : tuple of int
        Seeds; each seed has its own hyperparameters, initial data and noise.
    beta : float, default 2.0
        Confidence scaling of the GP.
    max_points : int, default 150
        GP training points kept (maximum-variance selection beyond).
    n_initial : int, default 25
        Transitions gathered under the backup before learning starts.
    initial_excitation : float, default 0.3
        The backup's inputs of those transitions are dithered uniformly by this fraction
        of the input bound. With 0 (the pure backup), ``u = K x`` exactly, the GP's linear
        kernel cannot separate the input's effect from the state's, its std keeps the
        prior slope along ``u``, and no pendulum tube with T = 5 fits the safe set.
    n_hyper : int, default 200
        Random transitions of the region for the one-off hyperparameter fit.
    hyper_iterations : int, default 100
        Optimiser iterations of that fit.
    lipschitz_samples : int, default 500
        Samples of the Lipschitz estimate (``GPResidualModel.estimate_lipschitz``).
    lipschitz_safety_factor : float, default 2.0
    lipschitz_metric : {"euclidean", "kernel"}, default "euclidean"
        The norm the Lipschitz constants are stated and estimated in: Euclidean (as in the
        method's source) or the GP's kernel metric (``GPResidualModel.kernel_metric``),
        in which inputs with long lengthscales, e.g. the input amplified by the
        feedback gain, widen the tube far less.
    kernel : str, default "matern52"
        Stationary kernel (with a linear kernel added).
    solver_max_iter : int, default 100
        Ipopt's iteration cap per solve.
    solver_max_cpu_time : float, default inf
        Ipopt's CPU-time cap per solve, in seconds; ``inf`` (TOML ``inf``) is none. A solve
        that reaches a CPU cap ends where the machine's load put it, so a finite cap makes
        the numbers depend on that load: the experiments default to none, so the same
        config and seed give the same numbers. The controller's own default is a 1 s cap,
        for real-time use.
    tube : {"ellipsoid", "zonotope"}, default "ellipsoid"
        The SafeMPC tube (``SafeMPCConfig.tube``).
    constants : {"sampled", "guaranteed"}, default "guaranteed"
        The remainder constants of the tube: the GP's guaranteed, data-dependent
        constants (``safempc.GuaranteedResidual``), recomputed from the data at every
        solve, or the sampled Lipschitz estimate of the setup (``lipschitz_*`` above; an
        estimate, not a bound, as in the method's source).
    lengthscale_floor : float, default ``safempc.models.gp.LENGTHSCALE_FLOOR``
        The hyperparameter fit constrains each lengthscale to at least this multiple of
        the fit data's spacing (``SetupRecipe.lengthscale_floor``; 0: unconstrained).
    noise_probability : float, default 0.0
        With p > 0 the SafeMPC tubes bound the plant's process noise by a set that holds
        all of a unit's noise draws (an episode's, or a unit's, steps) with
        probability p (:meth:`noise_bound`; 0.99 is the stated choice): the zonotope by
        a box, the ellipsoid by an ellipsoid (:meth:`noise_fields`); 0: the tube ignores
        the noise. Off by default for now: with p = 0.99 the pendulum (seed 0)
        finds no plan from the origin at T = 3 or 5, and the cart-pole's safe set is not
        invariant under the backup with that noise box (sampled states leave X), so the
        noise-robust premise does not hold there yet.
    accept_feasible_iterates : bool, default True
        Controllers use the iterate of a solve that did not converge when it passes the
        exact re-check (``MPCConfig.accept_feasible_iterates``); runs recorded before the
        field existed resume with False.
    """

    horizons: tuple[int, ...] = (1, 2, 3, 4, 5)
    seeds: tuple[int, ...] = (0,)
    beta: float = 2.0
    max_points: int = 150
    n_initial: int = 25
    initial_excitation: float = 0.3
    n_hyper: int = 200
    hyper_iterations: int = 100
    lipschitz_samples: int = 500
    lipschitz_safety_factor: float = 2.0
    lipschitz_metric: str = "euclidean"
    kernel: str = "matern52"
    solver_max_iter: int = 100
    solver_max_cpu_time: float = math.inf
    tube: str = "ellipsoid"
    constants: str = "guaranteed"
    lengthscale_floor: float = LENGTHSCALE_FLOOR
    noise_probability: float = 0.0
    accept_feasible_iterates: bool = True

    def __post_init__(self) -> None:
        for name, value in to_dict(self).items():
            kind = field_kind(type(self), name)
            object.__setattr__(self, name, _coerce(name, value, kind))
        if not self.horizons or min(self.horizons) < 1:
            raise ConfigError(f"horizons must be positive integers, got {self.horizons}")
        if not self.seeds:
            raise ConfigError("seeds must not be empty")
        for name in ("max_points", "n_initial", "n_hyper", "hyper_iterations",
                     "lipschitz_samples", "solver_max_iter"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.beta > 0 or self.lipschitz_safety_factor < 1:
            raise ConfigError("beta must be > 0 and lipschitz_safety_factor >= 1")
        if self.lipschitz_metric not in sm.LIPSCHITZ_METRICS:
            raise ConfigError(f"lipschitz_metric must be one of {sm.LIPSCHITZ_METRICS}, "
                              f"got {self.lipschitz_metric!r}")
        if self.tube not in sm.TUBES:
            raise ConfigError(f"tube must be one of {sm.TUBES}, got {self.tube!r}")
        if self.constants not in CONSTANTS:
            raise ConfigError(f"constants must be one of {CONSTANTS}, got {self.constants!r}")
        if self.lengthscale_floor < 0:
            raise ConfigError(f"lengthscale_floor must be >= 0, got {self.lengthscale_floor}")
        if not 0.0 <= self.noise_probability < 1.0:
            raise ConfigError("noise_probability must lie in [0, 1) (0: no noise in the "
                              f"tube), got {self.noise_probability}")
        if not self.solver_max_cpu_time > 0:
            raise ConfigError("solver_max_cpu_time must be > 0 (inf for no cap), "
                              f"got {self.solver_max_cpu_time}")

    def noise_bound(self, plant: Any, steps: int) -> NoiseBound | None:
        """The tube's bound of ``plant``'s noise over ``steps`` draws, or None.

        :func:`safempc.models.noise.gaussian_noise_bound` of ``plant.noise_std`` at
        ``noise_probability``; None if that is 0 or the plant has no noise.
        """
        std = np.asarray(plant.noise_std, dtype=float)
        if self.noise_probability == 0.0 or not np.any(std > 0):
            return None
        return gaussian_noise_bound(std, self.noise_probability, steps)

    def noise_fields(self, bound: NoiseBound | None) -> dict[str, Any]:
        """The ``SafeMPCConfig`` noise field of the config's ``tube`` for ``bound`` (an
        experiment's :meth:`noise_bound`): ``NoiseBound.for_tube``, the box for a
        zonotope, the ellipsoid for an ellipsoid; nothing without a bound."""
        return {} if bound is None else bound.for_tube(self.tube)

    def solver_options(self) -> sm.IpoptOptions:
        """The Ipopt options of every controller of the experiment."""
        return sm.IpoptOptions(max_iter=self.solver_max_iter,
                               max_cpu_time=self.solver_max_cpu_time)

    def controller_settings(self) -> dict[str, Any]:
        """The ``MPCConfig`` fields every controller of the experiment shares: the solver
        (:meth:`solver_options`) and ``accept_feasible_iterates``."""
        return {"solver": self.solver_options(),
                "accept_feasible_iterates": self.accept_feasible_iterates}


def to_dict(config: Any) -> dict[str, Any]:
    """The fields of ``config`` as a plain dict (tuples stay tuples)."""
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}


def from_dict(cls: type[C], values: Mapping[str, Any]) -> C:
    """Build ``cls`` from a mapping, rejecting unknown keys."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} key(s) {unknown}; known: {sorted(names)}")
    return cls(**dict(values))


def parse_assignment(text: str) -> tuple[str, str]:
    """Split ``key=value``."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"expected key=value, got {text!r}")
    return key.strip(), value.strip()


def resolve(cls: type[C], quick: Mapping[str, Any] | None = None,
            toml_path: str | Path | None = None,
            assignments: Iterable[tuple[str, str]] = ()) -> C:
    """Defaults, then ``quick``, then the TOML file, then the string assignments.

    Parameters
    ----------
    cls : type
        The experiment's configuration dataclass.
    quick : mapping, optional
        The ``--quick`` overrides.
    toml_path : path, optional
        A TOML file with top-level ``key = value`` pairs.
    assignments : iterable of (str, str)
        ``key=value`` overrides; lists as ``1,2,3`` or ``[1, 2, 3]``.
    """
    values: dict[str, Any] = dict(quick or {})
    if toml_path is not None:
        with open(toml_path, "rb") as handle:
            values.update(tomllib.load(handle))
    for key, text in assignments:
        kind = field_kind(cls, key)
        values[key] = parse_value(key, text, kind)
    return from_dict(cls, values)


def to_toml(config: Any) -> str:
    """The configuration as TOML that :func:`resolve` reads back to an equal object."""
    lines = [f"# {type(config).__name__}"]
    for name, value in to_dict(config).items():
        lines.append(f"{name} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        if math.isnan(value):
            raise ConfigError(f"cannot write {value} to TOML")
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int):
        return str(value)
    return json.dumps(str(value))


def field_kind(cls: type, name: str) -> tuple[type, type | None]:
    """``(container, element)`` type of a field from its default value."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            default = f.default
            if isinstance(default, tuple):
                element = type(default[0]) if default else float
                return tuple, element
            return type(default), None
    raise ConfigError(f"unknown {cls.__name__} key {name!r}; known: "
                      f"{sorted(f.name for f in dataclasses.fields(cls))}")


def parse_value(name: str, text: str, kind: tuple[type, type | None]) -> Any:
    container, element = kind
    if container is tuple:
        body = text.strip()
        if body.startswith("[") and body.endswith("]"):
            body = body[1:-1]
        items = [item.strip() for item in body.split(",") if item.strip()]
        return tuple(_scalar(name, item, element or float) for item in items)
    return _scalar(name, text, container)


def _scalar(name: str, text: str, kind: type) -> Any:
    try:
        if kind is bool:
            if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(text)
            return text.lower() in ("true", "1", "yes")
        if kind is int:
            return int(text)
        if kind is float:
            return float(text)
        return text.strip().strip('"').strip("'")
    except ValueError as error:
        raise ConfigError(f"{name}: cannot read {text!r} as {kind.__name__}") from error


def _coerce(name: str, value: Any, kind: tuple[type, type | None]) -> Any:
    container, element = kind
    if container is tuple:
        if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
            value = (value,)
        return tuple(_coerce_scalar(name, v, element or float) for v in value)
    return _coerce_scalar(name, value, container)


def _coerce_scalar(name: str, value: Any, kind: type) -> Any:
    if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return int(value)
    if kind is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, kind):
        return value
    raise ConfigError(f"{name} must be {kind.__name__}, got {value!r}")
