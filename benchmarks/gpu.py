"""Throughput on one accelerator: ISPH steps from 10k to 1M particles in float64 and
float32, and a 64-member sweep (issue 19's GPU check; driven by ``benchmarks/gpu.sh``).

The step scenes are ``step_cost.py``'s family: horizontal slugs in D = 0.01 m at
d = D / 8, as long as the particle count asks (so 10k matches step_cost's 10k row; the
1M slug is 139 m long and steps at dt = 1.7e-5 s, the largest its CFL check accepts, where
the others use 2e-5 s). CG iterations grow with the slug's length (the axial coarse space
has 64 nodes), so the long slugs' steps are dearer per particle. For
each size and dtype: the chunk's compile time, the wall time per step (median of
repeats, compile excluded, from the state the first chunk reached, neighbour rebuilds
included where the chunk rebuilds), particle-steps/s, CG iterations per step, the
rebuild fraction and the device's peak memory where it reports one. The sweep: 64
members of ``sweep_cost.py``'s short slug over P in one batch, cold (compile included)
and warm, in member-steps/s.

A row that fails (out of memory, a fault) is written with its error and the script goes
on. Every row is written to the report as soon as it is measured, and a size whose
estimated cost would pass ``--budget-s`` is skipped (and says so), so a run cut short
still leaves a report. Where ``gpu_cpu.json`` (this script run on the CPU) holds the
same size and dtype, the report gives the ratio to it.

    python benchmarks/gpu.py [--sizes 10000 100000 1000000] [--dtypes float64 float32]
                             [--steps 10] [--repeats 3] [--members 64] [--budget-s 540]
                             [--out benchmarks/results]

Writes ``gpu.{json,md}`` on a GPU and ``gpu_cpu.{json,md}`` on a CPU (``--out`` picks
the directory).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import jslug  # noqa: E402
from jslug.step import make_step  # noqa: E402
from jslug.status import describe_fault  # noqa: E402
from step_cost import scene_for  # noqa: E402
from sweep_cost import scene as sweep_scene  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def _peak_bytes(dev):
    try:
        stats = dev.memory_stats() or {}
    except Exception:  # a backend without memory statistics (the CPU)
        return None
    return stats.get("peak_bytes_in_use")


def measure_step(n_target, dtype, steps, repeats):
    sc = scene_for(n_target)
    if sc.dt > sc.max_stable_dt():  # the longest slugs' velocity scale: the largest dt the check accepts, to 1e-6 s
        dt = float(np.floor(sc.max_stable_dt() * 1e6) / 1e6)
        sc = sc.replace(dt=dt, output_interval=100 * dt)
    # float32 residuals stall near 1e-7: the tolerance the float32 tests use
    sc = sc.replace(solver=replace(sc.solver, dtype=dtype, cg_tol=sc.solver.cg_tol if dtype == "float64" else 1e-5))
    t0 = time.perf_counter()
    cfg, prm, x, v, act = sc.build()
    n = int(act.sum())
    init, step = make_step(cfg)
    st = jax.jit(init)(x, v, act, prm)
    jax.block_until_ready(st)
    init_s = time.perf_counter() - t0
    chunk = jax.jit(lambda s, p: jax.lax.scan(lambda c, _: step(c, p), s, None, length=steps))
    t0 = time.perf_counter()
    st1, _ = chunk(st, prm)
    jax.block_until_ready(st1)
    compile_s = time.perf_counter() - t0
    if int(st1.status) != 0:
        raise RuntimeError(describe_fault(np.asarray(st1.fault), sc))
    ts, cur, infos = [], st1, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        cur, info = chunk(cur, prm)
        jax.block_until_ready(cur)
        ts.append(time.perf_counter() - t0)
        infos.append(info)
    if int(cur.status) != 0:
        raise RuntimeError(describe_fault(np.asarray(cur.fault), sc))
    per_step = statistics.median(ts) / steps
    return {"particles": n, "dtype": dtype, "init_s": init_s, "compile_s": compile_s, "step_s": per_step,
            "particle_steps_per_s": n / per_step,
            "cg_iters_per_step": float(np.mean([np.mean(np.asarray(i.cg_iters)) for i in infos])),
            "rebuild_fraction": float(np.mean([np.mean(np.asarray(i.rebuilt)) for i in infos])),
            "state_bytes": int(sum(a.nbytes for a in jax.tree_util.tree_leaves(cur))),
            "peak_device_bytes": _peak_bytes(jax.devices()[0])}


def measure_sweep(members, scene=None):
    """A sweep of ``members`` values of P over ``scene`` (default sweep_cost.py's slug), cold and warm."""
    sc = sweep_scene() if scene is None else scene
    Ps = np.linspace(2e3, 5e3, members)
    t0 = time.perf_counter()
    cold = jslug.sweep(sc, P=Ps)
    cold_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    warm = jslug.sweep(sc, P=Ps)
    warm_s = time.perf_counter() - t0
    member_steps = float(np.sum(warm.summary["steps"]))
    return {"members": members, "particles": int(sc.build()[4].sum()), "steps_per_member": int(warm.summary["steps"][0]),
            "cold_s": cold_s, "warm_s": warm_s, "member_steps_per_s": member_steps / warm_s,
            "completed": int(sum(s == "completed" for s in warm.status)),
            "same_as_cold": bool(np.array_equal(cold.diagnostics["front_velocity"], warm.diagnostics["front_velocity"]))}


def _cpu_reference(out):
    p = Path(out) / "gpu_cpu.json"
    if not p.exists():
        return {}
    rows = json.loads(p.read_text()).get("rows", [])
    return {(r["dtype"], r["particles"]): r for r in rows if "particle_steps_per_s" in r}


def row_line(r, ref):
    """One size and dtype as a markdown table row (ref: the CPU rows by (dtype, particles))."""
    if "error" in r:
        return f"| {r['target']} | {r['dtype']} | | | | | | | | {r['error']} |"
    cpu = ref.get((r["dtype"], r["particles"]))
    ratio = f"{r['particle_steps_per_s'] / cpu['particle_steps_per_s']:.1f}" if cpu else "-"
    peak = "-" if r["peak_device_bytes"] is None else f"{r['peak_device_bytes'] / 1e6:.0f}"
    return (f"| {r['particles']} | {r['dtype']} | {r['compile_s']:.1f} | {1e3 * r['step_s']:.2f} | "
            f"{r['particle_steps_per_s']:.3g} | {ratio} | {r['cg_iters_per_step']:.1f} | "
            f"{r['rebuild_fraction']:.2f} | {r['state_bytes'] / 1e6:.1f} | {peak} |")


def report(meta, rows, sweep, out, tag):
    ref = _cpu_reference(out) if tag == "gpu" else {}
    lines = [f"# Throughput on {meta['device']}", "",
             f"jax {meta['jax']}, {meta['cpus']} host cores; median of {meta['repeats']} chunks of "
             f"{meta['steps']} steps, compile excluded; written by `bash benchmarks/gpu.sh` "
             f"({meta['date']}).", "",
             "| particles | dtype | compile s | ms/step | particle-steps/s | x CPU (2 cores) | CG it/step | "
             "rebuild fraction | state MB | peak device MB |", "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [row_line(r, ref) for r in rows]
    if sweep is not None:
        lines += ["", f"Sweep: {sweep.get('members')} members"]
        if "error" in sweep:
            lines[-1] += f": {sweep['error']}"
        else:
            lines[-1] += (f" of a {sweep['particles']}-particle slug, {sweep['steps_per_member']} steps each, one "
                          f"batch: {sweep['cold_s']:.1f} s cold (compile included), {sweep['warm_s']:.2f} s warm, "
                          f"{sweep['member_steps_per_s']:.3g} member-steps/s; {sweep['completed']} completed; "
                          f"warm equals cold: {sweep['same_as_cold']}.")
    if meta.get("note"):
        lines += ["", meta["note"]]
    if meta.get("skipped"):
        lines += ["", "Skipped (estimated past the time budget): " + ", ".join(meta["skipped"])]
    lines += ["", "x CPU: against `gpu_cpu.json`, this script run on the 2-core CPU machine, same size and dtype "
              "('-' where it has no such row). The float32 rows solve the PPE to cg_tol = 1e-5 (float32 "
              "residuals stall near 1e-7), the float64 rows to the default 1e-8."]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{tag}.json").write_text(json.dumps({"meta": meta, "rows": rows, "sweep": sweep}, indent=1))
    (out / f"{tag}.md").write_text("\n".join(lines) + "\n")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10000, 100000, 1000000])
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"], choices=["float64", "float32"])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--members", type=int, default=64, help="sweep members (0: no sweep)")
    ap.add_argument("--budget-s", type=float, default=540.0, help="skip a size estimated to end past this wall time")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--note", default="", help="a line for the report (what else ran beside it)")
    a = ap.parse_args(argv)
    t_start = time.perf_counter()
    dev = jax.devices()[0]
    tag = "gpu_cpu" if dev.platform == "cpu" else "gpu"
    meta = {"device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
            "machine": platform.machine(), "cpus": os.cpu_count(), "steps": a.steps, "repeats": a.repeats,
            "date": time.strftime("%Y-%m-%d"), "skipped": [], "note": a.note}
    rows, sweep, last = [], None, None  # last: (particles, wall s) of the previous size
    for dtype in a.dtypes:
        for n in sorted(a.sizes):
            elapsed = time.perf_counter() - t_start
            if last is not None and elapsed + last[1] * n / last[0] > a.budget_s:
                meta["skipped"].append(f"{n} {dtype}")
                continue
            t0 = time.perf_counter()
            try:
                rows.append(measure_step(n, dtype, a.steps, a.repeats))
            except Exception as e:  # out of memory, a fault: the row says so and the script goes on
                rows.append({"target": n, "dtype": dtype, "error": f"{type(e).__name__}: {str(e)[:200]}"})
            last = (n, time.perf_counter() - t0)
            report(meta, rows, sweep, a.out, tag)  # the report so far: a run cut short keeps it
            print(row_line(rows[-1], _cpu_reference(a.out) if tag == "gpu" else {}), flush=True)
            jax.clear_caches()
        last = None
    if a.members > 0:
        try:
            sweep = measure_sweep(a.members)
        except Exception as e:
            sweep = {"members": a.members, "error": f"{type(e).__name__}: {str(e)[:200]}"}
    meta["wall_s"] = time.perf_counter() - t_start
    print(report(meta, rows, sweep, a.out, tag))


if __name__ == "__main__":
    main()
