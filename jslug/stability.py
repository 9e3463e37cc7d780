"""Stability of the discrete projection (the PPE step, Eqs. 5-7), as a dense matrix.

One step projects the auxiliary velocity v* onto (discretely) divergence-free fields:

    A q = -D v*  on the interior rows, q = 0 on the Dirichlet rows,   v = v* - G q,

with q = (dt/rho) p, D the corrected divergence, G the corrected gradient (Eq. 6) and
A the compact Laplacian of Eq. (5). The map v* -> v is linear, Pi = I + G A^-1 D,
independent of dt. An exact projection has eigenvalues 0 and 1. The paper's scheme is
an approximate projection (A is not D G), and on particles with a truncated support
it can have eigenvalues above one: a velocity field living there grows by that
factor every step, whatever dt is, until the particles run away. Smaller steps fail
sooner, as observed. The compatible scheme (``solver.scheme = 'compatible'``) takes
G = -D^T and A = D D^T + eps L_c, so Pi = I - G A^-1 G^T is symmetric with eigenvalues
in (0, 1] on every configuration; the matrix here is built with the scheme the
configuration names.

:func:`projection_matrix` builds Pi for a state by forward-mode differentiation of
the step's own operators (neighbour list, ghosts, Gamma, classification), so it is
the operator the solver applies. It is for diagnosis of small scenes (the matrix is
2N x 2N): benchmarks/projection_spectrum.py and tests/test_stability.py use it.
The hybrid model's coupled rows are not included (its cut faces would count as
surface).
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import neighbors, pressure
from .step import StepConfig, classify
from .step.pairs import turned_weights
from .step.stages import Frame, PressureSolution, scheme_for


def projection_matrix(cfg: StepConfig, prm, x, active, projection_guard=None, v=None, dt=None):
    """Dense projection matrix Pi (2n, 2n) over the n active particles, and the Dirichlet mask.

    Args:
        cfg, prm: a built scene's step configuration and parameters (``Scene.build``).
        x: (N, 2) positions, m; active: (N,) bool slots in use.
        projection_guard: overrides ``cfg.pressure.projection_guard`` (False: Marrone's classification alone).
        v, dt: the velocities at the start of the step (N, 2), m/s, and the step, s: on curved
            walls the compatible scheme mirrors the images' velocities in the wall normal where
            each source ends the step (``solver.divergence_at = 'end'``), which these decide.
            None (default): the normal at the start.
    Returns:
        (Pi as a numpy array, ordered (particle, component) over the active particles;
        (n,) bool Dirichlet rows of those particles).
    """
    if cfg.hybrid is not None:
        raise ValueError("projection_matrix does not model the hybrid model's coupled rows; "
                         "build the scene without the 'hybrid' effect")
    if projection_guard is not None:
        cfg = cfg.replace(projection_guard=bool(projection_guard))
    x = jnp.asarray(x)
    active = jnp.asarray(active)
    nl = neighbors.build(cfg.neighbors, x, active)
    if int(nl.overflow):
        raise ValueError("the neighbour capacities of this configuration are too small for the state; "
                         "build the scene with larger solver.max_neighbors / column_capacity / ghost_capacity")
    if (v is None) != (dt is None):
        raise ValueError("give both v (the velocities at the start of the step) and dt, or neither")
    turn = None if v is None else (jnp.asarray(v, x.dtype), jnp.asarray(dt, x.dtype))
    Pi, surface = _projection(cfg, prm, x, active, nl, turn)
    keep = np.repeat(np.asarray(active), 2)
    return np.asarray(Pi)[np.ix_(keep, keep)], np.asarray(surface)[np.asarray(active)]


@partial(jax.jit, static_argnums=0)
def _projection(cfg: StepConfig, prm, x, active, nl, turn=None):
    spec = cfg.neighbors
    scheme = scheme_for(cfg)
    geo = scheme.pair_data(cfg, nl, x)
    if turn is not None:
        geo = turned_weights(cfg, nl, x, geo, *turn)
    surface, _, _, _, _ = classify(cfg, geo, x, active, prm.P, nl=nl)
    unknown = active & ~surface
    coef = scheme.laplacian(cfg, geo)
    zero = jnp.zeros_like(coef)
    n = x.shape[0]
    zn = jnp.zeros((n,), x.dtype)
    fr = Frame(x, jnp.zeros_like(x), active, nl, geo, coef, surface, jnp.zeros_like(surface), zn, zn,
               jnp.zeros_like(x), jnp.zeros_like(surface), jnp.ones((), x.dtype), None)
    sys0, _ = scheme.poisson(cfg, fr, zero, unknown, None)
    A = jax.vmap(lambda e: pressure.matvec(sys0, e))(jnp.eye(n, dtype=x.dtype)).T

    def project(vflat):
        v = vflat.reshape(n, 2)
        _, vg = neighbors.ghost_positions(spec, nl, x, v)
        div = scheme.divergence(cfg, geo, v, jnp.concatenate([v, vg]))
        q = jnp.linalg.solve(A, jnp.where(sys0.unknown, -div, 0.0))
        sol = PressureSolution(q, None, jnp.int32(0), zn[0], jnp.array(False), q)
        g = scheme.pressure_gradient(cfg, fr, sol, zero)
        return (v - jnp.where(active[:, None], g, 0.0)).reshape(-1)

    return jax.jacfwd(project)(jnp.zeros(2 * n, x.dtype)), surface


def spectral_radius(cfg: StepConfig, prm, x, active, projection_guard=None):
    """Largest |eigenvalue| of :func:`projection_matrix`, and the particle (slot) index
    where its eigenvector is largest."""
    Pi, _ = projection_matrix(cfg, prm, x, active, projection_guard)
    return radius_of(Pi, active)


def radius_of(Pi, active):
    """(largest |eigenvalue| of Pi, slot index of the peak of its eigenvector)."""
    ev, vec = np.linalg.eig(Pi)
    k = int(np.argmax(np.abs(ev)))
    slots = np.nonzero(np.asarray(active))[0]
    return float(np.abs(ev[k])), int(slots[int(np.argmax(np.abs(vec[:, k]).reshape(-1, 2).sum(axis=1)))])
