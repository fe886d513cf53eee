"""Solvers that turn a CasADi NLP into a solution.

A leaf package: it never imports ``safempc`` or ``models``.
"""

from .ipopt import IpoptOptions, IpoptSolver
from .problem import NLPProblem, NLPSolver, SolveResult, SolverInputError

__all__ = ["IpoptOptions", "IpoptSolver", "NLPProblem", "NLPSolver", "SolveResult",
           "SolverInputError"]
