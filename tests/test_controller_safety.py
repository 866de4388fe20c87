"""The controller on sensors: nothing non-finite reaches a valve, the safe state, a bounded step.

* a hypothesis property over sensor frames (NaN, inf, huge, stale, out of range,
  jumps) fed through the guards, the estimator and the controller: every
  command is finite and within its bounds (10 000 examples, in four seeded shards);
* the latched safe state: consecutive rejects, QP failures, release by reset;
* the steady-state step allocates nothing on the Python heap (tracemalloc);
* the yaw-rate task turns the machine (kinematic engine, skid steer).
"""

from __future__ import annotations

import math
import pickle
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from quadcrawler.contact import initial_state
from quadcrawler.control import Controller, ControllerSettings, Reference
from quadcrawler.control.estimator import Estimator, EstimatorSettings, estimate_from
from quadcrawler.scenario import load_scenario
from quadcrawler.sensors import SensorFrame

SC = load_scenario("course")
M = SC.machine
ST0 = initial_state(SC)
G = 9.80665

BAD = np.array([math.nan, math.inf, -math.inf, 1e300, -1e300, 1e9, -1e9])
"""What a broken sensor may send, besides plausible values out of range."""

GOOD = {"gyro": np.zeros(3), "accel": np.array([0.0, 0.0, G]), "alpha": ST0.alpha,
        "stroke": np.full(4, 0.2), "beta": np.zeros(4), "pressure": np.full((4, 2), 5e6),
        "drive": np.zeros(4)}

# per channel: how it is spoiled and how far off, three bytes of one byte string a frame
# (hypothesis' drawing was over half of each example's time as an integer and a float a
# channel; one draw a frame for all seven channels is a third of that), read as an
# integer that encodes the mode (0 good, 1 one entry bad, 2 all bad, 3 offset), which
# entry (0-7), which bad value and, above those, the offset (one of _N_STEP + 1 steps
# over [-1e3, 1e3], both ends included). A stale timestamp (dt) is per frame; the six
# validity flags are the bits of one integer.
_N_HOW = 4 * 8 * BAD.size
_N_STEP = (2 ** 24 - 1) // _N_HOW
_frame_parts = st.tuples(
    st.one_of(st.just(0.005), st.floats(-1.0, 1.0), st.sampled_from(list(BAD))),
    st.binary(min_size=3 * len(GOOD), max_size=3 * len(GOOD)),
    st.integers(0, 2 ** 6 - 1),
).map(lambda t: {"dt": t[0], **{name: int.from_bytes(t[1][3 * j:3 * j + 3], "little")
                                for j, name in enumerate(GOOD)},
                 "valid": tuple(bool(t[2] >> i & 1) for i in range(6))})


def _spoil(good: np.ndarray, how: int) -> np.ndarray:
    code, step = how % _N_HOW, how // _N_HOW
    mode, k, b = code // (8 * BAD.size), code // BAD.size % 8, code % BAD.size
    off = -1e3 + 2e3 * step / _N_STEP
    x = np.array(good, dtype=float)
    if mode == 1:
        x.flat[k % x.size] = BAD[b]
    elif mode == 2:
        x[...] = BAD[b]
    elif mode == 3:
        x = x + off
    return x


def _frames(n: int) -> st.SearchStrategy[list[dict]]:
    return st.lists(_frame_parts, min_size=n, max_size=n)


CTRL = Controller(M)
EST0 = Estimator(M, EstimatorSettings())
for _k in range(81):  # a good start: the estimator levelled and ready
    EST0_LAST = EST0.step(SensorFrame(0.005 * (_k + 1), np.zeros(3), np.array([0.0, 0.0, G]),
                                      ST0.alpha, np.full(4, 0.2), np.zeros(4),
                                      np.full((4, 2), 5e6)), 0.005 * (_k + 1))
"""The estimator after 81 good frames, and its last estimate (each example starts from
copies of both: the good frames are the same in every example, so they run once)."""
EST0_PICKLED = pickle.dumps((EST0, EST0_LAST))
"""Both pickled: each example unpickles its copies (half the time of ``copy.deepcopy``)."""


def _bounded(cmd) -> None:
    assert np.all(np.isfinite(cmd.alpha_rate)) and np.all(np.isfinite(cmd.sprocket_rate))
    assert np.all(np.isfinite(cmd.twist_b))
    assert np.all(cmd.alpha_rate >= cmd.lower - 1e-9) and np.all(cmd.alpha_rate <= cmd.upper
                                                                  + 1e-9)
    # the tracks never asked for more than the machine's top speed
    assert np.all(np.abs(cmd.sprocket_rate * M.sprocket_radii) <= 2.0)


N_SHARDS = 4
"""The 10 000 examples run as four seeded streams of 2 500 (four tests, so that
pytest-xdist spreads them over the workers; seeds fixed, so every run draws the same)."""


def _check_frames(parts, speed, yaw):
    # a good start (the estimator levelled and ready), then four arbitrary frames
    CTRL.reset()
    EST, est = pickle.loads(EST0_PICKLED)
    t = EST.t
    assert est.status == "ok"
    ref = Reference(height=1.0, forward_speed=speed, yaw_rate=yaw)
    cmd = CTRL.step(est, ref)
    _bounded(cmd)
    for p in parts:
        t += 0.005
        ts = t - p["dt"] if math.isfinite(p["dt"]) else p["dt"]
        v = {name: _spoil(good, p[name]) for name, good in GOOD.items()}
        frame = SensorFrame(ts, v["gyro"], v["accel"], v["alpha"], v["stroke"], v["beta"],
                            v["pressure"], p["valid"], v["drive"])
        est = EST.step(frame, t)
        cmd = CTRL.step(est, ref)
        _bounded(cmd)


def _shard(k: int):
    """Shard ``k`` of the property: its seed, its share of the examples."""
    def decorate(test):
        return pytest.mark.slow(seed(17_000 + k)(settings(
            max_examples=10_000 // N_SHARDS, deadline=None, database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])(
            given(_frames(4), st.floats(-0.5, 0.5), st.floats(-0.3, 0.3))(test))))
    return decorate


@_shard(0)
def test_no_non_finite_or_unbounded_command_whatever_the_sensors_say_0(parts, speed, yaw):
    _check_frames(parts, speed, yaw)


@_shard(1)
def test_no_non_finite_or_unbounded_command_whatever_the_sensors_say_1(parts, speed, yaw):
    _check_frames(parts, speed, yaw)


@_shard(2)
def test_no_non_finite_or_unbounded_command_whatever_the_sensors_say_2(parts, speed, yaw):
    _check_frames(parts, speed, yaw)


@_shard(3)
def test_no_non_finite_or_unbounded_command_whatever_the_sensors_say_3(parts, speed, yaw):
    _check_frames(parts, speed, yaw)


def test_consecutive_rejects_latch_the_safe_state_until_reset():
    s = ControllerSettings(max_rejects=5, safe_decel=0.5)
    ctrl = Controller(M, s)
    ref = Reference(height=1.0, forward_speed=0.3)
    est = estimate_from(0.0, 0.0, 0.0, 1.0, ST0.alpha)
    for k in range(300):  # up to speed
        cmd = ctrl.step(estimate_from(0.01 * k, 0.0, 0.0, 1.0, ST0.alpha), ref)
    assert cmd.status == "ok"
    assert np.all(cmd.sprocket_rate * M.sprocket_radii > 0.29)
    est = estimate_from(3.0, 0.0, 0.0, 1.0, ST0.alpha, consecutive_rejects=(4, 0, 0, 0, 0))
    cmd = ctrl.step(est, ref)
    assert cmd.status == "ok"  # four rejects: not yet
    v0 = cmd.sprocket_rate * M.sprocket_radii
    est = estimate_from(3.01, 0.0, 0.0, 1.0, ST0.alpha, consecutive_rejects=(5, 0, 0, 0, 0))
    cmd = ctrl.step(est, ref)
    assert cmd.status == "safe_state"
    assert [(e.t, e.reason) for e in ctrl.safe_events] == [(3.01, "sensor_rejects")]
    speeds = [float(np.max(cmd.sprocket_rate * M.sprocket_radii))]
    for k in range(100):  # latched although the sensors are good again
        cmd = ctrl.step(estimate_from(3.02 + 0.01 * k, 0.0, 0.0, 1.0, ST0.alpha), ref)
        assert cmd.status == "safe_state"
        assert np.all(cmd.alpha_rate == 0.0)  # valves closed
        speeds.append(float(np.max(cmd.sprocket_rate * M.sprocket_radii)))
    # the tracks ramp down at the stated deceleration, then stand
    dv = np.diff(np.r_[np.max(v0), speeds])
    assert np.all(dv <= 1e-12) and np.min(dv) == pytest.approx(-0.5 * 0.01, rel=1e-9)
    assert speeds[-1] == 0.0 and speeds[int(0.3 / 0.005) - 2] > 0.0  # 0.3 m/s at 0.5 m/s^2
    ctrl.reset()
    assert ctrl.step(estimate_from(5.0, 0.0, 0.0, 1.0, ST0.alpha), ref).status == "ok"
    assert ctrl.safe_events == []


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_non_finite_estimate_latches_and_sends_zero(bad):
    ctrl = Controller(M)
    ref = Reference(height=1.0, forward_speed=0.3)
    for k in range(50):
        ctrl.step(estimate_from(0.01 * k, 0.0, 0.0, 1.0, ST0.alpha), ref)
    cmd = ctrl.step(estimate_from(0.5, bad, 0.0, 1.0, ST0.alpha), ref)
    assert cmd.status == "safe_state" and ctrl.safe_events[0].reason == "non_finite_estimate"
    assert np.all(cmd.alpha_rate == 0.0) and np.all(np.isfinite(cmd.sprocket_rate))


def test_two_qp_failures_in_a_row_latch():
    ctrl = Controller(M)
    ref = Reference(height=1.0)
    est = estimate_from(0.0, 0.0, 0.0, 1.0, ST0.alpha)
    calls = []

    def fail():
        calls.append(1)
        return None

    ctrl.step(est, ref)
    ctrl._solve = fail  # a solver that finds nothing (as an infeasible or capped solve)
    assert ctrl.step(est, ref).status == "failed"
    assert ctrl.step(est, ref).status == "safe_state"
    assert ctrl.safe_events[0].reason == "qp_failed"
    assert len(calls) == 4  # each step tries with, then without, the slew bound


def test_daqp_iteration_cap_is_passed_and_reported():
    ctrl = Controller(M, ControllerSettings(qp_iter_limit=1))
    ref = Reference(height=1.1, forward_speed=0.3, roll=0.1)
    statuses = {ctrl.step(estimate_from(0.01 * k, 0.05, 0.0, 1.0, ST0.alpha), ref).status
                for k in range(20)}
    # one iteration cannot solve these QPs: capped solves are failures, then the latch
    assert "safe_state" in statuses and ctrl.safe_events[0].reason == "qp_failed"
    ok = Controller(M)
    cmd = ok.step(estimate_from(0.0, 0.05, 0.0, 1.0, ST0.alpha), ref)
    assert cmd.status == "ok" and 1 <= cmd.qp_iterations <= ok.settings.qp_iter_limit


def test_steady_state_step_allocates_nothing():
    ctrl = Controller(M)
    ref = Reference(height=1.0, forward_speed=0.3, yaw_rate=0.05)
    rng = np.random.default_rng(3)
    ests = [estimate_from(0.01 * k, rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02),
                          rng.uniform(0.95, 1.05), ST0.alpha + rng.uniform(-0.1, 0.1, 4),
                          crawler_load=rng.uniform(1e4, 4e4, 4),
                          pressure=rng.uniform(1e6, 1e7, (4, 2))) for k in range(200)]
    for e in ests[:50]:  # warm-up
        ctrl.step(e, ref)
    tracemalloc.start()
    try:
        for e in ests[50:80]:  # the tracer's own first-use allocations
            ctrl.step(e, ref)
        worst = 0
        for k, e in enumerate(ests[80:]):
            if k == 20:
                base, _ = tracemalloc.get_traced_memory()
            before, _ = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()
            cmd = ctrl.step(e, ref)
            _, peak = tracemalloc.get_traced_memory()
            worst = max(worst, peak - before)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert cmd.status == "ok"
    assert after - base <= 0  # nothing kept step after step (100 steps)
    # what a step holds at its peak: numba boxing the compiled build's 43 arguments
    # (3.1-3.5 kB, measured) or DAQP's returned solution, multipliers and info dict, all
    # freed within the step; the QP's own arrays are allocated once
    assert worst < STEP_PEAK_BYTES, worst


STEP_PEAK_BYTES = 5000
"""Bound on the Python-heap peak of one steady-state step, bytes (see the test)."""


def test_yaw_rate_task_turns_the_machine_on_the_kinematic_engine():
    import dataclasses

    from quadcrawler.control import run_closed_loop
    from quadcrawler.control.metrics import true_yaw_rate

    sc = load_scenario("drive")
    inp = sc.inputs
    if inp.sprocket != "coordinated":
        pytest.skip("drive is not a coordinated scenario")
    k = inp.time.size
    yaw = np.radians(np.where(inp.time >= 2.0, 1.5, 0.0))
    sc = dataclasses.replace(sc, inputs=dataclasses.replace(inp, yaw_rate=yaw))
    run = run_closed_loop(sc, "kinematic", duration=min(sc.duration, 8.0))
    w = true_yaw_rate(run)
    late = run.trajectory.t > 4.5
    assert k >= 2 and run.safe_events == ()
    # skid steer slips: the integral of the yaw loop finds the extra turn the tracks need
    assert np.degrees(np.mean(w[late])) == pytest.approx(1.5, abs=0.15)
    # and the tracks turn differentially: the right side faster when turning left
    br = run.trajectory.sprocket_rate[late]
    left = sc.machine.sides > 0
    assert np.mean(br[:, ~left]) > np.mean(br[:, left]) + 0.3


# ------------------------------------------------------------- the interlock on the axles


def _side_slope_estimate(slope_deg: float, roll_deg: float) -> tuple:
    """An estimate of the default machine at alpha = 60 deg on a side slope falling to
    the right by ``slope_deg``, the platform rolled ``roll_deg`` (right side down), and
    its margins by hand: the sprocket centres at y = +-1.0 m, 0.3 m above the patches
    (+-1.2 m at the patches' outer edges), the CoG h above the ground."""
    from quadcrawler import load_machine

    m = load_machine("default")
    th = math.radians(slope_deg)
    n = np.array([0.0, -math.sin(th), math.cos(th)])
    alpha = np.radians([60.0] * 4)
    height = 0.4 + 1.2 * math.sin(math.radians(60.0)) + 0.3  # {B} above the ground, normal
    est = estimate_from(0.0, math.radians(roll_deg), 0.0, height, alpha,
                        support_normal_h=n)
    return m, est


def _margin_by_hand(m, slope_deg: float, support: str) -> float:
    """Downhill static margin with the platform parallel to the slope: in the slope's
    frame the CoG is at (y, z) = (0, h_g) above the ground, the downhill support edge at
    y = -w, z = z_e (patch: w = 1.2, z_e = 0; axle: w = 1.0, z_e = r = 0.3); seen along
    gravity the margin is (w cos th - (h_g - z_e) sin th)."""
    from quadcrawler.stability import mass_model
    from quadcrawler.state import State

    th = math.radians(slope_deg)
    cog_b = mass_model(m, State.from_rpy(m, np.radians([60.0] * 4))).cog_b
    h_g = 0.4 + 1.2 * math.sin(math.radians(60.0)) + 0.3 + cog_b[2]
    w, z_e = (1.2, 0.0) if support == "patch" else (1.0, 0.3)
    return w * math.cos(th) - (h_g - z_e) * math.sin(th)


def _one_step(m, est, support: str, threshold: float | None = None):
    import dataclasses

    if threshold is not None:
        m = dataclasses.replace(m, margin_threshold=threshold)
    ctrl = Controller(m, ControllerSettings(support=support))
    cmd = ctrl.step(est, Reference(height=1.74, forward_speed=0.3)).copy()
    return cmd, ctrl.events


def test_interlock_acts_on_the_axle_margin_where_the_patch_margin_still_passes():
    # 25 deg side slope, platform parallel to it, threshold 0.5 m: the patch margin
    # (0.511 m by hand) passes, the axle margin (0.456 m) does not; the crawlers are
    # 8.7 deg from rolling over (outside the 5 deg band), so the margin alone acts
    m, est = _side_slope_estimate(25.0, 25.0)
    patch, ev_p = _one_step(m, est, "patch", 0.5)
    axle, ev_a = _one_step(m, est, "axle", 0.5)
    assert patch.static_margin == pytest.approx(_margin_by_hand(m, 25.0, "patch"), abs=2e-3)
    assert axle.static_margin == pytest.approx(_margin_by_hand(m, 25.0, "axle"), abs=2e-3)
    assert patch.static_margin > 0.5 > axle.static_margin
    assert not patch.interlock and ev_p == []
    assert axle.interlock and axle.forward_speed_ref < 0.3
    assert [(e.action, e.cause) for e in ev_a] == [("stop_and_level", "static_margin")]
    # the crawlers' roll-over margin by hand: atan(W / 2r) - slope
    assert math.degrees(axle.roll_over_margin) == pytest.approx(
        math.degrees(math.atan(0.2 / 0.3)) - 25.0, abs=1e-9)


def test_interlock_on_the_shipped_threshold_before_the_crawlers_roll():
    # 31.6 deg, the shipped 0.3 m threshold: the patch margin (0.307 m) passes, the
    # axle margin (0.294 m) and the crawlers 2.1 deg from rolling over (33.7 deg) act
    m, est = _side_slope_estimate(31.6, 31.6)
    patch, _ev_p = _one_step(m, est, "patch")
    axle, ev_a = _one_step(m, est, "axle")
    assert patch.static_margin == pytest.approx(_margin_by_hand(m, 31.6, "patch"), abs=2e-3)
    assert axle.static_margin == pytest.approx(_margin_by_hand(m, 31.6, "axle"), abs=2e-3)
    assert patch.static_margin > m.margin_threshold > axle.static_margin
    assert not patch.interlock and axle.interlock
    assert ev_a[0].cause == "static_margin+crawler_roll_over"


def test_interlock_acts_on_the_crawlers_roll_over_with_a_level_platform():
    # 30 deg side slope, platform levelled: the machine's margins stay near 1 m, but
    # the crawlers on their free hinges are 3.7 deg from rolling over their edges
    m, est = _side_slope_estimate(30.0, 0.0)
    patch, _ev_p = _one_step(m, est, "patch")
    axle, ev_a = _one_step(m, est, "axle")
    assert patch.static_margin > 0.9 and axle.static_margin > 0.9
    assert not patch.interlock
    assert axle.interlock and [e.cause for e in ev_a] == ["crawler_roll_over"]
    assert math.degrees(axle.roll_over_margin) == pytest.approx(33.690067525979785 - 30.0,
                                                                abs=1e-9)


def test_initialising_step_reports_no_margin():
    # a margin that was not computed is NaN, not 0 (a user reads 0 as "tipping")
    ctrl = Controller(M)
    est = estimate_from(0.0, 0.0, 0.0, 1.7, ST0.alpha, status="initialising")
    cmd = ctrl.step(est, Reference(height=1.7))
    assert cmd.status == "initialising"
    assert math.isnan(cmd.static_margin) and math.isnan(cmd.roll_over_margin)
    assert np.all(cmd.alpha_rate == 0.0)
