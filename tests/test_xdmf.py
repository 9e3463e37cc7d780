"""Results that open in ParaView: the XDMF file beside every result file (read back by parsing it
and by meshio), `jslug export --vtk`, units on every dataset, integer counts, the environment."""
import json
import shutil
import xml.etree.ElementTree as ET

import h5py
import jax
import jaxlib
import meshio
import numpy as np
import pytest

import jslug
import jslug.cli
from jslug import io

# shares the compiled step of tests/test_io.py (the same tiny scene): one worker runs both
pytestmark = pytest.mark.xdist_group("io")

FLAGS = ("surface", "upstream", "active", "parked")
NUMBER_TYPES = {("Float", "8"): np.float64, ("Float", "4"): np.float32, ("Int", "8"): np.int64,
                ("Int", "4"): np.int32, ("UChar", "1"): np.uint8, ("Char", "1"): np.int8}


def small():
    return jslug.scenes.horizontal_slug("coarse", L0=0.1, t_end=0.002, output_interval=0.0005)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The tiny run, streamed to result.h5 (5 outputs). Returns (Result, path)."""
    path = tmp_path_factory.mktemp("xdmf") / "result.h5"
    return jslug.simulate(small(), out=path), path


def _dataset(f, item):
    name, dset = item.text.split(":")
    assert item.get("Format") == "HDF" and name == f.filename.rsplit("/", 1)[-1]
    return f[dset]


def xdmf_grids(path):
    """Parse the XDMF file of result ``path``: every DataItem names a dataset of the file with the
    stated shape and number type. Returns [(time, {name: array})], one per grid."""
    root = ET.parse(io.xdmf_path(path)).getroot()
    assert root.tag == "Xdmf" and root.get("Version") == "3.0"
    (domain,) = root.findall("Domain")
    (collection,) = domain.findall("Grid")
    assert collection.get("GridType") == "Collection" and collection.get("CollectionType") == "Temporal"
    grids = []
    with h5py.File(path, "r") as f:
        for grid in collection.findall("Grid"):
            assert grid.get("GridType") == "Uniform"
            for item in grid.iter("DataItem"):
                ds = _dataset(f, item)
                assert ds.shape == tuple(int(d) for d in item.get("Dimensions").split()), item.text
                assert ds.dtype == NUMBER_TYPES[item.get("NumberType"), item.get("Precision")], item.text
            topology, geometry = grid.find("Topology"), grid.find("Geometry")
            n = int(topology.get("NumberOfElements"))
            assert topology.get("TopologyType") == "Polyvertex" and geometry.get("GeometryType") == "XY"
            np.testing.assert_array_equal(_dataset(f, topology.find("DataItem"))[()], np.arange(n)[:, None])
            arrays = {"x": _dataset(f, geometry.find("DataItem"))[()]}
            for att in grid.findall("Attribute"):
                assert att.get("Center") == "Node"
                assert att.get("AttributeType") == ("Vector" if att.get("Name") == "velocity" else "Scalar")
                arrays[att.get("Name")] = _dataset(f, att.find("DataItem"))[()]
            assert all(len(a) == n for a in arrays.values())
            grids.append((float(grid.find("Time").get("Value")), arrays))
    return grids


def check_xdmf_matches_file(path) -> int:
    """The XDMF grids are the outputs on disk (as jslug.load reads them), array for array, at
    the output times; returns their number."""
    back = jslug.load(path)
    grids = xdmf_grids(path)
    assert len(grids) == len(back.diagnostics["time"]) == back.snapshots["x"].shape[0]
    for k, (t, a) in enumerate(grids):
        assert t == back.diagnostics["time"][k]
        np.testing.assert_array_equal(a["x"], back.snapshots["x"][k])
        np.testing.assert_array_equal(a["velocity"][:, :2], back.snapshots["v"][k])
        assert np.all(a["velocity"][:, 2] == 0)
        np.testing.assert_array_equal(a["pressure"], back.snapshots["p"][k])
        for name in FLAGS:
            np.testing.assert_array_equal(a[name], back.snapshots[name][k].astype(np.uint8))
    return len(grids)


def test_xdmf_beside_streamed_saved_and_copied_results(run, tmp_path, capsys):
    r, path = run
    assert io.xdmf_path(path) == path.with_name("result.xdmf")
    assert check_xdmf_matches_file(path) == len(r.diagnostics["time"]) == 5
    saved = r.save(tmp_path / "saved.h5")
    assert check_xdmf_matches_file(saved) == 5
    # a copy under another name: `jslug export --xdmf` writes its own XDMF file (the views are
    # virtual datasets of the same file, so they travel with it)
    copy = tmp_path / "copy.h5"
    shutil.copy(path, copy)
    assert jslug.cli.main(["export", str(copy), "--xdmf"]) == 0
    assert "copy.xdmf" in capsys.readouterr().out
    assert check_xdmf_matches_file(copy) == 5


def test_meshio_reads_the_xdmf_back(run):
    r, path = run
    with meshio.xdmf.TimeSeriesReader(io.xdmf_path(path)) as reader:
        points, cells = reader.read_points_cells()  # meshio reads one geometry: the first grid's
        np.testing.assert_array_equal(points, r.snapshots["x"][0])
        assert [c.type for c in cells] == ["vertex"] and len(cells[0].data) == points.shape[0]
        assert reader.num_steps == len(r.diagnostics["time"])
        for k in range(reader.num_steps):
            t, point_data, _ = reader.read_data(k)
            assert t == r.diagnostics["time"][k]
            np.testing.assert_array_equal(point_data["velocity"][:, :2], r.snapshots["v"][k])
            assert np.all(point_data["velocity"][:, 2] == 0)
            np.testing.assert_array_equal(point_data["pressure"], r.snapshots["p"][k])
            for name in FLAGS:
                assert point_data[name].dtype == np.uint8
                np.testing.assert_array_equal(point_data[name], r.snapshots[name][k])


def test_export_vtk_writes_vtu_files_and_a_pvd(run, tmp_path, capsys):
    r, path = run
    out = tmp_path / "vtk"
    assert jslug.cli.main(["export", str(path), "--vtk", str(out)]) == 0
    assert f"wrote 5 VTU files and {out / 'result.pvd'}" in capsys.readouterr().out
    root = ET.parse(out / "result.pvd").getroot()
    assert root.tag == "VTKFile" and root.get("type") == "Collection"
    sets = root.findall("./Collection/DataSet")
    assert [float(d.get("timestep")) for d in sets] == list(r.diagnostics["time"])
    for k, d in enumerate(sets):
        m = meshio.read(out / d.get("file"))
        n = r.snapshots["x"].shape[1]
        np.testing.assert_array_equal(m.points[:, :2], r.snapshots["x"][k])
        assert np.all(m.points[:, 2] == 0)
        assert [c.type for c in m.cells] == ["vertex"] and len(m.cells[0].data) == n
        np.testing.assert_array_equal(m.point_data["velocity"][:, :2], r.snapshots["v"][k])
        assert np.all(m.point_data["velocity"][:, 2] == 0)
        np.testing.assert_array_equal(m.point_data["pressure"], r.snapshots["p"][k])
        for name in FLAGS:
            np.testing.assert_array_equal(m.point_data[name], r.snapshots[name][k])
        assert m.field_data["TimeValue"][0] == r.diagnostics["time"][k]


def _datasets(f):
    out = []
    f.visititems(lambda name, obj: out.append((name, obj)) if isinstance(obj, h5py.Dataset) else None)
    return out


def test_units_on_every_dataset_counts_as_integers_and_the_environment(run, tmp_path):
    r, path = run
    dev = jax.devices()[0]
    with h5py.File(path, "r") as f:
        datasets = _datasets(f)
        assert {n.split("/")[0] for n, _ in datasets} == {"snapshots", "diagnostics", "steps", "chunks", "xdmf"}
        for name, ds in datasets:
            assert ds.attrs.get("units") not in (None, "", "unknown"), name
        units = {"snapshots/x": "m", "snapshots/v": "m/s", "snapshots/p": "Pa", "snapshots/active": "1",
                 "diagnostics/time": "s", "diagnostics/front_velocity": "m/s", "steps/t": "s", "steps/dt": "s",
                 "steps/cg_iters": "1", "chunks/dt_min": "s", "chunks/wall_s": "s", "xdmf/00000/v": "m/s"}
        for name, u in units.items():
            assert f[name].attrs["units"] == u, name
        for name in ("diagnostics/n_surface", "diagnostics/n_interior", "diagnostics/n_detached",
                     "diagnostics/n_active", "diagnostics/steps", "diagnostics/rebuilds", "diagnostics/cg_iters_max",
                     "steps/cg_iters", "steps/wall_collisions", "chunks/steps", "chunks/cg_iters_max"):
            assert f[name].dtype.kind == "i", name
        for name in [f"snapshots/{k}" for k in FLAGS] + ["steps/rebuilt"]:
            assert f[name].dtype == np.uint8, name  # not HDF5's enum, which XDMF readers cannot read
        a = f.attrs
        assert (a["jslug_version"], a["jax_version"], a["jaxlib_version"]) == (jslug.__version__, jax.__version__,
                                                                              jaxlib.__version__)
        assert (a["device"], a["platform"]) == (str(dev), dev.platform)
    # the file's uint8 flags and integer counts read back as the run holds them
    back = jslug.load(path)
    for group in ("snapshots", "diagnostics", "steps"):
        for k, v in getattr(r, group).items():
            assert getattr(back, group)[k].dtype == v.dtype, (group, k)
            np.testing.assert_array_equal(getattr(back, group)[k], v)
    # a sweep file: units on the datasets of every group, counts as integers, the environment
    sw = jslug.SweepResult(scene=small(), axes={"P": np.array([1e3, 2e3])},
                           diagnostics={"time": np.zeros((3, 2)), "front_velocity": np.ones((3, 2)),
                                        "steps": np.array([[0, 0], [4, 4], [8, 8]])},
                           status=["completed", "failed"], faults=["", "CFL"],
                           summary={"P": np.array([1e3, 2e3]), "steps": np.array([8.0, 8.0]),
                                    "front_velocity_at_0.1m": np.array([1.0, np.nan])},
                           monitors={"t": np.zeros((2, 3)), "p": np.zeros((2, 3, 1))})
    sweep_path = sw.save(tmp_path / "sweep.h5")
    with h5py.File(sweep_path, "r") as f:
        for name, ds in _datasets(f):
            if "/" in name:  # status and faults are text
                assert ds.attrs.get("units") not in (None, "", "unknown"), name
        assert f["axes/P"].attrs["units"] == "Pa" and f["monitors/p"].attrs["units"] == "Pa"
        assert f["summary/front_velocity_at_0.1m"].attrs["units"] == "m/s"
        assert f["summary/steps"].dtype.kind == "i" and f["diagnostics/steps"].dtype.kind == "i"
        assert (f.attrs["jax_version"], f.attrs["device"]) == (jax.__version__, str(dev))
    np.testing.assert_array_equal(jslug.load_sweep(sweep_path).summary["steps"], [8, 8])


def test_killed_run_leaves_an_xdmf_of_the_outputs_on_disk_and_resume_completes_it(tmp_path, monkeypatch):
    path = tmp_path / "killed.h5"
    output = io.ResultWriter.output

    def killed_after_three_outputs(self, *args, **kw):
        output(self, *args, **kw)
        if self.f["diagnostics"]["time"].shape[0] == 3:
            self.close()  # what a killed process leaves: the file as flushed after its last output
            raise RuntimeError("killed")

    with monkeypatch.context() as m:
        m.setattr(io.ResultWriter, "output", killed_after_three_outputs)
        with pytest.raises(RuntimeError, match="killed"):
            jslug.simulate(small(), out=path)
    assert check_xdmf_matches_file(path) == 3
    # as in test_io's truncated file: one dataset an output short; the rewritten XDMF follows
    with h5py.File(path, "a") as f:
        ds = f["diagnostics"]["time"]
        ds.resize(ds.shape[0] - 1, axis=0)
    io.write_xdmf(path)
    assert check_xdmf_matches_file(path) == 2
    res = jslug.resume(path)
    assert res.status == "completed"
    assert check_xdmf_matches_file(path) == len(res.diagnostics["time"]) == 5
    with h5py.File(path, "r") as f:
        assert len(f["xdmf"]) == 5 + 1  # the views of 5 outputs and the vertices
        assert json.loads(f.attrs["resumed_with"])[0]["jax_version"] == jax.__version__


def test_export_errors_name_the_file_and_what_it_is_not(tmp_path, capsys):
    missing, text, foreign = tmp_path / "missing.h5", tmp_path / "notes.h5", tmp_path / "foreign.h5"
    text.write_text("not HDF5")
    h5py.File(foreign, "w").close()
    for path, what in ((missing, "not found"), (text, "is not an HDF5 file"), (tmp_path, "is a directory"),
                       (foreign, "not a jslug result")):
        assert jslug.cli.main(["export", str(path), "--vtk", str(tmp_path / "vtk")]) == 2
        err = capsys.readouterr().err
        assert str(path) in err and what in err, err
    assert not (tmp_path / "vtk").exists()
    assert jslug.cli.main(["export", str(foreign)]) == 2
    assert "nothing to export" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        io.export_vtk(missing, tmp_path / "vtk")
    with pytest.raises(ValueError, match="notes.h5.*not an HDF5 file"):
        io.write_xdmf(text)
