"""What the compatible scheme costs and buys, against the paper's scheme (issue 17).

Every run is inviscid (no 'viscosity' effect, nu = 0) with shifting on; the compatible
scheme runs with the projection guard off, the paper's scheme with it on (its default):
- the hydrostatic tank (0.05 m, d = 5 mm, 0.1 s): pressure error, largest speed, CG iterations;
- the accuracy study's slug (benchmarks/accuracy_cost.py: L0 = 0.1 m, D = 0.01 m, P = 1e4 Pa,
  f = 0.02, to 0.05 s) at D/d = 8 (CFL 0.25), both schemes; at D/d = 12 the compatible scheme
  at CFL 0.4, 0.2, 0.1 and 0.05 and the paper's at 0.2 and 0.05: status, (B1) error of the
  front velocity (5 ms <= t, travel <= L0 / 2), of the mean axial velocity, the fitted beta,
  the largest speed over the (B1) peak, CG iterations per step, wall time;
- the dam break (jslug.scenes.dam_break, a/d = 20, to T = 8): status, kinetic energy over
  the potential energy released, largest speed over sqrt(4 g a), surge front at T = 2.

    python benchmarks/compatible_scheme.py     # about 15 minutes on 2 cores

Writes benchmarks/results/compatible_scheme.{json,md}.
"""
from __future__ import annotations

import dataclasses
import json
import math
import platform
import time
from pathlib import Path

import jax
import numpy as np

import jslug
from jslug.oned import tanh_velocity
from accuracy_cost import D, F, L0, P, RHO, scene  # noqa: E402 (benchmarks/ is the script's directory)

OUT = Path(__file__).parent / "results"


def solver_of(sc, scheme):
    return dataclasses.replace(sc.solver, scheme=scheme, projection_guard="auto")


def tank(scheme):
    sc = jslug.scenes.hydrostatic_tank(width=0.05, depth=0.05, d=0.005)
    sc = sc.replace(solver=solver_of(sc, scheme))
    t0 = time.perf_counter()
    r = jslug.simulate(sc, t_end=0.1)
    wall = time.perf_counter() - t0
    x0 = r.snapshots["x"][0]
    y_top = x0[:, 1].max()
    H = y_top - x0[:, 1].min()
    err = max(float(np.max(np.abs(r.snapshots["p"][k] - RHO * 9.81 * (y_top - r.snapshots["x"][k][:, 1]))))
              for k in range(1, len(r.times)))
    return {"case": "tank", "scheme": scheme, "status": r.status, "p_err_rel": err / (RHO * 9.81 * H),
            "vmax": float(np.max(np.linalg.norm(r.snapshots["v"], axis=-1))),
            "cg_per_step": float(np.mean(r.steps["cg_iters"])), "wall_s": wall}


def slug(scheme, D_over_d, cfl):
    sc, dt = scene(D_over_d=D_over_d, cfl=cfl)
    sc = sc.replace(nu=0.0, effects=tuple(e for e in sc.effects if e != "viscosity"), solver=solver_of(sc, scheme))
    t0 = time.perf_counter()
    r = jslug.simulate(sc, throw=False, snapshots=False)
    wall = time.perf_counter() - t0
    dg = r.diagnostics
    t, u, um = (np.asarray(dg[k]) for k in ("time", "front_velocity", "mean_axial_velocity"))
    xf = np.asarray(dg["front_position"]) - dg["front_position"][0]
    ub1 = np.asarray(tanh_velocity(t, P=P, L0=L0, f=F, D=D, rho=RHO))
    early = (t >= 0.005) & (xf <= 0.5 * L0)
    rec = {"case": "slug", "scheme": scheme, "D_over_d": D_over_d, "cfl": cfl, "status": r.status,
           "t_last": float(t[-1]), "fault": r.fault, "wall_s": wall,
           "err_b1_front": float(np.max(np.abs(u[early] / ub1[early] - 1))) if early.any() else float("nan"),
           "err_b1_mean": float(np.max(np.abs(um[early] / ub1[early] - 1))) if early.any() else float("nan"),
           "beta": float("nan"),
           "vmax_over_b1": float(np.max(r.steps["cfl"] / r.steps["dt"]) * sc.h / ub1.max()) if len(r.steps["cfl"])
           else float("nan"),
           "cg_per_step": float(np.mean(dg["cg_iters"][1:]))}
    if r.status == "completed":
        rec["beta"] = float(jslug.holdup.fit_beta(xf[t >= 0.005], u[t >= 0.005], P=P, L0=L0, f=F, D=D, rho=RHO).beta)
    return rec


def dam(scheme, a_over_d=20):
    a, g = 0.1, 9.81
    sc = jslug.scenes.dam_break(a=a, a_over_d=a_over_d, T_end=8.0, scheme=scheme)
    t0 = time.perf_counter()
    r = jslug.simulate(sc, throw=False)
    wall = time.perf_counter() - t0
    m = sc.rho * sc.particle_volume
    xs, vs = r.snapshots["x"], r.snapshots["v"]
    T = np.asarray(r.times) * math.sqrt(2 * g / a)
    pe0 = m * g * np.sum(xs[0][:, 1])
    ratio = [0.5 * m * np.sum(v * v) / max(pe0 - m * g * np.sum(x[:, 1]), 1e-30) for x, v in zip(xs[1:], vs[1:])]
    k2 = int(np.argmin(np.abs(T - 2.0)))
    return {"case": "dam", "scheme": scheme, "a_over_d": a_over_d, "status": r.status, "T_last": float(T[-1]),
            "fault": r.fault, "wall_s": wall, "ke_over_released_max": float(np.max(ratio)),
            "vmax_over_sqrt4ga": float(max(np.max(np.linalg.norm(v, axis=1)) for v in vs) / math.sqrt(4 * g * a)),
            "front_T2_over_a": float(xs[k2][:, 0].max() / a) if abs(T[k2] - 2.0) < 1e-6 else float("nan"),
            "steps": int(r.timing.get("steps", 0))}


def main():
    rows = [tank("compatible"), tank("paper")]
    for scheme in ("compatible", "paper"):
        rows.append(slug(scheme, 8.0, 0.25))
    for cfl in (0.4, 0.2, 0.1, 0.05):
        rows.append(slug("compatible", 12.0, cfl))
    for cfl in (0.2, 0.05):
        rows.append(slug("paper", 12.0, cfl))
    rows += [dam("compatible"), dam("paper")]
    for r in rows:
        print(r, flush=True)
    meta = {"machine": platform.platform(), "jax": jax.__version__}
    OUT.mkdir(exist_ok=True)
    (OUT / "compatible_scheme.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    L = ["# The compatible scheme against the paper's (benchmarks/compatible_scheme.py)", "",
         "Inviscid runs, shifting on. Compatible: `solver.scheme = 'compatible'`, projection guard off; "
         "paper: `solver.scheme = 'paper'`, guard on (its default).", "",
         "Hydrostatic tank (0.05 m square, d = 5 mm, 500 steps):", "",
         "| scheme | status | max pressure error / (rho g H) | max speed (m/s) | CG iterations / step | wall (s) |",
         "|---|---|---|---|---|---|"]
    for r in rows:
        if r["case"] == "tank":
            L.append(f"| {r['scheme']} | {r['status']} | {r['p_err_rel']:.1e} | {r['vmax']:.1e} | "
                     f"{r['cg_per_step']:.1f} | {r['wall_s']:.1f} |")
    L += ["", "The accuracy study's slug (L0 = 0.1 m, P = 1e4 Pa, to 0.05 s); (B1) errors over "
          "5 ms <= t, travel <= L0 / 2:", "",
          "| scheme | D/d | CFL | status | (B1) error, front | (B1) error, mean velocity | beta | max speed / (B1) peak | "
          "CG / step | wall (s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["case"] == "slug":
            st = r["status"] if r["status"] == "completed" else f"{r['status']} at {r['t_last'] * 1e3:.1f} ms"
            L.append(f"| {r['scheme']} | {r['D_over_d']:g} | {r['cfl']:g} | {st} | {r['err_b1_front']:.2%} | "
                     f"{r['err_b1_mean']:.2%} | {r['beta']:.4f} | {r['vmax_over_b1']:.2f} | {r['cg_per_step']:.0f} | "
                     f"{r['wall_s']:.0f} |")
    L += ["", "Dam break (a/d = 20, 800 particles, adaptive dt, to T = t sqrt(2 g / a) = 8):", "",
          "| scheme | status | reached T | max KE / PE released | max speed / sqrt(4 g a) | front at T = 2 (a) | steps | wall (s) |",
          "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["case"] == "dam":
            L.append(f"| {r['scheme']} | {r['status']} | {r['T_last']:.2f} | {r['ke_over_released_max']:.3f} | "
                     f"{r['vmax_over_sqrt4ga']:.2f} | {r['front_T2_over_a']:.2f} | {r['steps']} | {r['wall_s']:.0f} |")
    L += ["", f"Machine: {meta['machine']}, jax {meta['jax']}."]
    (OUT / "compatible_scheme.md").write_text("\n".join(L) + "\n")
    print(f"wrote {OUT / 'compatible_scheme.md'}")


if __name__ == "__main__":
    main()
