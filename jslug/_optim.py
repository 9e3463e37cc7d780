"""The optimisers jslug fits with, behind one door: jaxopt today, a successor later.

``holdup`` fits the 1D model by least squares (:func:`least_squares`, jaxopt's
Levenberg-Marquardt) and ``gradients`` fits scene parameters through the SPH solver
(:func:`minimize`, jaxopt's L-BFGS). jaxopt still works but warns on import that it is no
longer maintained; that one warning is filtered here so that it never reaches a user, and
a successor optimiser replaces jaxopt in this module alone.
"""
from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import jax

# the start of jaxopt's import-time warning (a regular expression, matched case-insensitively)
_UNMAINTAINED = "jaxopt is no longer maintained"


class Solution(NamedTuple):
    """What an optimiser hands back.

    Attributes:
        x: the minimiser, the shape of the start.
        value: the solver's objective at ``x`` (jaxopt's ``state.value``).
        iterations: iterations taken (int array).
        error: the solver's stopping measure at ``x`` (a gradient norm).
    """
    x: Any
    value: Any
    iterations: Any
    error: Any


def _jaxopt():
    """The jaxopt module, imported without its "no longer maintained" DeprecationWarning."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_UNMAINTAINED, category=DeprecationWarning)
        import jaxopt
    return jaxopt


def least_squares(residual, x0, *, maxiter: int, tol: float, gtol: float, xtol: float) -> Solution:
    """Minimum of 0.5 |residual(x)|^2 from ``x0`` by Levenberg-Marquardt (jaxopt).

    Pure and traceable: call it under ``jit`` or ``vmap``.

    Args:
        residual: ``residual(x) -> (m,)`` array.
        x0: start, (n,) array.
        maxiter: most iterations.
        tol, gtol, xtol: jaxopt's stopping tolerances (loss, gradient, step).
    """
    solver = _jaxopt().LevenbergMarquardt(residual_fun=residual, maxiter=maxiter, tol=tol, gtol=gtol, xtol=xtol)
    x, state = solver.run(x0)
    return Solution(x, state.value, state.iter_num, state.error)


def minimize(fun, x0, *, maxiter: int, tol: float) -> Solution:
    """Minimum of the scalar ``fun(x)`` from ``x0`` by L-BFGS (jaxopt), as one compiled program.

    The whole run is jitted: outside ``jit`` every jaxopt iteration would trace ``fun``
    (for ``gradients``, the SPH gradient) again.

    Args:
        fun: ``fun(x) -> ()`` array, differentiable.
        x0: start, (n,) array.
        maxiter: most iterations.
        tol: tolerance on the gradient norm.
    """
    solver = _jaxopt().LBFGS(fun=fun, maxiter=maxiter, tol=tol)
    x, state = jax.jit(solver.run)(x0)
    return Solution(x, state.value, state.iter_num, state.error)
