"""Inviscid where the paper is inviscid: do the hard runs complete with the compatible scheme? (issue 17)

Every run: no 'viscosity' effect (nu = 0), ``solver.scheme = 'compatible'``, projection guard
off, shifting on (and, as a second row, off). "Complete" means all of:
- the run reaches its end time (no fault);
- no particle faster than 3 times the 1D slug speed: at each output, the fastest particle
  against the larger of the scene's speed scale sqrt(2 P / rho) and the slug's bulk speed
  |mean v| at that output (the dam break: 3 sqrt(2 g 2a));
- the kinetic energy below the work done plus the potential energy released, at every output
  where that budget is at least 5 % of its largest value (earlier the ratio of two small
  numbers says nothing). Work of the drive: P D times the front's travel (incompressible
  liquid: the gas region behind grows by what the front sweeps); potential energy with the
  scene's gravity vector over every particle, parked ones included;
- the particle count exact (active plus parked);
- the volume within 1 %: the ``fluid_volume`` diagnostic (interior particles weighted by
  sigma_ref / sigma_i, a measure of compression), on runs without density relaxation, so
  not the quantity a relaxation drives.

The cases:
- the dam break (``jslug.scenes.dam_break``, a/d = 20, to T = 8);
- the coarse Sec. 3.2 slug (L0 = 2 m, D = 0.1 m, P = 5e5 Pa, no friction), d = 0.01 m,
  dt = 5e-5 s, to t = 0.25 s, full model (where the paper's scheme with its viscosity
  stopped at 0.06 s);
- the coarse Bozkus runs, read from the files of
  ``python benchmarks/bozkus.py --lengths 3,5 --scheme compatible --inviscid --tag _compatible_inviscid``.

    python benchmarks/inviscid_complete.py [--cases dam,sec32,bozkus] [--no-shift-off]

Writes benchmarks/results/inviscid_complete.{json,md} (merging the rows of cases not rerun).
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

import jax
import numpy as np

import jslug

OUT = Path(__file__).parent / "results"


def inviscid(sc, shifting=True):
    eff = tuple(e for e in sc.effects if e != "viscosity" and (shifting or e != "shifting"))
    return sc.replace(nu=0.0, effects=eff, solver={"scheme": "compatible", "projection_guard": False})


def criteria(r, sc, U_fixed=None, t_end=None):
    """The issue's "complete" checks on a result."""
    cfg, prm, *_ = sc.build(validate=False)
    g = np.asarray(prm.g, float) if "gravity" in sc.effects else np.zeros(2)
    m = sc.rho * float(cfg.V)
    xs, vs = r.snapshots["x"], r.snapshots["v"]
    live = r.snapshots["active"] | r.snapshots.get("parked", np.zeros_like(r.snapshots["active"]))
    U_scale = sc.velocity_scale()
    ratio_v, ke, budget = [], [], []
    xf = np.asarray(r.diagnostics.get("front_position", np.zeros(len(xs))))
    drive = "drive" in sc.effects
    for k in range(len(xs)):
        v = vs[k][live[k]]
        speed = np.linalg.norm(v, axis=1)
        U = U_fixed if U_fixed is not None else max(U_scale, float(np.linalg.norm(v.mean(axis=0))))
        ratio_v.append(float(speed.max() / U))
        ke.append(0.5 * m * float(np.sum(speed ** 2)))
        pe_rel = m * float(np.sum((xs[k][live[k]] - xs[0][live[0]]) @ g))  # g . displacement: energy released
        work = sc.P * sc.D * float(xf[k] - xf[0]) if drive else 0.0
        budget.append(pe_rel + work)
    ke, budget = np.asarray(ke), np.asarray(budget)
    big = budget >= 0.05 * max(budget.max(), 1e-300)
    e_ratio = float(np.max(ke[big] / budget[big])) if big.any() else math.nan
    n_live = live.sum(axis=1)
    vol = np.asarray(r.diagnostics["fluid_volume"])
    t_last = float(r.times[-1])
    end = sc.t_end if t_end is None else t_end
    rec = {"status": r.status, "fault": r.fault, "t_last": t_last, "t_end": end,
           "vmax_over_1d": float(max(ratio_v)), "ke_over_budget": e_ratio,
           "count_exact": bool(np.all(n_live == n_live[0])), "particles": int(n_live[0]),
           "volume_change": float(np.max(np.abs(vol / vol[0] - 1))),
           "density_relaxation": float(sc.solver.density_relaxation),
           "steps": int(r.timing.get("steps", 0)) if r.timing else 0}
    rec["complete"] = bool(r.status == "completed" and t_last >= end * (1 - 1e-9) and rec["vmax_over_1d"] < 3
                           and not (rec["ke_over_budget"] > 1) and rec["count_exact"]
                           and (rec["density_relaxation"] > 0 or rec["volume_change"] < 0.01))
    return rec


def dam(shifting=True, a_over_d=20):
    a = 0.1
    sc = inviscid(jslug.scenes.dam_break(a=a, a_over_d=a_over_d, T_end=8.0), shifting)
    t0 = time.perf_counter()
    r = jslug.simulate(sc, throw=False)
    rec = criteria(r, sc, U_fixed=math.sqrt(2 * 9.81 * 2 * a))
    rec.update(case="dam break, a/d = %d, T = 8" % a_over_d, shifting=shifting, wall_s=time.perf_counter() - t0)
    return rec


def sec32(shifting=True):
    sc = inviscid(jslug.scenes.horizontal_slug("sec3.2", d=0.01, dt=5e-5, output_interval=0.005), shifting)
    t0 = time.perf_counter()
    r = jslug.simulate(sc, throw=False)
    rec = criteria(r, sc)
    rec.update(case="Sec. 3.2 slug, d = 0.01 m, dt = 5e-5 s, to 0.25 s", shifting=shifting,
               wall_s=time.perf_counter() - t0)
    return rec


def bozkus(tag="_compatible_inviscid"):
    rows = []
    for L0 in (3.0, 5.0):
        f = OUT / f"bozkus_L0={L0:g}{tag}.h5"
        if not f.exists():
            continue
        r = jslug.load(f)
        rec = criteria(r, r.scene)
        wf = f.with_suffix(".wall")
        rec.update(case=f"Bozkus pipe, L0 = {L0:g} m, d = {r.scene.d:.4g} m (bozkus.py{tag and ' ' + tag})",
                   shifting="shifting" in r.scene.effects,
                   wall_s=float(wf.read_text()) if wf.exists() else math.nan)
        summ = OUT / f"bozkus{tag}.json"
        if summ.exists():
            s = next((x for x in json.loads(summ.read_text()).get("runs", []) if x.get("L0") == L0), None)
            if s is not None:
                rec["at_elbow"] = s.get("at_elbow")
        rows.append(rec)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default="dam,sec32,bozkus")
    ap.add_argument("--no-shift-off", action="store_true", help="skip the shifting-off rows")
    args = ap.parse_args()
    cases = args.cases.split(",")
    path = OUT / "inviscid_complete.json"
    old = json.loads(path.read_text())["rows"] if path.exists() else []
    rows = []
    for shifting in ((True,) if args.no_shift_off else (True, False)):
        if "dam" in cases:
            rows.append(dam(shifting))
            print(json.dumps(rows[-1]), flush=True)
        if "sec32" in cases:
            rows.append(sec32(shifting))
            print(json.dumps(rows[-1]), flush=True)
    if "bozkus" in cases:
        rows += bozkus()
    fresh = {(r["case"], r["shifting"]) for r in rows}
    rows = [r for r in old if (r["case"], r["shifting"]) not in fresh] + rows
    rows.sort(key=lambda r: (r["case"], not r["shifting"]))
    meta = {"machine": platform.platform(), "jax": jax.__version__}
    OUT.mkdir(exist_ok=True)
    path.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=str))
    L = ["# Inviscid where the paper is inviscid (benchmarks/inviscid_complete.py)", "",
         "No viscosity (nu = 0), `solver.scheme = 'compatible'`, projection guard off. 'complete': the run reaches "
         "its end; no particle above 3 times the 1D slug speed (the larger of sqrt(2 P / rho) and the bulk speed "
         "at that output; the dam break: sqrt(2 g 2a)); kinetic energy at most the work of the drive (P D times the "
         "front's travel) plus the potential energy released, wherever that budget is 5 % of its largest value or "
         "more; the particle count exact; the volume (`fluid_volume`, compression from the kernel sum, no density "
         "relaxation) within 1 %.", "",
         "| case | shifting | complete | status (reached / end, s) | max speed / 1D speed | max KE / budget | "
         "count exact | volume change | steps | wall (s) |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        st = r["status"] + ("" if r["status"] == "completed" else f" ({r['fault'][:90]})")
        L.append(f"| {r['case']} | {'on' if r['shifting'] else 'off'} | {'yes' if r['complete'] else '**no**'} | "
                 f"{st} ({r['t_last']:.4g} / {r['t_end']:.4g}) | {r['vmax_over_1d']:.2f} | {r['ke_over_budget']:.4f} | "
                 f"{'yes' if r['count_exact'] else 'no'} | {r['volume_change']:.2%} | {r['steps']} | "
                 f"{r['wall_s']:.0f} |")
    L += ["", f"Machine: {meta['machine']}, jax {meta['jax']}."]
    (OUT / "inviscid_complete.md").write_text("\n".join(L) + "\n")
    print(f"wrote {OUT / 'inviscid_complete.md'}")


if __name__ == "__main__":
    main()
