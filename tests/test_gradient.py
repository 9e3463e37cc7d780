"""jax.grad through a few ISPH steps against central finite differences (P and f)."""
import jax
import jax.numpy as jnp
import numpy as np

import jslug
from jslug.step import make_step


def _outcome_fn():
    sc = jslug.scenes.horizontal_slug("coarse", L0=0.05, t_end=0.001)
    cfg, prm, x, v, act = sc.build()
    init, step = make_step(cfg)
    st0 = init(x, v, act, prm)

    def outcome(P, f):
        pr = prm._replace(P=P, f=f)
        st, _ = jax.lax.scan(lambda s, _: step(s, pr), st0, None, length=5)
        return jnp.mean(st.v[:, 0]), st.status
    return outcome, prm


def test_gradient_matches_central_differences():
    outcome, prm = _outcome_fn()
    val = jax.jit(lambda P, f: outcome(P, f)[0])
    (u, status) = jax.jit(outcome)(prm.P, prm.f)
    assert int(status) == 0
    assert float(u) > 0.01  # the slug moves: the outcome is not trivially constant
    gP, gf = jax.jit(jax.grad(lambda P, f: outcome(P, f)[0], argnums=(0, 1)))(prm.P, prm.f)
    fdP = (val(prm.P + 1.0, prm.f) - val(prm.P - 1.0, prm.f)) / 2.0
    fdf = (val(prm.P, prm.f + 1e-3) - val(prm.P, prm.f - 1e-3)) / 2e-3
    assert np.isfinite(gP) and np.isfinite(gf)
    np.testing.assert_allclose(gP, fdP, rtol=1e-5)
    np.testing.assert_allclose(gf, fdf, rtol=1e-5)
    assert float(gf) < 0  # friction slows the slug
