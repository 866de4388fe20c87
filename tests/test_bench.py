"""The benchmark's protocol (what runs, in which cache, in which order), not its timings."""

from __future__ import annotations

import quadcrawler.bench as bench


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
