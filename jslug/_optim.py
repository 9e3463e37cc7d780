"""The optimisers jslug fits with, behind one door: jaxopt today, a successor later.

``holdup`` fits the 1D model by least squares (:func:`least_squares`, Levenberg-Marquardt
written here for a few parameters) and ``gradients`` fits scene parameters through the SPH
solver (:func:`minimize`, jaxopt's L-BFGS). jaxopt still works but warns on import that it is no
longer maintained; that one warning is filtered here so that it never reaches a user, and
a successor optimiser replaces jaxopt in this module alone.
"""
from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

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


def spd_solve(A, b):
    """x with A x = b for a small symmetric positive definite (n, n) A (n static) and b (n,) or
    (n, k) (k right-hand sides at once): a Cholesky factorisation A = L L^T unrolled in jnp,
    then the two triangular solves. No LAPACK call
    (under ``vmap`` on two cores LAPACK kernels can deadlock; see :mod:`jslug.pressure`). A
    pivot that round-off leaves at or below zero is floored at the dtype's tiny."""
    n = A.shape[0]
    L = {}
    for j in range(n):
        L[j, j] = jnp.sqrt(jnp.maximum(A[j, j] - sum(L[j, k] ** 2 for k in range(j)), jnp.finfo(A.dtype).tiny))
        for i in range(j + 1, n):
            L[i, j] = (A[i, j] - sum(L[i, k] * L[j, k] for k in range(j))) / L[j, j]
    y = {}
    for i in range(n):
        y[i] = (b[i] - sum(L[i, k] * y[k] for k in range(i))) / L[i, i]
    z = {}
    for i in reversed(range(n)):
        z[i] = (y[i] - sum(L[k, i] * z[k] for k in range(i + 1, n))) / L[i, i]
    return jnp.stack([z[i] for i in range(n)])


def least_squares(residual, x0, *, maxiter: int, tol: float, gtol: float, xtol: float) -> Solution:
    """Minimum of 0.5 |residual(x)|^2 from ``x0`` by Levenberg-Marquardt (Madsen and Nielsen,
    "Introduction to Optimization and Data Fitting", Algorithm 6.18: the algorithm jaxopt's
    ``LevenbergMarquardt`` implements), for a few parameters.

    Pure and traceable: call it under ``jit`` or ``vmap``. Written here rather than taken from
    jaxopt, whose solver compiled in 22 s for a three-parameter fit of the (B2) model (it
    applies J^T J by a vjp of a jvp inside a CG loop, and evaluates the residual both ways of
    each accept-or-reject branch): here each iteration evaluates the residual and its
    Jacobian once, by n forward-mode passes in one batched evaluation, and solves the n x n
    damped normal equations by a Cholesky factorisation written out in jnp (no LAPACK call,
    which under ``vmap`` on two cores can deadlock; see :mod:`jslug.pressure`).

    Args:
        residual: ``residual(x) -> (m,)`` array.
        x0: start, (n,) array (n small: the factorisation is unrolled).
        maxiter: most iterations.
        tol, gtol: stop when the gradient J^T r has an l2 norm at most max(tol, gtol).
        xtol: or when a step h has |h| <= xtol (|x| + xtol).
    Returns:
        :class:`Solution` with ``error`` the gradient norm at ``x``.
    """
    x0 = jnp.asarray(x0)
    n = x0.shape[0]
    eye = jnp.eye(n, dtype=x0.dtype)
    gstop = max(float(tol), float(gtol))

    def value_and_jacobian(x):
        # residual and Jacobian (m, n) together: n jvps of one batched evaluation
        return jax.vmap(lambda e: jax.jvp(residual, (x,), (e,)), out_axes=(None, 1))(eye)

    r0, J0 = value_and_jacobian(x0)
    A0 = J0.T @ J0
    g0 = J0.T @ r0
    mu0 = 1e-6 * jnp.max(jnp.diag(A0))
    # (k, x, r, J, gradient, damping mu, its growth nu, step too small)
    init = (jnp.asarray(0), x0, r0, J0, g0, mu0, jnp.asarray(2.0, x0.dtype), jnp.asarray(False))

    def cond(c):
        k, x, _, _, g, _, _, small = c
        return (k < maxiter) & (jnp.sqrt(jnp.sum(g * g)) > gstop) & ~small

    def body(c):
        k, x, r, J, g, mu, nu, _ = c
        A = J.T @ J
        h = spd_solve(A + mu * eye, -g)
        small = jnp.sqrt(jnp.sum(h * h)) <= xtol * (jnp.sqrt(jnp.sum(x * x)) + xtol)
        x_new = x + h
        r_new, J_new = value_and_jacobian(x_new)
        predicted = 0.5 * jnp.dot(h, mu * h - g)
        gain = (0.5 * jnp.sum(r * r) - 0.5 * jnp.sum(r_new * r_new)) / predicted
        ok = (gain > 0) & ~small
        pick = lambda a, b: jnp.where(ok, a, b)
        mu_new = pick(mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3), mu * nu)
        nu_new = pick(jnp.asarray(2.0, x.dtype), 2.0 * nu)
        return (k + 1, pick(x_new, x), pick(r_new, r), pick(J_new, J), pick(J_new.T @ r_new, g), mu_new, nu_new,
                small)

    k, x, r, _, g, _, _, _ = jax.lax.while_loop(cond, body, init)
    return Solution(x, 0.5 * jnp.sum(r * r), k, jnp.sqrt(jnp.sum(g * g)))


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
