"""What accuracy costs in time (issue 6).

A 0.1 m slug in a D = 0.01 m pipe (P = 1e4 Pa, f = 0.02) runs to t = 0.05 s; its front
travels about 1.5 L0, so the run covers the early phase, where (B1) holds (Sec. 4.1),
and the holdup phase, where the corrected (B2) with a fitted beta does (Sec. 4.3,
docs/theory.md). Every run has the same viscosity, nu = 1.68e-4 m^2/s (the presets' value
NU_ALPHA h sqrt(2 P / rho) at D/d = 8), so that all resolutions discretise one equation;
with the presets' nu, which shrinks with h, the D/d = 32 run stopped on the CFL check at
t = 9 ms (a jet at the front's wall corner; noted in the README). Each run varies one
setting from a base:
- particle spacing D/d in {8, 12, 16, 24, 32, 40} (the rest at their defaults:
  CFL 0.25, cg_tol 1e-8, two correction passes, float64, shifting on, full model);
- at D/d = 12: CFL number 0.1 and 0.45, float32, shifting off, hybrid model on, and the
  three solver presets (jslug.SOLVER_PRESETS); the presets also at D/d = 24; with --dt8,
  CFL 0.1 and 0.45 at D/d = 8 (the order in dt there, where a D/d = 12 run stopped).
For each run it records:
- the wall time (compile separate);
- err_b1: the largest relative error of the front velocity against (B1) for
  5 ms <= t and front travel <= L0 / 2 (early phase);
- err_b2: the largest relative error against (B2) with beta fitted to the finest run
  (D/d = 40), for travel > L0 / 2 (holdup phase); and the run's own fitted beta;
- err_u: the RMS difference of the front velocity from the finest run over t >= 5 ms,
  over the finest run's largest velocity;
- err_inner: the RMS difference of the straight inner length from the finest run, over L0.

It reports the observed order in d and in dt (slope of log-error against log-resolution)
and writes benchmarks/results/accuracy_cost.{json,md} and a Pareto plot of error
against time, accuracy_cost.png.

    python benchmarks/accuracy_cost.py            # about 15 minutes on 2 cores
    python benchmarks/accuracy_cost.py --sizes 8,12,16,24 --scheme compatible --tag _compatible
        # a subset of the spacings (the finest given is the reference; the solver presets at
        # D/d = 24 only with 24 among them), one scheme, written to accuracy_cost_compatible.*
    python benchmarks/accuracy_cost.py --report   # table and plot again from the json
    python benchmarks/accuracy_cost.py --dt8      # add the CFL pair at D/d = 8 (order in dt)
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import jslug  # noqa: E402
from jslug.oned import holdup_velocity, tanh_velocity  # noqa: E402

OUT = Path(__file__).parent / "results"
D, L0, P, F, T_END, DT_OUT, RHO = 0.01, 0.1, 1e4, 0.02, 0.05, 0.00125, 1000.0
RESOLUTIONS = (8.0, 12.0, 16.0, 24.0, 32.0, 40.0)
VARIANT_AT = 12.0
NU = jslug.scenes.NU_ALPHA * 1.5 * (D / 8.0) * math.sqrt(2 * P / RHO)


def scene(D_over_d=8.0, cfl=0.25, solver=None, dtype="float64", shifting=True, hybrid=False, scheme=None,
          inviscid=False):
    """The study's slug; ``scheme`` sets solver.scheme ('compatible' also turns the projection
    guard off), ``inviscid`` drops the viscosity (nu = 0)."""
    d = D / D_over_d
    h = 1.5 * d
    U = math.sqrt(2 * P / RHO)
    # dt from the CFL number, rounded down to a whole number of steps per output
    n = math.ceil(DT_OUT / (cfl * h / U))
    dt = DT_OUT / n
    effects = (["gravity", "free_surface", "drive", "friction"] + ([] if inviscid else ["viscosity"])
               + (["shifting"] if shifting else []))
    sv = jslug.Solver(dtype=dtype) if solver is None else jslug.Solver.from_preset(solver, dtype=dtype)
    if scheme is not None:
        sv = dataclasses.replace(sv, scheme=scheme, projection_guard=(scheme == "paper") and sv.projection_guard)
    if inviscid:
        # the nominal CFL numbers are at sqrt(2 P / rho), which the inviscid slug outruns
        sv = dataclasses.replace(sv, cfl_max=1.5)
    return jslug.scenes.horizontal_slug("coarse", L0=L0, D=D, d=d, P=P, f=F, dt=dt, t_end=T_END,
                                        output_interval=DT_OUT, effects=tuple(effects), hybrid=hybrid,
                                        solver=sv, nu=0.0 if inviscid else NU), dt


def run(label, **kw):
    sc, dt = scene(**kw)
    t0 = time.perf_counter()
    r = jslug.simulate(sc, throw=False, snapshots=False)
    wall = time.perf_counter() - t0
    dg = r.diagnostics
    t, u = np.asarray(dg["time"]), np.asarray(dg["front_velocity"])
    xf = np.asarray(dg["front_position"]) - dg["front_position"][0]
    tm = r.timing
    rec = {"label": label, **kw, "dt": dt, "particles": int(len(sc.particles()[0])), "status": r.status,
           "fault": r.fault, "wall_s": wall, "run_s": tm.get("run_s", 0.0),
           "compile_s": tm.get("setup_and_compile_s", 0.0) + tm.get("first_chunk_s", 0.0),
           "steps": int(tm.get("steps", 0)), "t": t.tolist(), "u": u.tolist(), "x": xf.tolist(),
           "inner": np.asarray(dg["inner_length"]).tolist(),
           "cg_iters_mean": float(np.nanmean(dg["cg_iters"][1:])) if "cg_iters" in dg else float("nan")}
    early = (t >= 0.005) & (xf <= 0.5 * L0)
    ub1 = np.asarray(tanh_velocity(t, P=P, L0=L0, f=F, D=D, rho=RHO))
    rec["err_b1"] = float(np.max(np.abs(u[early] / ub1[early] - 1.0))) if r.status == "completed" else float("nan")
    rec["beta"] = float("nan")
    if r.status == "completed":
        fit = jslug.holdup.fit_beta(xf[t >= 0.005], u[t >= 0.005], P=P, L0=L0, f=F, D=D, rho=RHO)
        rec["beta"] = fit.beta
    print(f"{label}: {r.status}, {rec['particles']} particles, {rec['steps']} steps, run {rec['run_s']:.1f} s, "
          f"compile {rec['compile_s']:.1f} s, B1 {rec['err_b1']:.4f}, beta {rec['beta']:.4f}", flush=True)
    return rec


def rms_diff(r, ref, key, scale):
    t, y = np.asarray(r["t"]), np.asarray(r[key], float)
    tr, yr = np.asarray(ref["t"]), np.asarray(ref[key], float)
    m = (t >= 0.005) & np.isfinite(y)
    ok = np.isfinite(yr)
    yi = np.interp(t[m], tr[ok], yr[ok])
    return float(np.sqrt(np.mean((y[m] - yi) ** 2)) / scale)


def observed_order(hs, errs):
    hs, errs = np.asarray(hs, float), np.asarray(errs, float)
    ok = np.isfinite(errs) & (errs > 0)
    return float(np.polyfit(np.log(hs[ok]), np.log(errs[ok]), 1)[0]) if ok.sum() >= 2 else float("nan")


def analyse(runs):
    by = {r["label"]: r for r in runs}
    finest = by[f"D/d = {RESOLUTIONS[-1]:g}"]
    beta_ref = finest["beta"]
    umax = float(np.max(np.abs(finest["u"])))
    for r in runs:
        if r["status"] != "completed":
            r.update(err_u=float("nan"), err_inner=float("nan"), err_b2=float("nan"))
            continue
        u, x = np.asarray(r["u"]), np.asarray(r["x"])
        late = x > 0.5 * L0
        ub2 = np.asarray(holdup_velocity(x, P=P, L0=L0, f=F, D=D, beta=beta_ref, rho=RHO))
        ok = late & np.isfinite(ub2)
        r["err_b2"] = float(np.max(np.abs(u[ok] / ub2[ok] - 1.0))) if ok.any() else float("nan")
        r["err_u"] = 0.0 if r is finest else rms_diff(r, finest, "u", umax)
        r["err_inner"] = 0.0 if r is finest else rms_diff(r, finest, "inner", L0)
    res = [by[f"D/d = {q:g}"] for q in RESOLUTIONS[:-1]]
    order_d = observed_order([D / r["D_over_d"] for r in res], [r["err_u"] for r in res])
    order_d_inner = observed_order([D / r["D_over_d"] for r in res], [r["err_inner"] for r in res])
    # time: against CFL 0.1 at the same spacing; at D/d = 8 (the --dt8 runs) where a run
    # at D/d = 12 stopped
    order_dt, dt_at = float("nan"), None
    for q, sfx in ((VARIANT_AT, ""), (8.0, ", D/d = 8")):
        labs = [f"CFL 0.1{sfx}", f"D/d = {q:g}", f"CFL 0.45{sfx}"]
        if not all(lab in by and by[lab]["status"] == "completed" for lab in labs):
            continue
        ref = by[labs[0]]
        order_dt = observed_order([by[lab]["dt"] for lab in labs[1:]], [rms_diff(by[lab], ref, "u", umax) for lab in labs[1:]])
        dt_at = q
        break
    return {"beta_finest": beta_ref, "order_in_d": order_d, "order_in_d_inner": order_d_inner,
            "order_in_dt": order_dt, "order_in_dt_at": dt_at, "u_max_finest": umax}


def _option(name, default=None):
    """The value after ``name`` on the command line, or ``default``."""
    return sys.argv[sys.argv.index(name) + 1] if name in sys.argv else default


TAG = _option("--tag", "")


def main():
    global RESOLUTIONS
    if "--sizes" in sys.argv:
        RESOLUTIONS = tuple(sorted(float(v) for v in _option("--sizes").split(",")))
    scheme = _option("--scheme")
    if "--report" in sys.argv or "--dt8" in sys.argv:
        data = json.loads((OUT / f"accuracy_cost{TAG}.json").read_text())
        RESOLUTIONS = tuple(data["meta"].get("resolutions", RESOLUTIONS))
        runs, meta = data["runs"], data["meta"]
        if "--dt8" in sys.argv:  # the time-step pair at D/d = 8, added to a finished study
            # with the study's own scheme (a study without one predates the compatible default)
            sk = {"scheme": meta.get("scheme", "paper")}
            runs = [r for r in runs if not r["label"].endswith(", D/d = 8")]
            runs += [run("CFL 0.1, D/d = 8", D_over_d=8.0, cfl=0.1, **sk),
                     run("CFL 0.45, D/d = 8", D_over_d=8.0, cfl=0.45, **sk)]
            meta.update(analyse(runs))
            (OUT / f"accuracy_cost{TAG}.json").write_text(json.dumps({"meta": meta, "runs": runs}, indent=1))
        return report(meta, runs)
    sk = {} if scheme is None else {"scheme": scheme}
    runs = [run(f"D/d = {q:g}", D_over_d=q, **sk) for q in RESOLUTIONS]
    q = VARIANT_AT
    runs += [run("CFL 0.1", D_over_d=q, cfl=0.1, **sk), run("CFL 0.45", D_over_d=q, cfl=0.45, **sk),
             run("float32 (fast preset)", D_over_d=q, dtype="float32", solver="fast", **sk),
             run("shifting off", D_over_d=q, shifting=False, **sk), run("hybrid on", D_over_d=q, hybrid=True, **sk)]
    for qq in (q, 24.0):
        if qq not in RESOLUTIONS:
            continue
        for name in jslug.SOLVER_PRESETS:
            runs.append(run(f"{name}, D/d = {qq:g}", D_over_d=qq, solver=name, **sk))
    meta = analyse(runs)
    meta.update({"resolutions": list(RESOLUTIONS),
                 "scheme": scheme or jslug.Solver().scheme})
    dev = jax.devices()[0]
    meta.update({"device": f"{dev.platform}", "cpus": os.cpu_count(), "jax": jax.__version__,
                 "machine": platform.machine(),
                 "scene": {"D": D, "L0": L0, "P": P, "f": F, "t_end": T_END, "output_interval": DT_OUT}})
    OUT.mkdir(exist_ok=True)
    (OUT / f"accuracy_cost{TAG}.json").write_text(json.dumps({"meta": meta, "runs": runs}, indent=1))
    report(meta, runs)


def beta_length(r):
    """beta from Eq. (13), the inner length's slope over the travel from L0 / 2 to the run's end
    (nan for a failed run or one too short)."""
    if r["status"] != "completed":
        return float("nan")
    x, inner = np.asarray(r["x"], float), np.asarray(r["inner"], float)
    try:
        return jslug.holdup.beta_from_length(x, inner, window=(0.5 * L0, float(np.max(x)))).beta
    except (jslug.holdup.HoldupError, ValueError):
        return float("nan")


def report(meta, runs):
    f4 = lambda v: "n/a" if v != v else f"{v:.4f}"
    e2 = lambda v: "n/a" if v != v else f"{v:.2e}"
    finest = f"D/d = {RESOLUTIONS[-1]:g}"
    scheme = meta.get("scheme", "paper (the default before the compatible scheme)")
    lines = [f"Accuracy against cost ({meta['device']}, {meta['cpus']} cores, jax {meta['jax']}; solver.scheme = "
             f"{scheme}; {L0:g} m slug, D = {D:g} m, P = {P:g} Pa, f = {F:g}, nu = {NU:.3g} m^2/s, to t = {T_END:g} s)", "",
             "| run | particles | dt s | steps | status | run s | compile + first chunk s | CG it./step | "
             "err B1 (early) | err B2, fitted beta (late) | fitted beta | beta, length slope | err u vs finest | "
             "err inner length vs finest |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        lines.append(f"| {r['label']} | {r['particles']} | {r['dt']:.3g} | {r['steps']} | {r['status']} | "
                     f"{r['run_s']:.1f} | {r['compile_s']:.1f} | {r['cg_iters_mean']:.1f} | {f4(r['err_b1'])} | "
                     f"{f4(r['err_b2'])} | {f4(r['beta'])} | {f4(beta_length(r))} | {e2(r['err_u'])} | "
                     f"{e2(r['err_inner'])} |")
    failed = [f"{r['label']}: {r['fault']}" for r in runs if r["status"] != "completed"]
    lines += ["", f"Fitted beta of the finest run ({finest}): {meta['beta_finest']:.4f}; (B2) uses it for every run.",
              f"Observed order in d: {meta['order_in_d']:.2f} (front velocity), {meta['order_in_d_inner']:.2f} "
              f"(inner length), from D/d = {RESOLUTIONS[0]:g} to {RESOLUTIONS[-2]:g} against {finest}.",
              f"Observed order in dt: {meta['order_in_dt']:.2f} (front velocity at D/d = "
              f"{meta.get('order_in_dt_at') or VARIANT_AT:g}, CFL 0.25 and 0.45 against CFL 0.1).", "",
              "err B1: max |u/u_B1 - 1| for t >= 5 ms and travel <= L0/2. err B2: max |u/u_B2 - 1| for travel > "
              "L0/2. fitted beta: (B2) fitted to the front velocity for t >= 5 ms; beta, length slope: Eq. (13) "
              "fitted to the inner length over the travel from L0/2 to the end. err u: RMS(u - u_finest) / "
              "max u_finest over t >= 5 ms. err inner: RMS(inner length - "
              "finest's) / L0. Run time excludes compilation and the first chunk."] + \
        (["", "Failed: " + "; ".join(failed)] if failed else [])
    (OUT / f"accuracy_cost{TAG}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.8))
    for ax, key, name in ((axs[0], "err_u", "front velocity"), (axs[1], "err_inner", "inner length")):
        for r in runs:
            if r["status"] == "completed" and r[key] > 0:
                mk = "s" if r["label"].startswith("D/d") else "o"
                ax.loglog(r["run_s"], r[key], mk)
                ax.annotate(r["label"], (r["run_s"], r[key]), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel(f"run time, s ({meta['cpus']} CPU cores, compile excluded)")
        ax.set_ylabel(f"RMS {name} difference from {finest}")
        ax.set_title(f"What accuracy costs: {name}")
    fig.tight_layout()
    fig.savefig(OUT / f"accuracy_cost{TAG}.png", dpi=120)


if __name__ == "__main__":
    main()
