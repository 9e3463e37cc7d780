"""GMRES against BiCGStab for the hybrid model's coupled (A6) PPE, in one run.

With the hybrid model engaged the coupling rows make the PPE non-symmetric, so it is not
solved by CG. ``solver.hybrid_krylov`` picks the Krylov method: restarted GMRES(32) (one
matvec an iteration) or BiCGStab (two). Two cases, float64 on this machine, each
variant resumed from the same stored state on a copy of its result file:

- **Sec. 3.2 slug** (``--sec32 RESULT.h5``: the L0 = 2 m, D = 0.1 m, P = 5e5 Pa hybrid run
  at d = 10 mm, made here first when absent, to ``--sec32-from`` s): continued for
  ``--outputs`` outputs.
- **film stage** (``--film RESULT.h5``, default the inviscid P = 1e6 Pa, D/d = 10 holdup
  run of ``benchmarks/holdup_convergence.py``; skipped when absent): the state at
  ``--film-from`` s, where BiCGStab stagnated (a residual plateau of 9.9e-8 for 850
  iterations with the two-level list at skin 0.8), continued for ``--outputs`` outputs.

Each variant runs ``--repeats`` times, round-robin; ms/step is the median (the first
output interval, with compilation, is not timed: ``result.timing['run_s']``). Matvecs
per step count both matvecs of a BiCGStab iteration. Writes
``benchmarks/results/coupled_krylov.{json,md}``.

    python benchmarks/coupled_krylov.py [--outputs 3] [--repeats 2] [--film PATH] [--film-from 0.19]
    python benchmarks/coupled_krylov.py --report   # the .md again from the stored .json
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
from pathlib import Path

import jax
import numpy as np

import jslug
from resume_copy import truncated_copy, with_solver  # benchmarks/resume_copy.py

jax.config.update("jax_enable_x64", True)

HERE = Path(__file__).parent
OUT = HERE / "results"
FILM = HERE / "holdup" / "out" / "sec4_P1e6_Dd10_inviscid" / "result.h5"
SEC32 = HERE / "holdup" / "out" / "krylov_sec32" / "result.h5"
METHODS = ("bicgstab", "gmres")
MATVECS = {"bicgstab": 2, "gmres": 1}


def sec32_state(path, t_from):
    """The Sec. 3.2 hybrid slug at d = 10 mm, run to ``t_from`` (engaged) when not stored."""
    path = Path(path)
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    sc = jslug.scenes.horizontal_slug("sec3.2", L0=2.0, d=0.01, t_end=t_from, output_interval=0.005, hybrid=True,
                                      name="krylov_sec32")
    r = jslug.simulate(sc, out=str(path), throw=False)
    if r.status != "completed":
        raise SystemExit(f"{path}: the Sec. 3.2 state did not complete ({r.status})")
    return path


def continue_from(path, t_from, n_outputs, method, tmp, tag, keys):
    dst = Path(tmp) / f"{tag}_{method}.h5"
    t_last = truncated_copy(path, dst, t_from)
    with_solver(dst, fresh_capacities=bool(keys), hybrid_krylov=method, **keys)
    dt_out = jslug.load(str(dst)).scene.output_interval
    r = jslug.resume(str(dst), t_end=t_last + n_outputs * dt_out * (1 + 1e-9), throw=False)
    stp = np.asarray(r["steps"])
    k0 = len(stp) - n_outputs
    t = r.timing
    import h5py
    with h5py.File(dst, "r") as f:
        fault = str(f.attrs.get("fault", "")) if r.status != "completed" else ""
    it = float(np.mean(np.asarray(r["cg_iters"])[k0:]))
    return dict(method=method, status=r.status, fault=fault, t_from=t_last,
                particles=int(np.asarray(r["n_active"])[-1]), engaged=bool(np.asarray(r["hybrid_engaged"])[-1]),
                ms_per_step=1e3 * t["run_s"] / max(t["run_steps"], 1), timed_steps=t["run_steps"],
                iters_per_step=it, matvecs_per_step=MATVECS[method] * it,
                worst_residual=float(np.max(np.asarray(r["cg_residual"])[k0:])),
                front_m=float(np.asarray(r["front_position"])[-1]),
                front_velocity=float(np.asarray(r["front_velocity"])[-1]))


def bench(path, t_from, n_outputs, repeats, tag, keys=None):
    runs = {m: [] for m in METHODS}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeats):  # round-robin: a drift of the machine's speed hits both alike
            for m in METHODS:
                runs[m].append(continue_from(path, t_from, n_outputs, m, tmp, tag, keys or {}))
                print(json.dumps(runs[m][-1]), flush=True)
    rows = []
    for m in METHODS:
        row = dict(runs[m][-1])
        row["ms_per_step"] = statistics.median(r["ms_per_step"] for r in runs[m])
        row["ms_repeats"] = [r["ms_per_step"] for r in runs[m]]
        rows.append(row)
    return rows


def write(cases):
    OUT.mkdir(exist_ok=True)
    dev = jax.devices()[0]
    head = (f"Coupled (A6) PPE: GMRES against BiCGStab ({dev.platform}, {jax.device_count()} device(s), "
            f"{platform.processor() or platform.machine()}, jax {jax.__version__}, float64; one run)")
    (OUT / "coupled_krylov.json").write_text(json.dumps({"header": head, "cases": cases}, indent=1))
    lines = [head, ""]
    for name, c in cases.items():
        lines += [f"## {name}", "", c["note"], ""]
        rows = c["rows"]
        if not rows:
            continue
        ref = rows[0]
        lines += ["| method | status | particles | ms/step (median) | speed-up | iterations/step | matvecs/step "
                  "| worst residual | front, m | front velocity, m/s |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            if r["status"] != "completed":
                lines.append(f"| {r['method']} | {r['status']} | - | - | - | - | - | - | - | - |")
                continue
            speed = f"{ref['ms_per_step'] / r['ms_per_step']:.2f}x" if ref["status"] == "completed" else "-"
            lines.append(f"| {r['method']} | {r['status']} | {r['particles']} | {r['ms_per_step']:.1f} | {speed} | "
                         f"{r['iters_per_step']:.1f} | {r['matvecs_per_step']:.1f} | {r['worst_residual']:.2g} | "
                         f"{r['front_m']:.6f} | {r['front_velocity']:.5f} |")
        for r in rows:
            if r["fault"]:
                lines.append(f"\nStopped ({r['method']}): {r['fault']}")
        lines.append("")
    lines += ["Iterations and matvecs per step are over all of a step's PPE solves (the lift, the increment, "
              "the correction passes). A BiCGStab iteration "
              "is two matvecs and two preconditioner applications, a GMRES iteration one of each plus "
              "two dense products with the Krylov basis. The worst residual is the largest true relative "
              "residual of a step's solves over the timed outputs (the tolerance is solver.cg_tol).", ""]
    (OUT / "coupled_krylov.md").write_text("\n".join(lines))
    print(f"wrote {OUT / 'coupled_krylov.md'}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--outputs", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--sec32", default=str(SEC32))
    ap.add_argument("--sec32-from", type=float, default=0.06)
    ap.add_argument("--film", default=str(FILM))
    ap.add_argument("--film-from", type=float, default=0.19)
    ap.add_argument("--film-skins", default="run,0.8",
                    help="comma-separated Verlet skins (d) of the film continuations; 'run': the run's own")
    ap.add_argument("--cases", default="sec32,film")
    ap.add_argument("--report", action="store_true", help="rewrite the .md from the stored .json only")
    a = ap.parse_args(argv)
    if a.report:
        write(json.loads((OUT / "coupled_krylov.json").read_text())["cases"])
        return
    cases = {}
    todo = a.cases.split(",")
    if "sec32" in todo:
        p = sec32_state(a.sec32, a.sec32_from)
        cases["Sec. 3.2 slug (L0 = 2 m, d = 10 mm, hybrid)"] = dict(
            note=f"State: the run at t = {a.sec32_from} s, continued for {a.outputs} outputs per variant.",
            rows=bench(p, a.sec32_from, a.outputs, a.repeats, "sec32"))
    film = Path(a.film)
    if "film" in todo and film.exists():
        rel = film.relative_to(HERE.parent) if film.is_relative_to(HERE.parent) else film
        for skin in a.film_skins.split(","):
            keys = {} if skin == "run" else dict(neighbor_list="two_level", skin=float(skin))
            what = "the run's own list" if skin == "run" else f"the two-level list at skin {float(skin):g} d"
            cases[f"Film stage (inviscid P = 1e6 Pa, D/d = 10 holdup run), {what}"] = dict(
                note=f"State: `{rel}` at t = {a.film_from} s, continued for {a.outputs} outputs per variant "
                     f"with {what}.",
                rows=bench(film, a.film_from, a.outputs, a.repeats, "film", keys))
    elif "film" in todo:
        cases["Film stage"] = dict(note=f"Not run: `{film}` is absent (run the holdup study first).", rows=[])
    write(cases)


if __name__ == "__main__":
    main()
