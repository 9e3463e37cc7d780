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
- the volume within 1 %: the kernel-sum volume (the ``fluid_volume`` diagnostic, interior
  particles weighted by sigma_ref / sigma_i), on runs without density relaxation, so not the
  quantity a relaxation drives. It reads disorder as compression (lattices jittered by
  0.1-0.3 d have kernel sums 0.4-5 % above the lattice's at the same number density). Beside
  it, where the liquid's box is simple (the tank, a straight pipe), the Voronoi area
  (:func:`voronoi_area`: a raster of d/10 inside the box, each point given to its nearest
  particle within d, within 0.58 d for a free-surface particle). That reads a lattice as
  1.0000, lattices jittered by 0.1-0.3 d as 0.994-0.987 and a lattice compressed by 5 % as
  0.949, but a free surface stretched to a particle spacing above d as lost area.

The cases:
- the dam break (``jslug.scenes.dam_break``, a/d = 20, to T = 8);
- the coarse Sec. 3.2 slug (L0 = 2 m, D = 0.1 m, P = 5e5 Pa, no friction), d = 0.01 m,
  dt = 5e-5 s, to t = 0.25 s, full model (where the paper's scheme with its viscosity
  stopped at 0.06 s);
- the coarse Bozkus runs, read from the files of
  ``python benchmarks/bozkus.py --lengths 3,5 --scheme compatible --inviscid --tag _compatible_inviscid``
  (made with the hybrid model's cut faces 'solved', the default then) and ``--tag
  _compatible_inviscid_block`` (the default 'block' cut faces).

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


def voronoi_area(x, surface, d, box, R_in=1.0, R_surf=0.58, res=10):
    """Area (m^2) of the Voronoi cells of the particles ``x`` (N, 2) clipped to discs of R_in d
    (R_surf d for the free-surface particles, ``surface`` (N,)) and to ``box`` ((x0, x1), (y0, y1)),
    on a raster of d / res."""
    from scipy.spatial import cKDTree
    (x0, x1), (y0, y1) = box
    s = d / res
    G = np.stack(np.meshgrid(np.arange(x0 + s / 2, x1, s), np.arange(y0 + s / 2, y1, s)), -1).reshape(-1, 2)
    dist, idx = cKDTree(x).query(G, distance_upper_bound=R_in * d)
    ok = np.isfinite(dist)
    R = np.where(surface, R_surf, R_in) * d
    ok[ok] &= dist[ok] <= R[idx[ok]]
    return float(ok.sum() * s * s)


def criteria(r, sc, U_fixed=None, t_end=None, box=None):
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
    vor = None
    if box is not None:
        bx = box(r) if callable(box) else box
        vor = np.array([voronoi_area(xs[k][live[k]], r.snapshots["surface"][k][live[k]], sc.d, bx)
                        for k in range(len(xs))])
    t_last = float(r.times[-1])
    end = sc.t_end if t_end is None else t_end
    rec = {"status": r.status, "fault": r.fault, "t_last": t_last, "t_end": end,
           "vmax_over_1d": float(max(ratio_v)), "ke_over_budget": e_ratio,
           "count_exact": bool(np.all(n_live == n_live[0])), "particles": int(n_live[0]),
           "volume_change_kernel_sum": float(np.max(np.abs(vol / vol[0] - 1))),
           "volume_change_voronoi": float(np.max(np.abs(vor / vor[0] - 1))) if vor is not None else None,
           "density_relaxation": float(sc.solver.density_relaxation),
           "steps": int(r.timing.get("steps", 0)) if r.timing else 0}
    return judge(rec)


def judge(rec):
    """The "complete" verdict of a record (also re-applied to stored rows)."""
    # the volume criterion: the kernel sum, only without density relaxation (which drives it)
    rec["volume_change"] = rec["volume_change_kernel_sum"] if rec["density_relaxation"] == 0 else math.nan
    rec["complete"] = bool(rec["status"] == "completed" and rec["t_last"] >= rec["t_end"] * (1 - 1e-9)
                           and rec["vmax_over_1d"] < 3 and not (rec["ke_over_budget"] > 1) and rec["count_exact"]
                           and rec["volume_change"] < 0.01)
    return rec


def dam(shifting=True, a_over_d=20):
    a = 0.1
    sc = inviscid(jslug.scenes.dam_break(a=a, a_over_d=a_over_d, T_end=8.0), shifting)
    t0 = time.perf_counter()
    r = jslug.simulate(sc, throw=False)
    rec = criteria(r, sc, U_fixed=math.sqrt(2 * 9.81 * 2 * a), box=((0.0, 4 * a), (0.0, 4 * a)))
    rec.update(case="dam break, a/d = %d, T = 8" % a_over_d, shifting=shifting, wall_s=time.perf_counter() - t0)
    return rec


def sec32(shifting=True):
    sc = inviscid(jslug.scenes.horizontal_slug("sec3.2", d=0.01, dt=5e-5, output_interval=0.005), shifting)
    t0 = time.perf_counter()
    r = jslug.simulate(sc, throw=False)
    rec = criteria(r, sc, box=lambda r: ((float(np.min(r.snapshots["x"][..., 0])) - 0.05,
                                          float(np.max(r.snapshots["x"][..., 0])) + 0.05), (0.0, sc.D)))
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
    ap.add_argument("--report", action="store_true", help="rewrite the table from the stored rows, no runs")
    ap.add_argument("--bozkus-tags", default="_compatible_inviscid,_compatible_inviscid_block",
                    help="tags of the bozkus.py runs to read (the second: the hybrid model's default "
                         "'block' cut faces; the first was run with 'solved')")
    args = ap.parse_args()
    cases = [] if args.report else args.cases.split(",")
    path = OUT / "inviscid_complete.json"
    old = json.loads(path.read_text())["rows"] if path.exists() else []
    rows = []
    for shifting in ((True,) if args.no_shift_off or args.report else (True, False)):
        if "dam" in cases:
            rows.append(dam(shifting))
            print(json.dumps(rows[-1]), flush=True)
        if "sec32" in cases:
            rows.append(sec32(shifting))
            print(json.dumps(rows[-1]), flush=True)
    if "bozkus" in cases:
        for tag in args.bozkus_tags.split(","):
            rows += bozkus(tag)
    fresh = {(r["case"], r["shifting"]) for r in rows}
    rows = [judge(r) for r in old if (r["case"], r["shifting"]) not in fresh and "volume_change_kernel_sum" in r] + rows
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
         "relaxation) within 1 %. Beside it the Voronoi area where the box is simple (tank, straight pipe): it reads "
         "jittered lattices within 1.3 %, where the kernel sum reads them 0.4-5 % compressed, but counts a free "
         "surface stretched beyond a spacing d as lost area (docstring).", "",
         "| case | shifting | complete | status (reached / end, s) | max speed / 1D speed | max KE / budget | "
         "count exact | volume change: kernel sum (Voronoi) | steps | wall (s) |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        st = r["status"] + ("" if r["status"] == "completed" else f" ({r['fault'][:90]})")
        L.append(f"| {r['case']} | {'on' if r['shifting'] else 'off'} | {'yes' if r['complete'] else '**no**'} | "
                 f"{st} ({r['t_last']:.4g} / {r['t_end']:.4g}) | {r['vmax_over_1d']:.2f} | {r['ke_over_budget']:.4f} | "
                 f"{'yes' if r['count_exact'] else 'no'} | {r['volume_change_kernel_sum']:.2%}"
                 f"{'' if r.get('volume_change_voronoi') is None else ' (' + format(r['volume_change_voronoi'], '.2%') + ')'}"
                 f" | {r['steps']} | "
                 f"{r['wall_s']:.0f} |")
    L += ["", f"Machine: {meta['machine']}, jax {meta['jax']}."]
    (OUT / "inviscid_complete.md").write_text("\n".join(L) + "\n")
    print(f"wrote {OUT / 'inviscid_complete.md'}")


if __name__ == "__main__":
    main()
