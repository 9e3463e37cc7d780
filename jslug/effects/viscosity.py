"""Laminar (artificial) viscosity (Morris et al. 1997) with the PPE's Laplacian coefficients.

The wall images carry free-slip velocities, so the walls exert no shear.
"""
from __future__ import annotations

import jax.numpy as jnp

from .. import neighbors, operators
from ..errors import SceneError
from .base import Effect


def force(cfg, fr, prm, model):
    vg0 = neighbors.mirror_velocities(cfg.neighbors, fr.nl, fr.pd.ghosts, fr.v)
    v_nb = operators.gather(jnp.concatenate([fr.v, vg0]), fr.nl.idx)
    return -(prm.nu * jnp.einsum("nk,nka->na", fr.coef, fr.v[:, None, :] - v_nb))


def validate(scene, declared):
    nu = scene.resolved_nu  # nu = "auto": the rule's value at the scene's d, P and rho
    shown = f"nu = \"auto\" = {nu:.4g} m^2/s" if scene.nu == "auto" else f"nu = {nu} m^2/s"
    if nu != 0 and not declared:
        raise SceneError(f"{shown} but 'viscosity' is not in effects: add 'viscosity' or set nu = 0")
    if declared and nu > 0 and scene.dt > 0.125 * scene.h**2 / nu * (1 + 1e-9):
        raise SceneError(f"dt = {scene.dt} s is past the explicit viscous limit 0.125 h^2 / nu = "
                         f"{0.125 * scene.h**2 / nu:.3g} s ({shown}): reduce dt or nu")


EFFECT = Effect("viscosity", "laminar viscosity nu (Morris et al. 1997)", validate=validate, body_force=force)
