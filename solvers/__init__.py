"""Solvers that turn a CasADi NLP into a solution.

A leaf package: it never imports ``safempc`` or ``models``.
"""

from .backends import BACKENDS, SolverOptions, SolverSpec, backend_name, make_solver, \
    solver_options
from .ipopt import IpoptOptions, IpoptSolver
from .problem import NLPProblem, NLPSolver, SolveResult, SolverInputError
from .sqp import SQPOptions, SQPSolver

__all__ = ["BACKENDS", "IpoptOptions", "IpoptSolver", "NLPProblem", "NLPSolver", "SQPOptions",
           "SQPSolver", "SolveResult", "SolverInputError", "SolverOptions", "SolverSpec",
           "backend_name", "make_solver", "solver_options"]
