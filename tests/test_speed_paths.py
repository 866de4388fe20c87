"""What keeps runs quick without changing results: plot decimation, --no-plots, the notice."""

from __future__ import annotations

import io
import time

import numpy as np

from quadcrawler._notice import MESSAGE, CompileNotice
from quadcrawler.app.cli import main
from quadcrawler.viz.plots import envelope


def test_envelope_keeps_every_extreme_and_the_ends():
    rng = np.random.default_rng(4)
    n = 100_001
    t = np.linspace(0.0, 100.0, n)
    y = np.sin(t) + 0.01 * rng.standard_normal(n)
    y[12_345] = 7.0  # a one-sample spike
    y[77_777] = -5.0
    te, ye = envelope(t, y, 500)
    assert te.size <= 2 * 500 + 2
    assert np.all(np.diff(te) > 0)  # time order kept
    assert ye.max() == 7.0 and ye.min() == -5.0
    assert te[0] == t[0] and te[-1] == t[-1]
    # every kept point is a real sample
    idx = np.searchsorted(t, te)
    np.testing.assert_array_equal(y[idx], ye)
    # per pixel column (ceil(n / columns) samples each) its min and max are both kept
    chunk = -(-n // 500)
    for k in (0, 137, 250, n // chunk - 1):
        seg = y[k * chunk:(k + 1) * chunk]
        inside = (te >= t[k * chunk]) & (te <= t[min(n, (k + 1) * chunk) - 1])
        assert ye[inside].max() == seg.max() and ye[inside].min() == seg.min()


def test_envelope_leaves_short_lines_alone():
    t = np.arange(100.0)
    y = np.cos(t)
    te, ye = envelope(t, y, 50)
    assert te is t and ye is y


def test_no_plots_writes_the_canonical_outputs_only(tmp_path):
    out = tmp_path / "run"
    assert main(["simulate", "pitch", "--out", str(out), "--quiet", "--no-plots"]) == 0
    names = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert names == ["metrics.json", "trajectory.csv"]


def test_compile_notice_speaks_once_and_only_while_compiling():
    stream = io.StringIO()
    notice = CompileNotice(after_s=0.02, stream=stream)
    notice.on_start(None)
    time.sleep(0.15)
    notice.on_end(None)
    notice.on_start(None)  # a second, later compile: no second line
    time.sleep(0.15)
    notice.on_end(None)
    assert stream.getvalue() == MESSAGE + "\n"
    quiet = io.StringIO()
    short = CompileNotice(after_s=0.1, stream=quiet)
    short.on_start(None)
    short.on_end(None)  # done before the timer fires
    time.sleep(0.25)
    assert quiet.getvalue() == ""
