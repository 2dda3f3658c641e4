"""dilumen.fit — σa, σs and g per channel from a measurement and its clear-water reference.

``fit.problem`` is the measurement model, ``fit.lsq`` the optimistix least squares with
its Laplace approximation, ``fit.mcmc`` the emcee posterior, ``fit.diagnostics`` what
says when the answer should not be trusted, ``fit.result`` the fit.json of DESIGN.md.
Depends on ``model`` only; the Monte Carlo check of multiple scattering is passed in
by the caller (the CLI), so that this stage does not import ``data_synthetic``.
"""

from .lsq import LsqResult, fit_least_squares, initial_guess
from .problem import FitProblem, build_problem, to_physical, to_theta

__all__ = ["FitProblem", "build_problem", "to_physical", "to_theta", "LsqResult", "fit_least_squares",
           "initial_guess"]
