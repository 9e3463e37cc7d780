"""Copies of a stored run to continue with other solver settings (for the benchmarks).

``truncated_copy`` cuts a copy of a result file back to one of its outputs;
``with_solver`` rewrites the copy's scene so that ``jslug.resume`` continues it with other
``[solver]`` keys. Together they time or compare solver variants from one stored state.
"""
from __future__ import annotations

import re
import shutil

import numpy as np

import jslug


def truncated_copy(src, dst, t_from):
    """A copy of result file ``src`` whose last output is the one at ``t_from`` (s); returns its time."""
    import h5py
    shutil.copy(src, dst)
    with h5py.File(dst, "r") as f:
        n = int(np.sum(f["diagnostics"]["time"][()] <= t_from * (1 + 1e-9)))
    if n < 1:
        raise SystemExit(f"{src}: no output at or before t = {t_from} s")
    return jslug.io.truncate(dst, n)


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    return repr(v)


def with_solver(path, fresh_capacities=False, **keys):
    """Rewrite a result file's scene so that its resume runs with these ``[solver]`` keys.

    ``fresh_capacities``: forget the stored reallocations (capacities that belong to other
    list settings), so the continuation sizes its buffers afresh.
    """
    import h5py
    with h5py.File(path, "a") as f:
        toml = f.attrs["scene_toml"]
        for k, v in keys.items():
            toml = re.sub(rf"^{k} = .*\n", "", toml, flags=re.M)
            toml = toml.replace("[solver]\n", f"[solver]\n{k} = {_toml_value(v)}\n", 1)
        f.attrs["scene_toml"] = toml
        if fresh_capacities:
            f.attrs["reallocations"] = "[]"
