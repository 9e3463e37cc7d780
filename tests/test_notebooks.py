"""The notebooks execute end to end (coarse settings, as shipped).

02_holdup.ipynb analyses the session's coarse P = 1e6 Pa run (conftest.p1e6_run),
handed over through JSLUG_HOLDUP_RESULT, instead of running it a second time;
03_hybrid.ipynb likewise gets the full and hybrid Sec. 3.2 runs (conftest.sec32_pair)
through JSLUG_HYBRID_RESULTS, and 04_inclined_pipe.ipynb the coarse Sec. 5 run
(conftest.bozkus_coarse) through JSLUG_BOZKUS_RESULT.
"""
import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
# with pytest-xdist, a notebook runs in the worker that holds its session fixture
# (05_sweeps runs tests/test_sweep.py's sweep: in one worker, the second finds its programs in
# the session's compilation cache)
GROUPS = {"02_holdup": "p1e6", "03_hybrid": "sec32", "04_inclined": "bozkus", "05_sweeps": "sweep"}


def _param(path):
    group = next((g for prefix, g in GROUPS.items() if path.name.startswith(prefix)), None)
    return pytest.param(path, id=path.name, marks=[pytest.mark.xdist_group(group)] if group else [])


@pytest.mark.parametrize("path", [_param(p) for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, request, monkeypatch):
    if path.name.startswith("02_holdup"):
        _, h5 = request.getfixturevalue("p1e6_run")
        monkeypatch.setenv("JSLUG_HOLDUP_RESULT", str(h5))
    if path.name.startswith("04_inclined"):
        _, h5 = request.getfixturevalue("bozkus_coarse")
        monkeypatch.setenv("JSLUG_BOZKUS_RESULT", str(h5))
    if path.name.startswith("03_hybrid"):
        *_, pf, ph = request.getfixturevalue("sec32_pair")
        monkeypatch.setenv("JSLUG_HYBRID_RESULTS", f"{pf}:{ph}")
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
