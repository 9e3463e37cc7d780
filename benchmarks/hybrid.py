"""Full 2D model against the hybrid 1D-2D model (issue 4's benchmark).

Two parts, both on the Sec. 3.2 slug (D = 0.1 m, P = 5e5 Pa, no friction, gravity,
float64) at the same particle spacing d:

1. Accuracy and speed: full and hybrid runs of L0 = 2 m to ``--t-end`` (the paper
   compares at 0.25 s). At every output: front and tail positions, separation
   points, the symmetric Hausdorff distance between the two sets of free-surface
   particles, total volume; wall time per simulated second (compile and the first
   chunk excluded and reported apart), CG iterations per step, active and parked
   particle counts, bytes of the simulation state. Figure: the tail and the front of
   both runs at the last output (the paper's Figs. 2-3).
2. Scaling: L0 = 2, 4, 8 m, ``--scale-steps`` steps each (after a warm-up chunk
   that compiles), median over ``--repeats`` chunks of the wall time per step,
   converted to wall time per simulated second.

Ratios are measured in this one run on this machine. Writes
benchmarks/results/hybrid.{json,md} and hybrid_shapes.png, hybrid_scaling.png.

    python benchmarks/hybrid.py [--d 0.005] [--t-end 0.1] [--scale-steps 40] [--repeats 3]
    python benchmarks/hybrid.py --t-end 0.25 --lengths '' --tag _t025   # the paper's comparison time
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import jax
import numpy as np

import jslug
from jslug.driver import runner_for

OUT = Path(__file__).parent / "results"


def scene(L0, d, t_end, hybrid, out_dt):
    dt = 2e-5 * d / 0.005
    sc = jslug.scenes.horizontal_slug("sec3.2", L0=L0, d=d, dt=dt, t_end=t_end, output_interval=out_dt)
    if hybrid:
        sc = sc.replace(effects=tuple(sc.effects) + ("hybrid",))
    return sc


def hausdorff(a, b):
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


def state_bytes(state):
    return int(sum(np.asarray(leaf).nbytes for leaf in jax.tree_util.tree_leaves(state)))


def accuracy(d, t_end, out_dt):
    runs = {}
    for name, hyb in (("full", False), ("hybrid", True)):
        t0 = time.perf_counter()
        r = jslug.simulate(scene(2.0, d, t_end, hyb, out_dt))
        wall = time.perf_counter() - t0
        sim_s = r.timing["run_steps"] * r.scene.dt
        runs[name] = {
            "result": r, "wall_s": wall, "compile_s": r.timing["setup_and_compile_s"],
            "first_chunk_s": r.timing["first_chunk_s"], "run_s": r.timing["run_s"],
            "reallocation_s": r.timing["reallocation_s"], "reallocations": r.reallocations,
            "wall_per_sim_s": r.timing["run_s"] / sim_s if sim_s > 0 else float("nan"),
            "cg_iters_per_step": float(np.mean(r.steps["cg_iters"])),
            "rebuild_fraction": float(np.mean(r.steps["rebuilt"])),
            "n_total": int(r.snapshots["x"].shape[1]),
            "n_active_first": int(r["n_active"][0]), "n_active_last": int(r["n_active"][-1]),
            "state_bytes": state_bytes(r.last_state),
        }
        print(f"{name}: {wall:.0f} s wall, {runs[name]['wall_per_sim_s']:.0f} s per simulated s", flush=True)
    f, h = runs["full"]["result"], runs["hybrid"]["result"]
    rows = []
    for k in range(len(f.times)):
        sf, sh = f.snapshots, h.snapshots
        a = sf["x"][k][sf["surface"][k] & sf["active"][k]]
        b = sh["x"][k][sh["surface"][k] & sh["active"][k]]
        rows.append({"t": float(f.times[k]),
                     **{f"d_{key}": float(h[key][k] - f[key][k]) for key in ("front_position", "tail_position",
                                                                             "x_t", "x_f")},
                     "hausdorff": hausdorff(a, b),
                     "volume_full": float(f["fluid_volume"][k]), "volume_hybrid": float(h["fluid_volume"][k]),
                     "n_parked": int(h["n_parked"][k]), "inner_volume_error": float(h["inner_volume_error"][k])})
    return runs, rows


def scaling(d, lengths, n_steps, repeats):
    out = []
    for L0 in lengths:
        for name, hyb in (("full", False), ("hybrid", True)):
            sc = scene(L0, d, 1.0, hyb, 0.01)
            cfg, prm, x, v, act = sc.build()
            runner = runner_for(cfg)
            st = runner.init(x, v, act, prm)
            chunk = runner.fixed(n_steps)
            t0 = time.perf_counter()
            st, _ = chunk(st, prm)
            jax.block_until_ready(st.x)
            first = time.perf_counter() - t0
            times, iters = [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                st, info = chunk(st, prm)
                jax.block_until_ready(st.x)
                times.append(time.perf_counter() - t0)
                iters.append(float(np.mean(info.cg_iters)))
            if int(st.status) != 0:
                raise RuntimeError(f"L0 = {L0} {name}: {jslug.step.describe_fault(st.fault)}")
            per_step = statistics.median(times) / n_steps
            row = {"L0": L0, "model": name, "n_total": int(len(x)), "n_active": int(np.sum(np.asarray(st.active))),
                   "capacity": cfg.neighbors.capacity, "ms_per_step": 1e3 * per_step,
                   "wall_per_sim_s": per_step / sc.dt, "first_chunk_s": first, "cg_iters_per_step": float(np.mean(iters)),
                   "state_bytes": state_bytes(st)}
            out.append(row)
            print(row, flush=True)
    return out


def figures(runs, scale_rows, tag="", out=OUT, tail_half=None):
    """Figs. 2-3 (tail and front of both runs at the last output) and the scaling plot; the tail
    panel spans the liquid's rear end to 0.4 m past x_t, or x_t +- ``tail_half`` (m) if given."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    f, h = runs["full"]["result"], runs["hybrid"]["result"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 5.5), sharey=True)
    for col, (res, label) in enumerate(((f, "full"), (h, "hybrid"))):
        sn = res.snapshots
        x, surf, parked = sn["x"][-1], sn["surface"][-1], sn["parked"][-1]
        tail = ((res["tail_position"][-1] - 0.02, res["x_t"][-1] + 0.4) if tail_half is None
                else (res["x_t"][-1] - tail_half, res["x_t"][-1] + tail_half))
        for row, (lo, hi) in enumerate((tail,
                                        (res["x_f"][-1] - 0.4, res["front_position"][-1] + 0.02))):
            ax = axes[row, col]
            m = (x[:, 0] > lo) & (x[:, 0] < hi)
            ax.scatter(x[m & ~parked, 0], x[m & ~parked, 1], s=1.5, c="tab:blue", label="2D (active)")
            ax.scatter(x[m & parked, 0], x[m & parked, 1], s=1.5, c="0.7", label="parked (1D)")
            ax.scatter(x[m & surf, 0], x[m & surf, 1], s=2.5, c="tab:red", label="free surface")
            ax.set_aspect("equal")
            ax.set_title(f"{label}: {'tail' if row == 0 else 'front'} at t = {res.times[-1]:.3g} s")
            ax.set_xlabel("x (m)")
        axes[0, 0].set_ylabel("y (m)")
        axes[1, 0].set_ylabel("y (m)")
    axes[0, 1].legend(loc="upper right", fontsize=7, markerscale=4)
    fig.tight_layout()
    fig.savefig(Path(out) / f"hybrid_shapes{tag}.png", dpi=130)
    plt.close(fig)
    if not scale_rows:
        return
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for model, mk in (("full", "o-"), ("hybrid", "s-")):
        rr = [r for r in scale_rows if r["model"] == model]
        ax.plot([r["L0"] for r in rr], [r["wall_per_sim_s"] for r in rr], mk, label=model)
    ax.set_xlabel("L0 (m)")
    ax.set_ylabel("wall time per simulated second (s)")
    ax.set_title("Sec. 3.2 slug, cost against slug length")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(Path(out) / f"hybrid_scaling{tag}.png", dpi=130)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--d", type=float, default=0.005)
    ap.add_argument("--t-end", type=float, default=0.1)
    ap.add_argument("--output-interval", type=float, default=0.01)
    ap.add_argument("--scale-steps", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--lengths", default="2,4,8", help="slug lengths of the scaling part ('' to skip it)")
    ap.add_argument("--tag", default="", help="suffix of the output files (hybrid{tag}.md, ...)")
    args = ap.parse_args(argv)
    OUT.mkdir(exist_ok=True)
    runs, rows = accuracy(args.d, args.t_end, args.output_interval)
    lengths = [float(v) for v in args.lengths.split(",") if v.strip()]
    scale_rows = scaling(args.d, lengths, args.scale_steps, args.repeats) if lengths else []
    figures(runs, scale_rows, args.tag)
    summary = {k: {kk: vv for kk, vv in v.items() if kk != "result"} for k, v in runs.items()}
    speedup = summary["full"]["wall_per_sim_s"] / summary["hybrid"]["wall_per_sim_s"]
    sc_h = {r["L0"]: r["wall_per_sim_s"] for r in scale_rows if r["model"] == "hybrid"}
    sc_f = {r["L0"]: r["wall_per_sim_s"] for r in scale_rows if r["model"] == "full"}
    Ls = sorted(sc_h)
    growth = lambda sc: sc[Ls[-1]] / sc[Ls[0]] if Ls else float("nan")
    data = {"machine": platform.processor() or platform.machine(), "jax": jax.__version__, "d": args.d,
            "t_end": args.t_end, "runs": summary, "speedup_wall_per_sim_s": speedup, "comparison": rows,
            "scaling": scale_rows,
            "hybrid_cost_growth": growth(sc_h), "full_cost_growth": growth(sc_f)}
    (OUT / f"hybrid{args.tag}.json").write_text(json.dumps(data, indent=1))
    last = rows[-1]
    md = [f"# Full against hybrid model (Sec. 3.2 slug, d = {args.d} m, float64)", "",
          f"`python benchmarks/hybrid.py --d {args.d} --t-end {args.t_end}"
          + (f" --lengths '{args.lengths}'" if args.lengths != "2,4,8" else "")
          + (f" --tag {args.tag}" if args.tag else "") + f"` on {data['machine']}, jax {jax.__version__}.",
          "", "## L0 = 2 m to t = %.3g s" % args.t_end, "",
          "| model | particles (total / active at start / end) | compile + first chunk (s) | reallocations (s) "
          "| wall per simulated s (s) | CG iterations per step | rebuilds per step | state (MB) |",
          "|---|---|---|---|---|---|---|---|"]
    for k in ("full", "hybrid"):
        s = summary[k]
        md.append(f"| {k} | {s['n_total']} / {s['n_active_first']} / {s['n_active_last']} | "
                  f"{s['compile_s'] + s['first_chunk_s']:.1f} | {len(s['reallocations'])} "
                  f"({s['reallocation_s']:.1f}) | {s['wall_per_sim_s']:.0f} | "
                  f"{s['cg_iters_per_step']:.1f} | {s['rebuild_fraction']:.2f} | {s['state_bytes'] / 1e6:.1f} |")
    md += ["", f"Speed-up (wall time per simulated second, full / hybrid, this run): **{speedup:.2f}**. "
           "Wall time per simulated second counts the chunks that neither compiled nor were redone "
           "after a reallocation; those are in the compile and reallocation columns.", "",
           "| t (s) | front diff (m) | tail diff (m) | x_t diff (m) | x_f diff (m) | Hausdorff surface (m) "
           "| volume change full | volume change hybrid | parked | inner volume error (m^2) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    v0f, v0h = rows[0]["volume_full"], rows[0]["volume_hybrid"]
    for r in rows:
        md.append(f"| {r['t']:.3f} | {r['d_front_position']:+.4f} | {r['d_tail_position']:+.4f} | {r['d_x_t']:+.4f} | "
                  f"{r['d_x_f']:+.4f} | {r['hausdorff']:.4f} | {r['volume_full'] / v0f - 1:+.4%} | "
                  f"{r['volume_hybrid'] / v0h - 1:+.4%} | {r['n_parked']} | {r['inner_volume_error']:+.2e} |")
    md += ["", f"At the last output the largest position difference is "
           f"{max(abs(last[k]) for k in ('d_front_position', 'd_tail_position', 'd_x_t', 'd_x_f')):.4f} m "
           f"and the surface Hausdorff distance {last['hausdorff']:.4f} m (2 d = {2 * args.d} m).", "",
           f"![tail and front](hybrid_shapes{args.tag}.png)", ""]
    if scale_rows:
        md += [f"## Cost against slug length ({args.scale_steps} steps, median of {args.repeats} chunks)", "",
               "| L0 (m) | model | particles | active | ms per step | wall per simulated s (s) | CG it/step | state (MB) |",
               "|---|---|---|---|---|---|---|---|"]
    for r in scale_rows:
        md.append(f"| {r['L0']:g} | {r['model']} | {r['n_total']} | {r['n_active']} | {r['ms_per_step']:.1f} | "
                  f"{r['wall_per_sim_s']:.0f} | {r['cg_iters_per_step']:.1f} | {r['state_bytes'] / 1e6:.1f} |")
    if scale_rows:
        md += ["", f"From L0 = {Ls[0]:g} m to {Ls[-1]:g} m the hybrid model's cost grows by a factor "
               f"{data['hybrid_cost_growth']:.2f}, the full model's by {data['full_cost_growth']:.2f}.", "",
               f"![scaling](hybrid_scaling{args.tag}.png)", ""]
    (OUT / f"hybrid{args.tag}.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
