"""Where the compatible scheme's pressure in a bend goes wrong: the pressure rise across a
90-degree bend against the free vortex's, fitted over the whole section and over its inner
part only.

The slug of tests/test_bends.py::test_slug_coasts_round_a_bend_with_free_vortex_pressure
(D = 0.1 m, bend radius R = 0.3 m, 2 m/s, nu = 0.002 m^2/s, no gravity, no drive) coasts
for 0.25 s. At each output from 0.2 s to 0.25 s (every 0.01 s), over the particles within 10
degrees of the bend's middle, it fits p = c - rho G^2 / (2 r^2) and compares G^2 with the
square of the circulation Gamma measured from the particles' velocities (1 is the free
vortex); the table gives the mean over those outputs and their standard deviation (the
pressure noise of one snapshot). The fit is repeated leaving out the particles within 1.2 d
and 2.2 d of either wall (one and two rows), for the paper's scheme and the compatible one
with both choices of ``solver.divergence_at`` ('start', the default, and 'end'), at two
spacings; with each, the kernel-sum volume's change over the run.

    python benchmarks/bend_pressure.py      # about 12 minutes on 2 cores

Writes benchmarks/results/bend_pressure.{json,md}.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import jslug
from jslug import scenes
from jslug.geometry import Centreline, PipeConduit
from jslug.scene import Scene

OUT = Path(__file__).parent / "results"
D, R, U, LS, RHO = 0.1, 0.3, 2.0, 0.8, 1000.0
EXCLUDE = (0.0, 1.2, 2.2)   # rows left out next to each wall, in d


T_FIT = (0.2, 0.25)   # outputs fitted, s


def run(scheme, d, at="start"):
    cl = Centreline(start=(-1.0, 0.0), heading=0.0, pieces=(("line", 1.0), ("arc", R, math.pi / 2), ("line", 1.5)))
    pc = PipeConduit(cl, D)
    pos = scenes.pipe_lattice(cl, D, 1.0 - LS - 0.05, 1.0 - 0.05, d)
    _, _, tang, _ = cl.locate(jnp.asarray(pos))
    sc = Scene(name="coasting_bend", d=d, D=D, conduit=pc, positions=pos, velocities=U * np.asarray(tang),
               dt=1e-3 * d / 0.0125, t_end=T_FIT[1], output_interval=0.01, nu=0.002,
               effects=("free_surface", "bends", "shifting", "viscosity"),
               solver=jslug.Solver(scheme=scheme, divergence_at=at))
    r = jslug.simulate(sc)
    fits = {ex: [] for ex in EXCLUDE}
    counts = {ex: [] for ex in EXCLUDE}
    gammas = []
    for k, t in enumerate(r.times):
        if t < T_FIT[0] - 1e-9:
            continue
        x, p, v = (np.asarray(r.snapshots[q][k]) for q in ("x", "p", "v"))
        act, surf = (np.asarray(r.snapshots[q][k]) for q in ("active", "surface"))
        rel = x - np.array([0.0, R])
        rr = np.hypot(*rel.T)
        ang = np.degrees(np.arctan2(rel[:, 0], -rel[:, 1]))
        sector = act & ~surf & (np.abs(ang - 45) < 10)
        ut = np.abs(rel[sector, 0] * v[sector, 1] - rel[sector, 1] * v[sector, 0]) / rr[sector]
        gamma = float(np.sum(ut / rr[sector]) / np.sum(1 / rr[sector] ** 2))
        gammas.append(gamma)
        for ex in EXCLUDE:
            m = sector & (rr > R - D / 2 + ex * d) & (rr < R + D / 2 - ex * d)
            A = np.stack([np.ones(m.sum()), -0.5 * RHO / rr[m] ** 2], 1)
            _, g2 = np.linalg.lstsq(A, p[m], rcond=None)[0]
            fits[ex].append(float(g2 / gamma ** 2))
            counts[ex].append(int(m.sum()))
    vol = np.asarray(r.diagnostics["fluid_volume"])
    row = {"scheme": scheme, "divergence_at": at, "d_mm": d * 1e3, "status": r.status,
           "gamma": float(np.mean(gammas)), "outputs": len(gammas), "volume_change": float(vol[-1] / vol[0] - 1)}
    for ex in EXCLUDE:
        row[f"ratio_ex{ex}"] = float(np.mean(fits[ex]))
        row[f"std_ex{ex}"] = float(np.std(fits[ex]))
        row[f"n_ex{ex}"] = int(round(np.mean(counts[ex])))
    print(row, flush=True)
    return row


def main():
    rows = [run(s, d, a) for d in (0.0125, 0.0125 / 1.5)
            for s, a in (("paper", "start"), ("compatible", "start"), ("compatible", "end"))]
    OUT.mkdir(exist_ok=True)
    (OUT / "bend_pressure.json").write_text(json.dumps(rows, indent=1))
    lines = ["# Pressure rise across a bend over the free vortex's (benchmarks/bend_pressure.py)", "",
             "A slug coasting round a 90-degree bend (D = 0.1 m, R = 0.3 m, 2 m/s, nu = 0.002 m^2/s), "
             "particles within 10 degrees of the bend's middle, at the outputs from 0.2 s to 0.25 s "
             "(every 0.01 s). 1 is the free vortex of the measured circulation. Each cell: the mean "
             "over those outputs +- their standard deviation (one snapshot's pressure noise), and the "
             "particles fitted in brackets. Columns: the fit over the whole section, and leaving out "
             "the particles within 1.2 d and 2.2 d of either wall. 'at' is `solver.divergence_at`; "
             "'volume' the kernel-sum volume's change from 0 to 0.25 s.", "",
             "| scheme | at | d (mm) | status | volume | whole section | rows > 1.2 d from the walls "
             "| rows > 2.2 d from the walls |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cells = " | ".join(f"{r[f'ratio_ex{ex}']:.3f} +- {r[f'std_ex{ex}']:.3f} ({r[f'n_ex{ex}']})"
                           for ex in EXCLUDE)
        lines.append(f"| {r['scheme']} | {r['divergence_at']} | {r['d_mm']:.2f} | {r['status']} "
                     f"| {100 * r['volume_change']:+.2f} % | {cells} |")
    (OUT / "bend_pressure.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
