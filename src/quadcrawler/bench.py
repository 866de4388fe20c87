"""Benchmarks of the model and the simulator (``quadcrawler bench``).

Speed targets live here, not in timed tests. Every figure is a median over
``repeat`` timings, after a warm-up that compiles the kernels.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from importlib import metadata
from typing import Any

import numpy as np

from . import _kernels
from .model import forward_twist
from .scenario import load_scenario
from .simulate import _machine_arrays, initial_state, simulate
from .state import pack_rates

__all__ = ["run_benchmarks"]


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("quadcrawler", "numpy", "scipy", "numba", "mujoco"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _median_us(fn, calls: int, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls)
    return statistics.median(times) * 1e6


def run_benchmarks(repeat: int = 7) -> dict[str, Any]:
    """Time the forward solve (compiled and reference) and the simulator.

    Returns
    -------
    dict
        ``forward_solve_us`` (compiled single-state forward model called
        from Python, median), ``forward_solve_kernel_us`` (the same inside a
        compiled loop), ``reference_forward_solve_us`` (plain NumPy/SVD
        implementation), ``sim_realtime_factor`` (10 s ``pitch`` scenario at
        its 1 kHz step), ``mujoco_realtime_factor`` (the MuJoCo plant on the
        same scenario, one core, settling included), with the CPU and the
        package versions.
    """
    scenario = load_scenario("pitch")
    machine = scenario.machine
    state = initial_state(scenario)
    rng = np.random.default_rng(0)
    arate = rng.normal(0.0, 0.05, 4)
    brate = rng.normal(0.0, 0.2, 4)
    q_dot = pack_rates(arate, brate)

    mach = _machine_arrays(machine, state.outrigger)
    tkind, tparams = scenario.terrain.kernel_params()
    tparams = np.ascontiguousarray(tparams, dtype=float)
    alpha, p, R = state.alpha.copy(), state.position_a.copy(), state.R_ab.copy()
    twist, residual = np.zeros(6), np.zeros(12)

    def fast() -> None:
        _kernels.forward_state(mach, alpha, p, R, tkind, tparams, arate, brate, twist, residual)

    fast()
    _kernels.forward_loop(10, mach, alpha, p, R, tkind, tparams, arate, brate, twist, residual)
    forward_us = _median_us(fast, 2000, repeat)
    n_loop = 200_000
    loop_times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        _kernels.forward_loop(n_loop, mach, alpha, p, R, tkind, tparams, arate, brate,
                              twist, residual)
        loop_times.append((time.perf_counter() - t0) / n_loop * 1e6)
    reference_us = _median_us(lambda: forward_twist(machine, state, q_dot), 200, repeat)

    simulate(scenario)  # warm-up
    rtf = statistics.median(
        scenario.duration / simulate(scenario).wall_time_s for _ in range(repeat)
    )
    from .mujoco_plant import plant_realtime_factor

    mujoco_rtf = statistics.median(plant_realtime_factor(scenario) for _ in range(min(repeat, 3)))
    return {
        "cpu": _cpu_name(),
        "cores": os.cpu_count(),
        "versions": _versions(),
        "forward_solve_us": round(forward_us, 3),
        "forward_solve_kernel_us": round(statistics.median(loop_times), 4),
        "reference_forward_solve_us": round(reference_us, 2),
        "sim_realtime_factor": round(rtf, 1),
        "sim_scenario": f"{scenario.name}: {scenario.duration:g} s at dt = {scenario.dt:g} s",
        "mujoco_realtime_factor": round(mujoco_rtf, 1),
    }
