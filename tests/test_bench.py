"""The benchmark's protocol (what runs, in which cache, in which order), not its timings."""

from __future__ import annotations

import pytest

import quadcrawler.app.bench as bench


def test_reproduce_figures_run_cold_then_first_simulate_then_warm_in_one_cache(monkeypatch):
    calls = []
    walls = iter([30.0, 1.5, 12.0, 1.0, 1.2, 0.9])

    def fake_wall(args, env=None):
        calls.append((args[3:5], env["NUMBA_CACHE_DIR"]))
        return next(walls)

    monkeypatch.setattr(bench, "_wall_s", fake_wall)
    figs = bench.reproduce_figures()
    verbs = [a[0] for a, _ in calls]
    assert verbs == ["reproduce", "simulate", "reproduce", "simulate", "simulate", "simulate"]
    assert len({cache for _, cache in calls}) == 1  # one cache, empty at the start
    assert figs["cold_reproduce_s"] == 30.0 and figs["warm_reproduce_s"] == 12.0
    assert figs["first_simulate_after_reproduce_s"] == 1.5
    assert figs["first_run_over_warm"] == 1.5  # over the median warm run, 1.0


def test_markdown_lists_the_ratios_first():
    figs = {"cpu": "x", "cores": 2, "versions": {}, "warm_run_s": 1.0,
            "first_run_over_warm": 1.2, "cold_over_warm": 9.0}
    lines = bench.figures_markdown(figs).splitlines()
    keys = [ln.split("`")[1] for ln in lines if ln.startswith("| `")]
    assert keys == ["cold_over_warm", "first_run_over_warm", "warm_run_s"]


def test_startup_figures_time_the_install_path_cold_and_the_jit_path_cold_apart(monkeypatch):
    from quadcrawler import _compiled

    calls = []

    def fake_wall(args, env=None):
        calls.append((args, dict(env or {})))
        return 2.0 if "--no-plots" in args else 1.0

    monkeypatch.setattr(bench, "_wall_s", fake_wall)
    monkeypatch.setenv(_compiled.ENV_JIT, "1")  # the caller's setting must not leak in
    figs = bench.startup_figures(repeat=1)
    runs = [(a, e) for a, e in calls if "simulate" in a]
    cold, jit_cold = runs[0], runs[1]
    assert _compiled.ENV_JIT not in cold[1]
    assert jit_cold[1][_compiled.ENV_JIT] == "1"
    assert cold[1]["NUMBA_CACHE_DIR"] != jit_cold[1]["NUMBA_CACHE_DIR"]  # both empty
    builds = [a for a, _ in calls if "quadcrawler._aot_build" in a]
    assert len(builds) == 1
    warm = [e for a, e in runs[2:]]
    assert all(e["NUMBA_CACHE_DIR"] == cold[1]["NUMBA_CACHE_DIR"] for e in warm)
    built, _ = _compiled.install_build()
    assert figs["compile_path"] == "aot" if built else figs["compile_path"].startswith("jit (")
    assert figs["cold_over_warm"] == 1.0 and figs["warm_no_plots_over_plot_floor"] == 2.0


@pytest.mark.slow
def test_closed_loop_figures_attribute_time_to_the_kernels():
    """The closed-loop figures on a short course: the profile finds time inside the
    compiled kernels (the share is below 1: the kernel files are recognised) and in
    the interpreter (above 0), and the run with the passive twin is the slower."""
    from quadcrawler.app.bench import closed_loop_figures

    f = closed_loop_figures(0.6, mujoco=False, profile_s=0.6)
    assert 0.0 < f["closed_loop_python_share"] < 1.0
    assert f["kinematic_course_realtime_factor"] > f[
        "kinematic_course_with_passive_realtime_factor"] > 0.0
    assert 0.0 < f["node_cycle_median_us"] <= f["node_cycle_p99_us"]


def test_targets_table_says_met_from_the_figures():
    # the targets table is computed from the figures: met, not met, absent keys left out
    figs = {"mujoco_course_realtime_factor": 16.0, "kinematic_course_realtime_factor": 20.0,
            "node_cycle_p99_us": 300.0, "estimator_step_us_median": None}
    rows = {line.split("|")[1].strip(" `"): line for line in
            bench.targets_markdown(figs).splitlines()[2:]}
    assert set(rows) == set(figs)
    assert rows["mujoco_course_realtime_factor"].rstrip(" |").endswith("yes")
    assert rows["kinematic_course_realtime_factor"].rstrip(" |").endswith("**no**")
    assert rows["node_cycle_p99_us"].rstrip(" |").endswith("yes")  # <= 300 holds at 300
    assert rows["estimator_step_us_median"].rstrip(" |").endswith("-")
    assert bench.targets_markdown({"cpu": "x"}) == ""
    assert "Against the targets:" in bench.figures_markdown(figs)
