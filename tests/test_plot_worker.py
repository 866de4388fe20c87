"""The run figures drawn in a forked child (viz/plot_worker.py) are the in-process ones."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

from quadcrawler.viz.plot_worker import FIGURE_GROUPS, PlotWorker

# in a fresh interpreter: the test process may run threads (pytest-xdist), and the
# worker forks only from a single-threaded one
_SCRIPT = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    import numpy as np
    from quadcrawler.trajectory import Trajectory
    from quadcrawler.viz.plot_worker import FIGURE_GROUPS, PlotWorker
    from quadcrawler.viz.plots import write_run_plots

    out = Path(sys.argv[1])
    n = 3001  # more rows than pixel columns: the envelope path
    t = np.arange(n) * 1e-3
    rng = np.random.default_rng(4)
    R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    traj = Trajectory(t=t, position_a=rng.standard_normal((n, 3)), R_ab=R,
                      twist_b=np.sin(t)[:, None] * np.arange(1, 7), alpha=np.ones((n, 4)),
                      alpha_rate=rng.standard_normal((n, 4)), sprocket_rate=np.ones((n, 4)),
                      residual=np.abs(rng.standard_normal(n)), beta=np.zeros((n, 4)),
                      gap=np.zeros((n, 4)))
    report = {}
    groups = [g[:1] for g in FIGURE_GROUPS]  # two children (one figure each: cheap)
    with PlotWorker(groups=groups) as w:  # their paths merged in RUN_FIGURES order
        report["forked"] = w.forked
        (out / "child").mkdir()
        w.submit(traj, out / "child", "synthetic")
        report["child"] = [p.name for p in w.result()]
    (out / "here").mkdir()
    report["here"] = [p.name for p in write_run_plots(traj, out / "here", "synthetic",
                                                       [g[0] for g in groups])]
    with PlotWorker() as w:
        w.submit(traj, out / "missing", "synthetic")  # no such folder: the first save fails
        try:
            w.result()
        except FileNotFoundError as exc:
            report["error"] = type(exc).__name__
    w = PlotWorker()
    t0 = time.perf_counter()
    w.close()  # before any job: the child is ended at once
    report["close_s"] = time.perf_counter() - t0
    report["closed"] = not w.forked
    print(json.dumps(report))
""")


def test_forked_figures_are_the_in_process_ones_and_errors_come_back(tmp_path):
    run = subprocess.run([sys.executable, "-c", _SCRIPT, str(tmp_path)], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert report["forked"]
    names = ["twist.png", "pose.png"]  # the first of each FIGURE_GROUPS entry, in order
    assert report["child"] == report["here"] == names
    for name in names:
        assert (tmp_path / "child" / name).read_bytes() == (tmp_path / "here" / name).read_bytes()
    assert report["error"] == "FileNotFoundError"  # raised in the child, again in the parent
    assert report["closed"] and report["close_s"] < 2.0


def test_without_a_child_the_figures_are_drawn_here(tmp_path, monkeypatch):
    import quadcrawler.viz.plot_worker as pw
    import quadcrawler.viz.plots

    calls = []

    def drawn(traj, folder, name=""):  # the drawing itself is the first test's
        calls.append((traj, folder, name))
        return [Path(folder) / "twist.png"]

    monkeypatch.setattr(pw, "_can_fork", lambda: False)
    monkeypatch.setattr(quadcrawler.viz.plots, "write_run_plots", drawn)
    traj = object()
    with PlotWorker() as w:
        assert not w.forked
        w.submit(traj, tmp_path, "flat")  # drawn here, at once
        assert calls == [(traj, tmp_path, "flat")]
        assert w.result() == [tmp_path / "twist.png"]


def test_input_error_survives_the_pipe():
    import pickle

    from quadcrawler.errors import InputError

    for err in (InputError("must be positive", file="m.toml", key="leg[1].mass", value=-1.0),
                InputError("cannot plot", file="<plot>")):
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is InputError
        assert back.one_line() == err.one_line()
        assert (back.file, back.key) == (err.file, err.key)
    assert pickle.loads(pickle.dumps(InputError("x"))).value is InputError.NO_VALUE


def test_the_default_split_draws_every_figure_once(monkeypatch):
    import os

    from quadcrawler.viz import plot_worker
    from quadcrawler.viz.plots import RUN_FIGURES

    for cores, children in ((1, 1), (2, 2), (8, 2)):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid, n=cores: set(range(n)))
        groups = plot_worker.default_groups()
        assert len(groups) == children
        assert sorted(f for g in groups for f in g) == sorted(RUN_FIGURES)


_EARLY_CLOSE = textwrap.dedent("""
    import json, os, sys, time
    from pathlib import Path
    import quadcrawler.viz.plots as plots
    from quadcrawler.viz.plot_worker import FIGURE_GROUPS, PlotWorker

    out = Path(sys.argv[1])

    def slow_drawing(traj, folder, name, figures):  # the children inherit it (fork)
        time.sleep(0.6)
        for f in figures:
            (Path(folder) / f"{f}.png").write_text("written after a pause")
        return [Path(folder) / f"{f}.png" for f in figures]

    plots.write_run_plots = slow_drawing
    w = PlotWorker(groups=FIGURE_GROUPS)
    pid = w._proc.pid
    w.submit({"a": "trajectory"}, out, "slow")
    kids = []
    for _ in range(200):  # the child imports matplotlib, then forks its drawer
        kids = [int(x) for x in open(f"/proc/{pid}/task/{pid}/children").read().split()]
        if kids:
            break
        time.sleep(0.02)
    time.sleep(0.2)  # both drawing (or about to)
    t0 = time.perf_counter()
    w.close()  # as after an error in the parent: the drawers must be gone when it returns
    close_s = time.perf_counter() - t0
    alive = [k for k in kids if os.path.exists(f"/proc/{k}")]
    time.sleep(0.9)  # past the drawing's pause
    print(json.dumps({"drawers": len(kids), "alive": alive, "close_s": close_s,
                      "written": sorted(p.name for p in out.iterdir())}))
""")


def test_an_early_close_ends_the_drawers_before_it_returns(tmp_path):
    run = subprocess.run([sys.executable, "-c", _EARLY_CLOSE, str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert report["drawers"] == len(FIGURE_GROUPS) - 1  # matplotlib imported once, then split
    assert report["alive"] == []  # ended and reaped before close() returned
    assert report["written"] == []  # and nothing written after it
    assert report["close_s"] < 1.0
