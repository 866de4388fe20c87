"""Benchmarks of the model, the simulator and the MuJoCo plant (``quadcrawler bench``).

Speed targets live here, not in timed tests. Every figure is a median over
``repeat`` timings, after a warm-up that compiles the kernels. What each key
measures is in ``docs/performance.md``; the issues' targets the figures are held to are
:data:`TARGETS`. The benchmarks and the table they make are one coherent unit (one place
for every figure of ``quadcrawler bench``, each a small function beside the others).
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from .. import _kernels
from ..batch import forward_twist_batch
from ..contact import initial_state
from ..engines.kinematic.simulator import simulate
from ..kinematics import constraint_jacobians
from ..machine import Machine
from ..model import forward_twist
from ..scenario import load_scenario
from ..state import State, pack_rates
from ..terrain import Terrain

__all__ = [
    "PinocchioForwardModel",
    "closed_loop_figures",
    "figures_markdown",
    "reproduce_figures",
    "rerun_overhead",
    "run_benchmarks",
    "startup_figures",
]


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
    for pkg in ("quadcrawler", "numpy", "scipy", "numba", "mujoco", "pin", "rerun-sdk"):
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


class PinocchioForwardModel:
    """The forward solve written with a general rigid-body library (Pinocchio).

    The platform is a free-flyer; each leg a revolute joint about y_B at its
    hip (joint angle ``d_i alpha_i``, so that the sprocket centre sits at
    ``(d_i l_i cos alpha_i, sigma_i e_i, -l_i sin alpha_i)`` from the hip) and
    a frame at the sprocket centre. Pinocchio computes the sprocket-frame
    Jacobians (``computeJointJacobians``, ``getFrameJacobian`` in
    ``LOCAL_WORLD_ALIGNED``); their linear rows, rotated into the contact
    frames, are L_i and the alpha column of J*_i, and the twist is the
    minimum-norm least-squares solution (``numpy.linalg.lstsq``).

    Parameters
    ----------
    machine : Machine
    outrigger : ndarray, shape (4,), m, optional
    """

    def __init__(self, machine: Machine, outrigger: np.ndarray | None = None) -> None:
        import pinocchio as pin

        self._pin = pin
        self.machine = machine
        e = machine.outriggers if outrigger is None else np.asarray(outrigger, float)
        model = pin.Model()
        root = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "platform")
        self.frames = []
        for i in range(4):
            hip = pin.SE3(np.eye(3), np.asarray(machine.hips_b[i], float))
            jid = model.addJoint(root, pin.JointModelRY(), hip, f"hip{i + 1}")
            d = machine.directions[i]
            tip = pin.SE3(np.eye(3), np.array([d * machine.link_lengths[i],
                                               machine.sides[i] * e[i], 0.0]))
            fid = model.addFrame(pin.Frame(f"sprocket{i + 1}", jid, tip, pin.FrameType.OP_FRAME))
            self.frames.append(fid)
        self.model = model
        self.data = model.createData()
        self.outrigger = e

    def configuration(self, state: State) -> np.ndarray:
        """Pinocchio configuration (free-flyer position, quaternion xyzw, hip angles)."""
        quat = self._pin.Quaternion(np.asarray(state.R_ab, float)).coeffs()
        return np.concatenate([state.position_a, quat, self.machine.directions * state.alpha])

    def forward_twist_flat(self, state: State, q_dot: np.ndarray) -> np.ndarray:
        """Least-squares twist (6,) in {B} on flat ground: Pinocchio and NumPy only.

        The contact frames on flat ground are z = z_A and x = x_B projected on
        the horizontal (docs/conventions.md section 1), computed here in NumPy, so
        none of quadcrawler's Python runs inside the solve (what
        ``forward_speedup_vs_pinocchio`` compares against).
        """
        pin = self._pin
        m, data = self.model, self.data
        R_ab = state.R_ab
        quat = pin.Quaternion(R_ab).coeffs()
        q = np.concatenate([state.position_a, quat, self.machine.directions * state.alpha])
        pin.computeJointJacobians(m, data, q)
        pin.updateFramePlacements(m, data)
        hx, hy = R_ab[0, 0], R_ab[1, 0]
        nh = np.hypot(hx, hy)
        R_ca = np.array([[hx / nh, hy / nh, 0.0], [-hy / nh, hx / nh, 0.0], [0.0, 0.0, 1.0]])
        L = np.empty((12, 6))
        rhs = np.empty(12)
        for i, fid in enumerate(self.frames):
            rows = R_ca @ pin.getFrameJacobian(m, data, fid,
                                               pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
            L[3 * i:3 * i + 3] = rows[:, :6]
            rhs[3 * i:3 * i + 3] = -rows[:, 6 + i] * self.machine.directions[i] * q_dot[2 * i]
            rhs[3 * i] += self.machine.sprocket_radii[i] * q_dot[2 * i + 1]
        return np.linalg.lstsq(L, rhs, rcond=None)[0]

    def forward_twist(self, state: State, q_dot: np.ndarray,
                      terrain: Terrain | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Least-squares twist (6,) in {B} and residual (12,) m/s, as :func:`forward_twist`."""
        pin = self._pin
        m, data = self.model, self.data
        q = self.configuration(state)
        pin.computeJointJacobians(m, data, q)
        pin.updateFramePlacements(m, data)
        R_cb = constraint_jacobians(self.machine, state, terrain).R_cb
        R_ca = R_cb @ state.R_ab.T
        L = np.empty((12, 6))
        rhs = np.empty(12)
        for i, fid in enumerate(self.frames):
            J = pin.getFrameJacobian(m, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            rows = R_ca[i] @ J[:3]
            L[3 * i:3 * i + 3] = rows[:, :6]
            # alpha column: d(joint)/d(alpha) = d_i; sprocket column (-r, 0, 0)
            j_alpha = rows[:, 6 + i] * self.machine.directions[i]
            rhs[3 * i:3 * i + 3] = -j_alpha * q_dot[2 * i]
            rhs[3 * i] += self.machine.sprocket_radii[i] * q_dot[2 * i + 1]
        twist = np.linalg.lstsq(L, rhs, rcond=None)[0]
        return twist, L @ twist - rhs


def _mujoco_run(name: str) -> float:
    """One plant run of a shipped scenario (worker): simulated seconds."""
    from ..engines.mujoco.run import simulate_mujoco

    scenario = load_scenario(name)
    kin = simulate(scenario).trajectory
    res = simulate_mujoco(scenario, alpha_profile=kin.alpha_rate,
                          sprocket_profile=kin.sprocket_rate)
    info = res.extra_metrics["mujoco"]
    return float(scenario.duration + info["settle_time_s"])


def mujoco_batch_throughput(runs: int = 4, workers: int | None = None,
                            scenario: str = "pitch") -> dict[str, Any]:
    """Many MuJoCo plant runs at once over a process pool.

    Returns simulated seconds per wall second in total
    (``mujoco_batch_realtime_factor``), the number of runs and workers. The
    wall time includes the workers' model compilation and kinematic pre-runs
    (what a design study pays).
    """
    workers = (os.cpu_count() or 1) if workers is None else workers
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        simulated = sum(pool.map(_mujoco_run, [scenario] * runs))
    wall = time.perf_counter() - t0
    return {"mujoco_batch_realtime_factor": round(simulated / wall, 1),
            "mujoco_batch_runs": runs, "mujoco_batch_workers": workers,
            "mujoco_batch_scenario": scenario}


def _controller_timing() -> dict[str, Any]:
    try:
        from ..control.timing import controller_step_timing

        t = controller_step_timing()
        return {"controller_step_us_median": round(float(t["median_us"]), 2),
                "controller_step_us_p99": round(float(t["p99_us"]), 2),
                "controller_step_reason": None}
    except (ImportError, AttributeError, KeyError, TypeError) as exc:
        return {"controller_step_us_median": None, "controller_step_us_p99": None,
                "controller_step_reason": f"quadcrawler.control unavailable: {exc!r}"}


def recorded_frames(duration: float = 5.0) -> tuple[Any, list]:
    """The estimator's settings and the (frame, t_now) pairs a closed-loop run of the course
    on the kinematic engine feeds it (``duration`` s; pressures and drive torques valid).

    The run's estimator is wrapped for the run only (``run_closed_loop`` builds its own)."""
    from ..control import estimator as est_mod
    from ..control.closed_loop import run_closed_loop

    frames: list = []
    made: list = []
    base = est_mod.Estimator

    class _Recording(base):  # type: ignore[misc, valid-type]
        def __init__(self, *a: Any, **k: Any) -> None:
            super().__init__(*a, **k)
            made.append(self)

        def step_into(self, frame: Any, t_now: float | None = None) -> Any:
            frames.append((frame, t_now))  # every sample (``step`` calls it too)
            return super().step_into(frame, t_now)

    est_mod.Estimator = _Recording  # type: ignore[misc]
    try:
        scenario = load_scenario("course")
        run_closed_loop(scenario, engine="kinematic", duration=duration)
    finally:
        est_mod.Estimator = base  # type: ignore[misc]
    e = made[0]
    return (scenario.machine, e.settings, e.spec), frames


def estimator_timing(steps: int = 5000, duration: float = 5.0) -> dict[str, Any]:
    """``estimator_step_us`` median and p99:
    :meth:`~quadcrawler.control.estimator.Estimator.step` (compiled, an
    :class:`~quadcrawler.control.estimator.Estimate` built each step) over ``steps`` steps
    cycling through :func:`recorded_frames` (reset at each pass, so the initialising phase
    is in), and the reference (:class:`~quadcrawler.control.estimator.ReferenceEstimator`)
    median over a fifth as many."""
    from ..control.estimator import Estimator, ReferenceEstimator

    args, frames = recorded_frames(duration)

    def times(est: Any, n: int) -> np.ndarray:
        for f, t in frames[:50]:  # warm-up
            est.step(f, t)
        est.reset()
        out = np.empty(n)
        j = 0
        pc = time.perf_counter
        for k in range(n):
            if j == len(frames):
                est.reset()
                j = 0
            f, t = frames[j]
            j += 1
            t0 = pc()
            est.step(f, t)
            out[k] = pc() - t0
        return out * 1e6

    fast = times(Estimator(*args), steps)
    ref = times(ReferenceEstimator(*args), max(steps // 5, 1))
    return {"estimator_step_us_median": round(float(np.median(fast)), 1),
            "estimator_step_us_p99": round(float(np.percentile(fast, 99)), 1),
            "estimator_reference_step_us_median": round(float(np.median(ref)), 1),
            "estimator_steps": steps}


def _user_env(**extra: str) -> dict[str, str]:
    """This process's environment as a user's shell has it, plus ``extra``.

    Without ``PYTHONDONTWRITEBYTECODE``: a user's Python keeps the bytecode of the
    modules it imports, as pip did for the floors' numpy, scipy and matplotlib at
    their install; with it set (as in some sandboxes) every run would compile
    quadcrawler's own modules again (~0.1 s a ``simulate``) and the floors not.
    """
    env = dict(os.environ, **extra)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _wall_s(args: list[str], env: dict[str, str] | None = None) -> float:
    """Wall time of one subprocess run, s (its output discarded; a failure raises).

    ``env`` defaults to :func:`_user_env`."""
    t0 = time.perf_counter()
    subprocess.run(args, env=_user_env() if env is None else env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def startup_figures(repeat: int = 3, *, cold: bool = True) -> dict[str, Any]:
    """What a user waits for: imports, a cold and a warm ``simulate pitch``, as ratios.

    Each is a fresh ``python`` process, timed wall to wall (median of
    ``repeat``): the import floors (``import numpy, scipy.linalg`` and
    ``import numpy, scipy, matplotlib.pyplot``), ``import quadcrawler``, and
    ``quadcrawler simulate pitch`` with an empty numba cache (``NUMBA_CACHE_DIR``
    set to a new temporary folder) and the kernels the install left
    (``compile_path``: ``aot`` where ``pip install`` built ``quadcrawler._aot``,
    else ``jit``): ``cold_start_s``, one run, what the first run after an install
    costs. Then warm with plots (``warm_run_s``) and without
    (``warm_run_no_plots_s``). With ``cold``, also the JIT path from an empty cache
    (``cold_start_jit_s``, ``QUADCRAWLER_JIT=1``: what a run pays whose
    install-time build is missing or older than the source) and the install-time
    build itself (``aot_build_s``, ``python -m quadcrawler._aot_build DIR``).
    """
    py = sys.executable
    floor_core = statistics.median(_wall_s([py, "-c", "import numpy, scipy.linalg"])
                                   for _ in range(repeat))
    floor_plot = statistics.median(
        _wall_s([py, "-c", "import numpy, scipy, matplotlib.pyplot"]) for _ in range(repeat))
    import_s = statistics.median(_wall_s([py, "-c", "import quadcrawler"])
                                 for _ in range(repeat))
    out: dict[str, Any] = {
        "import_floor_s": round(floor_core, 3),
        "import_s": round(import_s, 3),
        "import_over_floor_s": round(import_s - floor_core, 3),
        "plot_import_floor_s": round(floor_plot, 3),
    }
    from .. import _compiled

    built, why = _compiled.install_build()
    out["compile_path"] = "aot" if built else f"jit ({why})"
    with tempfile.TemporaryDirectory(prefix="qc-bench-") as tmp:
        env = _user_env(NUMBA_CACHE_DIR=str(Path(tmp) / "numba-cache"))
        env.pop(_compiled.ENV_JIT, None)
        cmd = [py, "-m", "quadcrawler", "simulate", "pitch", "--quiet", "--out"]
        if cold:
            out["cold_start_s"] = round(_wall_s([*cmd, str(Path(tmp) / "cold")], env), 2)
            jit_env = dict(env, NUMBA_CACHE_DIR=str(Path(tmp) / "jit-cache"),
                           **{_compiled.ENV_JIT: "1"})
            out["cold_start_jit_s"] = round(
                _wall_s([*cmd, str(Path(tmp) / "cold-jit")], jit_env), 2)
            out["aot_build_s"] = round(_wall_s(
                [py, "-m", "quadcrawler._aot_build", str(Path(tmp) / "aot")],
                dict(env, NUMBA_CACHE_DIR=str(Path(tmp) / "build-cache"))), 2)
        else:
            _wall_s([*cmd, str(Path(tmp) / "cold")], env)
        warm = statistics.median(_wall_s([*cmd, str(Path(tmp) / f"w{k}")], env)
                                 for k in range(repeat))
        bare = statistics.median(_wall_s([*cmd, str(Path(tmp) / f"n{k}"), "--no-plots"], env)
                                 for k in range(repeat))
    out["warm_run_s"] = round(warm, 3)
    out["warm_run_no_plots_s"] = round(bare, 3)
    if cold:
        out["cold_over_warm"] = round(out["cold_start_s"] / warm, 2)
        out["cold_jit_over_warm"] = round(out["cold_start_jit_s"] / warm, 2)
    out["warm_over_plot_floor"] = round(warm / floor_plot, 2)
    out["warm_no_plots_over_plot_floor"] = round(bare / floor_plot, 2)
    return out


def reproduce_figures() -> dict[str, Any]:
    """The README's main job, ``quadcrawler reproduce``, cold and warm, and what it leaves.

    In one fresh numba cache (``NUMBA_CACHE_DIR`` a new temporary folder), each a
    fresh process timed wall to wall, once (each takes tens of seconds):
    ``cold_reproduce_s`` (the first run after an install: it compiles the
    simulator's and the plant's kernels), then ``first_simulate_after_reproduce_s``
    (``simulate pitch`` right after it: the first ``simulate`` after the README's
    install command, which runs ``reproduce``), then ``warm_reproduce_s``. With
    ``first_run_over_warm``, that first ``simulate`` over a warm one in the same
    cache. Targets: warm at most 10 s, cold at most 30 s, first run at most 6x a
    warm one (issue 17).
    """
    py = sys.executable
    with tempfile.TemporaryDirectory(prefix="qc-bench-repro-") as tmp:
        base = Path(tmp)
        env = _user_env(NUMBA_CACHE_DIR=str(base / "numba-cache"))
        repro = [py, "-m", "quadcrawler", "reproduce", "--out"]
        sim = [py, "-m", "quadcrawler", "simulate", "pitch", "--quiet", "--out"]
        cold = _wall_s([*repro, str(base / "r-cold")], env)
        first = _wall_s([*sim, str(base / "s-first")], env)
        warm = _wall_s([*repro, str(base / "r-warm")], env)
        sim_warm = statistics.median(_wall_s([*sim, str(base / f"s{k}")], env) for k in range(3))
    return {
        "cold_reproduce_s": round(cold, 2),
        "warm_reproduce_s": round(warm, 2),
        "first_simulate_after_reproduce_s": round(first, 3),
        "first_run_over_warm": round(first / sim_warm, 2),
    }


def rerun_overhead(repeat: int = 5) -> dict[str, Any]:
    """Wall time of a warm ``quadcrawler simulate pitch`` with ``--rerun`` over without.

    Both run in this process, alternately (after one warm-up of each), the
    median of ``repeat`` each, as the command runs them
    (:func:`~quadcrawler.app.simulate_report.run_simulate`, quiet); the
    target is at most 1.2 (issue 18).

    Returns
    -------
    dict
        ``rerun_overhead_ratio`` (of the medians), ``rerun_overhead_ratio_best``
        (of the fastest runs: less sensitive to other work on the machine),
        ``simulate_pitch_wall_s``, ``simulate_pitch_rerun_wall_s``,
        ``rerun_write_s`` (:func:`~quadcrawler.viz.rerun.write_recording` alone on
        the same run, median), ``rerun_recording_mb`` (None and ``rerun_reason``
        without rerun-sdk).
    """
    import tempfile
    from pathlib import Path

    from .simulate_report import run_simulate

    try:
        import rerun  # noqa: F401
    except ImportError as exc:
        return {"rerun_overhead_ratio": None, "rerun_reason": f"rerun-sdk not installed: {exc}"}
    with tempfile.TemporaryDirectory(prefix="qc-bench-rerun-") as tmp:
        base = Path(tmp)
        rrd = base / "pitch.rrd"
        plain, with_rr = (base / "plain", None), (base / "rr", rrd)

        def wall(run: tuple[Path, Path | None]) -> float:
            t0 = time.perf_counter()
            run_simulate("pitch", run[0], progress=False, rerun=run[1])
            return time.perf_counter() - t0

        wall(plain), wall(with_rr)  # warm-up: kernels, imports
        a, b = [], []
        for _ in range(repeat):
            a.append(wall(plain))
            b.append(wall(with_rr))
        size = rrd.stat().st_size
        from ..viz.rerun import track_from_result, write_recording

        result = simulate(load_scenario("pitch"))
        write_s = statistics.median(
            write_recording(base / "direct.rrd", [track_from_result(result)]).wall_time_s
            for _ in range(repeat))
    ta, tb = statistics.median(a), statistics.median(b)
    return {
        "rerun_overhead_ratio": round(tb / ta, 3),
        "rerun_overhead_ratio_best": round(min(b) / min(a), 3),
        "simulate_pitch_wall_s": round(ta, 3),
        "simulate_pitch_rerun_wall_s": round(tb, 3),
        "rerun_write_s": round(write_s, 3),
        "rerun_recording_mb": round(size / 1e6, 2),
        "rerun_reason": None,
    }


def hydraulics_timing(repeat: int = 7, *, mujoco: bool = True, n_commands: int = 50
                      ) -> dict[str, Any]:
    """Cost of the pressure model per plant step, alone and as a share of the closed loop.

    ``hydraulics_step_us``: one :meth:`quadcrawler.engines.mujoco.oil_drive.OilDrive.apply`
    (read the hips, advance the four legs' oil one 2 ms plant step in its
    substeps with the compiled kernel, set the hip forces), median over
    repeats; ``hydraulics_kernel_us`` the kernel call alone;
    ``hydraulics_overhead_ratio`` that step's share of a closed-loop MuJoCo
    plant step on the oil (``course``, ``ClosedLoopPlant.step`` with a
    levelling command), None without MuJoCo.
    """
    from ..hydraulics import _kernels as hk
    from ..hydraulics.pressure import HydraulicLegs

    scenario = load_scenario("course")
    hyd = scenario.machine.hydraulics
    legs = HydraulicLegs(hyd, 0.002)
    S0 = legs.S.copy()
    u = np.array([0.5, -0.3, 0.2, 0.0])
    zero, one = np.zeros(4), np.ones(4)

    def kernel() -> None:
        legs.S[:] = S0
        hk.hydraulic_step(legs.PL, legs.PG, legs.S, legs.PS, u, zero, one, legs.dt, legs.n_sub,
                          False, legs.O)

    kernel()
    out: dict[str, Any] = {"hydraulics_kernel_us": round(_median_us(kernel, 5000, repeat), 3),
                           "hydraulics_substeps": legs.n_sub}
    if not mujoco:
        out.update(hydraulics_step_us=None, hydraulics_overhead_ratio=None)
        return out
    from ..engines.mujoco.closed_loop import ClosedLoopPlant

    plant = ClosedLoopPlant(scenario, drive="oil")
    oil, data = plant.oil, plant.data
    spool = np.array([0.3, -0.2, 0.15, 0.0])
    apply_us = _median_us(lambda: oil.apply(data, spool), 2000, repeat)
    n = max(1, int(round(0.01 / plant.h)))  # plant steps of one 100 Hz command
    cmd = np.array([0.02, -0.02, 0.01, -0.01])
    br = np.zeros(4)
    times = []
    for _ in range(repeat):
        plant.reset()
        t0 = time.perf_counter()
        for _ in range(n_commands):
            plant.step(cmd, br, n * plant.h)
        times.append((time.perf_counter() - t0) / (n_commands * n) * 1e6)
    step_us = statistics.median(times)
    out.update(hydraulics_step_us=round(apply_us, 2),
               closed_loop_plant_step_us=round(step_us, 1),
               hydraulics_overhead_ratio=round(apply_us / step_us, 3))
    return out


def run_benchmarks(repeat: int = 7, *, mujoco: bool = True,
                   reproduce: bool = True) -> dict[str, Any]:
    """Time the model's fast paths, the reference, Pinocchio, the simulators.

    Returns
    -------
    dict
        ``forward_solve_us`` (compiled single-state forward model called from
        Python, median), ``forward_solve_kernel_us`` (the same inside a
        compiled loop), ``batch_states_per_s`` (:func:`forward_twist_batch`,
        one core), ``reference_forward_solve_us`` (plain NumPy/SVD),
        ``pinocchio_forward_solve_us`` (the same solve on Pinocchio
        Jacobians), ``sim_realtime_factor`` (10 s ``pitch`` at 1 kHz),
        ``controller_step_us_median`` / ``_p99``, ``estimator_step_us_median`` / ``_p99``
        (:func:`estimator_timing`), the CAN loop's ``bus_*``
        figures (:func:`bus_figures`), the pressure model's cost
        (:func:`hydraulics_timing`), ``mujoco_realtime_factor``
        (one plant run, one core, shear-law contact),
        ``mujoco_frictionless_realtime_factor`` and
        ``mujoco_contact_overhead_ratio`` (:func:`contact_overhead`),
        ``mujoco_batch_realtime_factor`` (a process pool), the closed loop's figures
        (:func:`closed_loop_figures`),
        ``rerun_overhead_ratio`` (:func:`rerun_overhead`), the startup figures
        (:func:`startup_figures`), with ``reproduce`` the README main job cold and warm
        (:func:`reproduce_figures`), with the CPU and the package versions.
    """
    scenario = load_scenario("pitch")
    machine = scenario.machine
    state = initial_state(scenario)
    rng = np.random.default_rng(0)
    q_dot = pack_rates(rng.normal(0.0, 0.05, 4), rng.normal(0.0, 0.2, 4))

    P = _kernels.machine_params(machine, state.outrigger)
    tkind, tparams = scenario.terrain.kernel_params()
    tparams = np.ascontiguousarray(tparams, dtype=float)
    x = _kernels.pack_state(state.position_a, state.R_ab, state.alpha)
    out = np.zeros(18)

    def fast() -> None:
        _kernels.forward_state(P, x, q_dot, tkind, tparams, out)

    fast()
    forward_us = _median_us(fast, 5000, repeat)
    _kernels.forward_loop(10, P, x, q_dot, tkind, tparams, out)
    n_loop = 200_000
    loop_times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        _kernels.forward_loop(n_loop, P, x, q_dot, tkind, tparams, out)
        loop_times.append((time.perf_counter() - t0) / n_loop * 1e6)

    n_batch = 200_000
    pos = np.broadcast_to(state.position_a, (n_batch, 3)).copy()
    R = np.broadcast_to(state.R_ab, (n_batch, 3, 3)).copy()
    alpha = state.alpha + rng.uniform(-0.1, 0.1, (n_batch, 4))
    qd = rng.normal(0.0, 0.1, (n_batch, 8))
    forward_twist_batch(machine, pos[:10], R[:10], alpha[:10], qd[:10])
    batch_times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        forward_twist_batch(machine, pos, R, alpha, qd)
        batch_times.append(time.perf_counter() - t0)

    reference_us = _median_us(lambda: forward_twist(machine, state, q_dot), 200, repeat)
    figures: dict[str, Any] = {
        "cpu": _cpu_name(),
        "cores": os.cpu_count(),
        "versions": _versions(),
        "forward_solve_us": round(forward_us, 3),
        "forward_solve_kernel_us": round(statistics.median(loop_times), 4),
        "batch_states_per_s": round(n_batch / statistics.median(batch_times)),
        "reference_forward_solve_us": round(reference_us, 2),
    }
    figures["forward_speedup_vs_reference"] = round(reference_us / forward_us, 1)
    try:
        pmodel = PinocchioForwardModel(machine, state.outrigger)
        pmodel.forward_twist_flat(state, q_dot)
        pin_us = _median_us(lambda: pmodel.forward_twist_flat(state, q_dot), 200, repeat)
        figures["pinocchio_forward_solve_us"] = round(pin_us, 2)
        figures["forward_speedup_vs_pinocchio"] = round(pin_us / forward_us, 1)
        figures["pinocchio_reason"] = None
    except ImportError as exc:
        figures["pinocchio_forward_solve_us"] = None
        figures["forward_speedup_vs_pinocchio"] = None
        figures["pinocchio_reason"] = f"pinocchio (PyPI 'pin') not installed: {exc}"

    simulate(scenario)  # warm-up
    figures["sim_realtime_factor"] = round(statistics.median(
        scenario.duration / simulate(scenario).wall_time_s for _ in range(repeat)), 1)
    figures["sim_scenario"] = f"{scenario.name}: {scenario.duration:g} s at dt = {scenario.dt:g} s"
    figures.update(_controller_timing())
    figures.update(estimator_timing())
    figures.update(bus_figures())
    figures.update(startup_figures())
    if reproduce:
        figures.update(reproduce_figures())
    figures.update(rerun_overhead(min(repeat, 5)))
    figures.update(hydraulics_timing(repeat, mujoco=mujoco))
    if mujoco:
        figures.update(contact_overhead(scenario, min(repeat, 3)))
        figures["sim_vs_mujoco_ratio"] = round(
            figures["sim_realtime_factor"] / figures["mujoco_realtime_factor"], 1)
        figures.update(mujoco_batch_throughput(runs=4 * (os.cpu_count() or 1)))
    figures.update(closed_loop_figures(mujoco=mujoco))
    return figures


def bus_figures(duration: float = 5.0) -> dict[str, Any]:
    """The CAN loop (``quadcrawler sil``: ECU emulator + controller node, virtual bus).

    Targets (issue 16): ``bus_deadline_misses`` 0 on an idle core and
    ``bus_latency_p99_ms`` (feedback frame in -> command frame out) at most 5.
    """
    from ..hardware.sil import run_fake_sil

    m = run_fake_sil(duration, None).metrics()
    out = {f"bus_{k}": (round(v, 4) if isinstance(v, float) else v) for k, v in m.items()
           if k in ("rate_hz", "deadline_misses", "latency_median_ms", "latency_p99_ms",
                    "latency_max_ms", "checksum_errors")}
    out["bus_ecu_deadline_misses"] = m["ecu"]["deadline_misses"]
    out["bus_targets_met"] = bool(m["deadline_misses"] == 0 and m["ecu"]["deadline_misses"] == 0
                                  and (m["latency_p99_ms"] or 1e9) <= 5.0)
    return out


def contact_overhead(scenario: Any, repeat: int = 3) -> dict[str, Any]:
    """The plant with the shear-law track contact against frictionless MuJoCo contacts.

    Runs :func:`~quadcrawler.engines.mujoco.run.plant_realtime_factor` on ``scenario``
    alternately with the default settings (shear law) and with
    ``contact_model="frictionless"`` (condim-1 MuJoCo contacts on the track
    boxes, no tangential force), ``repeat`` times each, in this process.

    Returns
    -------
    dict
        ``mujoco_realtime_factor`` (shear law, median),
        ``mujoco_frictionless_realtime_factor`` and their ratio
        ``mujoco_contact_overhead_ratio`` (>= 1: the shear law is the faster).
    """
    from ..engines.mujoco.run import plant_realtime_factor
    from ..engines.mujoco.settings import PlantSettings

    bare = PlantSettings(contact_model="frictionless")
    shear, base = [], []
    for _ in range(repeat):
        shear.append(plant_realtime_factor(scenario))
        base.append(plant_realtime_factor(scenario, settings=bare))
    s, b = statistics.median(shear), statistics.median(base)
    return {"mujoco_realtime_factor": round(s, 1),
            "mujoco_frictionless_realtime_factor": round(b, 1),
            "mujoco_contact_overhead_ratio": round(s / b, 3)}


def closed_loop_figures(duration: float | None = None, *, mujoco: bool = True,
                        profile_s: float = 10.0) -> dict[str, Any]:
    """The closed loop's speed (issue 26): the ``course`` on each engine, controlled only
    and with the passive twin ``control`` runs beside it, the controller node's cycle on
    the bus, and the share of a course's wall time spent in the interpreter.

    Parameters
    ----------
    duration : float, s, optional
        Simulated time of each course run (default the scenario's, 85 s).
    mujoco : bool
        Also the MuJoCo plant's figures.
    profile_s : float, s
        Simulated time of the profiled MuJoCo (or kinematic) course run.

    Returns
    -------
    dict
        ``kinematic_course_realtime_factor`` and ``mujoco_course_realtime_factor``
        (controlled run only: simulated over wall seconds of
        :func:`~quadcrawler.control.closed_loop.run_closed_loop`'s loop),
        ``*_course_with_passive_realtime_factor`` (both runs, as ``control`` makes
        them), ``node_cycle_median_us`` / ``_p99_us`` / ``_max_after_start_us``
        (:func:`~quadcrawler.hardware.sil.node_cycle_summary` of a lockstep ``sil``
        course on the kinematic engine) and ``closed_loop_python_share``: of a profiled
        course run's time, the share outside the compiled kernels (functions of the
        files numba compiles, :data:`quadcrawler._jit_cache.KERNEL_SOURCES`) and
        MuJoCo's own calls (a profile inflates Python's share: an upper bound).
    """
    import cProfile
    import pstats

    from .._jit_cache import KERNEL_SOURCES
    from ..control.closed_loop import run_closed_loop
    from ..hardware.sil import run_engine_sil

    sc = load_scenario("course")
    T = sc.duration if duration is None else float(duration)
    out: dict[str, Any] = {"closed_loop_scenario": f"course, {T:g} s"}
    engines = ("kinematic", "mujoco") if mujoco else ("kinematic",)
    for name in engines:
        run_closed_loop(sc, name, duration=1.0)  # compile and load before the clock runs
        ctl = run_closed_loop(sc, name, duration=T)
        pas = run_closed_loop(sc, name, duration=T, passive=True)
        out[f"{name}_course_realtime_factor"] = round(T / ctl.wall_time_s, 2)
        out[f"{name}_course_with_passive_realtime_factor"] = round(
            T / (ctl.wall_time_s + pas.wall_time_s), 2)
    node = run_engine_sil(sc, "kinematic", duration=min(T, 10.0)).metrics
    out.update({k: node[k] for k in ("node_cycle_median_us", "node_cycle_p99_us",
                                     "node_cycle_max_after_start_us")})
    prof = cProfile.Profile()
    prof.enable()
    run_closed_loop(sc, engines[-1], duration=profile_s)
    prof.disable()
    stats = pstats.Stats(prof).stats  # {(file, line, name): (cc, nc, tottime, cumtime, ...)}
    kernel_files = tuple(str(Path(__file__).resolve().parent.parent / rel)
                         for rel in KERNEL_SOURCES)
    total = compiled = 0.0
    for (file, _line, func), row in stats.items():
        total += row[2]
        if file in kernel_files or "mujoco._functions" in func or "mj_step" in func:
            compiled += row[2]
    out["closed_loop_python_share"] = round(1.0 - compiled / total, 3) if total else None
    out["closed_loop_python_share_engine"] = engines[-1]
    return out


RATIO_KEYS = (
    "forward_speedup_vs_reference", "forward_speedup_vs_pinocchio", "sim_vs_mujoco_ratio",
    "cold_over_warm", "cold_jit_over_warm", "first_run_over_warm", "warm_over_plot_floor",
    "warm_no_plots_over_plot_floor",
    "import_over_floor_s", "rerun_overhead_ratio", "hydraulics_overhead_ratio",
    "mujoco_contact_overhead_ratio",
)
"""Keys measured side by side in one run: listed first by :func:`figures_markdown`."""


def two_process_figures(engine: str = "mujoco", duration: float = 85.0, *,
                        hog: bool = False, realtime: bool = False,
                        scenario: str = "course") -> dict[str, Any]:
    """The machine and the controller as two processes over ``udp_multicast`` (issue 27):
    ``quadcrawler controller`` started first, then ``quadcrawler machine``, on a fresh
    group and port, for ``duration`` s of course; with ``hog`` a CPU-bound process runs
    beside them the whole time (one core's worth of a busy loop, pinned to the first core:
    "a job on the other core"); with ``realtime`` both run as on real-time cores: the
    controller ``--cpu`` the last core, ``--realtime-priority 50``, the machine the first
    core at priority 40, above the job (SCHED_FIFO, where the OS allows it; each warns
    where it does not).

    Returns
    -------
    dict
        ``two_process_*``: the scenario, engine and load; the machine's truth-scored
        ``roll_rms_deg`` / ``roll_max_deg`` / ``pitch_rms_deg`` / ``pitch_max_deg`` and
        ``attitude_targets_met``; the controller's ``cycles``, ``deadline_misses`` (latency
        over half a period), ``late_share`` (their share of the cycles), ``late_over_period``
        (latency over one period), ``cycles_without_feedback``, the node's own work per
        cycle (``cycle_p99_ms``, ``cycle_max_ms``: feedback taken to commands sent), the
        latency from the bus log (``bus_latency_p99_ms``), the machine loop's deadline
        misses, and whether the controller's log replays identically.
    """
    import json
    import random
    import tempfile

    exe = [sys.executable, "-m", "quadcrawler"]
    group = f"239.74.{random.randrange(1, 250)}.{random.randrange(1, 250)}"
    env = _user_env(CAN_CONFIG=json.dumps({"port": random.randrange(40000, 60000)}))
    bus = ["--bus", "udp_multicast", "--channel", group, "--duration", f"{duration:g}",
           "--wait", "180"]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        hog_proc = (subprocess.Popen([sys.executable, "-c", "import os\n"
                                      "os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})"
                                      "\nwhile True: pass"]) if hog else None)
        cores = sorted(os.sched_getaffinity(0))
        rt = (["--cpu", str(cores[-1]), "--realtime-priority", "50"] if realtime else [])
        rt_machine = (["--cpu", str(cores[0]), "--realtime-priority", "40"] if realtime
                      else [])
        try:
            ctl = subprocess.Popen([*exe, "controller", "--scenario", scenario, *bus, *rt,
                                    "--out", str(out / "ctl")], env=env,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            time.sleep(1.0)
            subprocess.run([*exe, "machine", scenario, "--engine", engine, *bus, *rt_machine,
                            "--out", str(out / "machine")], env=env, check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            ctl.wait(timeout=300)
        finally:
            if hog_proc is not None:
                hog_proc.kill()
                hog_proc.wait()
        c = json.loads((out / "ctl" / "metrics.json").read_text())
        m = json.loads((out / "machine" / "metrics.json").read_text())
        replay = subprocess.run([*exe, "replay", str(out / "ctl" / "bus.blf"), "--out",
                                 str(out / "rp")], env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        identical = (replay.returncode == 0
                     and json.loads((out / "rp" / "metrics.json").read_text())[
                         "commands_identical"])
        late = _log_latencies(out / "ctl" / "bus.blf")
    cycles = int(c["cycles"])
    k = "two_process_"
    return {
        k + "scenario": f"{scenario}, {duration:g} s, {engine}",
        k + "cpu_hog": hog, k + "realtime": realtime,
        k + "roll_rms_deg": _r(m["roll_rms_deg"]), k + "roll_max_deg": _r(m["roll_max_deg"]),
        k + "pitch_rms_deg": _r(m["pitch_rms_deg"]),
        k + "pitch_max_deg": _r(m["pitch_max_deg"]),
        k + "attitude_targets_met": m["attitude_targets_met"],
        k + "cycles": cycles, k + "deadline_misses": c["deadline_misses"],
        k + "late_share": round(c["deadline_misses"] / max(cycles, 1), 5),
        k + "late_over_period": sum(x > 0.01 for x in late),
        k + "cycles_without_feedback": c["cycles_without_feedback"],
        k + "cycle_p99_ms": _r(c["pickup_to_send_p99_ms"]),
        k + "cycle_max_ms": _r(c["pickup_to_send_max_ms"]),
        k + "latency_p99_ms": _r(c["latency_p99_ms"]),
        k + "bus_latency_p99_ms": _r(c["bus_latency_p99_ms"]),
        k + "machine_deadline_misses": m["loop"]["deadline_misses"],
        k + "commands_identical": bool(identical),
    }


def _r(x: Any, nd: int = 3) -> Any:
    return None if x is None else round(float(x), nd)


def _log_latencies(log: Path) -> list[float]:
    """Each answered cycle's latency (s) in a controller's log, from its bus timestamps
    (:func:`~quadcrawler.hardware.node.command_latencies`)."""
    from ..hardware.codec import FrameCodec
    from ..hardware.node import command_latencies
    from ..hardware.replay import read_log

    ids = FrameCodec().frame_ids
    return command_latencies(read_log(log), ids["ECU_STATUS"],
                             {ids["VALVE_CMD"], ids["DRIVE_CMD"]})[0]


TARGETS = (
    # (key, ">=" or "<=", target, what)
    ("mujoco_course_realtime_factor", ">=", 15.0, "MuJoCo course, controlled run (issue 26)"),
    ("kinematic_course_realtime_factor", ">=", 60.0,
     "kinematic course, controlled run (issue 26)"),
    ("estimator_step_us_median", "<=", 50.0, "estimator step, median, us (issue 26)"),
    ("estimator_step_us_p99", "<=", 100.0, "estimator step, p99, us (issue 26)"),
    ("node_cycle_p99_us", "<=", 300.0, "bus node's cycle, p99, us (issue 26)"),
    ("node_cycle_max_after_start_us", "<=", 1000.0,
     "bus node's cycle, max after start-up, us (issue 26)"),
    ("two_process_cycle_p99_ms", "<=", 2.0, "two processes: controller cycle p99, ms (issue 27)"),
    ("two_process_cycle_max_ms", "<=", 5.0, "two processes: controller cycle max, ms (issue 27)"),
    ("two_process_roll_rms_deg", "<=", 0.5, "two processes: roll RMS, deg (issue 27)"),
    ("two_process_pitch_rms_deg", "<=", 0.5, "two processes: pitch RMS, deg (issue 27)"),
    ("two_process_roll_max_deg", "<=", 2.0, "two processes: roll max, deg (issue 27)"),
    ("two_process_pitch_max_deg", "<=", 2.0, "two processes: pitch max, deg (issue 27)"),
    ("two_process_deadline_misses", "<=", 0, "two processes: deadline misses (issue 27)"),
    ("two_process_hog_late_share", "<=", 0.001,
     "two processes + a CPU-bound job: share of cycles late (issue 27)"),
    ("two_process_hog_late_over_period", "<=", 0,
     "two processes + a CPU-bound job: cycles later than one period (issue 27)"),
    ("two_process_rt_cycle_p99_ms", "<=", 2.0,
     "two processes, real-time core: controller cycle p99, ms (issue 27)"),
    ("two_process_rt_cycle_max_ms", "<=", 5.0,
     "two processes, real-time core: controller cycle max, ms (issue 27)"),
    ("two_process_rt_deadline_misses", "<=", 0,
     "two processes, real-time core: deadline misses (issue 27)"),
    ("two_process_rt_hog_late_share", "<=", 0.001,
     "two processes, real-time core + a CPU-bound job: share of cycles late (issue 27)"),
    ("two_process_rt_hog_late_over_period", "<=", 0,
     "two processes, real-time core + a CPU-bound job: cycles later than a period (issue 27)"),
)
"""The issues' speed targets the figures are held to by :func:`targets_markdown`."""


def two_process_benchmarks(duration: float = 85.0) -> dict[str, Any]:
    """``quadcrawler bench --only two-process``: the CPU, then :func:`two_process_figures`
    on the MuJoCo course, the controller as a plain process (``two_process_*``) and on a
    real-time core (``two_process_rt_*``), each idle and with a CPU-bound job on the other
    core (``*_hog_*``)."""
    figures: dict[str, Any] = {"cpu": _cpu_name(), "cores": os.cpu_count(),
                               "versions": _versions()}
    for realtime, tag in ((False, "two_process_"), (True, "two_process_rt_")):
        for hog, sub in ((False, ""), (True, "hog_")):
            run = two_process_figures(duration=duration, hog=hog, realtime=realtime)
            figures.update({k.replace("two_process_", tag + sub): v for k, v in run.items()})
    return figures


def closed_loop_benchmarks() -> dict[str, Any]:
    """``quadcrawler bench --only closed-loop``: the CPU, :func:`estimator_timing` and
    :func:`closed_loop_figures` (both engines), without the rest of
    :func:`run_benchmarks`."""
    figures: dict[str, Any] = {"cpu": _cpu_name(), "cores": os.cpu_count(),
                               "versions": _versions()}
    figures.update(estimator_timing())
    figures.update(closed_loop_figures())
    return figures


def targets_markdown(figures: dict[str, Any]) -> str:
    """The figures against :data:`TARGETS` as a Markdown table (empty when the figures
    hold none of the keys): key, what, target, measured, met."""
    rows = []
    for key, op, target, what in TARGETS:
        if key not in figures:
            continue
        v = figures[key]
        met = "-" if v is None else (
            "yes" if (v >= target if op == ">=" else v <= target) else "**no**")
        rows.append(f"| `{key}` | {what} | {op} {target:g} | {v} | {met} |")
    if not rows:
        return ""
    return "\n".join(["| key | what | target | measured | met |", "|---|---|---|---|---|",
                      *rows]) + "\n"


def figures_markdown(figures: dict[str, Any]) -> str:
    """The figures of :func:`run_benchmarks` as a Markdown table, ratios first.

    What ``quadcrawler bench --markdown`` prints and docs/performance.md quotes,
    so the docs are regenerated from a run, not typed in.
    """
    def cell(v: Any) -> str:
        return "null" if v is None else str(v)

    skip = {"cpu", "cores", "versions"}
    rows = [k for k in RATIO_KEYS if k in figures]
    rows += [k for k in figures if k not in rows and k not in skip]
    versions = ", ".join(f"{k} {v}" for k, v in figures.get("versions", {}).items())
    out = [f"CPU: {figures.get('cpu')} ({figures.get('cores')} cores); {versions}", "",
           "| key | value |", "|---|---|"]
    out += [f"| `{k}` | {cell(figures[k])} |" for k in rows]
    targets = targets_markdown(figures)
    if targets:
        out += ["", "Against the targets:", "", targets.rstrip("\n")]
    return "\n".join(out) + "\n"
