"""Why particles ran away at the tail, and the remedy (jslug/stability.py, jslug/free_surface.py).

The accuracy study's D/d = 8 slug (benchmarks/accuracy_cost.py: 0.1 m, D = 0.01 m,
P = 1e4 Pa, f = 0.02) at CFL 0.1 runs to t = 0.05 s with each classification of the
Dirichlet rows:
- projection_guard = False: Marrone's surface alone (the classification before this study);
- projection_guard = True (the default now): also the particles next to the surface with
  lambda <= 0.75 whose projection self-coupling (D G)_ii has the wrong sign,
each with the plain scheme (pressure_corrections = 0) and with the default two passes.
At every output of the Marrone-only plain run, and of the default run, it computes the
spectral radius of the discrete projection v* -> v (jslug.stability), under both
classifications. A radius above one is a velocity field that the pressure step
amplifies every step, whatever dt is.

Writes benchmarks/results/projection_spectrum.{json,md} and, with --save-state, the
ragged-tail state tests/test_stability.py checks (tests/data/ragged_tail_dd8.npz).

    python benchmarks/projection_spectrum.py               # about 10 minutes on 2 cores
    python benchmarks/projection_spectrum.py --save-state  # also write the test's state
    python benchmarks/projection_spectrum.py --compatible  # the compatible scheme (about 5 minutes)
"""
from __future__ import annotations

import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

import jslug
from jslug import stability
import accuracy_cost  # noqa: E402 (benchmarks/ is the script's directory)
from accuracy_cost import scene  # noqa: E402

OUT = Path(__file__).parent / "results"
DATA = Path(__file__).parent.parent / "tests" / "data"


def make(guard, corrections):
    sc, dt = scene(D_over_d=8.0, cfl=0.1)
    return sc.replace(solver=dataclasses.replace(sc.solver, projection_guard=guard,
                                                 pressure_corrections=corrections, max_neighbors=64))


def radii(sc, res, every=1):
    cfg, prm, _, _, _ = sc.build(validate=False)
    n = cfg.neighbors.capacity
    out = []
    xs, acts, ts = res.snapshots["x"], res.snapshots["active"], res.diagnostics["time"]
    for k in range(0, len(xs), every):
        x = np.zeros((n, 2))
        act = np.zeros(n, bool)
        m = len(xs[k])
        x[:m], act[:m] = xs[k], acts[k]
        row = {"t": float(ts[k]), "snapshot": k}
        for guard in (False, True):
            r, where = stability.spectral_radius(cfg, prm, x, act, projection_guard=guard)
            row[f"radius_{guard}"], row[f"where_{guard}"] = r, [float(c) for c in x[where]]
        out.append(row)
        print(f"  t = {row['t'] * 1e3:5.2f} ms: radius {row['radius_False']:.3f} (Marrone only), "
              f"{row['radius_True']:.3f} (guarded)", flush=True)
    return out, (cfg, prm)


def main():
    save_state = "--save-state" in sys.argv
    runs = []
    results = {}
    for guard in (False, True):
        for corr in (0, 2):
            sc = make(guard, corr)
            t0 = time.perf_counter()
            r = jslug.simulate(sc, throw=False, snapshots=True)
            wall = time.perf_counter() - t0
            t_last = float(r.diagnostics["time"][-1])
            rec = {"projection_guard": guard, "pressure_corrections": corr, "status": r.status,
                   "fault": r.fault, "t_last": t_last, "wall_s": wall}
            print(f"projection_guard {guard}, corrections {corr}: {r.status} at t = {t_last * 1e3:.2f} ms "
                  f"({wall:.1f} s) {r.fault}", flush=True)
            runs.append(rec)
            results[(guard, corr)] = r
    spectra = {}
    for key in ((False, 0), (True, 2)):
        print(f"spectra along the run with projection_guard {key[0]}, corrections {key[1]}:")
        spectra[f"{key[0]}/{key[1]}"], _ = radii(make(*key), results[key], every=1 if key == (False, 0) else 2)
        if key == (False, 0) and save_state:
            rows = spectra[f"{key[0]}/{key[1]}"]
            # the earliest output whose projection amplifies by more than 10 % a step
            row = next(row for row in rows if row["radius_False"] > 1.1)
            k = row["snapshot"]
            res = results[key]
            DATA.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(DATA / "ragged_tail_dd8.npz", x=np.asarray(res.snapshots["x"][k]),
                                v=np.asarray(res.snapshots["v"][k]), active=np.asarray(res.snapshots["active"][k]),
                                t=row["t"])
            print(f"saved the state at t = {row['t'] * 1e3:.2f} ms to {DATA / 'ragged_tail_dd8.npz'}")
    # the study's default runs (CFL 0.25) with the guard off and on: does it change the answer?
    defaults = []
    for dd in (8.0, 12.0):
        for guard in (False, True):
            orig = accuracy_cost.scene

            def patched(**kw):
                sc_, dt_ = orig(**kw)
                return sc_.replace(solver=dataclasses.replace(sc_.solver, projection_guard=guard)), dt_
            accuracy_cost.scene = patched
            try:
                rec = accuracy_cost.run(f"D/d = {dd:g}, guard {guard}", D_over_d=dd)
            finally:
                accuracy_cost.scene = orig
            defaults.append({"D_over_d": dd, "projection_guard": guard, "status": rec["status"],
                             "err_b1": rec["err_b1"], "beta": rec["beta"], "run_s": rec["run_s"]})
    meta = {"machine": platform.platform(), "jax": jax.__version__, "devices": str(jax.devices())}
    OUT.mkdir(exist_ok=True)
    (OUT / "projection_spectrum.json").write_text(json.dumps({"meta": meta, "runs": runs, "spectra": spectra, "defaults": defaults},
                                                             indent=1))
    lines = ["# Spectral radius of the discrete projection (benchmarks/projection_spectrum.py)", "",
             "D/d = 8 slug of benchmarks/accuracy_cost.py at CFL 0.1 (dt = 2.8e-5 s), to t = 0.05 s. "
             "`projection_guard` False is Marrone's classification alone; True (the default) also makes "
             "the particles next to the surface with lambda <= 0.75 and a wrong-signed self-coupling "
             "(D G)_ii Dirichlet rows.", "",
             "| projection_guard | PPE passes | status | reached t (ms) | wall (s) |", "|---|---|---|---|---|"]
    for r in runs:
        lines.append(f"| {r['projection_guard']} | {1 + r['pressure_corrections']} | {r['status']} | "
                     f"{r['t_last'] * 1e3:.2f} | {r['wall_s']:.1f} |")
    for key, rows in spectra.items():
        guard, corr = key.split("/")
        lines += ["", f"Along the run with projection_guard {guard}, {1 + int(corr)} PPE passes: "
                  "spectral radius of the projection under each classification", "",
                  "| t (ms) | radius, Marrone only | radius, guarded | "
                  "where (Marrone only), mm |", "|---|---|---|---|"]
        for row in rows:
            w = row["where_False"]
            lines.append(f"| {row['t'] * 1e3:.2f} | {row['radius_False']:.3f} | {row['radius_True']:.3f} | "
                         f"({w[0] * 1e3:.1f}, {w[1] * 1e3:.1f}) |")
    lines += ["", "The study's default runs (CFL 0.25, three PPE passes) with the guard off and on:", "",
              "| D/d | projection_guard | status | (B1) error, early phase | fitted beta | run (s) |",
              "|---|---|---|---|---|---|"]
    for r in defaults:
        lines.append(f"| {r['D_over_d']:g} | {r['projection_guard']} | {r['status']} | {r['err_b1']:.2%} | "
                     f"{r['beta']:.4f} | {r['run_s']:.1f} |")
    lines += ["", f"Machine: {meta['machine']}, jax {meta['jax']}."]
    (OUT / "projection_spectrum.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT / 'projection_spectrum.md'}")


def compatible():
    """The compatible scheme (solver.scheme = 'compatible'): its spectral radius on the stored ragged
    state and along an inviscid run with the guard off, with stabilisation eps = 0.1 and 0."""
    d = np.load(DATA / "ragged_tail_dd8.npz")
    sc, _ = scene(D_over_d=8.0, cfl=0.1)
    sc = sc.replace(nu=0.0, effects=tuple(e for e in sc.effects if e != "viscosity"),
                    solver=dataclasses.replace(sc.solver, scheme="compatible", projection_guard=False,
                                               max_neighbors=64))
    cfg, prm, _, _, _ = sc.build(validate=False)
    n = cfg.neighbors.capacity
    rows = []

    def measure(label, x_, act_):
        x = np.zeros((n, 2))
        act = np.zeros(n, bool)
        x[: len(x_)], act[: len(x_)] = x_, act_
        row = {"state": label}
        for eps in (0.1, 0.0):
            c = cfg.replace(stabilization=eps)
            Pi, _ = stability.projection_matrix(c, prm, x, act)
            ev = np.linalg.eigvals(Pi)
            row[f"radius_eps{eps}"] = float(np.max(np.abs(ev)))
            row[f"asym_eps{eps}"] = float(np.max(np.abs(Pi - Pi.T)))
        r_paper, _ = stability.spectral_radius(cfg.replace(scheme="paper"), prm, x, act, projection_guard=False)
        row["radius_paper_unguarded"] = r_paper
        rows.append(row)
        print(row, flush=True)

    measure(f"stored ragged tail (t = {float(d['t']) * 1e3:.2f} ms)", d["x"], d["active"])
    t0 = time.perf_counter()
    res = jslug.simulate(sc, throw=False, snapshots=True)
    wall = time.perf_counter() - t0
    print(f"inviscid compatible run: {res.status} at t = {res.times[-1]:.4f} s ({wall:.0f} s)")
    for k in range(0, len(res.times), 4):
        measure(f"inviscid compatible run, t = {res.times[k] * 1e3:.2f} ms", res.snapshots["x"][k],
                res.snapshots["active"][k])
    worst = max(max(r["radius_eps0.1"], r["radius_eps0.0"]) for r in rows)
    lines = ["# Spectral radius of the compatible projection (benchmarks/projection_spectrum.py --compatible)", "",
             "The D/d = 8 slug of benchmarks/accuracy_cost.py at CFL 0.1, inviscid, projection guard off, "
             "scheme 'compatible' (the gradient of the pressure increment is -D^T; PPE D D^T + eps L_c). "
             "Each row: the largest |eigenvalue| of v* -> v with eps = 0.1 (the default) and eps = 0, the "
             "largest asymmetry |Pi - Pi^T| (the map is symmetric by construction), and the paper's scheme "
             "(Marrone's classification alone) on the same state.", "",
             f"Inviscid run: {res.status} at t = {res.times[-1] * 1e3:.1f} ms ({wall:.0f} s). "
             f"Largest radius over all states: {worst:.15f} (bound: 1 + 1e-10).", "",
             "| state | radius, eps = 0.1 | radius, eps = 0 | asymmetry | paper's scheme |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['state']} | {r['radius_eps0.1']:.12f} | {r['radius_eps0.0']:.12f} | "
                     f"{max(r['asym_eps0.1'], r['asym_eps0.0']):.1e} | {r['radius_paper_unguarded']:.4f} |")
    meta = {"machine": platform.platform(), "jax": jax.__version__}
    lines += ["", f"Machine: {meta['machine']}, jax {meta['jax']}."]
    OUT.mkdir(exist_ok=True)
    (OUT / "projection_spectrum_compatible.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    (OUT / "projection_spectrum_compatible.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT / 'projection_spectrum_compatible.md'}")


if __name__ == "__main__":
    if "--compatible" in sys.argv:
        compatible()
    else:
        main()
