"""The stored golden outputs (tests/golden_runs.py) are reproduced.

Every float array must match to 1e-12 of its own largest magnitude (NaNs where the
stored file has them); flags, counts and integers exactly. The file was written with
the jax/jaxlib versions it records; a failure under other versions may be XLA's
reordering rather than ours: then rerun ``python tests/golden_runs.py`` on the old
code with the new versions first, and compare again.
"""
import numpy as np
import pytest

import golden_runs

RTOL = 1e-12


@pytest.fixture(scope="module")
def golden():
    with np.load(golden_runs.GOLDEN_PATH) as f:
        return {k: f[k] for k in f.files}


def _compare(name, new, gold):
    keys = sorted(k for k in gold if k.startswith(name + "/"))
    assert keys, f"no stored arrays for the golden run {name!r}"
    assert sorted(new) == keys, f"{name}: arrays added {sorted(set(new) - set(keys))}, " \
                                f"missing {sorted(set(keys) - set(new))}"
    worst = 0.0
    for k in keys:
        a, b = np.asarray(new[k]), gold[k]
        assert a.shape == b.shape, f"{k}: shape {a.shape}, stored {b.shape}"
        if b.dtype.kind in "fc":
            nan_a, nan_b = np.isnan(a), np.isnan(b)
            assert np.array_equal(nan_a, nan_b), f"{k}: NaNs at other places"
            scale = float(np.max(np.abs(np.where(nan_b, 0.0, b)), initial=0.0))
            err = float(np.max(np.abs(np.where(nan_b, 0.0, a - b)), initial=0.0))
            rel = err / scale if scale > 0 else err
            worst = max(worst, rel)
            assert rel <= RTOL, f"{k}: differs by {rel:.3g} of its magnitude {scale:.3g} (allowed {RTOL})"
        else:
            assert np.array_equal(a, b), f"{k}: {a} != stored {b}"
    return worst


# the bent run is the Bozkus fixture's scene (tests/conftest.py) over its first 10 ms: in that
# fixture's worker it reuses the fixture's compiled steps
_GROUPS = {"bent": "bozkus"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=[pytest.mark.xdist_group(_GROUPS[n])] if n in _GROUPS else [])
                                  for n in golden_runs.RUNS])
def test_golden_run_is_reproduced(name, golden):
    worst = _compare(name, golden_runs.RUNS[name](), golden)
    print(f"golden {name}: largest relative difference {worst:.3g}")
