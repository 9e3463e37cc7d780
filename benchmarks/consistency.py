"""Consistency of the discrete operators on linear fields near a free surface (issue 17).

On the stored ragged tail (tests/data/ragged_tail_dd8.npz, the D/d = 8 study slug) every
active particle is binned by its distance to the nearest free-surface particle, in h. For an
axial linear velocity u = (a x, 0) (divergence a) and an axial linear pressure q = b x (gradient
(b, 0)) (axial, so that the wall images keep them linear; q is zero at the slug's centroid), the
table gives the largest relative error in each bin of:
- the corrected divergence D (both schemes use it);
- the corrected gradient G_c (the paper's gradient, and the compatible scheme's lift);
- the sum-form gradient -D^T (the compatible scheme's gradient of the pressure increment);
and h |-D^T 1|, the force the sum form makes from a unit constant pressure (its zeroth-order
defect, which is why the compatible scheme applies it to the small increment only).
Particles whose Gamma is regularised (smallest singular value below 0.25, thin supports) are
counted apart: there no gradient of this family is exact.

    python benchmarks/consistency.py      # seconds

Writes benchmarks/results/consistency.{json,md}.
"""
from __future__ import annotations

import dataclasses
import json
import platform
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jslug import neighbors, operators
from jslug import step as S

HERE = Path(__file__).parent
OUT = HERE / "results"
DATA = HERE.parent / "tests" / "data" / "ragged_tail_dd8.npz"
sys.path.insert(0, str(HERE))


def main():
    from accuracy_cost import scene
    sc, _ = scene(D_over_d=8.0, cfl=0.1)
    sc = sc.replace(solver=dataclasses.replace(sc.solver, max_neighbors=64, pressure_corrections=0,
                                               scheme="compatible", projection_guard=False))
    cfg, prm, _, _, _ = sc.build(validate=False)
    d = np.load(DATA)
    n = cfg.neighbors.capacity
    x, act = np.zeros((n, 2)), np.zeros(n, bool)
    x[: len(d["x"])], act[: len(d["x"])] = d["x"], d["active"]
    a, b = 1.0, 1.0

    @jax.jit
    def fields(x, act):
        nl = neighbors.build(cfg.neighbors, x, act)
        pd = S.compatible_pair_data(cfg, nl, x)
        surface = S.classify(cfg, pd, x, act, prm.P, nl=nl)[0]
        B, BM, Bsum = pd.weights
        u = jnp.where(act[:, None], jnp.stack([a * x[:, 0], jnp.zeros_like(x[:, 0])], 1), 0.0)
        # the linear field's zero at the slug's centroid: the sum form is not zeroth-order
        # consistent (-D^T of a constant is not zero), so its error depends on that choice
        xc = jnp.sum(jnp.where(act, x[:, 0], 0.0)) / jnp.sum(act)
        q = jnp.where(act, b * (x[:, 0] - xc), 0.0)
        div = operators.weighted_divergence(BM, Bsum, pd.nb_src, u)
        g_c = operators.weighted_gradient(B, pd.nb_src, q)
        g_s = -operators.weighted_divergence_transpose(BM, Bsum, pd.nb_src, q)
        g_1 = -operators.weighted_divergence_transpose(BM, Bsum, pd.nb_src, jnp.where(act, 1.0, 0.0))
        smin = operators.regularized_inverse(pd.G)[1]
        return div, g_c, g_s, g_1, surface, smin

    div, g_c, g_s, g_1, surface, smin = (np.asarray(v) for v in fields(jnp.asarray(x), jnp.asarray(act)))
    xs = x[surface & act]
    dist = np.array([np.min(np.linalg.norm(xs - p, axis=1)) for p in x]) / cfg.h
    e_div = np.abs(div - a) / a
    e_gc = np.linalg.norm(g_c - [b, 0.0], axis=1) / b
    e_gs = np.linalg.norm(g_s - [b, 0.0], axis=1) / b
    e_g1 = np.linalg.norm(g_1, axis=1) * cfg.h  # a unit constant: the force it makes, per 1/h
    bins = [(0.0, 0.01, "on the surface"), (0.01, 1.0, "(0, 1) h"), (1.0, 2.0, "[1, 2) h"), (2.0, 3.0, "[2, 3) h"),
            (3.0, np.inf, ">= 3 h")]
    rows = []
    for lo, hi, label in bins:
        for regular in (True, False):
            m = act & (dist >= lo) & (dist < hi) & ((smin >= 0.25) == regular)
            if not m.any():
                continue
            rows.append({"distance": label, "regular": regular, "particles": int(m.sum()),
                         "div": float(e_div[m].max()), "grad_corrected": float(e_gc[m].max()),
                         "grad_sum_form": float(e_gs[m].max()), "sum_form_of_constant": float(e_g1[m].max())})
    meta = {"machine": platform.platform(), "jax": jax.__version__, "particles": int(act.sum()),
            "surface": int((surface & act).sum())}
    OUT.mkdir(exist_ok=True)
    (OUT / "consistency.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    L = ["# Operators on linear fields near a free surface (benchmarks/consistency.py)", "",
         f"The stored ragged tail of the D/d = 8 study slug ({meta['particles']} particles, {meta['surface']} on the "
         "free surface). Largest relative error, by distance to the nearest free-surface particle, of the corrected "
         "divergence D of u = (a x, 0), the corrected gradient G_c and the sum form -D^T of q = b (x - x_c) (x_c the "
         "slug's centroid), and h |-D^T 1|, the sum form of a unit constant (zero for a consistent gradient). "
         "'regular': "
         "Gamma inverted exactly (smallest singular value >= 0.25); the others are regularised thin supports. "
         "The paper's scheme uses D and G_c; the compatible scheme uses D, G_c for the lift and -D^T for the "
         "pressure increment (and G_c on the hybrid model's cut faces).", "",
         "| distance to the surface | Gamma | particles | D | G_c | -D^T | h -D^T 1 |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['distance']} | {'regular' if r['regular'] else 'regularised'} | {r['particles']} | "
                 f"{r['div']:.1e} | {r['grad_corrected']:.1e} | {r['grad_sum_form']:.1e} | {r['sum_form_of_constant']:.1e} |")
    L += ["", f"Machine: {meta['machine']}, jax {meta['jax']}."]
    (OUT / "consistency.md").write_text("\n".join(L) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
