"""HDF5 results through h5py: one file per run, readable up to its last output.

Layout: attributes ``scene_toml``, ``units`` (JSON), ``status``, ``fault``,
``jslug_version``; groups ``snapshots`` (x, v, p, surface, upstream, active with
a leading output axis), ``diagnostics`` (one dataset per name, attribute
``units``), ``steps`` (per-step records) and ``chunks``. The streaming
:class:`ResultWriter` grows every dataset along the first axis and flushes
after each output, so a run that is stopped or killed leaves a valid file.
"""
from __future__ import annotations

import json

import h5py
import numpy as np

SNAPSHOT_FIELDS = ("x", "v", "p", "surface", "upstream", "active", "parked")


def _append(group, name, value, units=None):
    value = np.asarray(value)
    if name not in group:
        ds = group.create_dataset(name, data=value[None], maxshape=(None,) + value.shape,
                                  chunks=(1,) + value.shape if value.ndim else (256,))
        if units is not None:
            ds.attrs["units"] = units
    else:
        ds = group[name]
        ds.resize(ds.shape[0] + 1, axis=0)
        ds[-1] = value


def _extend(group, name, values):
    values = np.asarray(values)
    if name not in group:
        group.create_dataset(name, data=values, maxshape=(None,) + values.shape[1:], chunks=True)
    elif len(values):
        ds = group[name]
        n = ds.shape[0]
        ds.resize(n + len(values), axis=0)
        ds[n:] = values


class ResultWriter:
    """Streams outputs of a running simulation into an HDF5 file."""

    def __init__(self, path, scene_toml: str, units: dict, version: str):
        self.path = str(path)
        self.f = h5py.File(self.path, "w")
        self.f.attrs["scene_toml"] = scene_toml
        self.f.attrs["units"] = json.dumps(units)
        self.f.attrs["status"] = "running"
        self.f.attrs["fault"] = ""
        self.f.attrs["jslug_version"] = version
        for g in ("snapshots", "diagnostics", "steps", "chunks"):
            self.f.create_group(g)

    @classmethod
    def append(cls, path):
        """Reopen a result file to append outputs to it (a resumed run)."""
        self = cls.__new__(cls)
        self.path = str(path)
        self.f = h5py.File(self.path, "a")
        self.f.attrs["status"] = "running"
        self.f.attrs["fault"] = ""
        for g in ("snapshots", "diagnostics", "steps", "chunks"):
            self.f.require_group(g)
        return self

    def output(self, snapshot: dict | None, diagnostics: dict, units: dict):
        if snapshot is not None:
            for k, val in snapshot.items():
                _append(self.f["snapshots"], k, val)
        for k, val in diagnostics.items():
            _append(self.f["diagnostics"], k, val, units.get(k))
        self.f.flush()

    def steps(self, records: dict):
        for k, val in records.items():
            _extend(self.f["steps"], k, val)

    def monitors(self, records: dict):
        g = self.f.require_group("monitors")
        for k, val in records.items():
            _extend(g, k, val)
        self.f.flush()

    def chunk(self, record: dict):
        for k, val in record.items():
            _append(self.f["chunks"], k, val)

    def finish(self, status: str, fault: str = "", extra: dict | None = None):
        self.f.attrs["status"] = status
        self.f.attrs["fault"] = fault
        for k, val in (extra or {}).items():
            self.f.attrs[k] = val
        self.f.flush()

    def close(self):
        if self.f:
            self.f.close()
            self.f = None


def write_result(path, result):
    """Write a complete :class:`jslug.Result` to ``path``."""
    from . import __version__
    w = ResultWriter(path, result.scene.to_toml(), result.units, __version__)
    try:
        g = w.f
        for k, val in result.snapshots.items():
            g["snapshots"].create_dataset(k, data=np.asarray(val))
        for k, val in result.diagnostics.items():
            ds = g["diagnostics"].create_dataset(k, data=np.asarray(val))
            if k in result.units:
                ds.attrs["units"] = result.units[k]
        for k, val in result.steps.items():
            g["steps"].create_dataset(k, data=np.asarray(val))
        for k, val in result.chunks.items():
            g["chunks"].create_dataset(k, data=np.asarray(val))
        if getattr(result, "monitors", None):
            gm = g.create_group("monitors")
            for k, val in result.monitors.items():
                gm.create_dataset(k, data=np.asarray(val))
        w.finish(result.status, result.fault, {"timing": json.dumps(result.timing),
                                              "reallocations": json.dumps(result.reallocations)})
    finally:
        w.close()


def read_result(path) -> dict:
    """Read a result file into plain dicts (complete or interrupted runs)."""
    with h5py.File(path, "r") as f:
        n_out = min((f["diagnostics"][k].shape[0] for k in f["diagnostics"]), default=0)
        if "snapshots" in f and len(f["snapshots"]):
            n_out = min([n_out] + [f["snapshots"][k].shape[0] for k in f["snapshots"]])
        snaps = {k: f["snapshots"][k][:n_out] for k in f["snapshots"]}
        diags = {k: f["diagnostics"][k][:n_out] for k in f["diagnostics"]}
        steps = {k: f["steps"][k][()] for k in f["steps"]}
        n_steps = min((len(v) for v in steps.values()), default=0)
        steps = {k: v[:n_steps] for k, v in steps.items()}
        chunks = {k: f["chunks"][k][()] for k in f["chunks"]}
        monitors = {k: f["monitors"][k][()] for k in f["monitors"]} if "monitors" in f else {}
        n_mon = min((len(v) for v in monitors.values()), default=0)
        monitors = {k: v[:n_mon] for k, v in monitors.items()}
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    return {"snapshots": snaps, "diagnostics": diags, "steps": steps, "chunks": chunks, "attrs": attrs,
            "monitors": monitors}


SWEEP_GROUPS = ("axes", "diagnostics", "summary", "monitors")


def write_sweep(path, res):
    """Write a :class:`jslug.SweepResult`: attributes scene_toml, units, jslug_version, timing,
    reallocations (JSON); groups axes (B,), diagnostics (M, B), summary (B,), monitors;
    datasets status and faults (B,) strings."""
    from . import __version__
    with h5py.File(str(path), "w") as f:
        f.attrs["scene_toml"] = res.scene.to_toml()
        f.attrs["units"] = json.dumps(res.units)
        f.attrs["jslug_version"] = __version__
        f.attrs["timing"] = json.dumps(res.timing)
        f.attrs["reallocations"] = json.dumps(res.reallocations)
        for name in SWEEP_GROUPS:
            g = f.create_group(name)
            for k, val in getattr(res, name).items():
                g.create_dataset(k, data=np.asarray(val))
        f.create_dataset("status", data=np.asarray(res.status, dtype="S"))
        f.create_dataset("faults", data=np.asarray(res.faults, dtype="S"))
    return path


def read_sweep(path) -> dict:
    """Read a file of :func:`write_sweep` into plain dicts: the groups, status, faults, attrs."""
    with h5py.File(str(path), "r") as f:
        out = {name: ({k: np.asarray(f[name][k]) for k in f[name]} if name in f else {}) for name in SWEEP_GROUPS}
        out["status"] = [s.decode() for s in f["status"][()]]
        out["faults"] = [s.decode() for s in f["faults"][()]]
        out["attrs"] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    return out
