"""benchmarks/paper.py --report rebuilds the paper-beside-jslug table from stored summaries.

The summaries in tests/data/paper/ are real ones, cut to a dozen points a curve: the coarse
Sec. 3.2 pair (d = 12.5 mm, to 0.02 s), the stored Sec. 4 run at the paper's d = 0.5 mm and
P = 1e5 Pa (stopped after 3.07 m), and the coarse inviscid Bozkus run of L0 = 3 m (12.83 mm).
No run is made here: the report reads JSON only."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
DATA = Path(__file__).parent / "data" / "paper"


def _paper():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import paper
    finally:
        sys.path.pop(0)
    return paper


def _row(text, quantity):
    rows = [line for line in text.splitlines() if line.startswith(f"| {quantity} |")]
    assert len(rows) == 1, (quantity, rows)
    return [c.strip() for c in rows[0].strip("|").split("|")]


def test_report_builds_the_table_from_the_summaries(tmp_path):
    paper = _paper()
    text = paper.report(DATA, tmp_path)
    assert text.startswith("# The paper's results at the paper's resolution")
    assert "| quantity | paper | jslug | difference | d | wall time |" in text
    assert (tmp_path / "paper.md").read_text() == text + "\n"
    # paper beside jslug, the difference where the paper gives a number, the run's spacing and wall time
    assert _row(text, "Sec. 5, L0 = 3 m: particles") == ["Sec. 5, L0 = 3 m: particles", "11,975", "2,106",
                                                         "-82 %", "12.83 mm", "7 min"]
    stored = json.loads((DATA / "bozkus_L3.json").read_text())
    length = _row(text, "Sec. 5, L0 = 3 m: inner length at the elbow")
    assert length[1] == "2.1 m" and length[2] == f"{stored['at_elbow']['inner_length']:.3g} m"
    assert length[3] == f"{100 * (stored['at_elbow']['inner_length'] / 2.1 - 1):+.0f} %"
    # a number the run could not give (the inner slug had broken up) is a dash, not a zero
    assert _row(text, "Sec. 5, L0 = 3 m: inner slug velocity at the elbow (Eq. 10)")[2:4] == ["-", "-"]
    s4 = json.loads((DATA / "sec4_P1e5.json").read_text())
    b, e = s4["estimates"]["velocity fit"]
    fit = _row(text, "Sec. 4, P = 1e5 Pa: beta, (B2) velocity fit")
    assert fit[1:4] == ["0.0415 (Fig. 4a)", f"{b:.4f} +- {e:.1g}", f"{100 * (b / 0.0415 - 1):+.0f} %"]
    assert fit[4] == "0.5 mm"
    # a run that stopped says how far it got
    assert "stopped at t = 0.37 s" in _row(text, "Sec. 4, P = 1e5 Pa: travel reached")[2]
    ratio = _row(text, "Sec. 3.2: wall-time ratio full / hybrid, whole run (compile and reallocations included)")
    full, hyb = (json.loads((DATA / f"sec32_{k}.json").read_text()) for k in ("full", "hybrid"))
    assert ratio[1:3] == ["5", f"{full['wall_s'] / hyb['wall_s']:.3g}"]
    # runs with no summary are "not run", every column
    for q in ("Sec. 5, L0 = 5 m: particles", "Sec. 4, P = 1e6 Pa: beta, (B2) velocity fit"):
        assert _row(text, q)[2:] == ["not run", "-", "-", "-"]
    for png in ("paper_fig4.png", "paper_fig6.png", "paper_fig12.png"):
        assert (tmp_path / png).stat().st_size > 10_000
        assert f"({png})" in text
    assert "## Choices the paper leaves open" in text


def test_report_refuses_a_summary_of_another_schema_and_runs_from_the_command_line(tmp_path):
    paper = _paper()
    data = tmp_path / "summaries"
    shutil.copytree(DATA, data)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "paper.py"), "--report", "--summaries",
                           str(data), "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (out / "paper.md").read_text() == proc.stdout
    s = json.loads((data / "bozkus_L3.json").read_text())
    s["schema"] = paper.SCHEMA + 1
    (data / "bozkus_L3.json").write_text(json.dumps(s))
    with pytest.raises(ValueError, match=r"bozkus_L3.json: summary schema 2, .* --summarise bozkus_L3"):
        paper.report(data, out)


def test_summaries_store_no_nan_and_thin_their_curves():
    paper = _paper()
    text = paper.dumps({"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": 2}})
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": {"d": 2}}
    kept = paper.thin(list(range(1000)), n=50)
    assert len(kept) == 50 and kept[0] == 0 and kept[-1] == 999
    with pytest.raises(ValueError, match="unequal lengths"):
        paper.curves(t=[0, 1, 2], u=[0, 1])
