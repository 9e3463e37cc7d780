"""Bends: curved walls. The images' area factor (1 + k d) / (1 - k d) and the centripetal term
2 d rho k u_t^2 of the Neumann condition dp/dn = rho (g . n - k u_t^2) on a curved wall."""
from __future__ import annotations

import jax.numpy as jnp

from .. import boundaries
from ..errors import SceneError
from ..geometry import PipeConduit
from .base import Effect


def ghost_offset(cfg, nl, x, pd, prm, v, src):
    if v is None:
        return None
    from ..step.pairs import ghost_wall_data
    d_w, k_w, n_w = ghost_wall_data(pd.ghosts)
    vs = v[src]
    vn = jnp.sum(vs * n_w, axis=-1)
    ut2 = jnp.sum(vs * vs, axis=-1) - vn * vn
    return jnp.where(nl.ghost_w2 >= 0, 0.0, boundaries.centripetal_offset(d_w, k_w, ut2, prm.rho))


def mirror_turn(cfg, nl, ghosts, v, dt):
    """The inward wall normal at the end of the step, n - k dt v_t (normalised), for each image.

    A particle that slides along a wall of curvature k (seen from the fluid) by u_t dt ends
    the step where the wall's inward normal has turned by k u_t dt: dn/ds = -k t. Its velocity
    must be tangent there, so the velocity images of the compatible scheme's divergence
    mirror it in that normal. Mirrored in the normal at the start, the divergence reads the
    turn that the wall's centripetal pressure (the Neumann offset) gives the velocity as a flux
    through the wall, and the pressure increment undoes it.
    """
    from ..step.pairs import ghost_wall_data
    d_w, k_w, n_w = ghost_wall_data(ghosts)
    vs = v[jnp.minimum(nl.ghost_src, cfg.neighbors.capacity - 1)]
    vt = vs - jnp.sum(vs * n_w, axis=-1, keepdims=True) * n_w
    n_e = n_w - (k_w * dt)[:, None] * vt
    norm = jnp.sqrt(jnp.sum(n_e * n_e, axis=-1, keepdims=True))
    single = (nl.ghost_w2 < 0)[:, None]
    return jnp.where(single & (norm > 0), n_e / jnp.where(norm > 0, norm, 1.0), n_w)


def validate(scene, declared):
    conduit = scene.get_conduit()
    curved = bool(getattr(conduit, "curved", False))
    if curved and not declared:
        raise SceneError("the conduit has bends (arcs in its centreline) but 'bends' is not in effects: "
                         "add 'bends' (curved-wall mirror terms) or use straight pieces only")
    if declared and not curved:
        raise SceneError("effect 'bends' needs a conduit with arcs (jslug.geometry.PipeConduit); "
                         "remove 'bends' for a straight conduit")
    if isinstance(conduit, PipeConduit):
        if scene.D is None or abs(scene.D - conduit.D) > 1e-12 * conduit.D:
            raise SceneError(f"D = {scene.D} m differs from the pipe's diameter conduit.D = {conduit.D} m: "
                             "set D to the pipe's diameter")
        for k, r in enumerate(conduit.centreline.table()):
            if r[0] == 1 and r[6] - 0.5 * conduit.D <= scene.H:
                raise SceneError(
                    f"centreline piece {k}: the inner wall radius R - D/2 = {r[6] - 0.5 * conduit.D:.4g} m is "
                    f"not larger than the kernel support H = {scene.H:.4g} m, so wall images would pass the "
                    f"bend's centre: use a bend radius above {0.5 * conduit.D + scene.H:.4g} m or a smaller d")


def image_area(cfg, nl, x, ghosts):
    from ..step.pairs import ghost_area_factor
    return ghost_area_factor(nl, ghosts)


EFFECT = Effect("bends", "curved walls: image area factor and centripetal wall pressure", validate=validate,
                ghost_offset=ghost_offset, image_area=image_area,
                mirror_turn=mirror_turn)
