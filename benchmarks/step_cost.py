"""Cost of one ISPH step against particle count (issue 2's benchmark).

For horizontal slugs of about 1k, 4k, 10k and 16k particles (D = 0.01 m,
d = D / 8, length chosen for the count) it measures, in float64 on this
machine: compile time of the chunk, wall time per step and per particle-step
(median of repeats, compile excluded), CG iterations per step, and where the
time goes (neighbour build, PPE solve, the rest) from separately jitted stages.
Writes benchmarks/results/step_cost.json and step_cost.md.

    python benchmarks/step_cost.py [--repeats 3] [--steps 20] [--sizes 1000 4000 10000 16000]
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jslug
from jslug import neighbors, operators, pressure
from jslug.step import _geometry, _ghost_offsets, classify, make_step

OUT = Path(__file__).parent / "results"


def scene_for(n_target, D=0.01, d=0.01 / 8):
    rows = int(np.floor(D / (d * np.sqrt(3) / 2)))
    L0 = (n_target / rows - 1) * d
    return jslug.scenes.horizontal_slug("coarse", L0=L0, D=D, d=d, dt=2e-5, t_end=1.0)


def timed(fn, *args, repeats=3):
    out = fn(*args)
    jax.block_until_ready(out)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn(*args)
        jax.block_until_ready(out)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def measure(n_target, steps, repeats):
    sc = scene_for(n_target)
    cfg, prm, x, v, act = sc.build()
    n = int(act.sum())
    init, step = make_step(cfg)
    st = jax.jit(init)(x, v, act, prm)
    # warm up to a moving state so CG warm starts are realistic
    chunk = jax.jit(lambda s, p: jax.lax.scan(lambda c, _: step(c, p), s, None, length=steps))
    t0 = time.perf_counter()
    st1, info = chunk(st, prm)
    jax.block_until_ready(st1)
    compile_s = time.perf_counter() - t0
    t_chunk, (st2, info2) = timed(chunk, st1, prm, repeats=repeats)
    assert int(st2.status) == 0, jslug.step.describe_fault(st2.fault)
    per_step = t_chunk / steps
    # stages
    spec = cfg.neighbors
    build = jax.jit(lambda xx, aa: neighbors.build(spec, xx, aa))
    t_build, nl = timed(build, st2.x, st2.active, repeats=repeats)

    def ppe(state):
        geo = _geometry(cfg, state.nbr, state.x)
        surface, upstream, p_known, lam, normal = classify(cfg, geo, state.x, state.active, prm.P)
        coef = operators.laplacian_coefficients(geo.pairs, cfg.V, cfg.h)
        off = _ghost_offsets(cfg, state.nbr, state.x, geo, prm)
        system, rhs = pressure.assemble(coef, geo.nb_src, off, state.active & ~surface, p_known,
                                        jnp.zeros_like(state.p))
        return pressure.solve(system, rhs, state.p * 0.999, prm.cg_tol, cfg.max_cg_iter,
                              s=cfg.conduit.axial(state.x), coarse_nodes=cfg.coarse_nodes,
                              coarse_min_width=4 * cfg.H)[1]
    t_ppe, _ = timed(jax.jit(ppe), st2, repeats=repeats)
    rebuild_frac = float(np.mean(np.asarray(info2.rebuilt)))
    mem = sum(a.nbytes for a in jax.tree_util.tree_leaves(st2))
    return {
        "particles": n, "max_neighbors": spec.max_neighbors, "compile_s": compile_s,
        "step_s": per_step, "particle_steps_per_s": n / per_step,
        "cg_iters_per_step": float(np.mean(np.asarray(info2.cg_iters))),
        "neighbor_build_s": t_build, "rebuild_fraction": rebuild_frac,
        "neighbor_share_of_step": t_build * rebuild_frac / per_step,
        "ppe_s": t_ppe, "ppe_share_of_step": t_ppe / per_step,
        "state_bytes": int(mem),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 4000, 10000, 16000])
    a = ap.parse_args()
    dev = jax.devices()[0]
    rows = [measure(n, a.steps, a.repeats) for n in a.sizes]
    meta = {"device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
            "machine": platform.machine(), "cpus": __import__("os").cpu_count(), "dtype": "float64",
            "steps_per_chunk": a.steps, "repeats": a.repeats}
    OUT.mkdir(exist_ok=True)
    tag = "" if dev.platform == "cpu" else f"_{dev.platform}"
    (OUT / f"step_cost{tag}.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    lines = [f"Step cost ({meta['device']}, {meta['cpus']} cores, jax {meta['jax']}, float64; "
             f"median of {a.repeats} chunks of {a.steps} steps, compile excluded)", "",
             "| particles | compile s | ms/step | particle-steps/s | CG it/step | neighbour build ms | rebuild fraction | PPE (geometry+assembly+CG) ms | state MB |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['particles']} | {r['compile_s']:.1f} | {1e3 * r['step_s']:.1f} | {r['particle_steps_per_s']:.3g} | "
                     f"{r['cg_iters_per_step']:.1f} | {1e3 * r['neighbor_build_s']:.1f} | {r['rebuild_fraction']:.2f} | "
                     f"{1e3 * r['ppe_s']:.1f} | "
                     f"{r['state_bytes'] / 1e6:.1f} |")
    (OUT / f"step_cost{tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
