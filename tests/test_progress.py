"""The progress bar (driver.Progress) and the warnings users see.

The bar's timing logic runs on a fake clock; one tiny run (the scene of test_io, whose
compiled step it shares) checks what ``simulate`` writes to a log. The holdup fit runs in
a fresh interpreter, where jaxopt is imported for the first time and no pytest filter
hides its warnings.
"""
import io
import subprocess
import sys
import textwrap

import pytest

import jslug
from jslug.driver import Progress

pytestmark = pytest.mark.xdist_group("io")


class Clock:
    """A wall clock that moves only when told to."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def _run(bar, clock, chunks, compile_s=10.0, chunk_s=1.0, steps=100, cg=12.0):
    """Feed ``bar`` a run of equal chunks: the first compiles (``compile_s``), each takes ``steps`` steps."""
    for k in range(1, chunks + 1):
        clock.now += compile_s if k == 1 else chunk_s
        bar.update(k / chunks * bar.total, k * steps, cg=cg, compiled=k == 1)
    bar.close()


def test_log_lines_are_plain_with_an_eta_and_a_rate_without_compilation():
    clock, buf = Clock(), io.StringIO()
    bar = Progress(0.04, True, file=buf, clock=clock)
    _run(bar, clock, chunks=40)
    text = buf.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    # one line at each 10 % of the run (the first chunk is already 2.5 %, the first line 10 %)
    assert [ln.split("%")[0].strip() for ln in lines] == [str(p) for p in range(10, 101, 10)]
    assert all("ETA" in ln and "CG  12.0 it/step" in ln for ln in lines)
    # 100 steps per 1 s chunk once compiled (the compile-inclusive rate would be 400 / 13 s)
    assert "100.0 steps/s" in lines[0]
    # at 10 %: 36 chunks of 1 s left
    assert lines[0].startswith(" 10% | t = 0.004/0.04 s |") and lines[0].endswith("ETA 0:36")
    assert lines[-1].endswith("ETA 0:00") and "  49.0 s" in lines[-1]  # 10 s + 39 chunks of 1 s


def test_no_rate_and_no_eta_before_a_chunk_without_compilation():
    clock, buf = Clock(), io.StringIO()
    bar = Progress(1.0, True, file=buf, clock=clock)
    clock.now += 30.0
    bar.update(0.5, 200, compiled=True)
    assert "    -- steps/s" in buf.getvalue() and "ETA --:--" in buf.getvalue()
    clock.now += 2.0
    bar.update(0.75, 300)  # 0.25 of the run in 2 s: 0.25 left, 2 s
    assert bar.text().endswith("|   50.0 steps/s |   32.0 s | ETA 0:02")


def test_a_slow_log_gets_a_line_every_30_s():
    clock, buf = Clock(), io.StringIO()
    bar = Progress(1.0, True, file=buf, clock=clock)
    _run(bar, clock, chunks=200, compile_s=20.0, chunk_s=20.0)  # 0.5 % per chunk of 20 s
    lines = buf.getvalue().splitlines()
    # a line when 30 s have passed (every second chunk) or a 10 % is crossed, whichever first
    assert len(lines) == 100 and lines[-1].startswith("100%")
    assert "ETA 1:06:00" in lines[0]  # 198 chunks of 20 s left after the second


def test_the_last_status_is_written_on_close():
    clock, buf = Clock(), io.StringIO()
    bar = Progress(1.0, True, file=buf, clock=clock)
    clock.now += 1.0
    bar.update(0.15, 10)  # a line at 10 %
    clock.now += 1.0
    bar.update(0.17, 12)  # below the next 10 % and 30 s: kept for close
    assert len(buf.getvalue().splitlines()) == 1
    bar.close()
    assert buf.getvalue().splitlines()[-1].startswith(" 17% |")


def test_disabled_prints_nothing():
    clock, buf = Clock(), io.StringIO()
    _run(Progress(1.0, False, file=buf, clock=clock), clock, chunks=5)
    assert buf.getvalue() == ""


def small():
    return jslug.scenes.horizontal_slug("coarse", L0=0.1, t_end=0.002, output_interval=0.0005)


def test_a_run_logs_plain_lines_and_progress_false_prints_nothing(capsys):
    jslug.simulate(small(), progress=True)
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert out == "" and "\r" not in err
    assert len(lines) == 4 and lines[-1].startswith("100% | t = 0.002/0.002 s |")  # one per output (25 % each)
    assert all("steps/s" in ln and "it/step" in ln and "ETA" in ln for ln in lines)
    assert "ETA --:--" in lines[0] and "ETA 0:00" in lines[-1]  # the first chunk compiled
    jslug.simulate(small(), progress=False)
    assert capsys.readouterr() == ("", "")


def test_the_optimisers_show_no_jaxopt_deprecation_warning():
    # a fresh interpreter (jaxopt warns once, on import); both optimisers jslug fits with, on
    # toy problems (the B2 fit itself would compile for 20 s): the warning comes from the
    # import, whatever is fitted
    code = textwrap.dedent("""
        import warnings
        import numpy as np
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            import jax.numpy as jnp
            import jslug
            from jslug import _optim
            a = _optim.least_squares(lambda x: x - jnp.array([1.0, 2.0]), jnp.zeros(2), maxiter=20,
                                     tol=1e-12, gtol=1e-12, xtol=1e-12)
            b = _optim.minimize(lambda x: jnp.sum((x - 3.0) ** 2), jnp.zeros(2), maxiter=50, tol=1e-10)
        np.testing.assert_allclose(np.asarray(a.x), [1.0, 2.0], atol=1e-8)
        np.testing.assert_allclose(np.asarray(b.x), [3.0, 3.0], atol=1e-6)
        for w in seen:
            print(w.category.__name__, w.filename, w.message)
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "maintained" not in done.stdout.lower() and "jaxopt" not in done.stdout.lower(), done.stdout
