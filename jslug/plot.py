"""Matplotlib plots of results: particles coloured by pressure, front velocity vs. the 1D model.

- :func:`plot_particles`: scatter of one output's particles coloured by pressure (Pa).
- :func:`plot_front_velocity`: SPH front velocity (m/s) against time (s), with the
  closed-form 1D solution (B1) of :func:`jslug.oned.tanh_velocity`.
- :func:`slug_figure`: the summary picture ``jslug run`` writes (full slug, zooms on
  tail and front, front velocity vs. B1), saved as PNG.
- :func:`plot_velocity_vs_travel`, :func:`plot_inner_length`, :func:`plot_beta_estimates`,
  :func:`holdup_figure`: the holdup plots of Figs. 4 and 6 (``jslug fit-beta``).
- :func:`plot_monitor` (Fig. 12: monitor pressure, its Eq. (15) average, rho u_avg^2),
  :func:`pipe_figure` (a long bent pipe: the whole layout, zooms on tail and front as in
  Figs. 8, 10, 11, and Fig. 12) and :func:`animate_pipe` (GIF, or MP4 where ffmpeg is).

Failed or interrupted runs are drawn from their last stored (last good) output.
Without a display (Linux, no ``DISPLAY``/``WAYLAND_DISPLAY``, no ``MPLBACKEND``)
the non-interactive Agg backend is selected; :func:`slug_figure` does not use
pyplot at all, so it works under any backend.
"""
from __future__ import annotations

import math
import os
import sys

import matplotlib

if ("matplotlib.pyplot" not in sys.modules and not os.environ.get("MPLBACKEND")
        and sys.platform.startswith("linux")
        and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))):
    matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

__all__ = ["plot_particles", "plot_front_velocity", "slug_figure", "b1_parameters", "last_output",
           "plot_velocity_vs_travel", "plot_inner_length", "plot_beta_estimates", "holdup_figure",
           "plot_monitor", "pipe_figure", "animate_pipe", "colour_range"]


# ----------------------------------------------------------------------------- helpers
def _finite_particles(x, p, active):
    x = np.asarray(x, float).reshape(-1, 2)
    p = np.asarray(p, float).reshape(-1)
    if p.shape[0] != x.shape[0]:
        raise ValueError(f"p has {p.shape[0]} values but x has {x.shape[0]} particles")
    keep = np.all(np.isfinite(x), axis=1) & np.isfinite(p)
    if active is not None:
        active = np.asarray(active, bool).reshape(-1)
        if active.shape[0] != x.shape[0]:
            raise ValueError(f"active has {active.shape[0]} flags but x has {x.shape[0]} particles")
        keep &= active
    return x[keep], p[keep]


def _spacing_estimate(x):
    """Rough particle spacing (m) from the density of the bulk of the particles."""
    if len(x) < 2:
        return None
    lo, hi = np.percentile(x, [1, 99], axis=0)
    ext = np.maximum(hi - lo, 0.0)
    area = float(ext[0] * ext[1])
    if area <= 0:
        e = float(max(ext))
        return e / len(x) if e > 0 else None
    return math.sqrt(area / len(x))


def _marker_size(ax, xlim, ylim, d, equal_aspect=False):
    """Marker area (pt^2) so that a marker is about one spacing d across on screen."""
    if not d or d <= 0:
        return 4.0
    bbox = ax.get_window_extent()
    dpi = ax.figure.dpi if ax.figure is not None else 72.0
    w_pt, h_pt = bbox.width * 72.0 / dpi, bbox.height * 72.0 / dpi
    rx, ry = xlim[1] - xlim[0], ylim[1] - ylim[0]
    if not (rx > 0 and ry > 0 and w_pt > 0 and h_pt > 0):
        return 4.0
    if equal_aspect:  # the box shrinks at draw time to the tighter of the two scales
        diam = 0.9 * d * min(w_pt / rx, h_pt / ry)
    else:  # a long thin slug is squeezed along x: size by y, so the particles paint a band
        diam = 1.2 * d * max(w_pt / rx, h_pt / ry)
    return float(np.clip(diam * diam, 0.25, 1600.0))


def _walls(walls):
    if walls is None:
        return ()
    if hasattr(walls, "walls"):  # a Conduit
        return tuple(walls.walls)
    if hasattr(walls, "get_conduit"):  # a Scene
        return tuple(walls.get_conduit().walls)
    return tuple(walls)


def _axis_aligned_wall_coords(walls):
    """x of vertical and y of horizontal straight walls, m."""
    wx, wy = [], []
    for w in _walls(walls):
        if not (hasattr(w, "point") and hasattr(w, "normal")):
            continue
        n = np.asarray(w.normal, float)
        if abs(n[0]) < 1e-12:
            wy.append(float(w.point[1]))
        elif abs(n[1]) < 1e-12:
            wx.append(float(w.point[0]))
    return np.asarray(wx, float), np.asarray(wy, float)


def _draw_walls(ax, walls):
    for w in _walls(walls):
        if hasattr(w, "outline"):  # a bent pipe's wall: its polyline, a little past both ends
            xy = w.outline(extend=1.0)
            ax.plot(xy[:, 0], xy[:, 1], color="0.3", lw=1.0, zorder=0)
            continue
        if not (hasattr(w, "point") and hasattr(w, "normal")):
            continue
        pt = np.asarray(w.point, float)
        n = np.asarray(w.normal, float)
        tangent = np.array([-n[1], n[0]])
        ax.axline(tuple(pt), tuple(pt + tangent), color="0.3", lw=1.2, zorder=0)


# ----------------------------------------------------------------------------- particles
def plot_particles(ax, x, p, active=None, cmap="viridis", *, xlim=None, ylim=None, equal_aspect=False,
                   d=None, s=None, vmin=None, vmax=None, colorbar=True, walls=None,
                   label="p (Pa)", **scatter_kw):
    """Scatter particles coloured by pressure.

    Args:
        ax: matplotlib Axes.
        x: (N, 2) positions, m.  p: (N,) pressures, Pa.
        active: optional (N,) flags; inactive and non-finite particles are skipped.
        cmap: colour map.
        xlim: optional (x_min, x_max), m: zoom to that x-range (only particles inside are
            drawn and used for the colour scale).  ylim: optional (y_min, y_max), m.
        equal_aspect: same scale in x and y (default False: slugs are long and thin).
        d: particle spacing, m, to size the markers (default: estimated from x).
        s: marker area in pt^2 (overrides the automatic size).
        vmin, vmax: colour range, Pa (default: the drawn particles' range).
        colorbar: add a colour bar labelled ``label``.
        walls: optional Scene, Conduit or walls to draw as lines.
        scatter_kw: passed on to ``ax.scatter``.
    Returns:
        the PathCollection of the scatter.
    """
    x, p = _finite_particles(x, p, active)
    if xlim is not None:
        xlim = (float(xlim[0]), float(xlim[1]))
        inside = (x[:, 0] >= xlim[0]) & (x[:, 0] <= xlim[1])
        if ylim is not None:
            inside &= (x[:, 1] >= ylim[0]) & (x[:, 1] <= ylim[1])
        x, p = x[inside], p[inside]
    if equal_aspect:
        ax.set_aspect("equal", adjustable="box" if xlim is not None and ylim is not None else "datalim")
    if len(x):
        pad = lambda lo, hi: (lo - 0.02 * (hi - lo or 1e-3), hi + 0.02 * (hi - lo or 1e-3))
        # axis-aligned walls (a straight pipe's y = 0 and y = D) are kept in view
        wx, wy = _axis_aligned_wall_coords(walls)
        xs, ys = np.concatenate([x[:, 0], wx]), np.concatenate([x[:, 1], wy])
        xl = xlim if xlim is not None else pad(float(xs.min()), float(xs.max()))
        yl = ylim if ylim is not None else pad(float(ys.min()), float(ys.max()))
    else:
        xl = xlim if xlim is not None else (0.0, 1.0)
        yl = ylim if ylim is not None else (0.0, 1.0)
    ax.set_xlim(*xl)
    ax.set_ylim(*yl)
    if s is None:
        s = _marker_size(ax, xl, yl, d if d else _spacing_estimate(x), equal_aspect)
    if vmin is None and vmax is None and len(p) and float(p.min()) == float(p.max()):
        vmin, vmax = float(p.min()) - 0.5, float(p.max()) + 0.5  # constant field: a visible scale
    scatter_kw.setdefault("linewidths", 0)
    sc = ax.scatter(x[:, 0], x[:, 1], c=p, s=s, cmap=cmap, vmin=vmin, vmax=vmax, **scatter_kw)
    _draw_walls(ax, walls)
    ax.set_xlim(*xl)
    ax.set_ylim(*yl)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if colorbar and ax.figure is not None:
        ax.figure.colorbar(sc, ax=ax, label=label)
    return sc


# ----------------------------------------------------------------------------- 1D model
def b1_parameters(result):
    """Parameters of the 1D solution (B1) for a result's scene, or None if it has none.

    P is taken as 0 when 'drive' is not among the scene's effects, f as 0 when
    'friction' is not. L0 is the length of the scene's only block; otherwise the
    initial front_position - tail_position of the diagnostics.
    Returns dict(P=Pa, L0=m, f=1, D=m, rho=kg/m^3) or None.
    """
    sc = result.scene
    effects = tuple(sc.effects)
    P = float(sc.P) if "drive" in effects else 0.0
    f = float(sc.f) if "friction" in effects else 0.0
    L0 = None
    if len(sc.blocks) == 1:
        L0 = float(sc.blocks[0].length)
    else:
        dg = result.diagnostics
        if "front_position" in dg and "tail_position" in dg and len(dg["front_position"]):
            L0 = float(dg["front_position"][0] - dg["tail_position"][0])
        elif sc.blocks:
            L0 = float(sc.blocks[0].length)
    if L0 is None or not (math.isfinite(L0) and L0 > 0):
        return None
    D = sc.D
    if D is None:
        if f > 0:
            return None  # friction (Eq. 3) needs a diameter
        D = 1.0  # irrelevant for f = 0
    return {"P": P, "L0": L0, "f": f, "D": float(D), "rho": float(sc.rho)}


def plot_front_velocity(ax, result, b1=True, *, n_b1=300, **plot_kw):
    """Front velocity of a result against time, with the 1D solution (B1).

    Args:
        ax: matplotlib Axes.
        result: a :class:`jslug.Result` (or one from :func:`jslug.load`).
        b1: also draw :func:`jslug.oned.tanh_velocity` for the scene's P, L0, f, D, rho
            (see :func:`b1_parameters`).
        n_b1: number of time samples of the B1 curve.
        plot_kw: passed to ``ax.plot`` for the SPH curve.
    Returns:
        the Axes.
    """
    dg = result.diagnostics
    t = np.asarray(dg.get("time", []), float)
    u = np.asarray(dg.get("front_velocity", np.full(t.shape, np.nan)), float)
    plot_kw.setdefault("marker", "o")
    plot_kw.setdefault("ms", 3)
    plot_kw.setdefault("label", "SPH front velocity")
    ax.plot(t, u, **plot_kw)
    if b1:
        prm = b1_parameters(result)
        t_max = float(np.nanmax(t)) if t.size and np.isfinite(t).any() else float(result.scene.t_end)
        if prm is not None and t_max > 0:
            from .oned import tanh_velocity
            tt = np.linspace(0.0, t_max, n_b1)
            ub = np.asarray(tanh_velocity(tt, **prm))
            ax.plot(tt, ub, "k--", lw=1.2,
                    label=(f"1D model (B1): P = {prm['P']:.3g} Pa, L0 = {prm['L0']:.3g} m, "
                           f"f = {prm['f']:.3g}"))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("front velocity (m/s)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return ax


# ----------------------------------------------------------------------------- summary figure
def last_output(result):
    """Index of the last stored output whose particles are finite (the last good one), or None."""
    snaps = result.snapshots or {}
    if "x" not in snaps or len(snaps["x"]) == 0:
        return None
    x = np.asarray(snaps["x"])
    act = np.asarray(snaps["active"], bool) if "active" in snaps else np.ones(x.shape[:2], bool)
    for k in range(len(x) - 1, -1, -1):
        xk = x[k][act[k]]
        if len(xk) and np.all(np.isfinite(xk)):
            return k
    return len(x) - 1


def _axial_window(result, k, name, half, x_k, act_k):
    """x-range of width 2 half around diagnostics[name][k] (falls back to the particles)."""
    dg = result.diagnostics
    s = float(dg[name][k]) if name in dg and len(dg[name]) > k else math.nan
    if not math.isfinite(s):
        xs = x_k[act_k][:, 0] if act_k is not None else x_k[:, 0]
        xs = xs[np.isfinite(xs)]
        if not len(xs):
            return None
        s = float(xs.max() if name == "front_position" else xs.min())
    c = _point_at(result.scene.get_conduit(), s)
    return (c[0] - half, c[0] + half), s


def _point_at(conduit, s):
    """Centre-line point (2,) at axial position s, m (a straight conduit: its axis line)."""
    if hasattr(conduit, "centreline"):
        return np.asarray(conduit.centreline.point(np.asarray([s]))[0], float)
    return np.asarray(conduit.origin, float) + s * np.asarray(conduit.axis, float)


def slug_figure(result, path, *, dpi=130, cmap="viridis"):
    """Summary picture of a run, saved as PNG; returns ``path``.

    Top: the particles of the last (good) output coloured by pressure, full slug;
    middle: zooms of 3 D in x around the tail and the front (D = scene.D);
    bottom: front velocity against time with the 1D solution (B1).
    """
    sc = result.scene
    fig = Figure(figsize=(12, 9.5), dpi=dpi, layout="constrained")
    gs = fig.add_gridspec(3, 2, height_ratios=[1.0, 1.25, 1.6])
    ax_full = fig.add_subplot(gs[0, :])
    ax_tail = fig.add_subplot(gs[1, 0])
    ax_front = fig.add_subplot(gs[1, 1])
    ax_u = fig.add_subplot(gs[2, :])

    k = last_output(result)
    dg = result.diagnostics
    status = getattr(result, "status", "completed")
    t_k = None
    if k is not None:
        snaps = result.snapshots
        x_k = np.asarray(snaps["x"][k], float)
        p_k = np.asarray(snaps["p"][k], float) if "p" in snaps else np.zeros(len(x_k))
        act_k = np.asarray(snaps["active"][k], bool) if "active" in snaps else np.ones(len(x_k), bool)
        t_k = float(dg["time"][k]) if "time" in dg and len(dg["time"]) > k else None
        n_act = int(act_k.sum())
        ylim = None
        D = sc.D
        if D is not None:
            ylim = (-0.05 * D, 1.05 * D)
        else:
            ys = x_k[act_k][:, 1]
            ys = ys[np.isfinite(ys)]
            D = float(np.ptp(ys)) if len(ys) > 1 else 10.0 * sc.d
            D = D if D > 0 else 10.0 * sc.d
        plot_particles(ax_full, x_k, p_k, act_k, cmap=cmap, d=sc.d, ylim=ylim, walls=sc)
        when = f"t = {t_k:.4g} s" if t_k is not None else f"output {k}"
        ax_full.set_title(f"{sc.name}: {n_act} particles at {when}, coloured by pressure")
        for ax, name, what in ((ax_tail, "tail_position", "tail"), (ax_front, "front_position", "front")):
            win = _axial_window(result, k, name, 1.5 * D, x_k, act_k)
            if win is None:
                ax.text(0.5, 0.5, "no particles", ha="center", va="center", transform=ax.transAxes)
                continue
            xl, s = win
            yl = ylim if ylim is not None else None
            plot_particles(ax, x_k, p_k, act_k, cmap=cmap, d=sc.d, xlim=xl, ylim=yl,
                           equal_aspect=yl is not None, walls=sc)
            ax.axvline(s, color="r", lw=0.8, ls=":")
            ax.set_title(f"{what}: {name} = {s:.4g} m (3 D window)")
    else:
        for ax in (ax_full, ax_tail, ax_front):
            ax.text(0.5, 0.5, "no particle snapshots stored", ha="center", va="center",
                    transform=ax.transAxes)
            ax.set_axis_off()

    if "time" in dg and len(dg["time"]):
        plot_front_velocity(ax_u, result)
    else:
        ax_u.text(0.5, 0.5, "no diagnostics stored", ha="center", va="center", transform=ax_u.transAxes)
    ax_u.set_title("front velocity: SPH vs. 1D model (B1)")

    head = f"status: {status}"
    if status != "completed":
        fault = getattr(result, "fault", "") or ""
        head += f" ({fault})" if fault else ""
        if t_k is not None:
            head += f"; last good output t = {t_k:.4g} s"
    fig.suptitle(head, color="k" if status == "completed" else "firebrick", fontsize="medium")
    fig.savefig(path, dpi=dpi)
    return path


# ----------------------------------------------------------------------------- holdup (Sec. 4)
def _finish(ax, xlabel, ylabel):
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return ax


def plot_velocity_vs_travel(ax, x, u, *, P, L0, f, D, rho=1000.0, betas=(0.03, 0.045, 0.06), fit=None,
                            label="SPH front velocity"):
    """Fig. 4 style: front velocity (m/s) against front travel (m), with the 1D models.

    Draws the data, (B1) (beta = 0), the corrected (B2) for each of ``betas``, and,
    given a :class:`jslug.holdup.FitResult` ``fit``, (B2) at the fitted beta (and P, f).
    """
    from .oned import holdup_velocity, tanh_velocity_at
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    ax.plot(x, u, "o", ms=2.5, color="0.3", label=label)
    xx = np.linspace(0.0, float(np.nanmax(x)) if x.size else 1.0, 400)
    ax.plot(xx, np.asarray(tanh_velocity_at(xx, P=P, L0=L0, f=f, D=D, rho=rho)), "k--", lw=1.2,
            label="1D, no holdup (B1)")
    for b in betas:
        ax.plot(xx, np.asarray(holdup_velocity(xx, P=P, L0=L0, f=f, D=D, beta=b, rho=rho)), lw=1.0,
                label=f"1D with holdup (B2), beta = {b:g}")
    if fit is not None:
        ub = holdup_velocity(xx, P=float(fit.P), L0=L0, f=float(fit.f), D=D, beta=float(fit.beta), rho=rho)
        ax.plot(xx, np.asarray(ub), "r-", lw=2.0,
                label=f"fitted: beta = {float(fit.beta):.4f} +- {float(fit.beta_stderr):.1g}")
    return _finish(ax, "front travel x (m)", "front velocity (m/s)")


def plot_inner_length(ax, x, inner_length, estimate=None):
    """Fig. 6a style: inner slug length (m) against front travel (m), with the linear fit of Eq. (13)."""
    x = np.asarray(x, float)
    ax.plot(x, np.asarray(inner_length, float), "o", ms=2.5, color="0.3", label="SPH inner length x_f - x_t")
    if estimate is not None:
        lo, hi = estimate.window
        xx = np.linspace(lo, hi, 50)
        ax.plot(xx, estimate.intercept + estimate.slope * xx, "r-", lw=1.8,
                label=f"linear fit: slope {estimate.slope:.4f}, beta = {estimate.beta:.4f}")
    return _finish(ax, "front travel x (m)", "inner length (m)")


def plot_beta_estimates(ax, length_estimate=None, tail_estimate=None, fit=None):
    """Fig. 6b style: beta against front travel from Eq. (13) (series and fit) and from the tail depth."""
    if length_estimate is not None:
        ax.plot(length_estimate.x_mid, length_estimate.beta_series, ".", ms=3, color="0.55",
                label="Eq. (13), finite differences")
        ax.axhline(length_estimate.beta, color="k", lw=1.5, label=f"Eq. (13), linear fit: {length_estimate.beta:.4f}")
    if tail_estimate is not None:
        ax.plot(tail_estimate.x, tail_estimate.beta, "s-", ms=3, color="tab:blue", lw=0.8,
                label="tail depth (Sec. 4.3)")
    if fit is not None:
        ax.axhline(float(fit.beta), color="r", lw=1.5, ls="--", label=f"fit to u(x): {float(fit.beta):.4f}")
    ax.set_ylim(-0.05, 0.2)
    return _finish(ax, "front travel x (m)", "holdup coefficient beta")


def holdup_figure(path, *, x, u, params, fit=None, inner_length=None, length_estimate=None,
                  tail_estimate=None, title=None, dpi=130):
    """The picture ``jslug fit-beta`` writes: Fig. 4 style (top) and, where data allow, Fig. 6 (bottom).

    Args:
        path: PNG path.  x, u: front travel (m) and velocity (m/s).
        params: dict(P, L0, f, D, rho) of the 1D model.  fit: a FitResult.
        inner_length, length_estimate, tail_estimate: for the Fig. 6 panels (optional).
    """
    bottom = inner_length is not None or tail_estimate is not None
    fig = Figure(figsize=(11, 8.5 if bottom else 4.8), dpi=dpi, layout="constrained")
    if bottom:
        gs = fig.add_gridspec(2, 2)
        ax4 = fig.add_subplot(gs[0, :])
        ax6a, ax6b = fig.add_subplot(gs[1, 0]), fig.add_subplot(gs[1, 1])
    else:
        ax4 = fig.add_subplot(1, 1, 1)
    kw = {k: params[k] for k in ("P", "L0", "f", "D", "rho")}
    plot_velocity_vs_travel(ax4, x, u, fit=fit, **kw)
    ax4.set_title(title or "front velocity against travel: SPH and the 1D models")
    if bottom:
        if inner_length is not None:
            plot_inner_length(ax6a, x, inner_length, length_estimate)
        plot_beta_estimates(ax6b, length_estimate, tail_estimate, fit)
    fig.savefig(path, dpi=dpi)
    return path


# ----------------------------------------------------------------------------- bent pipes (Sec. 5)
def plot_monitor(ax, result, k: int = 0, *, window=None, raw=True):
    """Fig. 12: pressure at monitor point k (Eq. 14), its moving average (Eq. 15) and rho u_avg^2.

    Pressures in bar (1 bar = 1e5 Pa) against time in s.
    """
    m = result.monitor(k, window)
    w = result.scene.solver.monitor_window if window is None else window
    if raw:
        ax.plot(m["t"], m["p"] / 1e5, color="0.7", lw=0.6, label="Eq. (14), every sample")
    ax.plot(m["t_avg"], m["p_avg"] / 1e5, color="C0", lw=1.6, label=f"Eq. (15), {w * 1e3:g} ms average")
    ax.plot(m["t"], m["rho_u2"] / 1e5, color="C3", lw=1.0, ls="--", label=r"$\rho u_{avg}^2$ (inner slug)")
    # a run-away particle at the end of a failed run can spike Eq. (14) by orders of
    # magnitude: keep the axis on the averaged signal and the estimate
    scale = [np.nanmax(a) for a in (m["p_avg"], m["rho_u2"]) if len(a) and np.isfinite(a).any()]
    raw = m["p"][np.isfinite(m["p"])]
    if raw.size:
        scale.append(float(np.percentile(raw, 99)))
    if scale and max(scale) > 0:
        lo = min(0.0, float(np.nanmin(m["p_avg"])) / 1e5 if np.isfinite(m["p_avg"]).any() else 0.0)
        ax.set_ylim(lo * 1.1, 1.25 * max(scale) / 1e5)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("gauge pressure (bar)")
    ax.set_title(f"monitor point ({m['point'][0]:g}, {m['point'][1]:g}) m")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return m


def _zoom(ax, result, k, s_c, half, cmap, vmin, vmax, title):
    snaps, sc = result.snapshots, result.scene
    x_k = np.asarray(snaps["x"][k], float)
    p_k = np.asarray(snaps["p"][k], float)
    act = np.asarray(snaps["active"][k], bool)
    if "parked" in snaps:
        act = act | np.asarray(snaps["parked"][k], bool)
    c = _point_at(sc.get_conduit(), s_c)
    xl, yl = (c[0] - half, c[0] + half), (c[1] - half, c[1] + half)
    plot_particles(ax, x_k, p_k, act, cmap=cmap, d=sc.d, xlim=xl, ylim=yl, equal_aspect=True, walls=sc,
                   vmin=vmin, vmax=vmax, colorbar=False)
    ax.set_title(title, fontsize="small")


def colour_range(fields):
    """(vmin, vmax) for one colour scale over several outputs' fields: the medians of their 0.5th
    and of their 99.5th percentiles, the typical output's range. A failed run's last output may
    hold a run-away pressure, and one output of a pressure surge (an impact) would otherwise
    leave every other output in one colour; such an output saturates instead. (None, None) when
    nothing is finite."""
    lo, hi = [], []
    for f in fields:
        f = f[np.isfinite(f)]
        if len(f):
            lo.append(float(np.percentile(f, 0.5)))
            hi.append(float(np.percentile(f, 99.5)))
    return (float(np.median(lo)), float(np.median(hi))) if lo else (None, None)


def pipe_figure(result, path, *, times=None, half=None, dpi=120, cmap="viridis"):
    """Picture of a run in a long (bent) pipe, saved as PNG; returns ``path``.

    Top: the whole layout with the particles of the last good output. Middle rows:
    for each time in ``times`` (default: four outputs spread over the run) zooms of
    2 ``half`` (default 2.5 D) around the tail and the front (centred on the separation
    points x_t and x_f, where the free surfaces meet the inner slug), coloured by pressure,
    as in Figs. 8, 10 and 11. Bottom: the monitor history (Fig. 12) when recorded.
    """
    sc = result.scene
    dg = result.diagnostics
    k_last = last_output(result)
    if k_last is None:
        raise ValueError("the result has no particle snapshots to draw")
    D = sc.D or 10 * sc.d
    half = 2.5 * D if half is None else half
    tk = np.asarray(dg["time"])
    if times is None:
        ks = sorted(set(np.linspace(0, k_last, 4).round().astype(int)))
    else:
        ks = [int(np.argmin(np.abs(tk[: k_last + 1] - t))) for t in times]
    has_mon = bool(getattr(result, "monitors", None)) and "p" in result.monitors and len(result.monitors["p"])
    rows = 1 + len(ks) + (1 if has_mon else 0)
    fig = Figure(figsize=(12, 2.6 + 2.6 * len(ks) + (3.2 if has_mon else 0)), dpi=dpi, layout="constrained")
    gs = fig.add_gridspec(rows, 2, height_ratios=[1.0] + [1.0] * len(ks) + ([1.2] if has_mon else []))
    snaps = result.snapshots
    vmin, vmax = colour_range([np.asarray(snaps["p"][k], float)[np.asarray(snaps["active"][k], bool)] for k in ks])
    ax0 = fig.add_subplot(gs[0, :])
    x_k = np.asarray(snaps["x"][k_last], float)
    act = np.asarray(snaps["active"][k_last], bool)
    if "parked" in snaps:
        act = act | np.asarray(snaps["parked"][k_last], bool)
    sc_ = plot_particles(ax0, x_k, np.asarray(snaps["p"][k_last], float), act, cmap=cmap, d=sc.d,
                         walls=sc, s=1.0, vmin=vmin, vmax=vmax, colorbar=False)
    walls = _walls(sc)
    if walls and hasattr(walls[0], "outline"):
        xy = np.concatenate([w.outline() for w in walls])
        ax0.set_xlim(xy[:, 0].min() - D, xy[:, 0].max() + D)
        ax0.set_ylim(xy[:, 1].min() - D, xy[:, 1].max() + D)
    for m in (sc.monitors or []):
        ax0.plot([m[0]], [m[1]], "rx")
    state = "" if result.status == "completed" else \
        f"  [{result.status}: {result.fault}]" if result.fault else f"  [{result.status}]"
    ax0.set_title(f"{sc.name}: t = {tk[k_last]:.4g} s{state}")
    for r, k in enumerate(ks, start=1):
        for c, (name, what, fallback) in enumerate((("x_t", "tail", "tail_position"),
                                                    ("x_f", "front", "front_position"))):
            ax = fig.add_subplot(gs[r, c])
            s_c = float(dg[name][k]) if name in dg else math.nan
            if not math.isfinite(s_c):  # no surface there: the last / first particle
                s_c = float(dg[fallback][k])
            else:  # the tail lies behind x_t, the front ahead of x_f
                s_c += (-0.5 if what == "tail" else 0.5) * half
            if not math.isfinite(s_c):
                ax.set_axis_off()
                continue
            _zoom(ax, result, k, s_c, half, cmap, vmin, vmax, f"{what}, t = {tk[k]:.4g} s, s = {s_c:.3g} m")
            for m in (sc.monitors or []):
                ax.plot([m[0]], [m[1]], "rx")
    fig.colorbar(sc_, ax=ax0, label="p (Pa)")
    if has_mon:
        plot_monitor(fig.add_subplot(gs[rows - 1, :]), result)
    fig.savefig(path, dpi=dpi)
    return path


def animate_pipe(result, path, *, follow="front", half=None, fps=10, dpi=90, cmap="viridis", every=1):
    """Animation of the stored outputs (every ``every``-th), zoomed on the front (or ``follow='tail'``).

    Written as GIF with Pillow (a matplotlib dependency) or, for a path ending in
    ``.mp4``, with ffmpeg where it is installed (a clear error otherwise). Returns ``path``.
    """
    from matplotlib import animation
    import matplotlib.pyplot as plt
    sc, dg, snaps = result.scene, result.diagnostics, result.snapshots
    if follow not in ("front", "tail"):
        raise ValueError(f"follow must be 'front' or 'tail', got {follow!r}")
    str_path = str(path)
    if str_path.endswith(".mp4"):
        if not animation.FFMpegWriter.isAvailable():
            raise RuntimeError("writing MP4 needs ffmpeg on the PATH; install it or write a .gif")
        writer = animation.FFMpegWriter(fps=fps)
    else:
        writer = animation.PillowWriter(fps=fps)
    D = sc.D or 10 * sc.d
    half = 2.5 * D if half is None else half
    name = f"{follow}_position"
    n = (last_output(result) or 0) + 1
    p_all = np.asarray(snaps["p"][:n], float)[np.asarray(snaps["active"][:n], bool)]
    p_all = p_all[np.isfinite(p_all)]
    vmin, vmax = (float(p_all.min()), float(p_all.max())) if len(p_all) else (None, None)
    fig, ax = plt.subplots(figsize=(6, 6), dpi=dpi)

    def draw(k):
        ax.clear()
        s_c = float(dg[name][k])
        if math.isfinite(s_c):
            _zoom(ax, result, k, s_c, half, cmap, vmin, vmax, f"{follow}, t = {float(dg['time'][k]):.4g} s")
        return ()

    if not (isinstance(every, int) and every >= 1):
        raise ValueError(f"every must be a positive integer (a frame stride), got {every!r}")
    anim = animation.FuncAnimation(fig, draw, frames=range(0, n, every), blit=False)
    try:
        anim.save(str_path, writer=writer)
    finally:
        plt.close(fig)
    return path
