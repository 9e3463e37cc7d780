"""1D slug models of Appendix B (the closed form (B1) here; the rest: issue 3)."""
from __future__ import annotations

import jax.numpy as jnp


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
