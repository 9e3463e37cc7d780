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
'viscosity' for the paper's inviscid scheme.
"""
from __future__ import annotations

import math

from .scene import Block, Scene, Solver
from .geometry import Conduit, LineWall

NU_ALPHA = 0.02

HORIZONTAL_VARIANTS = {
    "sec3.2": dict(L0=2.0, D=0.1, P=5e5, f=0.0, d=0.005, dt=2e-5, t_end=0.25, output_interval=0.01),
    "sec4-p1e5": dict(L0=1.0, D=0.01, P=1e5, f=0.02, d=5e-4, dt=1e-5, t_end=0.4, output_interval=0.005),
    "sec4-p1e6": dict(L0=1.0, D=0.01, P=1e6, f=0.02, d=5e-4, dt=5e-6, t_end=0.4, output_interval=0.0025),
    # 7 hexagonal rows fill D exactly (d = D / (7 sqrt(3)/2)): the wall rows sit dy/2 from the walls
    "coarse": dict(L0=1.0, D=0.01, P=1e5, f=0.02, d=0.01 / (7 * math.sqrt(3) / 2), dt=5e-5, t_end=0.08,
                   output_interval=0.002),
}


def horizontal_slug(variant: str = "coarse", **overrides) -> Scene:
    """A block-shaped slug at rest in a horizontal pipe, pushed by P from the left (Fig. 1).

    Args:
        variant: one of ``HORIZONTAL_VARIANTS`` (module docstring).
        overrides: L0, D, P, f, d, dt, t_end, output_interval, theta, effects, solver, name, ...;
            ``hybrid=True`` adds the 'hybrid' effect (Appendix A) to the effects.
    """
    if variant not in HORIZONTAL_VARIANTS:
        raise ValueError(f"unknown variant {variant!r} of horizontal_slug; known: {', '.join(HORIZONTAL_VARIANTS)}")
    p = dict(HORIZONTAL_VARIANTS[variant])
    p.update(overrides)
    L0, D = p.pop("L0"), p["D"]
    if not (isinstance(L0, (int, float)) and math.isfinite(L0) and L0 > 0):
        raise ValueError(f"L0 (initial slug length, m) must be positive, got {L0!r}")
    effects = p.pop("effects", None)
    use_hybrid = bool(p.pop("hybrid", False))
    if "nu" not in p and (effects is None or "viscosity" in effects):
        h = 1.5 * p["d"]
        rho = p.get("rho", 1000.0)
        ok = isinstance(rho, (int, float)) and rho > 0 and math.isfinite(p["P"]) and math.isfinite(h)
        # left at 0 for bad inputs, so that validation names the bad parameter instead
        p["nu"] = NU_ALPHA * h * math.sqrt(2.0 * abs(p["P"]) / rho) if ok else 0.0
    if effects is None:
        effects = (("gravity", "free_surface", "shifting", "drive") + (("friction",) if p["f"] > 0 else ())
                   + (("viscosity",) if p.get("nu", 0.0) > 0 else ()))
    if use_hybrid and "hybrid" not in effects:
        effects = tuple(effects) + ("hybrid",)
    solver = p.pop("solver", None)
    if solver is None:
        # density relaxation only where the hexagonal rows fit the pipe (wall rows dy/2 from the walls)
        dy = p["d"] * math.sqrt(3.0) / 2.0
        rows = math.floor(D / dy + 1e-9)
        fits = abs(D - rows * dy) < 0.05 * dy
        solver = Solver(density_relaxation=0.05 if fits else 0.0)
    name = p.pop("name", f"horizontal_slug[{variant}]")
    return Scene(name=name, blocks=[Block(0.0, 0.0, L0, D)], effects=tuple(effects), solver=solver, **p)


def inclined_straight_pipe(theta: float = 0.08, L0: float = 1.0, D: float = 0.1, P: float = 5e5,
                           f: float = 0.0, d: float | None = None, **overrides) -> Scene:
    """A slug in a straight pipe rising at angle theta (rad); gravity tilts in the pipe frame.

    Defaults follow Sec. 5 (D = 0.1 m, P = 5 bar, theta = 0.08 rad) with a shorter slug
    and d = D / 10 so it runs in minutes.
    """
    d = D / 10.0 if d is None else d
    kw = dict(theta=theta, L0=L0, D=D, P=P, f=f, d=d, dt=overrides.pop("dt", 1e-4),
              t_end=overrides.pop("t_end", 0.1), output_interval=overrides.pop("output_interval", 0.005))
    kw.update(overrides)
    kw.setdefault("name", "inclined_straight_pipe")
    return horizontal_slug("coarse", **kw)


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
    kw.update(overrides)
    return Scene(**kw)


PRESETS = {
    "horizontal_slug": horizontal_slug,
    "inclined_straight_pipe": inclined_straight_pipe,
    "hydrostatic_tank": hydrostatic_tank,
}


def default_scene() -> Scene:
    """The CLI's embedded default: ``horizontal_slug('coarse')``."""
    return horizontal_slug("coarse")
