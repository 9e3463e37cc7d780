"""The hybrid 1D-2D model of Appendix A, in fixed-size masked buffers.

In a straight pipe the inner part of a slug flows unidirectionally; the paper
takes it out of the 2D solve and couples front and tail through a pressure
that is linear along the axis. Here:

- **Separation points** (Appendix A): x_t is the largest axial position of the
  upstream free-surface particles, x_f the smallest of the downstream ones
  (taken from the previous step's flags, at the start of the step).
- **Inner set S** (A1): particles with x_t + (Dw + Db) < s < x_f - (Dw + Db). It is
  removed at the start of the step, before the auxiliary velocities, and only
  while the model is *engaged*: the inner length x_f - x_t exceeds
  2 (Dw + Db) + margin and the conduit is straight between the two cuts.
- **Boundary layers** (A2): B_t with x_t + Dw < s <= x_t + Dw + Db and B_f with
  x_f - Dw - Db <= s < x_f - Dw. Their Poisson rows are replaced by Eq. (A6):
  p_b = <p>(x_b,near) + (<p>(x_b,far) - <p>(x_b,near)) 4 Db / (Ds + 9 Db), with
  x_b,near 4 Db into its own part and x_b,far Ds + 5 Db across the gap
  (Ds = x_f - x_t - 2 (Dw + Db)). The kernel averages (A4)-(A5) include the
  mirror images of the wall particles and are Shepard-normalised
  (sum_j K_j V_j = 1): the printed (A5) is not, which biases p_b by the kernel
  sum's deviation from 1 (about 1% in the bulk, 50% at a wall).
  All the probe points lie in two thin strips, one in the tail part and one
  in the front part, so the averages are taken over two short compact lists.
- **Parked particles** (A7)-(A9): after the 2D step, u = eta y + zeta with
  (eta, zeta) the mean of the fits through B_t and B_f (``velocity_fit``:
  'extremes', the paper's two particles with the smallest and largest y, or
  'least_squares' over the whole layer), v = 0 across, positions by Eq. (8).
  With ``cut_faces = 'block'`` (the default) the layers then move with the same
  profile: the gap between them is rigid, no parked particle drifts into an
  active one, and the tail and front push against moving boundaries their own
  rows of the 2D solve see. With 'solved' (the paper's) the layers keep their 2D
  velocities, and an inviscid tail can run into the parked particles beside its
  cut, out of sight of the 2D solve, until both are released a fraction of d
  apart.
- **Friction** (Eqs. 10-11): with the model engaged every particle is
  decelerated along the axis by (f / 2D) u_avg^2, u_avg the mean speed of the
  parked particles. A particle slower than u_avg gets the share u/u_avg of it
  (none when u <= 0): the printed rule would push the stationary holdup film
  backwards at (f / 2D) u_avg^2, hundreds of m/s^2, where the full model's
  Eq. (3) exerts no force at all.

Buffers. The 2D solve runs over the *active* buffer, whose capacity (the
``NeighborSpec.capacity``) is fixed when the step is built; the *parked*
buffer holds up to every particle of the scene. A particle entering or
leaving S moves between the buffers through free slots (ranks by cumsum, a
fixed-size ``nonzero``): masks and indices change, shapes never do, so the
step compiles once whether the model is off, on or switching. More particles
than the active buffer holds (the model released, a growing holdup film)
raise ``HYBRID_OVERFLOW`` and freeze the step like a neighbour overflow; the
host grows the buffer and redoes the chunk. Each particle keeps its scene
index (``pid``), so outputs are in scene order.

Volume of the inner part. The parked particles move as one quasi-1D block;
with 'solved' cut faces the faces move with their layers' mean velocities and
the gap between the cuts changes at D (u_Bf - u_Bt) (with 'block' the gap is
rigid, and the same quantity is what the layers' 2D velocities would have made
of it). ``HybridState.volume_error``
accumulates D int (u_Bf - u_Bt) dt (m^2): positive means the gap the inner
block must fill grew (the parked volume fell short), negative that front and
tail crowd into it, the crowding the paper notes at the front interface.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..boundaries import separation_points  # noqa: F401 (part of the model's vocabulary)
from ..kernels import wendland
from ..effects import scoped
from ..status import Status

HYBRID_OVERFLOW = int(Status.HYBRID_OVERFLOW)  # active buffer, boundary layer or probe strip full


@dataclass(frozen=True)
class HybridSpec:
    """Static settings of the hybrid model.

    Args:
        total: particles in the scene (parked buffer capacity).
        delta_omega: distance Dw from a separation point to its boundary layer, m.
        delta_b: boundary-layer width Db, m (at least the kernel support).
        b_capacity: slots for the particles of one boundary layer.
        strip_capacity: slots for the particles of one probe strip.
        velocity_fit: 'extremes' (paper) or 'least_squares'.
        cut_faces: 'block' (the boundary layers move with the parked block's velocity, A8,
            after their 2D velocities made the fits) or 'solved' (paper: with their 2D
            velocities).
        band_capacity: strip entries within H (across the axis) of one probe.
        full_ghost_capacity: mirror slots of the one neighbour search over all particles
            that finds the first split.
        krylov: the coupled system's Krylov method, 'gmres' or 'bicgstab'
            (:func:`jslug.pressure.solve_coupled`).
    """

    total: int
    delta_omega: float
    delta_b: float
    b_capacity: int
    strip_capacity: int
    velocity_fit: str = "extremes"
    cut_faces: str = "block"
    full_ghost_capacity: int = 16
    band_capacity: int = 64
    krylov: str = "gmres"


class HybridNeeded(NamedTuple):
    """The largest counts the hybrid buffers saw (int32 scalars): what capacities they needed."""

    active: jax.Array    # particles in the 2D solve (hybrid_capacity)
    layer: jax.Array     # particles of one boundary layer (hybrid_b_capacity)
    strip: jax.Array     # particles of one probe strip (hybrid_strip_capacity)
    band: jax.Array      # strip entries near one probe (hybrid_band_capacity)

    def max(self, other: "HybridNeeded") -> "HybridNeeded":
        """The element-wise largest of two records."""
        return HybridNeeded(*(jnp.maximum(a, b) for a, b in zip(self, other)))


class HybridState(NamedTuple):
    """Parked buffer and bookkeeping of the hybrid model (a pytree)."""

    pid: jax.Array        # (Na,) int32 scene index of each active slot (-1: empty)
    xp: jax.Array         # (Np, 2) parked positions, m
    vp: jax.Array         # (Np, 2) parked velocities, m/s
    pp: jax.Array         # (Np,) parked pressures (linear model, for output), Pa
    parked: jax.Array     # (Np,) bool slot holds a parked particle
    pidp: jax.Array       # (Np,) int32 scene index of each parked slot (-1: empty)
    x_t: jax.Array        # tail separation point used this step, m
    x_f: jax.Array        # front separation point used this step, m
    engaged: jax.Array    # bool: inner part removed this step
    delta_s: jax.Array    # length of the inner part Ds, m (0 when not engaged)
    volume_error: jax.Array  # D int (u_Bf - u_Bt) dt, m^2
    moves: jax.Array      # int32 particles moved between buffers so far
    needed: HybridNeeded  # the largest active, layer, strip and band counts seen


def transverse(conduit, x):
    """Coordinate across the axis (y of the pipe frame), m."""
    a = jnp.asarray(conduit.axis, x.dtype)
    o = jnp.asarray(conduit.origin, x.dtype)
    nrm = jnp.stack([-a[1], a[0]])
    return jnp.sum((x - o) * nrm, axis=-1)


@scoped("hybrid")
def inner_window(spec: HybridSpec, x_t, x_f, margin, conduit=None):
    """(engaged, lo, hi): the open interval (lo, hi) of Eq. (A1) and whether it is used.

    Engaged when the inner length x_f - x_t exceeds 2 (Dw + Db) + margin and the conduit
    is straight from x_t to x_f.
    """
    reach = spec.delta_omega + spec.delta_b
    lo, hi = x_t + reach, x_f - reach
    ok = jnp.isfinite(x_t) & jnp.isfinite(x_f)
    straight = True if conduit is None else conduit.straight_between(x_t, x_f)
    engaged = ok & (x_f - x_t > 2.0 * reach + margin) & straight
    big = jnp.asarray(jnp.inf, lo.dtype)
    return engaged, jnp.where(engaged, lo, big), jnp.where(engaged, hi, -big)


@scoped("hybrid")
def layers(spec: HybridSpec, s, active, x_t, x_f, engaged):
    """Boundary layers (A2): (B_t, B_f) masks over the active buffer."""
    reach = spec.delta_omega + spec.delta_b
    bt = active & engaged & (s > x_t + spec.delta_omega) & (s <= x_t + reach)
    bf = active & engaged & (s >= x_f - reach) & (s < x_f - spec.delta_omega)
    return bt, bf


def _move(mover, dst_free, cap):
    """Destination slot of each mover (cap: none) and the overflow flag."""
    (free_idx,) = jnp.nonzero(dst_free, size=cap, fill_value=cap)
    rank = jnp.cumsum(mover.astype(jnp.int32)) - 1
    dest = jnp.where(mover, free_idx[jnp.clip(rank, 0, cap - 1)], cap)
    dest = jnp.where(mover & (rank < cap), dest, cap)
    over = jnp.sum(mover) > jnp.sum(dst_free)
    return dest.astype(jnp.int32), over


@scoped("hybrid")
def repartition(x, v, p, active, hs: HybridState, to_park, to_active):
    """Move particles between the active and parked buffers (fixed shapes).

    Returns (x, v, p, active, hs, n_moved, overflow).
    """
    na, npk = x.shape[0], hs.xp.shape[0]
    keep_a = active & ~to_park
    keep_p = hs.parked & ~to_active
    d_a, over_a = _move(to_active, ~keep_a, na)     # parked -> active slots
    d_p, over_p = _move(to_park, ~keep_p, npk)       # active -> parked slots
    x_n = x.at[d_a].set(hs.xp, mode="drop")
    v_n = v.at[d_a].set(hs.vp, mode="drop")
    p_n = p.at[d_a].set(hs.pp, mode="drop")
    pid_n = jnp.where(keep_a, hs.pid, -1).at[d_a].set(hs.pidp, mode="drop")
    act_n = keep_a.at[d_a].set(True, mode="drop")
    xp_n = hs.xp.at[d_p].set(x, mode="drop")
    vp_n = hs.vp.at[d_p].set(v, mode="drop")
    pp_n = hs.pp.at[d_p].set(p, mode="drop")
    pidp_n = jnp.where(keep_p, hs.pidp, -1).at[d_p].set(hs.pid, mode="drop")
    park_n = keep_p.at[d_p].set(True, mode="drop")
    x_n = jnp.where(act_n[:, None], x_n, 0.0)
    v_n = jnp.where(act_n[:, None], v_n, 0.0)
    xp_n = jnp.where(park_n[:, None], xp_n, 0.0)
    vp_n = jnp.where(park_n[:, None], vp_n, 0.0)
    moved = jnp.sum(to_park) + jnp.sum(to_active)
    hs = hs._replace(pid=pid_n, xp=xp_n, vp=vp_n, pp=pp_n, parked=park_n, pidp=pidp_n)
    return x_n, v_n, p_n, act_n, hs, moved.astype(jnp.int32), over_a | over_p


class Probes(NamedTuple):
    """Compact particle lists of the two probe strips (with wall images)."""

    src: jax.Array     # (E,) active slot of each entry (N: empty)
    x: jax.Array       # (E, 2) entry positions (images mirrored), m
    off: jax.Array     # (E,) pressure offset of the entry (wall Neumann term), Pa


@scoped("hybrid")
def strips(spec: HybridSpec, conduit, x, s, active, x_t, x_f, H, rho, g, gravity: bool):
    """Particles (and their wall images) within H of the two probe strips.

    Tail strip: s in [x_t + Dw - 4 Db, x_t + Dw - 3 Db]; front strip:
    s in [x_f - Dw + 3 Db, x_f - Dw + 4 Db]. Returns ((tail Probes, front Probes),
    largest strip count).
    """
    n = x.shape[0]
    cap = spec.strip_capacity
    dw, db = spec.delta_omega, spec.delta_b
    t_lo, t_hi = x_t + dw - 4 * db - H, x_t + dw - 3 * db + H
    f_lo, f_hi = x_f - dw + 3 * db - H, x_f - dw + 4 * db + H
    out, counts = [], []
    for lo, hi in ((t_lo, t_hi), (f_lo, f_hi)):
        srcs, xs, offs = [], [], []
        m = active & (s >= lo) & (s <= hi)
        (idx,) = jnp.nonzero(m, size=cap, fill_value=n)
        counts.append(jnp.sum(m))
        valid = idx < n
        xi = x[jnp.minimum(idx, n - 1)]
        srcs.append(jnp.where(valid, idx, n))
        xs.append(xi)
        offs.append(jnp.zeros((cap,), x.dtype))
        for wall in conduit.walls:
            xm = wall.mirror(xi)
            near = valid & (wall.signed_distance(xi) < H)
            srcs.append(jnp.where(near, idx, n))
            xs.append(xm)
            offs.append(rho * jnp.sum((xm - xi) * g, axis=-1) if gravity else jnp.zeros((cap,), x.dtype))
        out.append(Probes(jnp.concatenate(srcs).astype(jnp.int32), jnp.concatenate(xs), jnp.concatenate(offs)))
    return tuple(out), jnp.maximum(counts[0], counts[1]).astype(jnp.int32)


@scoped("hybrid")
def coupling_rows(spec: HybridSpec, conduit, x, bt, bf, probes, x_t, x_f, H, V, k_max):
    """Rows of Eq. (A6) for the boundary particles.

    Returns (rows (R,), src (R, K), w (R, K), rhs (R,), largest layer count, largest
    band count, largest support count); R = 2 b_capacity, K = 2 k_max (near and far
    probe; k_max is the neighbour-list width, more support entries are an overflow).
    """
    n = x.shape[0]
    cap = spec.b_capacity
    db = spec.delta_b
    delta_s = (x_f - x_t) - 2.0 * (spec.delta_omega + db)
    theta = 4.0 * db / (delta_s + 9.0 * db)
    a = jnp.asarray(conduit.axis, x.dtype)
    tail, front = probes

    y_of = lambda z: transverse(conduit, z)
    cap_band = spec.band_capacity

    def average(q, pr: Probes):
        """Shepard-normalised kernel weights of probe points q (R, 2) -> (R, band_capacity).

        Entries sorted by their transverse coordinate y: the candidates of a probe are
        the contiguous run with |y - y_q| < H (a band of the strip), at most
        ``band_capacity`` of them (more is reported to the caller as an overflow).
        """
        e = pr.src.shape[0]
        y_e = jnp.where(pr.src < n, y_of(pr.x), jnp.inf)
        order = jnp.argsort(y_e)
        ys = y_e[order]
        yq = y_of(q)
        lo = jnp.searchsorted(ys, yq - H, side="left")
        hi = jnp.searchsorted(ys, yq + H, side="right")
        pos = lo[:, None] + jnp.arange(cap_band, dtype=lo.dtype)[None, :]
        in_band = pos < hi[:, None]
        cand = order[jnp.minimum(pos, e - 1)]
        d = q[:, None, :] - pr.x[cand]
        r = jnp.sqrt(jnp.sum(d * d, axis=-1))
        w = jnp.where(in_band & (r < H), wendland(r, H) * V, 0.0)
        w = w / jnp.maximum(jnp.sum(w, axis=1, keepdims=True), jnp.finfo(x.dtype).tiny)
        rhs = jnp.sum(w * pr.off[cand], axis=1)
        # compact the band's nonzero weights (the support) into k_max slots: every Krylov
        # iteration reads them twice
        keep = w > 0
        rank = jnp.cumsum(keep, axis=1, dtype=jnp.int32) - 1
        slot = jnp.where(keep & (rank < k_max), rank, k_max)
        rows_i = jnp.broadcast_to(jnp.arange(w.shape[0], dtype=jnp.int32)[:, None], w.shape)
        wk = jnp.zeros((w.shape[0], k_max + 1), w.dtype).at[rows_i, slot].set(w, mode="drop")[:, :k_max]
        sk = jnp.full((w.shape[0], k_max + 1), n, jnp.int32).at[rows_i, slot].set(pr.src[cand], mode="drop")[:, :k_max]
        return sk, wk, rhs, jnp.max(hi - lo), jnp.max(jnp.sum(keep, axis=1))

    # the probes of both layers: near (own part) and far (the other part) points
    layers = []
    for mask, sign in ((bt, 1.0), (bf, -1.0)):
        (idx,) = jnp.nonzero(mask, size=cap, fill_value=n)
        xb = x[jnp.minimum(idx, n - 1)]
        layers.append((mask, idx, xb - sign * 4.0 * db * a, xb + sign * (delta_s + 5.0 * db) * a))
    # one search per strip: the tail strip holds the tail layer's near and the front
    # layer's far probes, the front strip the others (each strip sorted once)
    (_, _, near_t, far_t), (_, _, near_f, far_f) = layers
    avg_tail = average(jnp.concatenate([near_t, far_f]), tail)
    avg_front = average(jnp.concatenate([far_t, near_f]), front)
    first = lambda r: tuple(v[:cap] for v in r[:3]) + r[3:]
    second = lambda r: tuple(v[cap:] for v in r[:3]) + r[3:]
    rows, srcs, ws, rhss, counts, support, kernel = [], [], [], [], [], [], []
    for (mask, idx, _, _), (s_n, w_n, o_n, k_n, c_n), (s_f, w_f, o_f, k_f, c_f) in (
            (layers[0], first(avg_tail), first(avg_front)), (layers[1], second(avg_front), second(avg_tail))):
        valid = idx < n
        rows.append(jnp.where(valid, idx, n))
        srcs.append(jnp.concatenate([s_n, s_f], axis=1))
        ws.append(jnp.where(valid[:, None], jnp.concatenate([(1 - theta) * w_n, theta * w_f], axis=1), 0.0))
        rhss.append(jnp.where(valid, (1 - theta) * o_n + theta * o_f, 0.0))
        counts.append(jnp.sum(mask))
        support.append(jnp.maximum(k_n, k_f))
        kernel.append(jnp.maximum(c_n, c_f))
    return (jnp.concatenate(rows).astype(jnp.int32), jnp.concatenate(srcs), jnp.concatenate(ws),
            jnp.concatenate(rhss), jnp.maximum(counts[0], counts[1]).astype(jnp.int32),
            jnp.maximum(support[0], support[1]).astype(jnp.int32),
            jnp.maximum(kernel[0], kernel[1]).astype(jnp.int32))


@scoped("hybrid")
def layer_fit(y, u, mask, method: str):
    """(eta, zeta, ok) of u = eta y + zeta over the masked layer (A7)."""
    n = jnp.sum(mask)
    big = jnp.asarray(jnp.inf, y.dtype)
    if method == "extremes":
        i_lo = jnp.argmin(jnp.where(mask, y, big))
        i_hi = jnp.argmax(jnp.where(mask, y, -big))
        dy = y[i_hi] - y[i_lo]
        ok = (n >= 2) & (dy > 0)
        eta = jnp.where(ok, (u[i_hi] - u[i_lo]) / jnp.where(ok, dy, 1.0), 0.0)
        zeta = jnp.where(ok, u[i_lo] - eta * y[i_lo], jnp.sum(jnp.where(mask, u, 0.0)) / jnp.maximum(n, 1))
        return eta, zeta, n >= 1
    w = mask.astype(y.dtype)
    nw = jnp.maximum(jnp.sum(w), 1.0)
    ym = jnp.sum(w * y) / nw
    um = jnp.sum(w * u) / nw
    var = jnp.sum(w * (y - ym) ** 2)
    ok = var > 0
    eta = jnp.where(ok, jnp.sum(w * (y - ym) * (u - um)) / jnp.where(ok, var, 1.0), 0.0)
    return eta, um - eta * ym, n >= 1


def merge(hs: HybridState, x, v, p, active, surface, upstream, total):
    """Full arrays in scene order from the two buffers (numpy, host side).

    Returns a dict of x, v, p, surface, upstream, active (present in either buffer), parked.
    """
    import numpy as np
    pid, pidp = np.asarray(hs.pid), np.asarray(hs.pidp)
    act, park = np.asarray(active), np.asarray(hs.parked)
    x, v, p = np.asarray(x), np.asarray(v), np.asarray(p)
    out = {"x": np.zeros((total, 2), x.dtype), "v": np.zeros((total, 2), v.dtype), "p": np.zeros(total, p.dtype),
           "surface": np.zeros(total, bool), "upstream": np.zeros(total, bool), "active": np.zeros(total, bool),
           "parked": np.zeros(total, bool)}
    ia = pid[act]
    out["x"][ia], out["v"][ia], out["p"][ia] = x[act], v[act], p[act]
    out["surface"][ia] = np.asarray(surface)[act]
    out["upstream"][ia] = np.asarray(upstream)[act]
    out["active"][ia] = True
    ip = pidp[park]
    out["x"][ip], out["v"][ip], out["p"][ip] = np.asarray(hs.xp)[park], np.asarray(hs.vp)[park], np.asarray(hs.pp)[park]
    out["active"][ip] = True
    out["parked"][ip] = True
    return out
