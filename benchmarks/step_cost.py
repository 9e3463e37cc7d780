"""Cost of one ISPH step against particle count (issue 2's benchmark).

For horizontal slugs of about 1k, 4k, 10k and 16k particles (D = 0.01 m,
d = D / 8, length chosen for the count) it measures, in float64 on this
machine: compile time of the chunk, wall time per step and per particle-step
(median of repeats, compile excluded), CG iterations per step, and where the
time goes: CG (the same chunk with a tolerance met at once), kernel data and
free surface, PPE operator and preconditioner, and the neighbour build (stages
jitted alone on the same state). Writes benchmarks/results/step_cost.json and
step_cost.md (with a GPU: step_cost_gpu.*).

    python benchmarks/step_cost.py [--repeats 5] [--steps 20] [--sizes 1000 4000 10000 16000]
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
from jslug.step import classify, ghost_offsets, make_step, pair_data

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
    # CG's share: the same compiled chunk from the same state with a tolerance that every
    # solve meets at once (cg_tol is a traced parameter, so nothing recompiles)
    t_nocg, (_, info_nocg) = timed(chunk, st1, prm._replace(cg_tol=jnp.asarray(1e30, prm.cg_tol.dtype)),
                                   repeats=repeats)
    assert int(np.max(np.asarray(info_nocg.cg_iters))) == 0
    cg_s = per_step - t_nocg / steps
    # stages, jitted separately on the state reached
    spec = cfg.neighbors
    build = jax.jit(lambda xx, aa: neighbors.build(spec, xx, aa))
    t_build, nl = timed(build, st2.x, st2.active, repeats=repeats)

    def kernel_and_surface(state):
        geo = pair_data(cfg, state.nbr, state.x)
        return geo, classify(cfg, geo, state.x, state.active, prm.P, nl=state.nbr)
    t_geo, (geo, cl) = timed(jax.jit(kernel_and_surface), st2, repeats=repeats)
    surface, _, p_known, _, _ = cl

    def operator_and_preconditioner(state, geo, surface):
        coef = operators.laplacian_coefficients(geo.pairs, cfg.V, cfg.h)
        off = ghost_offsets(cfg, state.nbr, state.x, geo, prm)
        system, _ = pressure.operator(coef, geo.nb_src, off, state.active & ~surface)
        pc = pressure.preconditioner(system, cfg.conduit.axial(state.x), cfg.pressure.coarse_nodes, 4 * cfg.H)
        return system, pc(state.p)
    t_op, _ = timed(jax.jit(operator_and_preconditioner), st2, geo, surface, repeats=repeats)
    rebuild_frac = float(np.mean(np.asarray(info2.rebuilt)))
    mem = sum(a.nbytes for a in jax.tree_util.tree_leaves(st2))
    return {
        "particles": n, "max_neighbors": spec.max_neighbors, "compile_s": compile_s,
        "step_s": per_step, "particle_steps_per_s": n / per_step,
        "cg_iters_per_step": float(np.mean(np.asarray(info2.cg_iters))),
        "cg_s_per_step": cg_s, "cg_share_of_step": cg_s / per_step,
        "neighbor_build_s": t_build, "rebuild_fraction": rebuild_frac,
        "neighbor_share_of_step": t_build * rebuild_frac / per_step,
        "kernel_and_surface_s": t_geo, "operator_and_preconditioner_s": t_op,
        "state_bytes": int(mem),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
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
             "| particles | K | compile s | ms/step | particle-steps/s | CG it/step | CG ms/step | "
             "kernel data + free surface ms | PPE operator + preconditioner ms | neighbour build ms | "
             "rebuild fraction | state MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['particles']} | {r['max_neighbors']} | {r['compile_s']:.1f} | {1e3 * r['step_s']:.1f} | "
                     f"{r['particle_steps_per_s']:.3g} | {r['cg_iters_per_step']:.1f} | {1e3 * r['cg_s_per_step']:.1f} | "
                     f"{1e3 * r['kernel_and_surface_s']:.1f} | {1e3 * r['operator_and_preconditioner_s']:.1f} | "
                     f"{1e3 * r['neighbor_build_s']:.1f} | {r['rebuild_fraction']:.2f} | "
                     f"{r['state_bytes'] / 1e6:.1f} |")
    lines += ["", "CG ms/step: the chunk's time less its time with a tolerance every solve meets at once "
              "(same compiled chunk, same state). Kernel data + free surface and PPE operator + "
              "preconditioner: the step's stages jitted alone on the same state (they run once per step). "
              "Neighbour build: one build; it runs in the rebuild fraction of steps (not in these chunks "
              "when 0). The rest of the step: auxiliary velocity, viscosity, divergence, correction "
              "passes' gradients and right-hand sides, accelerations, shifting, wall collisions, checks."]
    (OUT / f"step_cost{tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
