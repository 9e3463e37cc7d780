"""Preset scenes. ``jslug scenes`` lists them; every preset takes keyword overrides.

Variants of :func:`horizontal_slug` (paper values):
- ``sec3.2``: L0 = 2 m, D = 0.1 m, P = 5e5 Pa, no friction, d = 5 mm (9223 particles).
- ``sec4-p1e5``: L0 = 1 m, D = 0.01 m, f = 0.02, P = 1e5 Pa, d = 0.5 mm, dt = 1e-5 s (46,023 particles).
- ``sec4-p1e6``: as sec4-p1e5 with P = 1e6 Pa, dt = 5e-6 s.
- ``coarse``: sec4-p1e5 at d = D / 6.06 (7 rows), dt = 5e-5 s, t_end = 0.08 s: the CLI's default
  scene (about two minutes on 2 cores).

Artificial viscosity. The paper's model is inviscid. Its tail face, pushed by the
gas, is Rayleigh-Taylor unstable (growth rate sqrt(a k), fastest at the particle
scale); the paper damps the particle scale with particle collisions. The presets
declare the 'viscosity' effect with nu = NU_ALPHA h sqrt(2 P / rho): it vanishes
linearly as h -> 0, and it does not act on a plug flow (a uniform velocity has
no Laplacian) or at the free-slip walls. Pass ``nu=0`` and effects without
'viscosity' for the paper's inviscid scheme. :func:`horizontal_slug` (and so
:func:`inclined_straight_pipe`) stores the rule, ``nu = "auto"`` (resolved when the
scene is built: it follows d, P and rho, also in a written scene file);
:func:`bozkus_pipe` and :func:`u_bend` store the number.

Time step. A preset whose d, P or rho is overridden without a dt gets the dt of
its own CFL number: C0 = dt0 sqrt(2 |P0| / rho0) / h0 at its defaults (coarse 0.29,
sec3.2 0.084, sec4-p1e5 0.19, sec4-p1e6 0.30), dt = min(C0, solver.cfl_max) h / U
(U the pre-run speed scale of :mod:`jslug.scene`, within the explicit viscous limit
0.125 h^2 / nu), rounded down to a whole fraction of output_interval. A written scene
file holds dt as a number: after editing d or P there, the pre-run check refuses a dt
past the limit and names the largest admissible one (or use solver.adaptive_dt).
"""
from __future__ import annotations

import inspect
import math
import numbers
from dataclasses import fields

import numpy as np

from .errors import check_keys
from .scene import NU_ALPHA, WALL_ROW_TOLERANCE, Block, Scene, Solver, auto_viscosity
from .geometry import Centreline, Conduit, LineWall, PipeConduit
from .kernels import smoothing_length

HORIZONTAL_VARIANTS = {
    "sec3.2": dict(L0=2.0, D=0.1, P=5e5, f=0.0, d=0.005, dt=2e-5, t_end=0.25, output_interval=0.01),
    "sec4-p1e5": dict(L0=1.0, D=0.01, P=1e5, f=0.02, d=5e-4, dt=1e-5, t_end=0.4, output_interval=0.005),
    "sec4-p1e6": dict(L0=1.0, D=0.01, P=1e6, f=0.02, d=5e-4, dt=5e-6, t_end=0.4, output_interval=0.0025),
    # 7 hexagonal rows fill D exactly (d = D / (7 sqrt(3)/2)): the wall rows sit dy/2 from the walls
    "coarse": dict(L0=1.0, D=0.01, P=1e5, f=0.02, d=0.01 / (7 * math.sqrt(3) / 2), dt=5e-5, t_end=0.08,
                   output_interval=0.002),
}

_SCENE_KEYS = tuple(f.name for f in fields(Scene))


def _finite(*vals) -> bool:
    return all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v) for v in vals)


def _speed_scale(sc: Scene) -> float:
    """An upper bound of :meth:`Scene.velocity_scale` (m/s) without filling the lattice: the
    fluid's extent from the blocks' bounding box (and the explicit positions)."""
    lo, hi, u = np.full(2, np.inf), np.full(2, -np.inf), 0.0
    for b in sc.blocks:
        lo = np.minimum(lo, [b.x0, b.y0])
        hi = np.maximum(hi, [b.x0 + b.length + sc.d, b.y0 + b.height])
        u = max(u, math.hypot(*b.velocity))
    if sc.positions is not None and len(sc.positions):
        x = np.asarray(sc.positions, float).reshape(-1, 2)
        lo, hi = np.minimum(lo, x.min(axis=0)), np.maximum(hi, x.max(axis=0))
    if sc.velocities is not None and len(sc.velocities):
        u = max(u, float(np.max(np.hypot(*np.asarray(sc.velocities, float).reshape(-1, 2).T))))
    extent = float(np.max(hi - lo)) if np.all(hi >= lo) else 0.0
    g = abs(sc.g) if "gravity" in sc.effects else 0.0
    p = abs(sc.P) if "drive" in sc.effects else 0.0
    return max(u, math.sqrt(2.0 * p / sc.rho), math.sqrt(2.0 * g * extent))


def _cfl_dt(sc: Scene, dt0: float, d0: float, P0: float, rho0: float = 1000.0) -> float:
    """dt, s, of ``sc`` at the CFL number its preset has at its defaults (module docstring):
    C0 = dt0 sqrt(2 |P0| / rho0) / h(d0), dt = min(C0, cfl_max) h / U, within the explicit
    viscous limit, rounded down to a whole fraction of the output interval. ``dt0`` where an
    input is invalid (validation then names it)."""
    try:
        if not (_finite(sc.d, sc.P, sc.rho, sc.g, sc.output_interval, sc.solver.cfl_max)
                and sc.d > 0 and sc.rho > 0 and sc.output_interval > 0 and sc.solver.cfl_max > 0):
            return dt0
        U = _speed_scale(sc)
        if not (math.isfinite(U) and U > 0):
            return dt0
        C0 = dt0 * math.sqrt(2.0 * abs(P0) / rho0) / smoothing_length(d0)
        dt = min(C0, sc.solver.cfl_max) * sc.h / U
        nu = sc.resolved_nu if "viscosity" in sc.effects else 0.0
        if _finite(nu) and nu > 0:
            dt = min(dt, 0.125 * sc.h**2 / nu)  # jslug.effects.viscosity's explicit limit
        return sc.output_interval / math.ceil(sc.output_interval / dt)
    except (TypeError, ValueError, AttributeError):
        return dt0


def horizontal_slug(variant: str = "coarse", **overrides) -> Scene:
    """A block-shaped slug at rest in a horizontal pipe, pushed by P from the left (Fig. 1).

    Args:
        variant: one of ``HORIZONTAL_VARIANTS`` (module docstring).
        overrides: L0, D, P, f, d, dt, t_end, output_interval, theta, effects, solver (a
            :class:`Solver` or a preset name, see :data:`jslug.SOLVER_PRESETS`), name, ...;
            ``hybrid=True`` adds the 'hybrid' effect (Appendix A) to the effects.
            Without ``nu`` the scene holds ``nu = "auto"`` (where P != 0 and 'viscosity' is
            declared or effects are left to the preset); with d, P or rho changed and no
            ``dt``, dt keeps the variant's CFL number (module docstring).
    """
    if variant not in HORIZONTAL_VARIANTS:
        raise ValueError(f"unknown variant {variant!r} of horizontal_slug; known: {', '.join(HORIZONTAL_VARIANTS)}")
    p = dict(HORIZONTAL_VARIANTS[variant])
    p.update(overrides)
    L0, D = p.pop("L0"), p["D"]
    if not (isinstance(L0, (int, float)) and math.isfinite(L0) and L0 > 0):
        raise ValueError(f"L0 (initial slug length, m) must be positive, got {L0!r}")
    effects = p.pop("effects", None)
    if isinstance(effects, str):
        effects = (effects,)
    use_hybrid = bool(p.pop("hybrid", False))
    rho = p.get("rho", 1000.0)
    ok = _finite(rho, p["P"], p["d"]) and rho > 0
    if "nu" not in p and (effects is None or "viscosity" in effects):
        # the rule, not its value (it follows d, P and rho); 0 for bad inputs, so that validation
        # names the bad parameter instead, and for P = 0 (nothing to damp: the inviscid scheme)
        p["nu"] = "auto" if ok and auto_viscosity(p["d"], p["P"], rho) > 0 else 0.0
    if effects is None:
        nu = p.get("nu", 0.0)
        viscous = (ok and auto_viscosity(p["d"], p["P"], rho) > 0) if nu == "auto" else _finite(nu) and nu > 0
        effects = (("gravity", "free_surface", "shifting", "drive") + (("friction",) if p["f"] > 0 else ())
                   + (("viscosity",) if viscous else ()))
    if use_hybrid and "hybrid" not in effects:
        effects = tuple(effects) + ("hybrid",)
    solver = p.pop("solver", None)
    if solver is None or isinstance(solver, str):
        # density relaxation only where the hexagonal rows fit the pipe (wall rows dy/2 from the walls)
        dy = p["d"] * math.sqrt(3.0) / 2.0
        rows = math.floor(D / dy + 1e-9)
        fits = abs(D - rows * dy) < 2 * WALL_ROW_TOLERANCE * dy  # Scene.validate's test, at both walls
        base = Solver(density_relaxation=0.05 if fits else 0.0)
        solver = base if solver is None else base.with_preset(solver)  # a preset name: over these defaults
    name = p.pop("name", f"horizontal_slug[{variant}]")
    check_keys("horizontal_slug", p, _SCENE_KEYS, extra=("variant", "L0", "hybrid"))
    sc = Scene(name=name, blocks=[Block(0.0, 0.0, L0, D)], effects=tuple(effects), solver=solver, **p)
    ref = HORIZONTAL_VARIANTS[variant]
    if "dt" not in overrides and (sc.d, sc.P, sc.rho) != (ref["d"], ref["P"], 1000.0):
        sc.dt = _cfl_dt(sc, ref["dt"], ref["d"], ref["P"])
    return sc


def inclined_straight_pipe(theta: float = 0.08, L0: float = 1.0, D: float = 0.1, P: float = 5e5,
                           f: float = 0.0, d: float | None = None, **overrides) -> Scene:
    """A slug in a straight pipe rising at angle theta (rad); gravity tilts in the pipe frame.

    Defaults follow Sec. 5 (D = 0.1 m, P = 5 bar, theta = 0.08 rad) with a shorter slug
    and d = D / 10 so it runs in minutes, dt = 1e-4 s (with d, P or rho changed and no
    dt: the same CFL number, module docstring).
    """
    d = D / 10.0 if d is None else d
    derive = "dt" not in overrides
    kw = dict(theta=theta, L0=L0, D=D, P=P, f=f, d=d, dt=overrides.pop("dt", 1e-4),
              t_end=overrides.pop("t_end", 0.1), output_interval=overrides.pop("output_interval", 0.005))
    kw.update(overrides)
    kw.setdefault("name", "inclined_straight_pipe")
    sc = horizontal_slug("coarse", **kw)
    d0 = 0.1 / 10.0  # the default D / 10
    if derive and (sc.d, sc.P, sc.rho) != (d0, 5e5, 1000.0):
        sc.dt = _cfl_dt(sc, 1e-4, d0, 5e5)
    return sc


def hydrostatic_tank(width: float = 0.1, depth: float = 0.1, d: float = 0.005, **overrides) -> Scene:
    """Fluid at rest in an open tank (bottom and side walls), on a square lattice.

    A square lattice with walls d/2 from the outer particles is an exact
    equilibrium of the discrete mirror walls, so any motion is the solver's.
    """
    import numpy as np
    nx, ny = int(round(width / d)), int(round(depth / d))
    X, Y = np.meshgrid((np.arange(nx) + 0.5) * d, (np.arange(ny) + 0.5) * d)
    pos = np.stack([X.ravel(), Y.ravel()], axis=1)
    W = nx * d
    conduit = Conduit(walls=(LineWall((0.0, 0.0), (0.0, 1.0)), LineWall((0.0, 0.0), (1.0, 0.0)),
                             LineWall((W, 0.0), (-1.0, 0.0))), axis=(1.0, 0.0))
    kw = dict(name="hydrostatic_tank", d=d, D=None, conduit=conduit, positions=pos, particle_volume=d * d, dt=2e-4,
              t_end=0.1, output_interval=0.01, effects=("gravity", "free_surface"))
    check_keys("hydrostatic_tank", overrides, _SCENE_KEYS)
    kw.update(overrides)
    return Scene(**kw)


def dam_break_time(a: float, T: float, g: float = 9.81) -> float:
    """Time t, s, of the dimensionless dam-break time T = t sqrt(2 g / a) (column width a, m)."""
    return T / math.sqrt(2.0 * g / a)


def dam_break(a: float = 0.1, a_over_d: int = 40, T_end: float = 8.0, T_out: float = 0.25,
              scheme: str = "compatible", **overrides) -> Scene:
    """A column of water a wide and 2a high collapses in a tank 4a wide (free-slip walls).

    The classic test of a free-surface solver: the surge runs along the bottom, hits the far
    wall at T = t sqrt(2 g / a) of about 2.4, climbs it and falls back as a plunging jet.
    The column fills a square lattice whose outer particles sit d/2 from the walls (an
    equilibrium of the mirror walls). Inviscid; the time step is adaptive (CFL 0.25),
    ``dt`` its largest value. The tank is open at the top, 4a high by default (no lid).

    Args:
        a: column width, m.  a_over_d: particles across the column (a / d, an integer).
        T_end, T_out: end time and output interval in units of sqrt(a / (2 g)).
        scheme: ``solver.scheme`` ('compatible' by default: the paper's scheme, inviscid,
            lets particles run away at the impact).
        overrides: any :class:`Scene` field (``solver=`` replaces the default solver).
    """
    if not (isinstance(a, (int, float)) and math.isfinite(a) and a > 0):
        raise ValueError(f"a (column width, m) must be positive, got {a!r}")
    if not (isinstance(a_over_d, int) and a_over_d >= 4):
        raise ValueError(f"a_over_d (particles across the column) must be an integer >= 4, got {a_over_d!r}")
    d = a / a_over_d
    nx, ny = a_over_d, 2 * a_over_d
    X, Y = np.meshgrid((np.arange(nx) + 0.5) * d, (np.arange(ny) + 0.5) * d)
    pos = np.stack([X.ravel(), Y.ravel()], axis=1)
    W = 4.0 * a
    conduit = Conduit(walls=(LineWall((0.0, 0.0), (0.0, 1.0)), LineWall((0.0, 0.0), (1.0, 0.0)),
                             LineWall((W, 0.0), (-1.0, 0.0))), axis=(1.0, 0.0))
    g = float(overrides.get("g", 9.81))
    t_unit = dam_break_time(a, 1.0, g)
    # outputs on a whole number of largest steps: dt_max = T_out t_unit / n
    U = math.sqrt(2.0 * g * 2.0 * a)
    n = max(1, math.ceil(T_out * t_unit / (0.25 * 1.5 * d / U)))
    dt = T_out * t_unit / n
    kw = dict(name="dam_break", d=d, D=None, conduit=conduit, positions=pos, particle_volume=d * d, dt=dt,
              t_end=T_end * t_unit, output_interval=T_out * t_unit,
              effects=("gravity", "free_surface", "shifting"),
              solver=Solver(scheme=scheme, adaptive_dt=True))  # the guard follows the scheme ("auto")
    check_keys("dam_break", overrides, _SCENE_KEYS)
    kw.update(overrides)
    return Scene(**kw)


def pipe_lattice(centreline: Centreline, D: float, s0: float, s1: float, d: float):
    """Particles (n, 2) filling a pipe for centreline arc length s in [s0, s1], m.

    Rows run parallel to the walls, ``d sqrt(3)/2`` apart and centred across D, as
    :class:`Block` does in a straight pipe; along its own length every row holds a
    particle every d, odd rows shifted by d/2. In a straight piece this is the
    hexagonal lattice; in a bend each row follows its own radius (spacing d along the
    row, the row spacing unchanged), so the walls see the same layout everywhere.
    """
    dy = d * math.sqrt(3.0) / 2.0
    rows = int(math.floor(D / dy + 1e-9))
    if rows < 1 or s1 < s0:
        raise ValueError(f"pipe_lattice: no particle fits (D = {D} m, d = {d} m, s in [{s0}, {s1}] m)")
    q0 = -0.5 * D + 0.5 * (D - (rows - 1) * dy)
    # piecewise-linear map from centreline s to a row's own length: d(row)/ds = 1 - k q
    tab = centreline.table()
    knots = [min(s0, tab[0][4])] + [r[4] + r[3] for r in tab]
    knots[-1] = max(knots[-1], s1)
    curv = [0.0 if r[0] == 0 else r[7] / r[6] for r in tab]
    xs = []
    for r in range(rows):
        q = q0 + r * dy
        u_knots = np.concatenate([[0.0], np.cumsum([(knots[k + 1] - knots[k]) * (1 - curv[k] * q)
                                                    for k in range(len(tab))])])
        u0, u1 = np.interp([s0, s1], knots, u_knots)
        u = u0 + (d / 2.0 if r % 2 else 0.0) + d * np.arange(int(round((u1 - u0) / d)) + 1)
        u = u[u <= u1 + 1e-9 + (d / 2.0 if r % 2 else 0.0)]
        s = np.interp(u, u_knots, knots)
        xs.append(centreline.point(s, np.full_like(s, q)))
    return np.concatenate(xs)


def bozkus_layout(D: float = 0.1, theta: float = 0.08, L_main: float = 12.0, R_elbow: float = 0.2,
                  R_lower: float = 1.0, theta_dip: float = 0.0, L_up: float = 4.0, L_out: float = 1.0):
    """The Sec. 5 pipe (Bozkus et al.): dip leg, lower bend, main pipe, elbow, outlet.

    Pipe frame as the paper's: x along the main pipe (rising at theta in the lab;
    gravity tilts), the main pipe's lower wall on y = 0 from x = 0, upper wall on y = D.
    The paper gives D, theta, the 12 m main pipe and the monitor point; the rest are
    choices (parameters here):

    - ``L_main``: x of the elbow's outer wall after the turn, so the main pipe with its
      elbow spans x in [0, L_main]; the elbow is a 90-degree arc of centreline radius
      ``R_elbow`` (default 2 D, a long-radius elbow) turning down, followed by a straight
      outlet leg of length ``L_out`` (it does not end: the run stops first). With the
      defaults the monitor point (11.965, -0.09) lies in the elbow, 27 mm from the outer
      wall that the slug hits, 74 degrees into the turn (0.223 m from the arc's centre at
      (11.75, -0.15)). A tight elbow (R_elbow = D, inner wall radius D/2) throws a
      one-particle jet along the outer wall of the outlet that the coarse runs do not
      survive (measured at d = 12.8 mm).
    - upstream: a straight leg of length ``L_up`` descending at ``theta_dip`` below the
      lab horizontal (default 0: horizontal), joined to the main pipe by the lower bend
      of radius ``R_lower`` turning by theta + theta_dip; its low point is the dip.

    Returns:
        (PipeConduit, dict of section positions: s_main0, s_elbow0, s_elbow1, s_outlet).
    """
    turn = theta + theta_dip
    pieces = [("line", L_up)]
    if turn > 0:
        pieces.append(("arc", R_lower, turn))
    elif turn < 0:
        raise ValueError(f"theta + theta_dip = {turn} rad < 0: the upstream leg would rise into the main pipe; "
                         "use theta_dip >= -theta")
    x_e = L_main - R_elbow - 0.5 * D
    if x_e <= 0:
        raise ValueError(f"L_main = {L_main} m leaves no straight main pipe before the elbow (R_elbow = {R_elbow} m)")
    pieces += [("line", x_e), ("arc", R_elbow, -math.pi / 2), ("line", L_out)]
    # the lower bend ends at (0, D/2) heading +x; walk back to the upstream start
    if turn > 0:
        bend0 = np.array([-R_lower * math.sin(turn), 0.5 * D + R_lower * (1 - math.cos(turn))])
    else:
        bend0 = np.array([0.0, 0.5 * D])
    start = bend0 - L_up * np.array([math.cos(turn), -math.sin(turn)])
    cl = Centreline(start=tuple(start), heading=-turn, pieces=tuple(pieces))
    main = [k for k, r in enumerate(cl.section_bounds()) if r[0] == "line"][1]
    pc = PipeConduit(cl, D, hybrid_piece=main)
    return pc, bozkus_marks(pc)


def bozkus_marks(conduit: PipeConduit) -> dict:
    """Arc lengths (m) of a Bozkus layout's sections: s_bend0 (end of the dip leg), s_main0,
    s_elbow0, s_elbow1 (start of the outlet leg); the main pipe is the hybrid piece."""
    b = conduit.centreline.section_bounds()
    main = conduit.hybrid_piece
    return {"s_bend0": b[0][2], "s_main0": b[main][1], "s_elbow0": b[main][2], "s_elbow1": b[main + 1][2]}


def bozkus_pipe(L0: float = 3.0, *, d: float = 0.006, dt: float | None = None, P: float = 5e5, f: float = 0.02,
                D: float = 0.1, theta: float = 0.08, hybrid: bool = True, monitor=(11.965, -0.09),
                t_end: float | None = None, output_interval: float = 0.005, layout: dict | None = None,
                **overrides) -> Scene:
    """Sec. 5: a slug of length L0 at rest in the dip, pushed by P up the 12 m pipe into the elbow.

    Paper values: D = 0.1 m, theta = 0.08 rad, P = 5e5 Pa, d = 0.006 m, dt = 1e-5 s (dt left
    out with d, P or rho changed: the paper's CFL number, module docstring),
    monitor (11.965, -0.09) m. Not in the paper (choices, see :func:`bozkus_layout`):
    the bend radii, the dip, and f = 0.02 (the Sec. 4 value; with it the 1D model
    of Appendix B gives the paper's 30 m/s and 4.5 m at the elbow for L0 = 5 m).
    The slug's front starts d/2 before the lower bend. Solver: the defaults with
    ``wall_gap = 0.5`` (particles kept d/2 off the walls: the thin holdup film the 5 bar
    drive leaves on 12 m of pipe otherwise sits at d/4, where its own wall images are
    d/2 away; at d = 12.8 mm a 1.5 m slug then got 14 ms further before a run-away).
    A solver given as a Solver object is used as given; a dict or a preset name is set over
    these defaults. Effects: gravity, friction,
    free surface, shifting, drive, bends, monitors, viscosity (module docstring) and
    hybrid (on the main pipe only).

    Args:
        L0: initial slug length, m.  layout: keyword arguments of :func:`bozkus_layout`.
        t_end: end time, s; default: when the 1D model of Appendix B (beta = 0.04, same
            P, f, theta) has the front at the elbow, plus 1.5 slug passages there.
        hybrid: add the hybrid model.  monitor: the monitor point (x, y), m, or None.
        overrides: further :class:`Scene` fields (solver, effects, nu, name, ...).
    """
    if not (isinstance(L0, (int, float)) and math.isfinite(L0) and L0 > 0):
        raise ValueError(f"L0 (initial slug length, m) must be positive, got {L0!r}")
    lay = dict(layout or {})
    check_keys("layout", lay, [k for k in inspect.signature(bozkus_layout).parameters if k not in ("D", "theta")])
    check_keys("bozkus_pipe", overrides, _SCENE_KEYS)
    if isinstance(overrides.get("solver"), dict):
        check_keys("solver", overrides["solver"], [f.name for f in fields(Solver)])
    lay.setdefault("L_up", L0 + 1.0)
    conduit, marks = bozkus_layout(D=D, theta=theta, **lay)
    s1 = marks["s_bend0"] - 0.5 * d
    s0 = s1 - L0
    if s0 < 0:
        raise ValueError(f"L0 = {L0} m does not fit the upstream leg (L_up = {lay['L_up']} m): raise layout['L_up']")
    pos = pipe_lattice(conduit.centreline, D, s0, s1 - 0.5 * d, d)
    effects = overrides.pop("effects", None)
    nu = overrides.pop("nu", None)
    rho = overrides.get("rho", 1000.0)
    if nu is None:
        nu = NU_ALPHA * 1.5 * d * math.sqrt(2.0 * abs(P) / rho) if rho > 0 and math.isfinite(P) else 0.0
    if effects is None:
        effects = (("gravity", "free_surface", "shifting", "drive", "bends") + (("friction",) if f > 0 else ())
                   + (("viscosity",) if nu == "auto" or (_finite(nu) and nu > 0) else ())
                   + (("monitors",) if monitor is not None else ())
                   + (("hybrid",) if hybrid else ()))
    if t_end is None:
        t_end = _elbow_time(L0, P, f, D, theta, marks["s_elbow0"] - s1, rho, output_interval)
    kw = dict(name=f"bozkus_pipe[L0={L0:g}]", d=d, D=D, conduit=conduit, positions=pos, P=P, f=f, theta=theta,
              nu=nu, dt=1e-5 if dt is None else dt, t_end=t_end, output_interval=output_interval,
              effects=(effects,) if isinstance(effects, str) else tuple(effects),
              monitors=[list(monitor)] if monitor is not None else [], solver=Solver(wall_gap=0.5))
    if isinstance(overrides.get("solver"), dict):
        overrides["solver"] = Solver(**{"wall_gap": 0.5, **overrides["solver"]})
    elif isinstance(overrides.get("solver"), str):  # a preset name: over this scene's defaults
        overrides["solver"] = Solver(wall_gap=0.5).with_preset(overrides["solver"])
    kw.update(overrides)
    sc = Scene(**kw)
    if dt is None and (sc.d, sc.P, sc.rho) != (0.006, 5e5, 1000.0):
        sc.dt = _cfl_dt(sc, 1e-5, 0.006, 5e5)  # the paper's dt at its d and P: the same CFL number
    return sc


def _elbow_time(L0, P, f, D, theta, travel, rho, step):
    """1D arrival at the elbow plus 1.5 L0 / u there, rounded up to ``step``, s."""
    from . import oned
    sol = oned.integrate(P=P, L0=L0, f=f, D=D, beta=0.04, theta=theta, t_end=3.0, n_steps=6000, rho=rho)
    x, u = np.asarray(sol.x), np.asarray(sol.u)
    j = int(np.searchsorted(x, travel))
    if j >= len(x) or not np.isfinite(u[j]) or u[j] <= 0:
        return 1.0
    return round(math.ceil((float(sol.t[j]) + 1.5 * L0 / float(u[j])) / step) * step, 9)


def u_bend(D: float = 0.1, R: float = 0.15, depth: float = 0.1, d: float = 0.01, **overrides) -> Scene:
    """Fluid at rest in a U-shaped bend (two vertical legs joined by a half circle).

    The pipe runs down the left leg, round the half circle of centreline radius R
    about (0, 0) and up the right leg; the fluid fills the bend and both legs to
    ``depth`` above the bend's centre (y = depth). Hydrostatic: p = rho g (depth - y).
    Lattice: :func:`pipe_lattice` (rows along the walls). Effects: gravity, free surface,
    bends and a small viscosity nu = NU_ALPHA h sqrt(2 g (depth + R + D/2)): the inviscid
    scheme's free surface is unstable at the particle scale (module docstring), also in a
    straight tank filled on a lattice that does not fit its walls.
    """
    cl = Centreline(start=(-R, depth + 0.5), heading=-math.pi / 2,
                    pieces=(("line", depth + 0.5), ("arc", R, math.pi), ("line", depth + 0.5)))
    conduit = PipeConduit(cl, D)
    pts = pipe_lattice(cl, D, 0.0, cl.length, d)
    pts = pts[pts[:, 1] < depth]
    nu = NU_ALPHA * 1.5 * d * math.sqrt(2.0 * 9.81 * (depth + R + 0.5 * D))
    kw = dict(name="u_bend", d=d, D=D, conduit=conduit, positions=pts, dt=2e-4, t_end=0.1, nu=nu,
              output_interval=0.01, effects=("gravity", "free_surface", "bends", "viscosity"))
    check_keys("u_bend", overrides, _SCENE_KEYS)
    kw.update(overrides)
    return Scene(**kw)


PRESETS = {
    "horizontal_slug": horizontal_slug,
    "inclined_straight_pipe": inclined_straight_pipe,
    "hydrostatic_tank": hydrostatic_tank,
    "dam_break": dam_break,
    "bozkus_pipe": bozkus_pipe,
    "u_bend": u_bend,
}


def default_scene() -> Scene:
    """The CLI's embedded default: ``horizontal_slug('coarse')``."""
    return horizontal_slug("coarse")
