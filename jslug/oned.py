"""1D slug models of Appendix B (Tijsseling et al.): closed forms and the ODE behind them.

Notation (Eq. B3): beta is the holdup coefficient (area of the liquid layer left
behind over the pipe area), x the distance travelled by the front (the paper's
L_pipe), L = L0 - beta / (1 - beta) x the slug length, u = dx/dt, and

    alpha = 2 (1 - beta) / (1 - beta / 2),
    f*    = (f / 2D) (1 - beta + beta^2 / 3) / (beta - beta^2 / 2).

The ODE (docs/theory.md, section 1; with beta = 0 it is the one of B1):

    (1 - beta/2) L du/dt = (1 - beta) P / rho + beta u^2
                           - (f / 2D) (1 - beta + beta^2 / 3) / (1 - beta) L u^2
                           - (1 - beta/2) L g sin(theta).

Gravity (our choice, see :func:`integrate`): the last term makes a slug at rest
on a slope accelerate at exactly -g sin(theta) for every beta, as any body does
under its weight alone. With (1 - beta) L or L in its place a resting slug
would fall faster (or slower) than free sliding, which no force explains.

Solved for u^2 as a function of L (integrating factor L^alpha exp(-2 f* L)),
the ODE gives the corrected (B2); the paper's printed (B2) and (B4) are
misprinted (their corrected forms and the derivation: docs/theory.md, section 1).

Slug used up: the slug is gone when L reaches 0, at x_end = L0 (1 - beta) / beta,
and u grows without bound as L -> 0. All functions here return NaN at and
beyond that point (never a clipped or extrapolated value); :func:`integrate`
returns NaN from the first step that would reach it and reports the time in
``OneDSolution.t_used_up``. Negative x gives NaN too.

Every function is pure JAX: jit, vmap and grad work in all physical arguments. The closed
forms, and :func:`integrate` for P a number or a table, are compiled (``jax.jit``), so a
call from plain Python compiles once per shape and runs as one program, not op by op.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.special import gammaln

G_ACC = 9.81  # m/s^2, the default of Scene.g

# log Gamma(a, z): continued fraction from z = _Z_CF on, lower-function series below,
# both with _TERMS terms (at z = 2 the fraction has converged to 1e-16 after about 45)
_Z_CF = 2.0
_TERMS = 60


@jax.jit
def tanh_velocity(t, *, P, L0, f, D, rho=1000.0):
    """Slug velocity without holdup, Eq. (B1): u = u_inf tanh(sqrt(C1 C2) t), m/s.

    C1 = P / (rho L0), C2 = f / (2 D), u_inf = sqrt(C1 / C2). For f = 0 the limit
    u = C1 t is returned.

    Args:
        t: time(s), s.  P: driving pressure, Pa.  L0: slug length, m.
        f: Darcy-Weisbach friction factor.  D: diameter, m.  rho: density, kg/m^3.
    """
    t = jnp.asarray(t)
    C1 = P / (rho * L0)
    C2 = f / (2.0 * D)
    k = jnp.sqrt(C1 * C2)
    safe = C2 > 0
    u_inf = jnp.sqrt(C1 / jnp.where(safe, C2, 1.0))
    return jnp.where(safe, u_inf * jnp.tanh(k * t), C1 * t)


@jax.jit
def tanh_position(t, *, P, L0, f, D, rho=1000.0):
    """Front travel of (B1): x = (u_inf / k) ln cosh(k t), m (C1 t^2 / 2 for f = 0)."""
    t = jnp.asarray(t)
    C1 = P / (rho * L0)
    C2 = f / (2.0 * D)
    k = jnp.sqrt(C1 * C2)
    safe = C2 > 0
    kt = k * t
    # ln cosh(y) = y + log1p(exp(-2y)) - ln 2, stable for large y
    lncosh = kt + jnp.log1p(jnp.exp(-2.0 * kt)) - jnp.log(2.0)
    return jnp.where(safe, lncosh / jnp.where(safe, C2, 1.0), 0.5 * C1 * t * t)


@jax.jit
def tanh_velocity_at(x_front, *, P, L0, f, D, rho=1000.0):
    """(B1) as a function of the front travel: u^2 = (C1 / C2) (1 - exp(-2 C2 x)), m/s."""
    x = jnp.asarray(x_front)
    C1 = P / (rho * L0)
    C2 = f / (2.0 * D)
    safe = C2 > 0
    C2s = jnp.where(safe, C2, 1.0)
    u2 = jnp.where(safe, -C1 / C2s * jnp.expm1(-2.0 * C2s * x), 2.0 * C1 * x)
    return jnp.where(x >= 0, _safe_sqrt(u2), jnp.nan)


def _safe_sqrt(a):
    """sqrt(max(a, 0)) with a zero (not NaN) gradient at a <= 0 (u = 0 at x = 0)."""
    pos = a > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, a, 1.0)), 0.0)


def holdup_parameters(beta, *, f, D):
    """alpha and f* of Eq. (B3) (f* in 1/m)."""
    alpha = 2.0 * (1.0 - beta) / (1.0 - 0.5 * beta)
    fstar = f / (2.0 * D) * (1.0 - beta + beta * beta / 3.0) / (beta - 0.5 * beta * beta)
    return alpha, fstar


def slug_length(x_front, *, L0, beta):
    """L = L0 - beta / (1 - beta) x, Eq. (B3), m."""
    return L0 - beta / (1.0 - beta) * jnp.asarray(x_front)


def used_up_distance(*, L0, beta):
    """Front travel at which the slug is used up (L = 0): L0 (1 - beta) / beta, m."""
    return L0 * (1.0 - beta) / beta


def log_upper_gamma(a, z):
    """log Gamma(a, z), the upper incomplete gamma function (see :func:`_log_upper_gamma_parts`)."""
    return _log_upper_gamma_parts(a, z)[0]


def _log_upper_gamma_parts(a, z):
    """log Gamma(a, z) for 0 < a <= 2 and z > 0; returns (value, uses_cf, log h).

    z >= _Z_CF: the continued fraction (Legendre; modified Lentz, _TERMS fixed terms)
    Gamma(a, z) = z^a e^-z h, h = 1 / (z + 1 - a - 1 (1 - a) / (z + 3 - a - ...)),
    taken in log space, so it never underflows (jax's gammaincc is 0 from z of about
    745, and log of it has NaN gradients long before: TOOLCHAIN.md). z < _Z_CF: the
    series of the lower function, Gamma(a) - gamma(a, z). Both run in one scan with a
    fixed trip count: cheap to compile (also under jacfwd and inside a solver),
    differentiable in a and z (the library's gammaincc is not twice differentiable
    in a). Relative accuracy about 1e-14 against jax.scipy.special.gammaincc
    (tests/test_oned.py).
    """
    a, z = jnp.broadcast_arrays(jnp.asarray(a, dtype=float), jnp.asarray(z, dtype=float))
    big = z >= _Z_CF
    zc = jnp.where(big, z, _Z_CF)
    zs = jnp.where(big, 1.0, z)
    tiny = 1e-300
    b0 = zc + 1.0 - a
    d0 = 1.0 / b0
    t0 = 1.0 / a

    def body(carry, i):
        b, c, d, h, term, total = carry
        # continued fraction, modified Lentz
        an = -i * (i - a)
        b = b + 2.0
        d = an * d + b
        d = jnp.where(jnp.abs(d) < tiny, tiny, d)
        c = b + an / c
        c = jnp.where(jnp.abs(c) < tiny, tiny, c)
        d = 1.0 / d
        # series: gamma(a, z) = z^a e^-z sum_n z^n / (a (a+1) ... (a+n))
        term = term * zs / (a + i)
        return (b, c, d, h * d * c, term, total + term), None

    init = (b0, jnp.full_like(b0, 1.0 / tiny), d0, d0, t0, t0)
    (_, _, _, h, _, total), _ = jax.lax.scan(body, init, jnp.arange(1, _TERMS + 1, dtype=b0.dtype))
    log_h = jnp.log(h)
    log_cf = -zc + a * jnp.log(zc) + log_h
    lower = jnp.exp(a * jnp.log(zs) - zs) * total
    log_series = jnp.log(jnp.exp(gammaln(a)) - lower)
    return jnp.where(big, log_cf, log_series), big, log_h


def _log_upper_gamma_pair(a, z1, dz):
    """(log Gamma(a, z1), log Gamma(a, z1 + dz) - log Gamma(a, z1)), dz >= 0, in one scan.

    Where both arguments take the continued fraction, the difference is formed as
    -dz + a log1p(dz / z1) + log h(z1 + dz) - log h(z1) instead of subtracting two
    numbers of size z1, so it keeps its digits for small dz (x -> 0 in B2).
    """
    a, z1, dz = jnp.broadcast_arrays(jnp.asarray(a, dtype=float), jnp.asarray(z1, dtype=float),
                                     jnp.asarray(dz, dtype=float))
    lg, big, lh = _log_upper_gamma_parts(jnp.stack([a, a]), jnp.stack([z1, z1 + dz]))
    z1s = jnp.where(big[0], z1, 1.0)
    fine = -dz + a * jnp.log1p(dz / z1s) + lh[1] - lh[0]
    return lg[0], jnp.where(big[0] & big[1], fine, lg[1] - lg[0])


def holdup_velocity_squared_ratio(x_front, *, L0, f, D, beta):
    """u^2 / (Q/a) of the corrected (B2), dimensionless, evaluated in log space.

    Returns (q, L): q = exp(2 f* L) [G(L) - (L0/L)^alpha G(L0)] with
    G(s) = Gamma(alpha, 2 s f*) / (2 s f*)^alpha, and the slug length L. Written as
    q = exp(2 f* L - alpha log(2 f* L) + log Gamma(alpha, 2 f* L)) (1 - R),
    R = Gamma(alpha, 2 f* L0) / Gamma(alpha, 2 f* L), the difference formed by expm1
    so that it keeps its digits as x -> 0.
    """
    alpha, fstar = holdup_parameters(beta, f=f, D=D)
    L = slug_length(x_front, L0=L0, beta=beta)
    ok = (L > 0) & (jnp.asarray(x_front) >= 0)
    Ls = jnp.where(ok, L, L0)
    z1 = 2.0 * fstar * Ls
    dz = 2.0 * fstar * (beta / (1.0 - beta)) * jnp.where(ok, jnp.asarray(x_front), 0.0)  # 2 f* (L0 - L)
    lg1, log_ratio = _log_upper_gamma_pair(alpha, z1, dz)
    pre = z1 - alpha * jnp.log(z1) + lg1
    one_minus_r = -jnp.expm1(log_ratio)
    return jnp.where(ok, jnp.exp(pre) * one_minus_r, jnp.nan), L


@jax.jit
def holdup_velocity(x_front, *, P, L0, f, D, beta, rho=1000.0):
    """Front velocity with holdup, the corrected Eq. (B2), as a function of the travel x, m/s.

    u(L) = exp(f* L) sqrt(G(L) - (L0/L)^alpha G(L0)) sqrt(2 (1-beta)^2 P / (beta (1-beta/2) rho)),
    G(s) = Gamma(alpha, 2 s f*) / (2 s f*)^alpha, L = L0 - beta/(1-beta) x (docs/theory.md, section 1).

    Evaluated in log space (:func:`log_upper_gamma`), so it is finite, with finite
    gradients in beta, P and f, for 0 < beta < 1 and 0 <= x < L0 (1-beta)/beta, also
    where the gamma functions underflow (2 L f* of 50 and far beyond). beta = 0
    gives (B1) in x (:func:`tanh_velocity_at`), its limit; f = 0 gives the frictionless
    solution u^2 = 2 (1-beta)^2 P / (beta (1-beta/2) rho) ((L0/L)^alpha - 1) / alpha. NaN for x < 0 and at or
    beyond the used-up distance (module docstring).

    Args:
        x_front: front travel(s), m.  P: driving pressure, Pa.  L0: initial slug length, m.
        f: friction factor (f >= 0).  D: diameter, m.  beta: holdup coefficient.  rho: kg/m^3.
    """
    beta = jnp.asarray(beta)
    f = jnp.asarray(f)
    pos = beta > 0
    bs = jnp.where(pos, beta, 0.5)
    fric = f > 0
    q, L = holdup_velocity_squared_ratio(x_front, L0=L0, f=jnp.where(fric, f, 1.0), D=D, beta=bs)
    # f = 0: u^2 (a/Q) = ((L0/L)^alpha - 1) / alpha, the same ODE without friction
    alpha, _ = holdup_parameters(bs, f=1.0, D=1.0)
    Ls = jnp.where(L > 0, L, L0)
    q0 = jnp.where(L > 0, jnp.expm1(alpha * jnp.log(L0 / Ls)) / alpha, jnp.nan)
    q = jnp.where(fric, q, q0)
    scale = 2.0 * (1.0 - bs) ** 2 * P / (bs * (1.0 - 0.5 * bs) * rho)
    u_h = _safe_sqrt(q * scale)
    u_h = jnp.where(jnp.isnan(q) | (jnp.asarray(x_front) < 0), jnp.nan, u_h)
    return jnp.where(pos, u_h, tanh_velocity_at(x_front, P=P, L0=L0, f=f, D=D, rho=rho))


@jax.jit
def holdup_velocity_asymptotic(x_front, *, P, L0, f, D, beta, rho=1000.0):
    """The corrected Eq. (B4), the leading asymptotic term of (B2) for large 2 L f*, m/s.

    u(L) = sqrt([1 - (L0/L)^(alpha-1) exp(-2 (L0-L) f*)] (1-beta)^2 P / (beta (1-beta/2) rho L f*)).
    Its relative error against (B2) is of order (alpha - 1) / (2 L f*). NaN where (B2) is.
    """
    alpha, fstar = holdup_parameters(beta, f=f, D=D)
    x = jnp.asarray(x_front)
    L = slug_length(x, L0=L0, beta=beta)
    ok = (L > 0) & (x >= 0)
    Ls = jnp.where(ok, L, L0)
    bracket = -jnp.expm1((alpha - 1.0) * jnp.log(L0 / Ls) - 2.0 * (L0 - Ls) * fstar)
    u2 = bracket * (1.0 - beta) ** 2 * P / (beta * (1.0 - 0.5 * beta) * rho * Ls * fstar)
    return jnp.where(ok, _safe_sqrt(u2), jnp.nan)


class OneDSolution(NamedTuple):
    """Solution of :func:`integrate` at n_steps + 1 times (all (n+1,) arrays, SI).

    t: s.  x: front travel, m.  L: slug length, m.  u: velocity, m/s.  P: driving pressure, Pa.
    t_used_up: time at which the slug was used up (NaN if it was not); from then on x, L, u are NaN.
    """

    t: jax.Array
    x: jax.Array
    L: jax.Array
    u: jax.Array
    P: jax.Array
    t_used_up: jax.Array


def pressure_history(P):
    """Turn P (a number, a callable t -> Pa, or a table (times, pressures)) into t -> Pa.

    A table is interpolated linearly and held constant beyond its ends (jnp.interp).
    """
    if callable(P):
        return P
    if isinstance(P, (tuple, list)) and len(P) == 2:
        tt, pp = (jnp.asarray(P[0], dtype=float), jnp.asarray(P[1], dtype=float))
        if tt.ndim != 1 or pp.shape != tt.shape or tt.shape[0] < 2:
            raise ValueError("P as a table must be (times, pressures), two 1D arrays of the same length >= 2")
        return lambda t: jnp.interp(t, tt, pp)
    return lambda t: P


def integrate(*, P, L0, f, D, beta=0.0, theta=0.0, rho=1000.0, t_end, n_steps=4000, g=G_ACC,
              min_length=None):
    """Integrate the 1D slug ODE (module docstring) with classical RK4 on a fixed grid.

    State (x, u), dx/dt = u, du/dt from the ODE with L = L0 - beta/(1-beta) x.
    Gravity enters as -(1 - beta/2) L g sin(theta) on the right-hand side, so
    du/dt gains exactly -g sin(theta) (theta > 0: the pipe rises in the flow
    direction; module docstring says why this form). RK4's error is of order
    (dt / tau)^4 with tau = sqrt(rho L0 2D / (P f)); the default 4000 steps give
    better than 1e-9 relative on the paper's cases (tests/test_oned.py checks the order).

    Args:
        P: driving pressure, Pa: a number, a callable t -> P(t) (jax-traceable),
            or a table (times, pressures) interpolated linearly.
        L0: initial slug length, m.  f: friction factor.  D: diameter, m.
        beta: holdup coefficient, 0 <= beta < 1.  theta: inclination, rad.  rho: kg/m^3.
        t_end: end time, s.  n_steps: RK4 steps (static).  g: gravity, m/s^2.
        min_length: None (default): NaN from the slug's end on (module docstring). A
            length, m: the state freezes (finite, zero derivatives) from the first step
            at which L would fall below it; for fitting, where a trial beta may use a
            model slug up and the solver must see a finite residual, not for physics.

    Returns:
        :class:`OneDSolution`; NaN after the slug is used up (module docstring).
    """
    n_steps = int(n_steps)
    if n_steps < 1:
        raise ValueError(f"n_steps must be a positive integer, got {n_steps}")
    args = (L0, f, D, beta, theta, rho, t_end, g)
    if callable(P):  # a Python function: traced with the rest where the caller traces
        return _rk4(P, *args, n_steps=n_steps, min_length=min_length)
    pressure_history(P)  # a malformed table raises here, outside the compiled program
    if isinstance(P, list):
        P = tuple(P)
    clamp = min_length is not None
    return _rk4_compiled(P, *args, 0.0 if min_length is None else min_length, n_steps=n_steps, clamp=clamp)


@partial(jax.jit, static_argnames=("n_steps", "clamp"))
def _rk4_compiled(P, L0, f, D, beta, theta, rho, t_end, g, min_length, *, n_steps, clamp):
    """:func:`_rk4` for P a number or a table, compiled once per n_steps (every physical
    argument traced: another P, beta or t_end reuses the program)."""
    return _rk4(pressure_history(P), L0, f, D, beta, theta, rho, t_end, g, n_steps=n_steps,
                min_length=min_length if clamp else None)


def _rk4(Pfun, L0, f, D, beta, theta, rho, t_end, g, *, n_steps, min_length):
    """The RK4 integration of :func:`integrate` for P(t) = ``Pfun(t)``."""
    dt = jnp.asarray(t_end, dtype=float) / n_steps
    ratio = beta / (1.0 - beta)
    c_fric = f / (2.0 * D) * (1.0 - beta + beta * beta / 3.0) / (1.0 - beta)
    m_fac = 1.0 - 0.5 * beta
    gs = g * jnp.sin(theta)

    clamp = min_length is not None

    def rhs(t, y):
        x, u = y
        L = L0 - ratio * x
        if clamp:
            Ls = jnp.maximum(L, min_length)
        else:
            Ls = jnp.where(L > 0, L, 1.0)
        dudt = ((1.0 - beta) * Pfun(t) / rho + beta * u * u - c_fric * Ls * u * jnp.abs(u)) / (m_fac * Ls) - gs
        return jnp.stack([u, dudt if clamp else jnp.where(L > 0, dudt, jnp.nan)])

    def step(carry, k):
        y, t_gone = carry
        t = k * dt
        k1 = rhs(t, y)
        k2 = rhs(t + 0.5 * dt, y + 0.5 * dt * k1)
        k3 = rhs(t + 0.5 * dt, y + 0.5 * dt * k2)
        k4 = rhs(t + dt, y + dt * k3)
        y_new = y + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        L_new = L0 - ratio * y_new[0]
        if clamp:
            bad = ~jnp.all(jnp.isfinite(y_new)) | (L_new < min_length)
            t_gone = jnp.where(bad & jnp.isnan(t_gone), t + dt, t_gone)
            y_new = jnp.where(bad | ~jnp.isnan(t_gone), y, y_new)
        else:
            bad = ~jnp.all(jnp.isfinite(y_new)) | (L_new <= 0)
            t_gone = jnp.where(bad & jnp.isnan(t_gone), t + dt, t_gone)
            y_new = jnp.where(bad, jnp.nan, y_new)
        return (y_new, t_gone), y_new

    y0 = jnp.zeros(2, dtype=dt.dtype)
    nan = jnp.asarray(jnp.nan, dtype=dt.dtype)
    (_, t_gone), ys = jax.lax.scan(step, (y0, nan), jnp.arange(n_steps, dtype=dt.dtype))
    ys = jnp.concatenate([y0[None], ys])
    t = jnp.arange(n_steps + 1, dtype=dt.dtype) * dt
    x, u = ys[:, 0], ys[:, 1]
    return OneDSolution(t=t, x=x, L=L0 - ratio * x, u=u, P=jax.vmap(lambda s: jnp.asarray(Pfun(s), float))(t),
                        t_used_up=t_gone)
