"""The NLP backends by name: ``"ipopt"``, ``"sqp"`` and ``"rti"``, and the one factory.

A backend is chosen by a *spec*: one of the names in :data:`BACKENDS`, or an options
object, which also carries the settings:

- ``"ipopt"`` or an :class:`.IpoptOptions`: :class:`.IpoptSolver` (interior point, exact
  Hessian, warm-started with multipliers);
- ``"sqp"`` or an :class:`.SQPOptions` with ``real_time=False``: :class:`.SQPSolver`
  iterated to a KKT point (OSQP subproblems, merit line search);
- ``"rti"`` or an :class:`.SQPOptions` with ``real_time=True`` (the default when
  ``max_iter == 1``): the same solver doing Diehl's real-time iteration, at most
  ``max_iter`` full steps from the warm start; a solve succeeds when its point is feasible
  to ``constr_viol_tol``, converged or not. The preset takes one step with up to five
  second-order corrections and ``constr_viol_tol=1e-6``, the controller's default
  back-off (``margin_tolerance``): the tube constraints are tightened by 1e-6, so a point
  within 1e-6 of them still has exact margins >= 0, which the controller re-checks.

``"sqp"`` and ``"rti"`` are this package's :class:`.SQPSolver`, not CasADi's
``sqpmethod`` (with its OSQP plugin): on the tube MPC problem in closed loop the latter
took more iterations and more time per step and found fewer plans (the figures are in
the commit that chose it).

:func:`solver_options` turns a spec into its options object (a name into its preset,
:data:`PRESETS`), :func:`backend_name` an options object into its name, and
:func:`make_solver` builds the solver. Options are validated by their own dataclasses
when they are constructed.
"""

from __future__ import annotations

from typing import Union

from .ipopt import IpoptOptions, IpoptSolver
from .problem import NLPProblem, NLPSolver, SolverInputError
from .sqp import SQPOptions, SQPSolver

__all__ = ["BACKENDS", "PRESETS", "SolverOptions", "SolverSpec", "backend_name", "make_solver",
           "solver_options"]

#: The backend names, in the order of the module docstring.
BACKENDS: tuple[str, ...] = ("ipopt", "sqp", "rti")

#: The options object of a backend.
SolverOptions = Union[IpoptOptions, SQPOptions]

#: A backend name or an options object.
SolverSpec = Union[str, IpoptOptions, SQPOptions]

#: What each name stands for: the options' defaults; for "rti" one iteration with up to
#: five second-order corrections, feasible to the controller's back-off (module docstring).
PRESETS: dict[str, SolverOptions] = {
    "ipopt": IpoptOptions(), "sqp": SQPOptions(),
    "rti": SQPOptions(max_iter=1, corrections=5, constr_viol_tol=1e-6)}


def solver_options(spec: SolverSpec) -> SolverOptions:
    """The options object of a spec: a name gives its preset (:data:`PRESETS`), an options
    object is returned as it is.

    Parameters
    ----------
    spec : {"ipopt", "sqp", "rti"} or IpoptOptions or SQPOptions

    Returns
    -------
    IpoptOptions or SQPOptions
        For a name, its entry of :data:`PRESETS`: ``IpoptOptions()``, ``SQPOptions()``
        and ``SQPOptions(max_iter=1, corrections=5, constr_viol_tol=1e-6)`` (real-time
        mode on).

    Raises
    ------
    SolverInputError
        ``spec`` is another name or another type; the message names ``solver`` and lists
        the valid names.
    """
    if isinstance(spec, (IpoptOptions, SQPOptions)):
        return spec
    if isinstance(spec, str) and spec in BACKENDS:
        return PRESETS[spec]
    got = repr(spec) if isinstance(spec, str) else type(spec).__name__
    raise SolverInputError(f"solver must be one of {BACKENDS} or an IpoptOptions / "
                           f"SQPOptions, got {got}")


def backend_name(spec: SolverSpec) -> str:
    """The name in :data:`BACKENDS` of a spec (``"rti"`` for an :class:`.SQPOptions` in
    real-time mode).

    Raises
    ------
    SolverInputError
        As :func:`solver_options`.
    """
    options = solver_options(spec)
    if isinstance(options, IpoptOptions):
        return "ipopt"
    return "rti" if options.real_time else "sqp"


def make_solver(problem: NLPProblem, spec: SolverSpec) -> NLPSolver:
    """The solver of ``spec`` for ``problem``, built once (CasADi functions, OSQP
    workspace).

    Parameters
    ----------
    problem : NLPProblem
    spec : {"ipopt", "sqp", "rti"} or IpoptOptions or SQPOptions

    Returns
    -------
    IpoptSolver or SQPSolver

    Raises
    ------
    SolverInputError
        As :func:`solver_options`.
    """
    options = solver_options(spec)
    if isinstance(options, IpoptOptions):
        return IpoptSolver(problem, options)
    return SQPSolver(problem, options)
