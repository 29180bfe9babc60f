"""ROS-free SOOC engine: system, moment propagation, problem, transcription + solver, Monte Carlo.

Imports casadi and numpy only.
"""
from .covariance import n_vech, unvech, vech
from .errors import CompileError, EvaluationError, InvalidProblem, SoocError, SolveError
from .integrate import COVARIANCE_STEPS
from .montecarlo import MonteCarloResult, monte_carlo, simulate
from .moments import PROPAGATIONS, moment_rhs
from .plan import Plan
from .problem import PathConstraint, Problem, TerminalConstraint, expected_quadratic, soften_terminal
from .system import StochasticSystem
from .transcription import Solver, solve

__all__ = [
    "StochasticSystem", "Problem", "TerminalConstraint", "PathConstraint", "expected_quadratic",
    "soften_terminal",
    "Solver", "solve", "Plan", "monte_carlo", "simulate", "MonteCarloResult", "moment_rhs",
    "PROPAGATIONS", "COVARIANCE_STEPS", "vech", "unvech", "n_vech",
    "SoocError", "CompileError", "SolveError", "EvaluationError", "InvalidProblem",
]
