"""What compiling a scene costs (most of the test suite's time, and a run's fixed price).

For a 0.3 m coarse slug (7 rows, the default effects) with the full and with the hybrid
model, each with the compatible scheme (the default) and the paper's with the projection
guard on (its default) and off: the time to lower and compile the
jitted init, a chunk of 5 steps and the diagnostics, and the size of the lowered
programs. Each variant is compiled once in a fresh jit (no compilation cache), so
repeated runs of this script vary by a few tenths of a second.

    python benchmarks/compile_cost.py     # about a minute on 2 cores

Writes benchmarks/results/compile_cost.{json,md}.
"""
from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import jax

import jslug
from jslug import diagnostics
from jslug.step import make_step

OUT = Path(__file__).parent / "results"


def _compile(fn, *args):
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    return compiled, t1 - t0, t2 - t1, len(lowered.as_text())


def measure(hybrid: bool, scheme: str, guard: bool) -> dict:
    sc = jslug.scenes.horizontal_slug("coarse", L0=0.3, t_end=0.01, hybrid=hybrid)
    sc = sc.replace(solver=dict(scheme=scheme, projection_guard=guard))
    cfg, prm, x, v, act = sc.build()
    init, step = make_step(cfg)
    init_c, il, ic, isz = _compile(jax.jit(init), x, v, act, prm)
    state = init_c(x, v, act, prm)
    chunk = jax.jit(lambda s, p: jax.lax.scan(lambda c, _: step(c, p), s, None, length=5))
    _, cl, cc, csz = _compile(chunk, state, prm)
    diag = jax.jit(diagnostics.make_diagnostics(cfg, 1.0))
    _, dl, dc, dsz = _compile(diag, state, prm)
    return {"model": "hybrid" if hybrid else "full", "scheme": scheme, "guard": guard, "particles": int(act.sum()),
            "init_lower_s": il, "init_compile_s": ic, "init_kchars": isz / 1e3,
            "chunk_lower_s": cl, "chunk_compile_s": cc, "chunk_kchars": csz / 1e3,
            "diag_compile_s": dc}


def main():
    rows = [measure(h, k, g) for h in (False, True) for k, g in (("compatible", False), ("paper", True),
                                                                 ("paper", False))]
    meta = {"machine": platform.platform(), "jax": jax.__version__}
    OUT.mkdir(exist_ok=True)
    (OUT / "compile_cost.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    lines = ["Compile cost of one scene (0.3 m coarse slug, default effects; fresh jit, no cache)", "",
             "| model | scheme | guard | init lower + compile (s) | init program (k chars) "
             "| chunk lower + compile (s) | chunk program (k chars) | diagnostics compile (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['scheme']} | {'on' if r['guard'] else 'off'} | {r['init_lower_s']:.1f} + "
                     f"{r['init_compile_s']:.1f} | {r['init_kchars']:.0f} | {r['chunk_lower_s']:.1f} + "
                     f"{r['chunk_compile_s']:.1f} | {r['chunk_kchars']:.0f} | {r['diag_compile_s']:.1f} |")
    lines += ["", f"Machine: {meta['machine']}, jax {meta['jax']}."]
    (OUT / "compile_cost.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
