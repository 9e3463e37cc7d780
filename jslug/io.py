"""HDF5 results through h5py: one file per run, readable up to its last output,
with an XDMF file beside it that opens in ParaView.

Layout of a result file (M outputs, N particles, S steps, C chunks):

- root attributes: ``scene_toml``, ``units`` (JSON: the diagnostics' units),
  ``status``, ``fault``, ``timing`` and ``reallocations`` (JSON), ``sigma_ref``;
  the environment of the run: ``jslug_version``, ``jax_version``,
  ``jaxlib_version``, ``device`` (``str(jax.devices()[0])``), ``platform``,
  ``device_kind``; a resumed run adds ``resumed_with`` (JSON list, one entry per
  continuation: ``time`` s where it started, ``t_end`` s, ``solver_changes`` (each
  changed solver field as ``[old, new]``) and its environment); ``scene_toml`` is then
  the scene the last continuation ran.
- ``snapshots``: x (M, N, 2) m, v (M, N, 2) m/s, p (M, N) Pa and the flags
  surface, upstream, active, parked (M, N), stored as uint8 0/1 (HDF5 keeps
  numpy booleans as an enum, which XDMF readers cannot read; :func:`read_result`
  gives them back as booleans).
- ``diagnostics``: one (M,) dataset per name (:data:`jslug.diagnostics.UNITS`),
  counts (:data:`jslug.diagnostics.COUNTS`) as int64.
- ``steps``: per-step records (S,) at fixed dt: t s, dt s, cg_iters, cg_residual
  (relative), cfl, rebuilt (uint8 0/1), shift_limited, wall_collisions.
- ``chunks``: per-chunk aggregates (C,): time s, steps, cg_iters_mean,
  cg_iters_max, cg_residual_max, cfl_max, dt_min s, wall_collisions_max, wall_s s.
- ``monitors`` (with the 'monitors' effect): t s, dt s, p (S, K) Pa, inner_u m/s.
- ``xdmf``: what the XDMF file points at, no data of its own: ``vertices``
  (N, 1) int64 (the point-cloud connectivity 0..N-1) and per output k a group
  (``00000``, ``00001``, ...) of HDF5 virtual datasets, views of output k of the snapshots:
  x (N, 2), v (N, 3) (z component 0, so ParaView takes it as a vector), p (N,)
  and the flags (N,).

Every dataset has a ``units`` attribute (SI; "1": dimensionless, counts and 0/1
flags); counts are integers. ``<stem>.xdmf`` beside ``<stem>.h5`` (XDMF 3) is a
Temporal collection of Uniform grids, one per output: a Polyvertex point cloud
with XY geometry, the attributes velocity, pressure and the four flags, and the
output time (diagnostics/time, s); its DataItems name whole datasets of the
``xdmf`` group, which ParaView (HDF5 >= 1.10), h5py and meshio's XDMF
TimeSeriesReader all read. The streaming :class:`ResultWriter` grows every
dataset along the first axis, flushes after each output and then rewrites the
XDMF file (atomically), so a run that is stopped or killed leaves a valid file
and an XDMF file that describes exactly the outputs on disk.
:func:`export_vtk` writes VTU files and a ``.pvd`` collection instead.
"""
from __future__ import annotations

import base64
import json
import os
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import h5py
import numpy as np

from .diagnostics import COUNTS, UNITS as DIAGNOSTIC_UNITS

SNAPSHOT_FIELDS = ("x", "v", "p", "surface", "upstream", "active", "parked")
FLAG_FIELDS = ("surface", "upstream", "active", "parked")

# units of each group's records ("1": dimensionless); diagnostics: jslug.diagnostics.UNITS.
# Producers: snapshots jslug.driver.full_state, steps jslug.step.StepInfo (simulate.STEP_FIELDS),
# chunks simulate.chunk_record, monitors the 'monitors' effect, axes/summary jslug.sweep
RECORD_UNITS = {
    "snapshots": {"x": "m", "v": "m/s", "p": "Pa", "surface": "1", "upstream": "1", "active": "1", "parked": "1"},
    "steps": {"t": "s", "dt": "s", "cg_iters": "1", "cg_residual": "1", "cfl": "1", "rebuilt": "1",
              "shift_limited": "1", "wall_collisions": "1"},
    "chunks": {"time": "s", "steps": "1", "cg_iters_mean": "1", "cg_iters_max": "1", "cg_residual_max": "1",
               "cfl_max": "1", "dt_min": "s", "wall_collisions_max": "1", "wall_s": "s"},
    "monitors": {"t": "s", "dt": "s", "p": "Pa", "inner_u": "m/s"},
    "axes": {"P": "Pa", "f": "1", "theta": "rad", "rho": "kg/m^3", "nu": "m^2/s", "L0": "m"},
    "summary": {"final_time": "s", "front_travel": "m", "volume_change": "1", "steps": "1",
                "peak_monitor_p": "Pa", "beta": "1", "beta_stderr": "1"},
}
# records stored as integers (counts) and as uint8 0/1 read back as booleans
INTEGER_RECORDS = {"diagnostics": COUNTS, "summary": frozenset({"steps"}),
                   "steps": frozenset({"cg_iters", "shift_limited", "wall_collisions"}),
                   "chunks": frozenset({"steps", "cg_iters_max", "wall_collisions_max"})}
BOOLEAN_RECORDS = {"snapshots": frozenset(FLAG_FIELDS), "steps": frozenset({"rebuilt"})}


def units_of(group: str, name: str, units: dict | None = None) -> str:
    """The units of record ``name`` of ``group`` (``units`` first, then :data:`RECORD_UNITS`,
    then the diagnostics' units); "unknown" for a record no table names."""
    if units and name in units:
        return units[name]
    if name in RECORD_UNITS.get(group, {}):
        return RECORD_UNITS[group][name]
    if group == "summary":
        if name in RECORD_UNITS["axes"]:
            return RECORD_UNITS["axes"][name]
        if name.startswith("front_velocity_at_"):
            return "m/s"
    if group in ("diagnostics", "summary") and name in DIAGNOSTIC_UNITS:
        return DIAGNOSTIC_UNITS[name]
    return "unknown"


def _stored(group, name, value):
    """``value`` as the file keeps it: booleans as uint8, counts as int64."""
    value = np.asarray(value)
    if value.dtype == bool:
        return value.astype(np.uint8)
    if name in INTEGER_RECORDS.get(group, ()) and value.dtype.kind == "f" and np.all(np.isfinite(value)):
        return np.rint(value).astype(np.int64)
    return value


def _loaded(group, name, value):
    """A stored record as a result holds it (uint8 flags back to booleans)."""
    return value.astype(bool) if name in BOOLEAN_RECORDS.get(group, ()) else value


def environment() -> dict:
    """The versions and the device of this process, as result files record them.

    Returns:
        dict of str: jslug_version, jax_version, jaxlib_version, device
        (``str(jax.devices()[0])``), platform ('cpu', 'gpu', 'tpu') and device_kind.
    """
    import importlib.metadata

    import jax

    from . import __version__
    try:
        jaxlib_version = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - jaxlib not installed as a package
        jaxlib_version = "unknown"
    dev = jax.devices()[0]
    return {"jslug_version": __version__, "jax_version": jax.__version__, "jaxlib_version": jaxlib_version,
            "device": str(dev), "platform": dev.platform, "device_kind": str(getattr(dev, "device_kind", ""))}


def _group_name(group):
    return group.name.rsplit("/", 1)[-1]


def _create(group, name, data, units: str | None = None, **kw):
    """A dataset of ``data`` (as stored) with its units attribute (``units``, else :func:`units_of`)."""
    g = _group_name(group)
    ds = group.create_dataset(name, data=_stored(g, name, data), **kw)
    ds.attrs["units"] = units if units is not None else units_of(g, name)
    return ds


def _append(group, name, value, units=None):
    value = _stored(_group_name(group), name, value)
    if name not in group:
        _create(group, name, value[None], units, maxshape=(None,) + value.shape,
                chunks=(1,) + value.shape if value.ndim else (256,))
    else:
        ds = group[name]
        ds.resize(ds.shape[0] + 1, axis=0)
        ds[-1] = value


def _extend(group, name, values):
    values = _stored(_group_name(group), name, values)
    if name not in group:
        _create(group, name, values, maxshape=(None,) + values.shape[1:], chunks=True)
    elif len(values):
        ds = group[name]
        n = ds.shape[0]
        ds.resize(n + len(values), axis=0)
        ds[n:] = values


class ResultWriter:
    """Streams outputs of a running simulation into an HDF5 file, and its XDMF file beside it
    (rewritten after every output, so that it always describes the outputs on disk)."""

    def __init__(self, path, scene_toml: str, units: dict, version: str):
        self.path = str(path)
        self.f = h5py.File(self.path, "w")
        self.f.attrs["scene_toml"] = scene_toml
        self.f.attrs["units"] = json.dumps(units)
        self.f.attrs["status"] = "running"
        self.f.attrs["fault"] = ""
        self.f.attrs.update(environment())
        self.f.attrs["jslug_version"] = version
        for g in ("snapshots", "diagnostics", "steps", "chunks"):
            self.f.create_group(g)
        _write_xdmf(self.f, self.path)  # replaces the XDMF file of an earlier run of this path

    @classmethod
    def append(cls, path, scene_toml: str | None = None, record: dict | None = None):
        """Reopen a result file to append outputs to it (a resumed run): ``scene_toml``, the
        continuing scene, replaces the stored one; ``record`` (the time the continuation
        starts, its end time, the solver fields it changed) joins its environment in
        ``resumed_with``."""
        self = cls.__new__(cls)
        self.path = str(path)
        self.f = h5py.File(self.path, "a")
        self.f.attrs["status"] = "running"
        self.f.attrs["fault"] = ""
        if scene_toml is not None:
            self.f.attrs["scene_toml"] = scene_toml
        env = environment()
        for k, val in env.items():  # a file of an older jslug: the continuation's environment
            if k not in self.f.attrs:
                self.f.attrs[k] = val
        resumed = json.loads(self.f.attrs.get("resumed_with", "[]"))
        self.f.attrs["resumed_with"] = json.dumps(resumed + [{**(record or {}), **env}], default=str)
        for g in ("snapshots", "diagnostics", "steps", "chunks"):
            self.f.require_group(g)
        _write_xdmf(self.f, self.path)
        return self

    def output(self, snapshot: dict | None, diagnostics: dict, units: dict):
        if snapshot is not None:
            for k, val in snapshot.items():
                _append(self.f["snapshots"], k, val)
        for k, val in diagnostics.items():
            _append(self.f["diagnostics"], k, val, units.get(k))
        _write_xdmf(self.f, self.path)  # flushes the file, then rewrites the XDMF file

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
        _write_xdmf(self.f, self.path)  # flushes the file, then rewrites the XDMF file

    def close(self):
        if self.f:
            self.f.close()
            self.f = None


def write_result(path, result):
    """Write a complete :class:`jslug.Result` to ``path`` and its XDMF file beside it."""
    from . import __version__
    w = ResultWriter(path, result.scene.to_toml(), result.units, __version__)
    try:
        g = w.f
        for k, val in result.snapshots.items():
            _create(g["snapshots"], k, val)
        for k, val in result.diagnostics.items():
            _create(g["diagnostics"], k, val, result.units.get(k))
        for k, val in result.steps.items():
            _create(g["steps"], k, val)
        for k, val in result.chunks.items():
            _create(g["chunks"], k, val)
        if getattr(result, "monitors", None):
            gm = g.create_group("monitors")
            for k, val in result.monitors.items():
                _create(gm, k, val)
        w.finish(result.status, result.fault, {"timing": json.dumps(result.timing),
                                              "reallocations": json.dumps(result.reallocations)})
    finally:
        w.close()


def read_result(path) -> dict:
    """Read a result file into plain dicts (complete or interrupted runs)."""
    with h5py.File(path, "r") as f:
        n_out = _complete_outputs(f)
        snaps = {k: _loaded("snapshots", k, f["snapshots"][k][:n_out]) for k in f["snapshots"]}
        diags = {k: f["diagnostics"][k][:n_out] for k in f["diagnostics"]}
        steps = {k: _loaded("steps", k, f["steps"][k][()]) for k in f["steps"]}
        n_steps = min((len(v) for v in steps.values()), default=0)
        steps = {k: v[:n_steps] for k, v in steps.items()}
        chunks = {k: f["chunks"][k][()] for k in f["chunks"]}
        monitors = {k: f["monitors"][k][()] for k in f["monitors"]} if "monitors" in f else {}
        n_mon = min((len(v) for v in monitors.values()), default=0)
        monitors = {k: v[:n_mon] for k, v in monitors.items()}
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    return {"snapshots": snaps, "diagnostics": diags, "steps": steps, "chunks": chunks, "attrs": attrs,
            "monitors": monitors}


def _complete_outputs(f) -> int:
    """The number of outputs every snapshot and diagnostics dataset of an open file holds."""
    n_out = min((f["diagnostics"][k].shape[0] for k in f["diagnostics"]), default=0)
    if "snapshots" in f and len(f["snapshots"]):
        n_out = min([n_out] + [f["snapshots"][k].shape[0] for k in f["snapshots"]])
    return n_out


WRITTEN_BY = "jslug result files are written by `jslug run` / simulate(out=...) / Result.save"


def _check_result_file(path) -> Path:
    """``path`` as a Path; FileNotFoundError, IsADirectoryError or ValueError saying what it is not."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"result file {str(path)!r} does not exist (not found)")
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not a result file: it is a directory "
                                f"(`jslug run --out {path}` writes {path / 'result.h5'})")
    if not h5py.is_hdf5(path):
        raise ValueError(f"{path} is not an HDF5 file ({WRITTEN_BY})")
    return path


def _check_jslug_result(f, path):
    """ValueError unless the open HDF5 file ``f`` is a jslug result of one run (not a sweep)."""
    missing = [g for g in ("snapshots", "diagnostics") if g not in f]
    if "scene_toml" not in f.attrs or missing:
        what = f"no group {missing[0]!r}" if missing else "no scene"
        raise ValueError(f"{path} is an HDF5 file but not a jslug result: it holds {what} ({WRITTEN_BY})")
    if "axes" in f and "summary" in f:
        raise ValueError(f"{path} is a sweep file (jslug.sweep(..., out=)), not a single run: use "
                         "jslug.load_sweep, and fit beta to its members with jslug.sweep(..., fit_beta=True) "
                         "or jslug.holdup.fit_beta_batch")


def check_result_file(path) -> Path:
    """``path`` as a Path when it is a jslug result file of one run.

    Raises:
        FileNotFoundError, IsADirectoryError, ValueError: the message says what the file is
            not (missing, a folder, not HDF5, HDF5 but not a jslug result, a sweep file).
    """
    path = _check_result_file(path)
    with h5py.File(str(path), "r") as f:
        _check_jslug_result(f, path)
    return path


# ---------------------------------------------------------------- XDMF (ParaView, VisIt, meshio)

XDMF_GROUP = "xdmf"
# (snapshot field, XDMF attribute name, AttributeType); x is the geometry
_XDMF_ATTRIBUTES = (("v", "velocity", "Vector"), ("p", "pressure", "Scalar")) + tuple(
    (k, k, "Scalar") for k in FLAG_FIELDS)


def truncate(path, n_out: int) -> float:
    """Keep the first ``n_out`` outputs of a result file and drop what lies beyond them (an
    interrupted write, or later outputs to run again from an earlier state); the XDMF file
    is rewritten to list the outputs kept. Returns the last kept output's time, s."""
    if n_out < 1:
        raise ValueError(f"truncate: n_out must be >= 1 (the initial output is kept), got {n_out}")
    with h5py.File(str(path), "a") as f:
        t_last = float(f["diagnostics"]["time"][n_out - 1])
        keep = {"snapshots": n_out, "diagnostics": n_out, "chunks": n_out - 1}
        for g, m in keep.items():
            for k in f.get(g, {}):
                if f[g][k].shape[0] > m:
                    f[g][k].resize(m, axis=0)
        for g in ("steps", "monitors"):
            if g in f and "t" in f[g]:
                m = int(np.sum(f[g]["t"][()] <= t_last * (1 + 1e-12)))
                for k in f[g]:
                    if f[g][k].shape[0] > m:
                        f[g][k].resize(m, axis=0)
    write_xdmf(path)
    return t_last


def xdmf_path(path) -> Path:
    """The XDMF file that goes with the result file ``path``: ``<stem>.xdmf`` beside it."""
    return Path(path).with_suffix(".xdmf")


def write_xdmf(path) -> Path:
    """Write the XDMF file of a result: its particle snapshots as a Temporal collection of
    point clouds, for ParaView, VisIt or meshio.

    A run writes it by itself (beside every result file, after every output); this function
    writes it for a file that lacks it (e.g. written by an older jslug, whose boolean flags it
    converts to uint8 in place) or after the file was edited.

    Args:
        path: a result file (``simulate(out=...)``, ``Result.save``, ``jslug run``); it is
            opened for appending: the ``xdmf`` group of views is brought up to date.
    Returns:
        Path of ``<stem>.xdmf`` beside ``path``. Each output k is a Uniform grid at time
        diagnostics/time[k] (s): N Polyvertex points, XY geometry x (m); point attributes
        velocity (m/s, z component 0), pressure (Pa) and the flags surface, upstream,
        active, parked (uint8 0/1). Only the outputs complete on disk are listed.
    """
    path = _check_result_file(path)
    with h5py.File(str(path), "a") as f:
        _check_jslug_result(f, path)
        return _write_xdmf(f, path)


def _flags_as_uint8(f):
    """Convert boolean (enum) snapshot flags of an older file to uint8, keeping their layout."""
    g = f["snapshots"]
    for k in FLAG_FIELDS:
        if k in g and g[k].dtype == bool:
            old = g[k]
            data, maxshape, chunks = old[()], old.maxshape, old.chunks
            del g[k]
            _create(g, k, data, maxshape=maxshape, chunks=chunks)


def _view_fields(s) -> dict:
    """{field: (dtype, shape)} of the views of one output: the snapshot fields the XDMF file shows."""
    out = {}
    for field in ["x"] + [k for k, _, _ in _XDMF_ATTRIBUTES if k in s]:
        shape = s[field].shape[1:]
        if field != "x" and len(shape) == 2 and shape[1] == 2:  # a 2D vector: z = 0, so ParaView takes it as one
            shape = (shape[0], 3)
        out[field] = (s[field].dtype, shape)
    return out


def _sync_views(f, n_out) -> dict:
    """Views (HDF5 virtual datasets) of outputs 0..n_out-1 in the ``xdmf`` group, later ones
    removed; the group's attribute ``outputs`` counts them. Returns :func:`_view_fields`."""
    s = f["snapshots"]
    g = f.require_group(XDMF_GROUP)
    made = int(g.attrs.get("outputs", 0))
    for k in range(n_out, made):
        if f"{k:05d}" in g:
            del g[f"{k:05d}"]
    g.attrs["outputs"] = min(made, n_out)
    if n_out == 0:
        return {}
    fields = _view_fields(s)
    if "vertices" not in g:
        _create(g, "vertices", np.arange(s["x"].shape[1], dtype=np.int64)[:, None], "1")
    for k in range(made, n_out):
        name = f"{k:05d}"
        if name in g:  # left by a write that was interrupted before it counted it
            del g[name]
        gk = g.create_group(name)
        for field, (dtype, shape) in fields.items():
            lay = h5py.VirtualLayout(shape=shape, dtype=dtype)
            src = h5py.VirtualSource(s[field])[k]
            if shape == s[field].shape[1:]:
                lay[...] = src
            else:
                lay[:, :2] = src
            gk.create_virtual_dataset(field, lay, fillvalue=0).attrs["units"] = units_of("snapshots", field)
    g.attrs["outputs"] = n_out
    return fields


def _number_type(dtype) -> str:
    """The XDMF NumberType and Precision attributes of a numpy dtype."""
    dtype = np.dtype(dtype)
    kind = {"f": "Float", "i": "Int", "u": "UInt"}[dtype.kind]
    if dtype.itemsize == 1:
        kind = {"Int": "Char", "UInt": "UChar"}[kind]
    return f'NumberType="{kind}" Precision="{dtype.itemsize}"'


def _data_item(h5name, dataset, dtype, shape) -> str:
    dims = " ".join(str(d) for d in shape)
    return (f'<DataItem Dimensions="{dims}" {_number_type(dtype)} Format="HDF">'
            f'{escape(h5name)}:{dataset}</DataItem>')


def _write_xdmf(f, path) -> Path:
    """Bring the views of the open result file ``f`` up to date, flush, and (re)write its XDMF
    file atomically (a reader never sees half a file)."""
    if "snapshots" in f:
        _flags_as_uint8(f)
    n_out = _complete_outputs(f) if "snapshots" in f and "x" in f["snapshots"] else 0
    views = _sync_views(f, n_out) if "snapshots" in f else {}
    f.flush()
    h5name = os.path.basename(str(path))
    times = f["diagnostics"]["time"][:n_out] if n_out else []
    lines = ['<?xml version="1.0" encoding="utf-8"?>', '<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>',
             '<Xdmf Version="3.0">', "  <Domain>",
             "    <Information Name=\"jslug\" Value=" + quoteattr(
                 f"particle snapshots of {h5name}: x in m, velocity in m/s (z component 0), pressure in Pa, "
                 "flags surface, upstream, active, parked 0/1; Time in s") + "/>",
             '    <Grid Name="particles" GridType="Collection" CollectionType="Temporal">']
    if n_out:
        # one grid's text, with {k} for the output's number and {t} for its time
        n = views["x"][1][0]
        name_t = h5name.replace("{", "{{").replace("}", "}}")
        base = f"/{XDMF_GROUP}/{{k}}"
        grid = ['      <Grid Name="output {k}" GridType="Uniform">', '        <Time Value="{t}"/>',
                f'        <Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1">'
                + _data_item(name_t, f"/{XDMF_GROUP}/vertices", np.int64, (n, 1)) + "</Topology>",
                '        <Geometry GeometryType="XY">' + _data_item(name_t, f"{base}/x", *views["x"]) + "</Geometry>"]
        grid += [f'        <Attribute Name="{name}" AttributeType="{kind}" Center="Node">'
                 + _data_item(name_t, f"{base}/{field}", *views[field]) + "</Attribute>"
                 for field, name, kind in _XDMF_ATTRIBUTES if field in views]
        grid = "\n".join(grid + ["      </Grid>"])
        lines += [grid.format(k=f"{k:05d}", t=repr(float(t))) for k, t in enumerate(times)]
    lines += ["    </Grid>", "  </Domain>", "</Xdmf>", ""]
    out = xdmf_path(path)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text("\n".join(lines), encoding="utf-8")
    os.replace(tmp, out)
    return out


# ---------------------------------------------------------------- VTK (VTU files and a .pvd)

_VTK_TYPES = {"f8": "Float64", "f4": "Float32", "i8": "Int64", "i4": "Int32", "u1": "UInt8", "i1": "Int8"}


def _vtk_array(name, a, components=1, extra="") -> str:
    """A VTK XML DataArray, inline binary: base64 of a UInt64 byte count and the little-endian data."""
    a = np.ascontiguousarray(a)
    a = a.astype(a.dtype.newbyteorder("<"), copy=False)
    payload = base64.b64encode(np.uint64(a.nbytes).tobytes() + a.tobytes()).decode("ascii")
    comps = f' NumberOfComponents="{components}"' if components > 1 else ""
    return (f'<DataArray type="{_VTK_TYPES[a.dtype.str[1:]]}" Name="{name}"{comps}{extra} '
            f'format="binary">{payload}</DataArray>')


def _vtu_text(x, point_data, time, cells) -> str:
    """One VTU file (UnstructuredGrid): the points x (N, 2) m at z = 0, one vertex cell each."""
    n = x.shape[0]
    pts = np.zeros((n, 3), x.dtype)
    pts[:, :2] = x
    arrays = []
    for name, a in point_data.items():
        if a.ndim == 2 and a.shape[1] == 2:  # a 2D vector with z = 0, so VTK takes it as a vector
            a = np.concatenate([a, np.zeros((n, 1), a.dtype)], axis=1)
        arrays.append(_vtk_array(name, a, a.shape[1] if a.ndim == 2 else 1))
    return "\n".join([
        '<?xml version="1.0"?>',
        '<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64">',
        "  <UnstructuredGrid>",
        "    <FieldData>" + _vtk_array("TimeValue", np.asarray([time], np.float64), extra=' NumberOfTuples="1"') + "</FieldData>",
        f'    <Piece NumberOfPoints="{n}" NumberOfCells="{n}">',
        "      <Points>" + _vtk_array("Points", pts, 3) + "</Points>",
        "      <Cells>" + cells + "</Cells>",
        '      <PointData Scalars="pressure" Vectors="velocity">', *("        " + a for a in arrays),
        "      </PointData>", "    </Piece>", "  </UnstructuredGrid>", "</VTKFile>", ""])


def export_vtk(result_h5, directory) -> Path:
    """Write a result's particle snapshots as VTU files and a ParaView ``.pvd`` collection.

    Args:
        result_h5: a result file (``simulate(out=...)``, ``Result.save``, ``jslug run``).
        directory: output folder (made if missing).
    Returns:
        Path of ``<stem>.pvd`` in ``directory``: one DataSet per complete output, its
        ``timestep`` the output time (s), its file ``<stem>_<k:05d>.vtu``. Each VTU file holds
        the N particles as points (x in m, z = 0) with one vertex cell each, the point data
        velocity (m/s, 3 components, z = 0), pressure (Pa) and the flags surface, upstream,
        active, parked (UInt8 0/1), and the time (s) as field data TimeValue.
    Raises:
        FileNotFoundError, IsADirectoryError, ValueError: ``result_h5`` is missing, a folder,
        not an HDF5 file, or holds no particle snapshots.
    """
    path = _check_result_file(result_h5)
    directory = Path(directory)
    with h5py.File(str(path), "r") as f:
        _check_jslug_result(f, path)
        s = f["snapshots"]
        if "x" not in s:
            raise ValueError(f"{str(path)!r} holds no particle snapshots (run with snapshots=True)")
        n_out = _complete_outputs(f)
        directory.mkdir(parents=True, exist_ok=True)
        n = s["x"].shape[1]
        cells = "".join([_vtk_array("connectivity", np.arange(n, dtype=np.int64)),
                         _vtk_array("offsets", np.arange(1, n + 1, dtype=np.int64)),
                         _vtk_array("types", np.ones(n, np.uint8))])  # VTK_VERTEX
        times = f["diagnostics"]["time"][:n_out]
        entries = []
        for k in range(n_out):
            data = {name: _stored("snapshots", field, s[field][k])
                    for field, name, _ in _XDMF_ATTRIBUTES if field in s}
            name = f"{path.stem}_{k:05d}.vtu"
            (directory / name).write_text(_vtu_text(s["x"][k], data, float(times[k]), cells), encoding="ascii")
            entries.append(f'    <DataSet timestep="{float(times[k])!r}" group="" part="0" file={quoteattr(name)}/>')
    pvd = directory / f"{path.stem}.pvd"
    pvd.write_text("\n".join(['<?xml version="1.0"?>',
                              '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
                              "  <Collection>", *entries, "  </Collection>", "</VTKFile>", ""]), encoding="utf-8")
    return pvd


SWEEP_GROUPS = ("axes", "diagnostics", "summary", "monitors")


def write_sweep(path, res):
    """Write a :class:`jslug.SweepResult`: attributes scene_toml, units, timing, reallocations
    (JSON) and the environment (:func:`environment`: jslug, jax and jaxlib versions, device);
    groups axes (B,), diagnostics (M, B), summary (B,), monitors (t (B, S) s, p (B, S, K) Pa),
    every dataset with a ``units`` attribute (:func:`units_of`), counts as integers;
    datasets status and faults (B,) strings."""
    with h5py.File(str(path), "w") as f:
        f.attrs["scene_toml"] = res.scene.to_toml()
        f.attrs["units"] = json.dumps(res.units)
        f.attrs.update(environment())
        f.attrs["timing"] = json.dumps(res.timing)
        f.attrs["reallocations"] = json.dumps(res.reallocations)
        for name in SWEEP_GROUPS:
            g = f.create_group(name)
            for k, val in getattr(res, name).items():
                _create(g, k, val, res.units.get(k) if name == "diagnostics" else None)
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
