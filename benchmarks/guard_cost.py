"""What the projection guard costs per step (solver.projection_guard, jslug/free_surface.py).

The accuracy study's slug (benchmarks/accuracy_cost.py) at D/d = 12, 16 and 24, the
default solver with the guard off and on, both in one run, compile separate:
- the classification alone (Marrone's test, and the guard's self-coupling at the
  candidate rows) on the same state (after 80 steps), median of 20 calls: the guard's
  own cost;
- the whole step, median over 5 chunks of 40 steps. The two runs diverge (the guard
  changes a few rows), so their CG counts differ and this ratio mixes the guard's cost
  with a different trajectory; the CG iterations are reported with it.

    python benchmarks/guard_cost.py     # about 3 minutes on 2 cores

Writes benchmarks/results/guard_cost.{json,md}.
"""
from __future__ import annotations

import dataclasses
import json
import platform
import time
from pathlib import Path

import jax
import numpy as np

from accuracy_cost import scene  # noqa: E402 (benchmarks/ is the script's directory)
from jslug import step as S

OUT = Path(__file__).parent / "results"
STEPS, REPEATS = 40, 5


def measure(dd, guard):
    sc, _ = scene(D_over_d=dd)
    sc = sc.replace(solver=dataclasses.replace(sc.solver, projection_guard=guard))
    cfg, prm, x0, v0, act = sc.build(validate=False)
    init, step = S.make_step(cfg)
    t0 = time.perf_counter()
    st = jax.jit(init)(x0, v0, act, prm)
    run = jax.jit(lambda s: jax.lax.scan(lambda c, _: step(c, prm), s, None, length=STEPS))
    st, _ = run(st)
    st, _ = run(st)
    jax.block_until_ready(st.x)
    compile_s = time.perf_counter() - t0
    ts, its = [], []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        st, info = run(st)
        jax.block_until_ready(st.x)
        ts.append((time.perf_counter() - t0) / STEPS)
        its.append(float(np.mean(info.cg_iters)))
    return {"D_over_d": dd, "guard": guard, "particles": int(act.sum()), "status": int(st.status),
            "step_ms": 1e3 * float(np.median(ts)), "cg_iters": float(np.mean(its)), "compile_s": compile_s,
            "state": st, "cfg": cfg, "prm": prm}


def classify_ms(cfg, prm, st, guard):
    """Median time of the kernel data and the classification on a fixed state, ms."""
    c = cfg.replace(projection_guard=guard)

    def f(x, active, nl):
        geo = S.pair_data(c, nl, x)
        return S.classify(c, geo, x, active, prm.P, nl=nl)[0]
    fj = jax.jit(f)
    jax.block_until_ready(fj(st.x, st.active, st.nbr))
    ts = []
    for _ in range(20):
        t0 = time.perf_counter()
        jax.block_until_ready(fj(st.x, st.active, st.nbr))
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def main():
    rows = []
    for dd in (12.0, 16.0, 24.0):
        off, on = measure(dd, False), measure(dd, True)
        c_off, c_on = (classify_ms(on["cfg"], on["prm"], on["state"], g) for g in (False, True))
        for r in (off, on):
            r.pop("state"), r.pop("cfg"), r.pop("prm")
            r["classify_off_ms"], r["classify_on_ms"] = c_off, c_on
        rows += [off, on]
        print(f"D/d = {dd:g} ({off['particles']} particles): classification {c_off:.2f} ms off, {c_on:.2f} ms on; "
              f"step {off['step_ms']:.2f} ms off ({off['cg_iters']:.0f} CG it), {on['step_ms']:.2f} ms on "
              f"({on['cg_iters']:.0f} CG it)", flush=True)
    meta = {"machine": platform.platform(), "jax": jax.__version__}
    OUT.mkdir(exist_ok=True)
    (OUT / "guard_cost.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    lines = ["# Cost of the projection guard (benchmarks/guard_cost.py)", "",
             "Accuracy-study slug, default solver, compile separate. Classification: kernel data, Gamma, "
             "Marrone's test and the guard on one state (after 80 steps of the guarded run), median of 20 "
             f"calls. Step: median of {REPEATS} chunks of {STEPS} steps; the two runs diverge, so their CG "
             "counts differ.", "",
             "| D/d | particles | classification off (ms) | on (ms) | added per step (ms) | step off (ms, CG it) | "
             "step on (ms, CG it) |", "|---|---|---|---|---|---|---|"]
    for off, on in zip(rows[::2], rows[1::2]):
        lines.append(f"| {off['D_over_d']:g} | {off['particles']} | {off['classify_off_ms']:.2f} | "
                     f"{off['classify_on_ms']:.2f} | {off['classify_on_ms'] - off['classify_off_ms']:.2f} | "
                     f"{off['step_ms']:.2f} ({off['cg_iters']:.0f}) | {on['step_ms']:.2f} ({on['cg_iters']:.0f}) |")
    lines += ["", f"Machine: {meta['machine']}, jax {meta['jax']}."]
    (OUT / "guard_cost.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT / 'guard_cost.md'}")


if __name__ == "__main__":
    main()
