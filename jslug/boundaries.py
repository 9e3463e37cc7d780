"""Boundary conditions of the pressure equation.

Walls: the Neumann condition from Eq. (2) for a free-slip wall at rest,
dp/dn = rho g.n, becomes p_ghost = p_src + rho g.(x_ghost - x_src) for a
mirror particle (docs/theory.md, section 5); a curved wall adds the centripetal
term (:func:`centripetal_offset`).

Free surface: p = P on the surface exposed to the driving gas, p = 0
downstream. Which surface particle sees which gas is decided by the axial
position of the slug's body: surface particles behind the mean axial position
of the interior particles face the driving gas (that includes every holdup
layer and droplet left behind the slug), the others face the downstream gas.
The interior particles lie almost all in the inner slug, which has no free
surface, so the split falls in the gap between the tail and front surfaces.
"""
from __future__ import annotations

import jax.numpy as jnp
from .effects import scoped


@scoped("gravity")
def ghost_pressure_offset(x_ghost, x_src, rho, g):
    """rho g.(x_ghost - x_src) (G,), Pa."""
    return rho * jnp.sum((x_ghost - x_src) * g, axis=-1)


@scoped("bends")
def centripetal_offset(d, k, ut2, rho):
    """2 d rho k u_t^2 (G,), Pa: the curved-wall part of p_ghost - p_src.

    On a free-slip wall of curvature k (seen from the fluid: k > 0 on the outer,
    concave wall of a bend) fluid moving along it at u_t accelerates towards the
    centre by u_t^2 |k|, so dp/dn = rho (g.n - k u_t^2) along the inward normal n;
    the image at distance 2d beyond the source gets -2 d dp/dn of it (the gravity
    part is :func:`ghost_pressure_offset`). In an arc this is rho (u_t^2 / R)(r_m - r_i)
    with the midpoint radius R of source and image.
    """
    return 2.0 * d * rho * k * ut2


@scoped("drive")
def split_position(s, active, surface):
    """Axial position separating upstream from downstream free surface, m."""
    interior = active & ~surface
    n_int = jnp.sum(interior)
    w = jnp.where(n_int > 0, interior, active).astype(s.dtype)
    return jnp.sum(w * s) / jnp.maximum(jnp.sum(w), 1.0)


def separation_points(s, active, surface, upstream):
    """(x_t, x_f): the flow-separation points of Appendix A, m: the largest axial position s
    of the upstream (driven) surface and the smallest of the downstream one (+-inf if none)."""
    big = jnp.asarray(jnp.inf, s.dtype)
    x_t = jnp.max(jnp.where(active & surface & upstream, s, -big))
    x_f = jnp.min(jnp.where(active & surface & ~upstream, s, big))
    return x_t, x_f


@scoped("drive")
def surface_pressure(s, active, surface, P, split=None):
    """Dirichlet values (N,): P on the upstream surface, 0 elsewhere; and the upstream mask.

    ``split``: axial position separating the two gases (default :func:`split_position`).
    """
    if split is None:
        split = split_position(s, active, surface)
    upstream = surface & active & (s < split)
    return jnp.where(upstream, P, 0.0).astype(s.dtype), upstream


def wall_collisions(walls, x, v, active, delta):
    """Inelastic particle-wall collisions (the paper's "particle collisions" remedy at walls).

    The mirror condition keeps particles off a wall only through pressure; where a
    particle comes closer than ``delta`` to a wall while moving towards it, the
    normal velocity is removed and the particle is put back at distance ``delta``
    (Korzilius 2016, collisions "active only when needed"); a particle found behind
    the wall is put back whichever way it moves. Returns the corrected
    (x, v) and the number of collisions, which the step records.
    """
    count = jnp.int32(0)
    for wall in walls:
        dist = wall.signed_distance(x)
        n = wall.normal_at(x)
        vn = jnp.sum(v * n, axis=-1)
        hit = active & (dist < delta) & (vn < 0)
        # a particle already past the wall goes back even if its new velocity points away
        # (the position update uses the mean of the old and new velocities)
        back = active & (dist < delta) & ((vn < 0) | (dist < 0))
        v = jnp.where(hit[:, None], v - vn[:, None] * n, v)
        x = jnp.where(back[:, None], x + (delta - dist)[:, None] * n, x)
        hit = back
        count = count + jnp.sum(hit).astype(jnp.int32)
    return x, v, count
