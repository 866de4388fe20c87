"""Fault campaign: injection, detection, reaction, the sweep, bad tables."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from quadcrawler._validate import Table
from quadcrawler.contact import initial_state
from quadcrawler.control import faults as F
from quadcrawler.control.closed_loop import run_closed_loop
from quadcrawler.errors import InputError
from quadcrawler.scenario import load_scenario
from quadcrawler.sweep.runner import run_sweep
from quadcrawler.sweep.spec import load_sweep, sweep_from_dict

RUN_S = 14.0
"""Closed-loop runs on the course: faults at 8 s, the hole reached at about 9.4 s (its
detection is allowed 4.5 s), the jammed piston found at about 11.6 s (4.5 s allowed);
the fault-free run as long."""

FAULT_RUN_S = 11.0
"""The other faults' runs: detected within 2 s of 8 s, the machine stopped by then,
the dropped sensor back at 10 s."""

LONG_RUNS = ("hole", "stuck")
"""The fault runs that take :data:`RUN_S`."""

FAULTS = {
    "stuck": F.StuckCylinder("stuck", 2, 8.0),
    "leak": F.PressureLoss("leak", 3, 8.0, math.radians(0.5)),
    "imu": F.ImuBias("imu", (math.radians(1.5), math.radians(-1.0), 0.0), math.radians(0.1),
                     1, 8.0),
    "dropout": F.SensorDropout("dropout", "imu", 8.0, 2.0),
    "hole": F.Hole("hole", 1, (6.5, 1.0), 2.4, 1.0),
    "track": F.TrackStopped("track", 4, 8.0),
}

# --------------------------------------------------------------------------- injection


def test_cylinder_and_track_faults_act_from_t_start():
    inj = F.FaultInjector((FAULTS["stuck"], FAULTS["leak"], FAULTS["track"]))
    ar = np.array([0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(inj.joint_rates(7.99, ar), ar)
    flow = np.ones(4)
    out = inj.joint_rates(8.0, ar, flow)
    assert out[1] == 0.0 and flow[1] == 0.0 and flow[0] == 1.0  # stuck: no motion, no flow
    assert out[2] == pytest.approx(0.3 - math.radians(0.5))  # leak: sags on top of the valve
    assert out[0] == 0.1 and out[3] == 0.4
    br = np.full(4, 1.0)
    np.testing.assert_array_equal(inj.sprocket_rates(7.0, br), br)
    np.testing.assert_array_equal(inj.sprocket_rates(9.0, br), [1.0, 1.0, 1.0, 0.0])


def _frame(t: float, gyro_x: float, alpha0: float = 1.0):
    from quadcrawler.sensors import SensorFrame

    return SensorFrame(t, np.array([gyro_x, 0.0, 0.0]), np.array([0.0, 0.0, 9.80665]),
                       np.full(4, alpha0), np.zeros(4), np.zeros(4), np.zeros((4, 2)))


def test_sensor_faults_tilt_hold_and_missing():
    """An IMU bias tilts the IMU's axes (the accelerometer's gravity turns by it); a held
    sensor repeats its last reading, a missing one reads NaN, both only while active."""
    from quadcrawler.rotations import rpy_to_matrix

    bias = F.FaultInjector((F.ImuBias("b", (0.02, -0.01, 0.0), 0.0, 0, 1.0),))
    f0 = _frame(0.5, 0.1)
    assert bias.frame(f0) is f0  # before the onset: untouched
    f = bias.frame(_frame(1.0, 0.1))
    Rb = rpy_to_matrix(np.array([0.02, -0.01, 0.0]))
    np.testing.assert_allclose(f.accel_b, Rb.T @ np.array([0.0, 0.0, 9.80665]), atol=1e-12)
    roll = math.atan2(f.accel_b[1], f.accel_b[2])
    pitch = math.atan2(-f.accel_b[0], math.hypot(f.accel_b[1], f.accel_b[2]))
    assert (roll, pitch) == (pytest.approx(0.02, abs=1e-9), pytest.approx(-0.01, abs=1e-9))
    hold = F.FaultInjector((F.SensorDropout("d", "imu", 1.0, 0.5),))
    assert hold.frame(_frame(1.0, 0.2)).gyro_b[0] == 0.2
    assert hold.frame(_frame(1.2, 0.3)).gyro_b[0] == 0.2  # held
    assert hold.frame(_frame(1.6, 0.4)).gyro_b[0] == 0.4  # back
    miss = F.FaultInjector((F.SensorDropout("d", "imu", 1.0, 0.5, mode="missing"),))
    assert np.all(np.isnan(miss.frame(_frame(1.1, 0.2)).accel_b))
    joint = F.FaultInjector((F.SensorDropout("d", "alpha", 1.0, 0.5, leg=3),))
    a0 = joint.frame(_frame(1.0, 0.0, 1.0)).alpha[2]
    f = joint.frame(_frame(1.1, 0.0, 1.1))
    assert f.alpha[2] == a0 and f.alpha[0] == 1.1


def test_hole_is_dug_into_the_ground_only():
    sc = load_scenario("course")
    hole = FAULTS["hole"]
    ground = F.FaultInjector((hole,)).plant_terrain(sc.terrain)
    c = np.array(hole.position)
    assert ground.height(c) == pytest.approx(sc.terrain.height(c) - hole.depth, abs=1e-9)
    far = c + [0.0, 1.3]  # just outside the rim
    assert ground.height(far) == pytest.approx(sc.terrain.height(far), abs=1e-12)
    flat = F.terrain_with_hole(load_scenario("pitch").terrain, F.Hole("h", 1, (0, 0), 1.0,
                                                                       0.2))
    assert flat.height(np.zeros(2)) == pytest.approx(-0.2)
    with pytest.raises(ValueError, match="inside the terrain grid"):
        F.terrain_with_hole(sc.terrain, F.Hole("h", 1, (100.0, 0.0), 1.0, 0.2))


def test_contact_margin_drops_a_hanging_crawler():
    sc = load_scenario("course")
    st = initial_state(sc)
    from quadcrawler.stability.fast import stability_margins

    full = F.contact_static_margin(sc.machine, st, sc.terrain)
    assert full == pytest.approx(stability_margins(sc.machine, st, sc.terrain).static_margin_m,
                                 abs=1e-6)
    lifted = st.alpha.copy()
    lifted[0] -= 0.2  # front-left crawler off the ground: three-leg polygon, smaller margin
    st3 = type(st)(st.position_a, st.R_ab, lifted, outrigger=st.outrigger)
    assert F.contact_static_margin(sc.machine, st3, sc.terrain) < full - 0.3


# --------------------------------------------------------------------------- detection


KINEMATIC_HOLE = ("the kinematic engine has no force balance to say which three crawlers "
                  "carry the machine: at the pit's rim its one-sided contact keeps crawler 1 "
                  "on its falling ground (gap under 3 mm) and lifts crawler 2 (148 mm), legs 2 "
                  "and 3 unload, legs 1 and 4 carry 52-55 kN; lost_contact is raised on legs "
                  "2 and 3 (crawler 2 truly off the ground) and the fault stop halts the "
                  "machine at the rim before crawler 1 hangs. The shipped kinematic campaign "
                  "leaves the hole out; faults_mujoco runs it")
"""Why the kinematic hole test is marked ``xfail(strict=True)``."""


@pytest.fixture(scope="module")
def runs():
    sc = load_scenario("course")
    out = {"none": run_closed_loop(sc, "kinematic", duration=RUN_S, monitor=True)}
    for name, f in FAULTS.items():
        out[name] = run_closed_loop(sc, "kinematic", duration=RUN_S if name in LONG_RUNS else
                                    FAULT_RUN_S, faults=(f,), monitor=True)
    return sc, out


@pytest.mark.slow
def test_no_false_alarm_without_a_fault(runs):
    _, r = runs
    assert r["none"].fault_events == ()


@pytest.mark.slow  # the shared fixture runs seven closed loops (about 19 s)
@pytest.mark.parametrize(("name", "max_delay"), [
    # a jammed piston is told from one holding position only once the valve model predicts
    # 0.3 deg of travel (STUCK_MIN_MOTION_RAD): since the warp gain came down tenfold the
    # controller asks the leg for less, found after 3.6 s (0.3-0.9 s before)
    ("stuck", 4.5), ("leak", 1.0),
    ("imu", 2.0),  # the estimator follows the tilted gravity within about 1.5 s
    ("dropout", 1.0),
    pytest.param("hole", 4.5, marks=pytest.mark.xfail(strict=True, reason=KINEMATIC_HOLE)),
    ("track", 0.5),
])
def test_each_detector_fires_on_its_fault(runs, name, max_delay):
    sc, r = runs
    f = FAULTS[name]
    ground = F.FaultInjector((f,)).plant_terrain(sc.terrain)
    out = F.fault_outcome(f, r[name], sc, ground)
    assert out["detected"], out["fault_events"]
    assert 0.0 <= out["detection_delay_s"] <= max_delay
    assert out["false_alarms"] == 0
    assert out["upright"] and out["margin_above_zero"]
    hit = next(e for e in r[name].fault_events if e.kind == F.DETECTED_AS[f.kind]
               and e.t == out["detection_t_s"])
    assert hit.leg == getattr(f, "leg", None)  # the right leg (None: the IMU)
    assert hit.evidence  # the numbers behind it


@pytest.mark.slow  # uses the seven closed loops of the `runs` fixture
def test_reactions(runs):
    _, r = runs
    stuck = r["stuck"]
    t_det = next(e.t for e in stuck.fault_events if e.kind == "stuck_cylinder")
    after = stuck.trajectory.t > t_det + 0.05
    assert np.all(stuck.alpha_rate_cmd[after, 1] == 0.0)  # excluded from the posture tasks
    for name in ("stuck", "leak", "track"):  # a fault stop (the mean of the last 0.5 s)
        assert abs(np.mean(r[name].trajectory.twist_b[-50:, 0])) < 0.05, name
    assert r["none"].trajectory.twist_b[-1, 0] > 0.25
    # the bias is reported with the tilt it found (the controller has no reaction to it:
    # Degradation carries no attitude source; the platform stays within 2 deg)
    bias = next(e for e in r["imu"].fault_events if e.kind == "imu_bias")
    assert abs(bias.evidence["roll_diff_deg"]) > 0.5 or abs(bias.evidence["pitch_diff_deg"]) > 0.5
    assert np.max(np.abs(np.degrees(r["imu"].trajectory.rpy[:, :2]))) < 2.0
    # the dropout is reported, then the sensor's recovery
    kinds = [e.kind for e in r["dropout"].fault_events]
    assert kinds == ["sensor_dropout", "sensor_recovered"]


def test_monitor_reads_no_engine_state():
    """The monitor's update takes sensor frames, the estimate and commands: nothing else."""
    import inspect

    params = list(inspect.signature(F.FaultMonitor.update).parameters)
    assert params == ["self", "frames", "estimate", "alpha_rate_cmd", "sprocket_rate_cmd"]
    src = inspect.getsource(F.detection)
    for name in ("terrain.", "State(", "project_to_contact", "position_a", "gaps"):
        assert name not in src, name


# --------------------------------------------------------------------------- the sweep


def _campaign(**over):
    data = {
        # the track stops at 3 s, at full speed (reached at 2 s): the campaign's plumbing
        # needs one detected fault, not the course's later ground (test_each_detector_...)
        "name": "fc", "scenario": "course", "run": {"duration": 5.0, "margin_stride": 20},
        "faults": {"track": {"kind": "track_stopped", "leg": 4, "t_start": 3.0}},
        "grid": {"fault": ["none", "track"]},
    }
    data.update(over)
    return data


@pytest.mark.slow
def test_campaign_through_run_sweep(tmp_path):
    from distributed import Client, LocalCluster

    sweep = sweep_from_dict(_campaign(), file=tmp_path / "fc.toml")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster, Client(cluster) as c:
        run = run_sweep(sweep, tmp_path / "out", client=c)
        assert run.complete and run.n_failed == 0
        summary = json.loads((tmp_path / "out" / "summary.json").read_text())
        assert summary["faults_tried"] == 1
        assert summary["faults_survived"] == 1 and summary["faults_detected"] == 1
        assert summary["baseline_false_alarms"] == 0
        lines = (tmp_path / "out" / "results.csv").read_text().splitlines()
        assert len(lines) == 3 and "detected" in lines[0] and "detection_delay_s" in lines[0]
        again = run_sweep(sweep, tmp_path / "out", client=c)  # resumable: nothing to do
        assert again.n_run == 0


def test_shipped_campaign_loads():
    sweep = load_sweep("faults")
    assert sweep.parameters == ("fault",)
    assert [c.params["fault"] for c in sweep.cases] == [
        "none", "stuck_fr", "leak_rl", "imu", "dropout", "track"]
    # the six faults of issue 8 less the hole, which the kinematic engine cannot show on
    # its leg (KINEMATIC_HOLE; faults_mujoco runs it, and the file says so in the
    # description summary.json carries); the oil's physical faults have their own campaign
    physical = {"hydraulic_leak", "spool_stuck", "relief_stuck_open", "pump_pressure_loss"}
    assert {f.kind for f in sweep.base.faults} == set(F.FAULT_KINDS) - physical - {"hole"}
    assert "hole runs on the MuJoCo plant only" in sweep.description


@pytest.mark.parametrize(("faults", "grid", "key"), [
    ({"x": {"kind": "stuck", "leg": 1, "t_start": 1.0}}, None, "faults.x.kind"),
    ({"x": {"kind": "stuck_cylinder", "leg": 5, "t_start": 1.0}}, None, "faults.x.leg"),
    ({"x": {"kind": "stuck_cylinder", "leg": 1}}, None, "faults.x.t_start"),
    ({"x": {"kind": "stuck_cylinder", "leg": 1, "t_start": -1.0}}, None, "faults.x.t_start"),
    ({"x": {"kind": "pressure_loss", "leg": 1, "t_start": 1.0, "sag_rate_deg_s": 0}}, None,
     "faults.x.sag_rate_deg_s"),
    ({"x": {"kind": "imu_bias", "bias_deg": [1, 2]}}, None, "faults.x.bias_deg"),
    ({"x": {"kind": "sensor_dropout", "sensor": "gps", "t_start": 1, "duration": 1}}, None,
     "faults.x.sensor"),
    ({"x": {"kind": "sensor_dropout", "sensor": "imu", "leg": 2, "t_start": 1,
            "duration": 1}}, None, "faults.x.leg"),
    ({"x": {"kind": "hole", "leg": 1, "position": [99.0, 0.0], "diameter": 1.0,
            "depth": 0.3}}, None, "faults.x.position"),
    ({"x": {"kind": "track_stopped", "leg": 1, "t_start": 1, "speed": 2}}, None,
     "faults.x.speed"),
    ({"x": {"kind": "track_stopped", "leg": 1, "t_start": 1}}, {"fault": ["none", "y"]},
     "grid.fault[1]"),
    ({"x": {"kind": "track_stopped", "leg": 1, "t_start": 1}}, {"link_length": [1.2]},
     "faults.x"),
    ({"none": {"kind": "track_stopped", "leg": 1, "t_start": 1}}, None, "faults.none"),
])
def test_bad_fault_tables_refused(tmp_path, faults, grid, key):
    data = _campaign(faults=faults, grid=grid or {"fault": ["none", *faults]})
    with pytest.raises(InputError) as err:
        sweep_from_dict(data, file=tmp_path / "fc.toml")
    assert err.value.key == key, err.value.one_line()


def test_fault_table_reader_names_the_key():
    with pytest.raises(InputError) as err:
        F.fault_from_table(Table({"kind": "hole", "leg": 1, "position": [0, 0],
                                  "diameter": -1.0, "depth": 0.2}, "f.toml", "faults.h"), "h")
    assert err.value.key == "faults.h.diameter" and err.value.file == "f.toml"


def test_shipped_hydraulic_campaigns_match_on_both_engines():
    """The physical campaign ships for the kinematic engine and for the MuJoCo plant alike."""
    kin, mbd = load_sweep("faults_hydraulic"), load_sweep("faults_hydraulic_mujoco")
    assert (kin.base.engine, mbd.base.engine) == ("kinematic", "mujoco")
    assert [c.params for c in kin.cases] == [c.params for c in mbd.cases]
    assert kin.base.faults == mbd.base.faults


def test_shipped_mujoco_campaign_loads():
    sweep = load_sweep("faults_mujoco")
    assert sweep.base.engine == "mujoco"
    assert [c.params["fault"] for c in sweep.cases] == [
        "none", "stuck_fr", "leak_rl", "imu", "dropout", "hole", "track"]


@pytest.mark.slow
def test_controller_gains_are_a_sweep_axis(tmp_path):
    """k_attitude / k_height vary the posture controller; a zero attitude gain levels nothing.

    On the shipped slope (the machine starts 6 deg nose up): 4 s, past the 3 s the
    controller is given to level it (tests/test_control.py, SETTLING_TIME_S). (On the
    course, the cross slope that tells the gains apart starts after 20 s: 30 s runs.)
    """
    from distributed import Client, LocalCluster

    data = {"name": "gains", "scenario": "slope", "run": {"duration": 4.0,
                                                           "margin_stride": 50},
            "grid": {"k_attitude": [0.0, 4.0]}}
    sweep = sweep_from_dict(data, file=tmp_path / "g.toml")
    assert sweep.parameters == ("k_attitude",)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster, Client(cluster) as c:
        run = run_sweep(sweep, tmp_path / "out", client=c)
    assert run.complete and run.n_failed == 0
    import csv

    rows = list(csv.DictReader((tmp_path / "out" / "results.csv").open()))
    pitch = {float(r["k_attitude"]): abs(float(r["final_pitch_deg"])) for r in rows}
    assert pitch[4.0] < 0.5 and pitch[0.0] > 5.0  # an unlevelled machine keeps the slope's
    bad = dict(data, grid={"k_attitude": [-1.0]})
    with pytest.raises(InputError, match="k_attitude"):
        sweep_from_dict(bad, file=tmp_path / "b.toml")


# --------------------------------------------------------------------------- in the oil


def test_old_cylinder_faults_act_physically_in_the_oil():
    """On the pressure model a stuck cylinder is a jammed piston (the valve's flow builds
    pressure against it) and a pressure loss a cap-to-tank orifice sized at its onset:
    the leg sags at ``sag_rate`` under the load it carries then."""
    from quadcrawler.hydraulics.pressure import PressureCylinderBank
    from quadcrawler.hydraulics.system import BAR, stroke_jacobian, stroke_length

    sc = load_scenario("course")
    m = sc.machine
    hyd = m.hydraulics
    alpha = initial_state(sc).alpha
    bank = PressureCylinderBank(m, hyd, (m.alpha_lower, m.alpha_upper), 0.002, alpha)
    inj = F.FaultInjector((F.StuckCylinder("s", 2, 1.0),
                           F.PressureLoss("l", 3, 1.0, math.radians(0.5))))
    inj.oil = True
    np.testing.assert_array_equal(inj.joint_rates(2.0, np.ones(4)), np.ones(4))
    inj.hydraulics(0.5, bank.legs)  # before the onset: nothing
    assert not bank.legs.jammed.any() and np.all(bank.legs.PL[:, 4] == 0.0)
    p_hold = bank.legs.p_cap.copy()
    inj.hydraulics(1.0, bank.legs)
    assert bank.legs.jammed[1] and not bank.legs.jammed[[0, 2, 3]].any()
    # the leak at the onset's cap pressure passes sag_rate * dL/dalpha * A_A (by hand)
    c = hyd.circuit
    g = stroke_jacobian(hyd, alpha)[2]
    want = math.radians(0.5) * g * hyd.cap_area[2]
    k = bank.legs.PL[2, 4]  # the leak orifice coefficient (L_KLEAK)
    dp = p_hold[2] - c.tank_pressure
    assert k * dp / math.sqrt(dp + c.laminar_pressure) == pytest.approx(want, rel=1e-9)
    assert p_hold[2] > 20 * BAR  # the leg carries load: the fault is not vacuous
    # a jammed leg commanded to extend stands, and its cap pressure climbs
    a = alpha.copy()
    for _ in range(150):  # 0.3 s (the pump pressure follows its LS demand with a lag)
        inj.hydraulics(1.5, bank.legs)
        ar = bank.step(a, np.array([0.0, 0.05, 0.0, 0.0]))
        a = a + ar * bank.dt
    assert a[1] == alpha[1]
    assert bank.legs.p_cap[1] > p_hold[1] + 20 * BAR
    x = stroke_length(hyd, a) - hyd.length_min
    assert x[1] == pytest.approx(stroke_length(hyd, alpha)[1] - hyd.length_min, abs=1e-12)
    # the leaking leg, not commanded, went down at about the sized rate
    rate = (a[2] - alpha[2]) / 0.3
    assert rate == pytest.approx(-math.radians(0.5), rel=0.25)


@pytest.fixture(scope="module")
def mujoco_oil_runs():
    pytest.importorskip("mujoco")
    sc = load_scenario("course")
    faults = {f.name: f for f in load_sweep("faults_hydraulic_mujoco").base.faults}
    out = {"none": run_closed_loop(sc, "mujoco", duration=11.0, monitor=True)}
    for name in ("spool_closed_fr", "spool_open_fr", "leak_rl"):
        out[name] = run_closed_loop(sc, "mujoco", duration=11.0, faults=(faults[name],),
                                    monitor=True)
    return sc, faults, out


@pytest.mark.slow  # four 11 s MuJoCo closed loops on oil (about 20 s)
def test_mujoco_on_oil_no_false_alarm_and_spools_found(mujoco_oil_runs):
    """The fault-free run on oil raises nothing (the oil column's give under a changing
    load is in the measured pressures: before the oil balance, a false pressure loss
    on leg 2 at 7.88 s); a spool stuck closed, one stuck open and a leak are each found
    on their leg within 0.6 s; the runaway of the open spool is stopped by unloading
    the pump, and the machine stays level."""
    sc, faults, r = mujoco_oil_runs
    assert r["none"].p_cap is not None  # the pressure model by default
    assert r["none"].fault_events == ()
    for name, kind in (("spool_closed_fr", "stuck_cylinder"), ("spool_open_fr",
                                                               "stuck_cylinder"),
                       ("leak_rl", "pressure_loss")):
        f = faults[name]
        first = r[name].fault_events[0]
        assert (first.kind, first.leg) == (kind, f.leg), (name, r[name].fault_events)
        assert 0.0 <= first.t - f.t_start < 0.6, name
        out = F.fault_outcome(f, r[name], sc, sc.terrain)
        assert out["false_alarms"] == 0 and out["upright"], name
    kinds = [e.kind for e in r["spool_open_fr"].fault_events]
    assert "pump_unloaded" in kinds
    rpy = np.degrees(r["spool_open_fr"].trajectory.rpy[:, :2])
    assert np.max(np.abs(rpy)) < 1.0  # without the unload: 6.5 deg and a hanging crawler
    gaps = r["spool_open_fr"].trajectory.gap[-1]
    assert np.all(gaps < F.detection.LOST_CONTACT_GAP_M)  # four crawlers still down


def test_monitor_keeps_no_view_of_frames_refilled_in_place(monkeypatch):
    # a bus node hands the monitor read-only views of its decoder's buffers, refilled in
    # place every cycle: the monitor must keep copies. Its inputs on 2 s of the course are
    # recorded, then fed to two fresh monitors, as fresh arrays and as views of one set of
    # buffers refilled before each step: the monitors' kept state and residual sums must
    # agree step by step (a kept view makes the second see this step's pressures as the
    # last step's, and its oil balance count the whole pressure change as missing oil)
    import dataclasses

    from quadcrawler.control.faults.detection import FaultMonitor
    from quadcrawler.sensors import SensorFrame

    seen = []
    orig = FaultMonitor.update

    def spy(self, frames, est, ar, br):
        seen.append(([dataclasses.replace(f) for f in frames], est, np.array(ar), np.array(br)))
        return orig(self, frames, est, ar, br)

    monkeypatch.setattr(FaultMonitor, "update", spy)
    sc = load_scenario("course")
    run_closed_loop(sc, "kinematic", duration=2.0, monitor=True)
    monkeypatch.setattr(FaultMonitor, "update", orig)
    assert len(seen) > 150
    names = ("gyro_b", "accel_b", "alpha", "stroke", "beta", "pressure", "drive_torque")
    bufs = {n: np.array(getattr(seen[0][0][0], n), dtype=float) for n in names}

    def refilled(f):
        for n in names:
            bufs[n][...] = getattr(f, n)
        views = {}
        for n in names:
            v = bufs[n].view()
            v.flags.writeable = False
            views[n] = v
        return SensorFrame(f.t, views["gyro_b"], views["accel_b"], views["alpha"],
                           views["stroke"], views["beta"], views["pressure"], f.valid,
                           views["drive_torque"])

    from quadcrawler.control.closed_loop import control_config

    settings = control_config(sc).settings
    fresh, shared = (FaultMonitor(sc.machine, settings) for _ in range(2))
    for frames, est, ar, br in seen:
        fresh.update(frames, est, ar, br)
        shared.update([refilled(f) for f in frames], est, ar, br)
        a, b = fresh._prev, shared._prev
        for key in ("alpha", "alpha_oil", "beta", "pressures"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        np.testing.assert_array_equal(np.asarray(fresh._oil_win, dtype=float),
                                      np.asarray(shared._oil_win, dtype=float))
    assert [e.as_dict() for e in fresh.events] == [e.as_dict() for e in shared.events]
