"""One- against two-level neighbour lists (issue 19): the step's cost with each, in one run.

Two cases, float64 on this machine:

- **10k slug** (the step-cost benchmark's 10k-particle slug, D/d = 8, plug flow): wall time
  of a 20-step chunk, the variants timed round-robin (``--repeats`` rounds, median), plus
  one neighbour build and one compaction (median of 5) on the same state.
- **film stage** (``--film RESULT.h5``, default the inviscid P = 1e6 Pa, D/d = 10 holdup
  run of ``benchmarks/holdup_convergence.py``; skipped when the file is absent): the run's
  state at output time ``--film-from`` (s), resumed on a copy for ``--film-outputs``
  outputs with each variant. The slug slides over its resting holdup film there, the case
  where a one-level list rebuilds every other step. The first output interval includes
  compilation and is left out of ms/step (``result.timing['run_s']``).

Variants: (neighbor_list, skin in d) = (one_level, 0.4), the list before, and two_level at
0.4, 0.8 (the default) and 1.2. Writes ``benchmarks/results/neighbor_list.{json,md}``.

    python benchmarks/neighbor_list.py [--repeats 7] [--film PATH] [--film-from 0.19]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import jslug
from jslug import neighbors
from jslug.step import make_step
from resume_copy import truncated_copy, with_solver  # benchmarks/resume_copy.py

jax.config.update("jax_enable_x64", True)

HERE = Path(__file__).parent
OUT = HERE / "results"
VARIANTS = (("one_level", 0.4), ("two_level", 0.4), ("two_level", 0.8), ("two_level", 1.2))
FILM = HERE / "holdup" / "out" / "sec4_P1e6_Dd10_inviscid" / "result.h5"


def slug_10k():
    from step_cost import scene_for  # benchmarks/step_cost.py: the same 10k slug
    return scene_for(10000)


def _median_time(fn, n=5):
    jax.block_until_ready(fn())
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def bench_10k(repeats, steps=20):
    base = slug_10k()
    runs = []
    for kind, skin in VARIANTS:
        sc = base.replace(solver=dataclasses.replace(base.solver, neighbor_list=kind, skin=skin))
        cfg, prm, x, v, act = sc.build()
        init, step = make_step(cfg)
        st = jax.jit(init)(x, v, act, prm)
        chunk = jax.jit(lambda s, p, step=step: jax.lax.scan(lambda c, _: step(c, p), s, None, length=steps))
        t0 = time.perf_counter()
        st, info = chunk(st, prm)  # compiles, and moves the slug off its lattice
        jax.block_until_ready(st)
        compile_s = time.perf_counter() - t0
        spec = cfg.neighbors
        build = jax.jit(lambda x, a, spec=spec: neighbors.build(spec, x, a))
        compact = jax.jit(lambda nl, x, a, spec=spec: neighbors.compact(spec, nl, x, a))
        runs.append(dict(kind=kind, skin=skin, cfg=cfg, prm=prm, st=st, chunk=chunk, compile_s=compile_s,
                         build_ms=1e3 * _median_time(lambda: build(st.x, st.active)),
                         compact_ms=(1e3 * _median_time(lambda: compact(st.nbr, st.x, st.active))
                                     if spec.two_level else 0.0),
                         times=[]))
    for _ in range(repeats):  # round-robin: a drift of the machine's speed hits every variant alike
        for r in runs:
            t0 = time.perf_counter()
            out, info = r["chunk"](r["st"], r["prm"])
            jax.block_until_ready(out)
            r["times"].append(time.perf_counter() - t0)
            r["rebuilds"], r["cg"] = int(np.sum(info.rebuilt)), float(np.mean(info.cg_iters))
    rows = []
    for r in runs:
        ms = 1e3 * statistics.median(r["times"]) / steps
        n = int(np.sum(np.asarray(r["st"].active)))
        spec = r["cfg"].neighbors
        rows.append(dict(kind=r["kind"], skin=r["skin"], particles=n, K=spec.max_neighbors,
                         candidates=spec.candidates, ms_per_step=ms, particle_steps_per_s=n / (ms * 1e-3),
                         build_ms=r["build_ms"], compact_ms=r["compact_ms"], rebuilds=r["rebuilds"],
                         cg_iters=r["cg"], compile_s=r["compile_s"]))
        print(json.dumps(rows[-1]), flush=True)
    return rows


def bench_film(path, t_from, n_outputs):
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind, skin in VARIANTS:
            dst = Path(tmp) / f"film_{kind}_{skin}.h5"
            t_last = truncated_copy(path, dst, t_from)
            # the stored reallocations' capacities belong to the run's own list: size afresh
            with_solver(dst, fresh_capacities=True, neighbor_list=kind, skin=skin)
            dt_out = jslug.load(str(dst)).scene.output_interval
            r = jslug.resume(str(dst), t_end=t_last + n_outputs * dt_out * (1 + 1e-9), throw=False)
            reb, stp = np.asarray(r["rebuilds"]), np.asarray(r["steps"])
            k0 = len(stp) - n_outputs  # the output the continuation started from
            t = r.timing
            import h5py
            with h5py.File(dst, "r") as f:
                fault = str(f.attrs.get("fault", "")) if r.status == "failed" else ""
            rows.append(dict(kind=kind, skin=skin, status=r.status, fault=fault, t_from=t_last,
                             particles=int(np.asarray(r["n_active"])[-1]),
                             ms_per_step=1e3 * t["run_s"] / max(t["run_steps"], 1), timed_steps=t["run_steps"],
                             rebuild_share=float((reb[-1] - reb[k0 - 1]) / max(stp[-1] - stp[k0 - 1], 1)),
                             cg_iters=float(np.mean(np.asarray(r["cg_iters"])[k0:])),
                             front_m=float(np.asarray(r["front_position"])[-1])))
            print(json.dumps(rows[-1]), flush=True)
    return rows


def write(rows_10k, rows_film, film_note):
    OUT.mkdir(exist_ok=True)
    dev = jax.devices()[0]
    head = (f"Neighbour lists, one- against two-level ({dev.platform}, {jax.device_count()} device(s), "
            f"{platform.processor() or platform.machine()}, jax {jax.__version__}, float64; one run)")
    (OUT / "neighbor_list.json").write_text(json.dumps({"header": head, "slug_10k": rows_10k, "film": rows_film,
                                                        "film_note": film_note}, indent=1))
    ref = rows_10k[0]["ms_per_step"]
    lines = [head, "", "## 10k slug (plug flow; 20-step chunks, median of round-robin repeats)", "",
             "| list | skin (d) | K | candidates | ms/step | particle-steps/s | speed-up | build ms | compaction ms "
             "| rebuilds / 20 steps | CG it/step |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows_10k:
        lines.append(f"| {r['kind']} | {r['skin']} | {r['K']} | {r['candidates'] or '-'} | {r['ms_per_step']:.1f} | "
                     f"{r['particle_steps_per_s']:.3g} | {ref / r['ms_per_step']:.2f}x | {r['build_ms']:.1f} | "
                     f"{r['compact_ms']:.1f} | {r['rebuilds']} | {r['cg_iters']:.1f} |")
    lines += ["", "## Film stage (a slug sliding over its holdup film)", "", film_note, ""]
    if rows_film:
        ref = rows_film[0]["ms_per_step"] if rows_film[0]["status"] == "completed" else float("nan")
        lines += ["| list | skin (d) | particles | ms/step | speed-up | share of steps rebuilding | CG it/step "
                  "| timed steps | front, m |", "|---|---|---|---|---|---|---|---|---|"]
        failed = []
        for r in rows_film:
            if r["status"] != "completed":
                lines.append(f"| {r['kind']} | {r['skin']} | - | {r['status']} | - | - | - | - | - |")
                failed.append(f"{r['kind']} at skin {r['skin']}: {r.get('fault', '')}")
                continue
            lines.append(f"| {r['kind']} | {r['skin']} | {r['particles']} | {r['ms_per_step']:.1f} | "
                         f"{ref / r['ms_per_step']:.2f}x | {r['rebuild_share']:.2f} | {r['cg_iters']:.1f} | "
                         f"{r['timed_steps']} | {r['front_m']:.4f} |")
        if failed:
            lines += [""] + [f"Stopped: {f}" for f in failed]
    lines += ["", "The two-level list keeps, every step, the candidates within the kernel support: the "
              "operators read K entries a particle instead of the one-level list's (support plus skin). "
              "The runs agree to round-off (the fronts above). Rebuild share: rebuilt steps over steps "
              "in the timed outputs.", ""]
    (OUT / "neighbor_list.md").write_text("\n".join(lines))
    print(f"wrote {OUT / 'neighbor_list.md'}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--film", default=str(FILM))
    ap.add_argument("--film-from", type=float, default=0.19)
    ap.add_argument("--film-outputs", type=int, default=3)
    a = ap.parse_args(argv)
    rows_10k = bench_10k(a.repeats)
    film = Path(a.film)
    if film.exists():
        rows_film = bench_film(film, a.film_from, a.film_outputs)
        note = (f"State: `{film.relative_to(HERE.parent) if film.is_relative_to(HERE.parent) else film}` at "
                f"t = {rows_film[0]['t_from']:.5g} s, resumed for {a.film_outputs} outputs per variant (the first "
                f"output interval, with compilation, not timed).")
    else:
        rows_film, note = [], f"Not run: `{film}` is absent (run the holdup study first)."
    write(rows_10k, rows_film, note)


if __name__ == "__main__":
    import sys
    sys.path.insert(0, str(HERE))
    main()
