"""The notebooks execute end to end (coarse settings, as shipped), through jslug.tools.notebooks.

Each notebook's parameters cell (tagged 'parameters') takes the suite's own runs instead of
running them a second time: 02_holdup.ipynb the coarse P = 1e6 Pa run (conftest.p1e6_run)
as RESULT_FILE, 03_hybrid.ipynb the full and hybrid Sec. 3.2 runs (conftest.sec32_pair) as
RESULT_FILES, 04_inclined_pipe.ipynb the coarse Sec. 5 run (conftest.bozkus_coarse);
01_quickstart.ipynb drives its slug for 4 ms instead of 20 (T_END): the scene and chunks of
tests/test_cli.py's run, whose compiled programs it finds in the session's cache.
"""
from pathlib import Path

import nbformat
import pytest

from jslug.tools import notebooks as nbtool

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
# with pytest-xdist, a notebook runs in the worker that holds its session fixture
# (05_sweeps runs tests/test_sweep.py's sweep: in one worker, the second finds its programs in
# the session's compilation cache)
# (01_quickstart runs tests/test_cli.py's default scene)
GROUPS = {"01_quickstart": "cli", "02_holdup": "p1e6", "03_hybrid": "sec32", "04_inclined": "bozkus",
          "05_sweeps": "sweep"}


def _param(path):
    group = next((g for prefix, g in GROUPS.items() if path.name.startswith(prefix)), None)
    return pytest.param(path, id=path.name, marks=[pytest.mark.xdist_group(group)] if group else [])


def _suite_runs(name, request) -> dict:
    if name.startswith("02_holdup"):
        return {"RESULT_FILE": str(request.getfixturevalue("p1e6_run")[1])}
    if name.startswith("03_hybrid"):
        *_, pf, ph = request.getfixturevalue("sec32_pair")
        return {"RESULT_FILES": (str(pf), str(ph))}
    if name.startswith("04_inclined"):
        return {"RESULT_FILE": str(request.getfixturevalue("bozkus_coarse")[1])}
    if name.startswith("01_quickstart"):
        return {"T_END": 0.004}  # a fifth of the shipped run (two outputs): the cells' code is the same
    return {}


@pytest.mark.parametrize("path", [_param(p) for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, request):
    nb = nbtool.execute(path, _suite_runs(path.name, request), write=False, timeout=600, cwd=tmp_path)
    assert not nbtool.errors(nb)


def test_notebooks_are_committed_executed_with_a_parameters_cell():
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        assert nbtool.parameters_index(nb) <= 2, f"{path.name}: the parameters cell should come first"
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert all(c.get("execution_count") for c in code), f"{path.name} is not committed executed"
        assert not nbtool.errors(nb), f"{path.name} is committed with an error output"
        assert any(o.get("data", {}).get("image/png") for c in code for o in c.get("outputs", [])), \
            f"{path.name} is committed without its pictures"
        assert "JSLUG_" not in "".join(c.source for c in code), f"{path.name} still reads the test's environment"


def test_inject_refuses_a_parameter_the_notebook_does_not_declare():
    nb = nbformat.read(NOTEBOOKS[0], as_version=4)
    with pytest.raises(ValueError, match="unknown notebook parameter.*RESULT_FIEL"):
        nbtool.inject(nb, {"RESULT_FIEL": "x.h5"})
    injected = nbtool.inject(nb, {"PAPER_RESOLUTION": False})
    i = nbtool.parameters_index(injected)
    assert nbtool.INJECTED_TAG in injected.cells[i + 1].metadata["tags"]
    assert len(injected.cells) == len(nb.cells) + 1
