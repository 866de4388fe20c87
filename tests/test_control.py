"""The posture controller: levelling, QP bounds, stroke ends, noise, interlock, command."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from quadcrawler.app.cli import main
from quadcrawler.contact import initial_state
from quadcrawler.control import Controller, ControllerSettings
from quadcrawler.control.closed_loop import ControlConfig, control_config, run_closed_loop
from quadcrawler.control.course import course_heightmap
from quadcrawler.control.timing import controller_step_timing
from quadcrawler.errors import InputError
from quadcrawler.hydraulics.system import stroke_jacobian
from quadcrawler.scenario import load_scenario, scenario_from_dict
from quadcrawler.state import State

SETTLING_TIME_S = 3.0
"""The slope test's stated settling time: |roll|, |pitch| < 0.5 deg from then on."""


def _scenario(terrain: dict, duration: float, speed: float = 0.0, **initial) -> object:
    return scenario_from_dict({
        "machine": "default", "duration": duration, "dt": 0.01,
        "initial": {"alpha_deg": [60, 60, 60, 60], **initial},
        "terrain": terrain,
        "inputs": {"time": [0, 1, duration], "alpha_rate_deg_s": [[0] * 4] * 3,
                   "sprocket": "coordinated", "forward_speed": [0, speed, speed]},
    })


@pytest.fixture(scope="module")
def slope_run():
    sc = load_scenario("slope")  # 6 deg slope: the machine settles 6 deg nose up
    return sc, run_closed_loop(sc, "kinematic", duration=6.0)


def test_levels_a_machine_started_tilted_on_a_slope(slope_run):
    _, run = slope_run
    rpy = np.degrees(run.trajectory.rpy)
    assert abs(rpy[0, 1]) == pytest.approx(6.0, abs=0.05)  # started tilted
    after = run.trajectory.t >= SETTLING_TIME_S
    assert np.max(np.abs(rpy[after, :2])) < 0.5
    # level to what the sensors allow: the accelerometer's bias (0.5 mg, 0.03 deg of tilt)
    assert np.max(np.abs(rpy[-50:, :2])) < 0.1
    # and it drives uphill at the wanted speed meanwhile
    assert run.trajectory.twist_b[-1, 0] == pytest.approx(0.2, abs=0.02)


def test_command_never_violates_the_qp_bounds(slope_run):
    sc, run = slope_run
    hyd = sc.machine.hydraulics
    assert np.all(run.alpha_rate_cmd <= run.upper + 1e-12)
    assert np.all(run.alpha_rate_cmd >= run.lower - 1e-12)
    assert np.max(run.pump_excess) <= 1e-9 * hyd.pump_flow
    # the bounds themselves keep within each valve's flow and the slew limit
    from quadcrawler.hydraulics.system import flow_demand

    g = stroke_jacobian(hyd, run.trajectory.alpha)
    q = flow_demand(hyd, g * run.alpha_rate_cmd)
    assert np.all(np.abs(q) <= hyd.max_flow * (1 + 1e-9))
    s = ControllerSettings()
    steps = np.abs(np.diff(run.alpha_rate_cmd, axis=0))
    assert np.max(steps) <= s.max_alpha_accel * s.period * (1 + 1e-9)
    assert run.status_counts.get("failed", 0) == 0


@pytest.mark.slow
def test_a_step_does_not_drive_a_cylinder_past_its_stroke():
    sc = _scenario({"kind": "step", "x": 3.5, "height": 0.3, "ramp": 0.3}, 20.0, 0.3)
    run = run_closed_loop(sc, "kinematic")
    hyd = sc.machine.hydraulics
    full = hyd.length_max - hyd.length_min
    assert np.all(run.stroke >= 0.0) and np.all(run.stroke <= full)
    # the keep-out band is respected (the damper never drives into it)
    margin = ControllerSettings().stroke_margin
    assert np.all(run.stroke >= margin - 1e-6) and np.all(run.stroke <= full - margin + 1e-6)
    # it climbed the step, and the pitch stayed small
    assert run.trajectory.position_a[-1, 0] > 5.0
    assert np.max(np.abs(np.degrees(run.trajectory.rpy[:, 1]))) < 2.0


@pytest.mark.slow  # the other closed-loop tests stay fast
def test_sensor_noise_does_not_make_the_command_chatter():
    # the machine's sensors with three times their noise, bias and resolution figures
    sc = load_scenario("slope")
    st0 = initial_state(sc)
    cfg = ControlConfig(seed=11)
    # start from the settled, levelled pose of a first run
    base = run_closed_loop(sc, "kinematic", duration=4.0)
    last = base.trajectory
    start = State(last.position_a[-1], last.R_ab[-1], last.alpha[-1], outrigger=st0.outrigger)
    run = run_closed_loop(sc, "kinematic", cfg, duration=4.0, initial_state=start,
                          sensors=sc.machine.sensors.scaled(3.0))
    cmd = run.alpha_rate_cmd - run.alpha_rate_cmd.mean(axis=0)
    fs = cfg.settings.rate_hz
    spec = np.abs(np.fft.rfft(cmd, axis=0)) ** 2
    f = np.fft.rfftfreq(cmd.shape[0], 1.0 / fs)
    hyd = sc.machine.hydraulics
    above = f > hyd.valve_bandwidth_hz
    # what the command holds above the valve's bandwidth is small against the joint-rate
    # range the valves allow (2 %; the sensor-fed loop's command is small and smooth:
    # a fraction of its power near 0.2 there, 2 mrad/s RMS)
    hf = np.fft.irfft(np.fft.rfft(cmd, axis=0) * above[:, None], n=cmd.shape[0], axis=0)
    g = stroke_jacobian(hyd, run.trajectory.alpha[0])
    full = float(np.min(hyd.extend_speed / g))
    assert np.sqrt(np.mean(hf**2)) < 0.02 * full
    assert spec[above].sum() / max(spec.sum(), 1e-30) < 0.5  # most power within it
    hp = np.std(np.diff(run.alpha_rate_cmd, axis=0))
    assert hp < 0.02 * full
    # the attitude still holds within what such sensors allow (the estimator restarts)
    assert np.max(np.abs(np.degrees(run.trajectory.rpy[:, :2]))) < 0.75


def test_interlock_stops_levels_and_releases():
    # a 15 deg cross slope: the machine settles tilted 15 deg, static margin on the axle
    # support 1.0 cos 15 - 1.065 sin 15 = 0.69 m (the CoG 1.065 m above the axles),
    # below a 0.8 m threshold: the interlock holds the machine and levels it (levelled,
    # the axle margin is back at the 1.0 m half track); once it is 0.85 m it releases
    # and the machine drives off
    sc = _scenario({"kind": "slope", "grade_deg": 15.0, "heading_deg": 90.0}, 6.0, 0.3)
    sc = dataclasses.replace(sc, machine=dataclasses.replace(sc.machine, margin_threshold=0.8))
    run = run_closed_loop(sc, "kinematic")
    assert run.support == "axle"
    actions = [e.action for e in run.events]
    assert actions[:2] == ["stop_and_level", "release"]
    assert run.events[0].cause == "static_margin"
    t_on, t_off = run.events[0].t, run.events[1].t
    assert run.events[0].margin_m < 0.8 <= 0.85 <= run.events[1].margin_m
    # (the events carry the estimate's time, which may lie a rounding above the row's)
    half = 0.5 / ControllerSettings().rate_hz
    held = (run.trajectory.t >= t_on - half) & (run.trajectory.t < t_off - half)
    assert np.all(run.interlock[held])
    # stopped (the controller sees the ground only through its estimated plane)
    assert np.max(np.abs(run.trajectory.twist_b[held, 0])) < 0.02
    roll = np.degrees(run.trajectory.rpy[:, 0])
    assert abs(roll[0]) > 14.0 and abs(roll[run.trajectory.t >= t_off][0]) < 10.0  # levelling
    assert run.trajectory.twist_b[-1, 0] > 0.1  # released: driving again


def test_fast_rows_match_the_reference():
    from quadcrawler.control.reference_step import ReferenceController

    sc = load_scenario("course")
    ctrl = Controller(sc.machine)
    st0 = initial_state(sc)
    rng = np.random.default_rng(2)
    for _ in range(10):
        st = State(st0.position_a + [rng.uniform(0, 15), rng.uniform(-1, 1), 0],
                   st0.R_ab, st0.alpha + rng.uniform(-0.3, 0.3, 4), outrigger=st0.outrigger)
        np.testing.assert_allclose(ctrl.no_slip_rows(st, sc.terrain),
                                   ReferenceController(sc.machine).rows(st, sc.terrain)[0],
                                   atol=1e-12)


COURSE_ATOL_M = 1e-12
"""How far the shipped ``course.npy`` may lie from a regeneration on another machine, m.

The rough section goes through an FFT (pocketfft), whose summation order
depends on the CPU's SIMD width: a regeneration on another CPU differs in the
last bit (6.9e-18 m seen on 44 of 72 561 cells, AMD against Intel). float64
round-off of heights up to 1.7 m is 4e-16 m per operation; the FFT's error
bound grows with log2(N) ~ 13 and the peak normalisation adds a few ulps, so
1e-14 m bounds it. 1e-12 m leaves a factor 100 and is still 1000 times below
the contact settling tolerance (1e-9 m), so no run can tell the two apart.
"""


def test_course_heightmap_is_reproducible_and_shipped():
    from quadcrawler._files import resolve

    z, cell, origin = course_heightmap()
    shipped = np.load(resolve("course", "scenario").parent / "course.npy")
    assert shipped.shape == z.shape == (201, 361)  # x -6..30 m, y -10..10 m
    np.testing.assert_allclose(z, shipped, rtol=0.0, atol=COURSE_ATOL_M)
    assert cell == 0.1 and origin == (-6.0, -10.0)
    # the tolerance still tells another course from the shipped one
    other, _, _ = course_heightmap(seed=6)
    assert np.max(np.abs(other - shipped)) > 1e6 * COURSE_ATOL_M


def test_course_heightmap_is_bit_identical_on_the_same_machine():
    """Same process, same machine, same numpy: the generator is deterministic."""
    a, _, _ = course_heightmap()
    b, _, _ = course_heightmap()
    np.testing.assert_array_equal(a, b)


@pytest.mark.mujoco
def test_mujoco_plant_steps_through_the_cylinders():
    pytest.importorskip("mujoco")
    from quadcrawler.engines.mujoco.closed_loop import ClosedLoopPlant

    sc = load_scenario("slope")
    plant = ClosedLoopPlant(sc)
    r0 = plant.reset()
    hyd = sc.machine.hydraulics
    # a huge extend command on the rear legs: the cylinders deliver at most max_flow
    cmd = np.array([-0.1, -0.1, 5.0, 5.0])
    for _ in range(30):
        r = plant.step(cmd, np.zeros(4), 0.01)
    assert np.all(np.abs(r.flow) <= hyd.max_flow + 1e-12)
    assert np.sum(np.abs(r.flow)) <= hyd.pump_flow * (1 + 1e-9)
    assert r.state.alpha[2] > r0.state.alpha[2] + 0.01
    assert np.all(r.stroke >= 0.0) and np.all(r.stroke <= hyd.length_max - hyd.length_min)


@pytest.mark.mujoco
def test_mujoco_closed_loop_levels_on_the_slope():
    pytest.importorskip("mujoco")
    sc = load_scenario("slope")
    run = run_closed_loop(sc, "mujoco", duration=4.0)
    rpy = np.degrees(run.trajectory.rpy)
    assert abs(rpy[0, 1]) > 5.0
    assert np.max(np.abs(rpy[run.trajectory.t >= SETTLING_TIME_S, :2])) < 0.5


def test_control_command_writes_outputs(tmp_path):
    out = tmp_path / "run"
    assert main(["control", "slope", "--engine", "kinematic", "--out", str(out),
                 "--duration", "1.0", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    keys = ("roll_rms_deg", "roll_max_deg", "pitch_rms_deg", "pitch_max_deg", "height_rms_m",
            "time_at_limits_s")
    for k in keys:
        assert k in metrics and k in metrics["passive"]
    assert "min_stability_margin_m" in metrics and "interlock_events" in metrics
    # the step's timing over the run: ordered, and the first call's cost shown apart
    med, p99, mx = (metrics[f"controller_step_{k}_us"] for k in ("median", "p99", "max"))
    assert 0.0 < med <= p99 <= mx
    assert 0.0 < metrics["controller_step_max_after_first_us"] <= mx
    lines = (out / "trajectory.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[:3] == ["t", "x", "y"] and "stroke1" in header and "flow4" in header
    for png in ("attitude.png", "height.png", "cylinders.png", "margin.png"):
        assert (out / png).stat().st_size > 1000
    # no invented values: while the estimate initialises the controller has no margin
    # and no height reference; those cells are empty and left out of the metrics, which
    # say over which rows they hold
    rows = [ln.split(",") for ln in lines[1:]]
    col = {h: k for k, h in enumerate(header)}
    empty = [r[col["static_margin"]] == "" for r in rows]
    assert empty[0] and not all(empty)
    first = empty.index(False)
    assert all(empty[:first]) and not any(empty[first:])
    assert all(r[col["height_ref"]] == "" for r in rows[:first])
    valid = metrics["stability_margin_valid"]
    assert valid["valid_rows"] == len(rows) - first and valid["rows"] == len(rows)
    assert valid["from_t_s"] == pytest.approx(float(rows[first][col["t"]]))
    assert metrics["min_stability_margin_t_s"] >= valid["from_t_s"] > 0.0
    assert metrics["min_stability_margin_m"] > 0.5  # the slope's, not an invented 0
    assert metrics["stability_support"] == "axle"
    assert metrics["height_ref_valid"]["from_t_s"] == valid["from_t_s"]
    # the passive machine has a margin (of its true state) on every row
    assert metrics["passive"]["stability_margin_valid"]["valid_rows"] == len(rows)


def test_bad_control_input_names_file_and_key(tmp_path, capsys):
    sc = load_scenario("slope")
    bad = dataclasses.replace(sc, control={"k_atitude": 1.0})
    with pytest.raises(InputError) as err:
        control_config(bad)
    assert err.value.key == "control.k_atitude" and "did you mean" in str(err.value)
    bad = dataclasses.replace(sc, control={"rate_hz": -5})
    with pytest.raises(InputError) as err:
        control_config(bad)
    assert err.value.key == "control.rate_hz"
    bad = dataclasses.replace(sc, control={"support": "wheels"})
    with pytest.raises(InputError) as err:
        control_config(bad)
    assert err.value.key == "control.support" and err.value.value == "wheels"
    good = dataclasses.replace(sc, control={"support": "patch"})
    assert control_config(good).settings.support == "patch"
    assert control_config(sc).settings.support == "axle"  # the crawlers' free hinges
    assert main(["control", "slope", "--engine", "kinematic", "--out", str(tmp_path / "x"),
                 "--duration", "-1"]) == 2
    assert "--duration" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("key, value", [
    ("noise_roll_deg", 0.1), ("noise_pitch_deg", 0.1), ("noise_height", 0.01),
    ("bias_roll_deg", 0.5), ("bias_pitch_deg", -0.5), ("bias_height", 0.02),
])
def test_the_retired_noise_keys_are_refused_naming_the_sensors_table(key, value, tmp_path,
                                                                     capsys):
    from importlib import resources

    text = (resources.files("quadcrawler") / "data" / "scenarios" / "slope.toml").read_text()
    path = tmp_path / "noisy.toml"
    path.write_text(text + f"\n[control]\n{key} = {value}\n")
    assert main(["control", str(path), "--engine", "kinematic", "--out",
                 str(tmp_path / "x"), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert str(path) in err[0] and f"control.{key}" in err[0] and repr(value) in err[0]
    assert "[sensors]" in err[0]
    assert not (tmp_path / "x").exists()


def test_controller_step_timing_reports_median_and_p99():
    """The figures' structure only: how fast is the benchmark's business (bench --json)."""
    t = controller_step_timing(200)
    assert set(t) >= {"median_us", "p99_us"}
    assert 0.0 < t["median_us"] <= t["p99_us"]


@pytest.mark.parametrize("solver", ["daqp", "quadprog"])
def test_compiled_step_matches_the_reference_step(solver):
    # the compiled QP build and the direct DAQP call against the plain NumPy step (the
    # former implementation, ReferenceController): same filters, interlock,
    # bounds and solution, over a sequence with a frozen leg, then a fault stop
    from quadcrawler.control import Degradation, Reference
    from quadcrawler.control.estimator import estimate_from
    from quadcrawler.control.reference_step import ReferenceController

    sc = load_scenario("course")
    st0 = initial_state(sc)
    settings = ControllerSettings(solver=solver)
    fast, ref_ctrl = Controller(sc.machine, settings), ReferenceController(sc.machine, settings)
    rng = np.random.default_rng(4)
    statuses = set()
    for k in range(120):
        n = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 1.0])
        meas = estimate_from(
            0.01 * k, rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05),
            rng.uniform(0.8, 1.0), st0.alpha + rng.uniform(-0.3, 0.3, 4),
            support_normal_h=n / np.linalg.norm(n), yaw_rate=rng.uniform(-0.05, 0.05),
            crawler_load=rng.uniform(0.0, 4e4, 4), pressure=rng.uniform(1e6, 8e6, (4, 2)),
            thrust_compensated=(k // 20) % 2 == 1)  # with and without the warp fade
        ref = Reference(roll=0.01, height=0.9, forward_speed=0.3, pitch_rate=0.01,
                        yaw_rate=0.05)
        deg = None if k < 60 else Degradation(stop=k >= 100, frozen_legs=(False, True, False,
                                                                          False))
        a, b = fast.step(meas, ref, deg), ref_ctrl.step(meas, ref, deg)
        assert (a.status, a.interlock, a.fault_stop) == (b.status, b.interlock, b.fault_stop)
        statuses.add(a.status)
        for name in ("alpha_rate", "sprocket_rate", "twist_b", "lower", "upper", "pump_rows"):
            x, y = getattr(a, name), getattr(b, name)
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(y))))
        for name in ("pump_bound", "static_margin", "forward_speed_ref", "yaw_rate_ref",
                     "roll_over_margin"):
            assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-12, abs=1e-12)
        assert a.slip_residual == pytest.approx(b.slip_residual, rel=1e-9, abs=1e-12)
    assert "ok" in statuses
    assert ([(e.t, e.action, e.cause) for e in fast.events]
            == [(e.t, e.action, e.cause) for e in ref_ctrl.events])
