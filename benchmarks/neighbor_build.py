"""The neighbour build's cost (issue 19): one rebuild against one step, and against an older
revision of ``jslug/neighbors.py``, in one run.

For slugs of the step-cost benchmark (D/d = 8, plug flow; ``--sizes``, default 10k and 40k
particles) and both list kinds (the default two-level list at skin 0.8 d, the one-level list
at 0.4 d), on the state after a 20-step chunk:

- ``build`` (search and, for a two-level list, compaction) and ``search`` alone, each the
  median of ``--repeats`` calls timed round-robin with the same calls of the revision given by
  ``--against`` (default ``HEAD``; ``none``: no comparison). That revision's module is loaded
  from ``git show REV:jslug/neighbors.py``; its lists must equal today's entry for entry (the
  table says whether they do).
- ``step``: one step of a 20-step chunk without a rebuild (median over the repeats), so the
  table gives a rebuild's cost as a share of a step (the goal: at most a quarter).
- ``rebuild step``: one step of the same chunk compiled with every step's rebuild forced
  (the ``force`` flag of ``jslug.step.stages.neighbours`` set while the step is traced). Its
  excess over ``step`` is what a rebuild adds to a run's step (a two-level list compacts every
  step either way, so the excess is the search and what the rebuild's branch costs).

Writes ``benchmarks/results/neighbor_build.{json,md}``.

    python benchmarks/neighbor_build.py [--against REV] [--sizes 10000 40000] [--repeats 15]
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jslug import neighbors
from jslug.step import make_step

jax.config.update("jax_enable_x64", True)

HERE = Path(__file__).parent
OUT = HERE / "results"
KINDS = (("two_level", 0.8), ("one_level", 0.4))


def module_at(rev):
    """``jslug/neighbors.py`` as it was at git revision ``rev``, loaded as a module of its own."""
    src = subprocess.run(["git", "show", f"{rev}:jslug/neighbors.py"], cwd=HERE.parent, check=True,
                         capture_output=True, text=True).stdout
    src = src.replace("from ._eager", "from jslug._eager").replace("from .operators", "from jslug.operators")
    path = Path(tempfile.mkdtemp()) / "neighbors_at_rev.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("neighbors_at_rev", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def state_for(n_target, kind, skin):
    sys.path.insert(0, str(HERE))
    from step_cost import scene_for  # benchmarks/step_cost.py: the same slugs
    base = scene_for(n_target)
    sc = base.replace(solver=dataclasses.replace(base.solver, neighbor_list=kind, skin=skin))
    cfg, prm, x, v, act = sc.build()
    init, step = make_step(cfg)
    st = jax.jit(init)(x, v, act, prm)
    chunk = jax.jit(lambda s, p: jax.lax.scan(lambda c, _: step(c, p), s, None, length=20))
    st, _ = chunk(st, prm)  # compiles, and moves the slug off its lattice
    jax.block_until_ready(st)
    return cfg, prm, st, chunk, forced_chunk(cfg, st, prm)


def forced_chunk(cfg, st, prm):
    """The 20-step chunk compiled with a rebuild forced in every step (traced while the
    stage's ``force`` flag is set; the step is otherwise the same program)."""
    from jslug.step import stages
    plain = stages.neighbours
    stages.neighbours = lambda c, nl, x, active, force: plain(c, nl, x, active, True)
    try:
        _, step = make_step(cfg)
        return jax.jit(lambda s, p: jax.lax.scan(lambda c, _: step(c, p), s, None, length=20)).lower(st, prm).compile()
    finally:
        stages.neighbours = plain


def same_lists(a, b):
    eq = bool(jnp.all(a.idx == b.idx)) and bool(jnp.all(a.ghost_src == b.ghost_src))
    if a.cand is not None:
        eq = eq and bool(jnp.all(a.cand == b.cand))
    return eq and all(int(p) == int(q) for p, q in zip(a.needed, b.needed))


def measure(n_target, kind, skin, old, repeats):
    cfg, prm, st, chunk, forced = state_for(n_target, kind, skin)
    spec = cfg.neighbors
    fns = {"build": jax.jit(lambda x, a: neighbors.build(spec, x, a)),
           "search": jax.jit(lambda x, a: neighbors._search(spec, x, a))}
    same = None
    if old is not None:
        ospec = old.NeighborSpec(**{f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)})
        fns["build_before"] = jax.jit(lambda x, a: old.build(ospec, x, a))
        fns["search_before"] = jax.jit(lambda x, a: old._search(ospec, x, a))
        same = same_lists(fns["build"](st.x, st.active), fns["build_before"](st.x, st.active))
    calls = {k: (lambda f=f: f(st.x, st.active)) for k, f in fns.items()}
    calls["step"] = lambda: chunk(st, prm)
    calls["rebuild_step"] = lambda: forced(st, prm)
    for c in calls.values():
        jax.block_until_ready(c())
    times = {k: [] for k in calls}
    rebuilt, forced_rebuilt = 0, 0
    for _ in range(repeats):  # round-robin: a drift of the machine's speed hits every call alike
        for k, c in calls.items():
            t0 = time.perf_counter()
            out = c()
            jax.block_until_ready(out)
            times[k].append(time.perf_counter() - t0)
            if k == "step":
                rebuilt = max(rebuilt, int(np.sum(np.asarray(out[1].rebuilt))))
            if k == "rebuild_step":
                forced_rebuilt = int(np.sum(np.asarray(out[1].rebuilt)))
    assert forced_rebuilt == 20, forced_rebuilt
    ms = {k: 1e3 * statistics.median(v) / (20 if k.endswith("step") else 1) for k, v in times.items()}
    row = dict(particles=int(np.sum(np.asarray(st.active))), kind=kind, skin=skin, K=spec.max_neighbors,
               candidates=spec.candidates, column_capacity=spec.column_capacity,
               ghost_capacity=spec.ghost_capacity, ghosts=int(fns["build"](st.x, st.active).needed.ghosts),
               step_ms=ms["step"], rebuilds_in_chunks=rebuilt, build_ms=ms["build"], search_ms=ms["search"],
               build_over_step=ms["build"] / ms["step"], rebuild_step_ms=ms["rebuild_step"],
               rebuild_excess_over_step=(ms["rebuild_step"] - ms["step"]) / ms["step"], identical=same)
    if old is not None:
        row.update(build_before_ms=ms["build_before"], search_before_ms=ms["search_before"],
                   speedup=ms["build_before"] / ms["build"])
    print(json.dumps(row), flush=True)
    return row


def write(rows, against, repeats):
    OUT.mkdir(exist_ok=True)
    dev = jax.devices()[0]
    head = (f"Neighbour build ({dev.platform}, {jax.device_count()} device(s), "
            f"{platform.processor() or platform.machine()}, jax {jax.__version__}, float64; one run, "
            f"median of {repeats} round-robin calls)")
    (OUT / "neighbor_build.json").write_text(json.dumps({"header": head, "against": against, "rows": rows},
                                                        indent=1))
    cmp = against is not None
    lines = [head, "", "Slugs of the step-cost benchmark (D/d = 8, plug flow) after a 20-step chunk. Build: "
             "search plus, for a two-level list, compaction. Step: one step of a 20-step chunk with no "
             "rebuild in it. Rebuild step: one step of that chunk compiled with a rebuild forced in every step; "
             "its excess over a step is what a rebuild adds to a run (a two-level list compacts every step "
             "either way).", ""]
    hdr = ("| particles | list | skin (d) | ghosts / slots | step ms | build ms | search ms | build / step "
           "| rebuild step ms | (rebuild step - step) / step |")
    sep = "|---|---|---|---|---|---|---|---|---|---|"
    if cmp:
        hdr += f" build ms at `{against}` | search ms at `{against}` | speed-up | lists identical |"
        sep += "---|---|---|---|"
    lines += [hdr, sep]
    for r in rows:
        line = (f"| {r['particles']} | {r['kind']} | {r['skin']} | {r['ghosts']} / {r['ghost_capacity']} | "
                f"{r['step_ms']:.1f} | {r['build_ms']:.1f} | {r['search_ms']:.1f} | {r['build_over_step']:.2f} | "
                f"{r['rebuild_step_ms']:.1f} | {r['rebuild_excess_over_step']:.2f} |")
        if cmp:
            line += (f" {r['build_before_ms']:.1f} | {r['search_before_ms']:.1f} | {r['speedup']:.2f}x | "
                     f"{'yes' if r['identical'] else 'NO'} |")
        lines.append(line)
    lines += ["", "Reproduce: `python benchmarks/neighbor_build.py" + (f" --against {against}" if cmp else
                                                                      " --against none") + "`.", ""]
    (OUT / "neighbor_build.md").write_text("\n".join(lines))
    print(f"wrote {OUT / 'neighbor_build.md'}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", default="HEAD", help="git revision to compare with; 'none': no comparison")
    ap.add_argument("--sizes", type=int, nargs="+", default=[10000, 40000])
    ap.add_argument("--repeats", type=int, default=15)
    a = ap.parse_args(argv)
    against = None if a.against.lower() == "none" else a.against
    old = module_at(against) if against else None
    rows = [measure(n, kind, skin, old, a.repeats) for n in a.sizes for kind, skin in KINDS]
    write(rows, against, a.repeats)


if __name__ == "__main__":
    main()
