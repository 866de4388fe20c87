"""The engines behind the bus and the posture controller on it (python-can virtual, lockstep).

Both sides run with their own bus objects and share nothing but frames
(:func:`quadcrawler.hardware.sil.run_engine_sil`, simulated clock): the
kinematic engine behind the ECU, the estimator and the posture controller on
the node. The attitude is scored on the engine's true state.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadcrawler import load_machine
from quadcrawler.control.closed_loop import run_closed_loop
from quadcrawler.hardware import ActuatorCommand, EngineHardware, spool_from_joint_rate
from quadcrawler.hardware.can_bus import ControllerEndpoint
from quadcrawler.hardware.codec import FrameCodec
from quadcrawler.hardware.posture import PostureController
from quadcrawler.hardware.replay import replay_log
from quadcrawler.hardware.sil import BusEvents, BusSetup, run_engine_sil
from quadcrawler.scenario import load_scenario

MACHINE = load_machine("default")
SLOPE = load_scenario("slope")
T_SLOPE = 8.0
SETTLED = 5.0  # s: the slope scenario starts 6 deg nose up and levels in the first seconds


@pytest.fixture(scope="module")
def slope_run(tmp_path_factory):
    log = tmp_path_factory.mktemp("sil") / "bus.blf"
    return run_engine_sil(SLOPE, "kinematic", duration=T_SLOPE, bus=BusSetup(log_path=log))


@pytest.mark.slow  # 8 s simulated on the bus, 8 s direct
def test_kinematic_engine_behind_the_bus_levels_the_machine_like_the_direct_loop(slope_run):
    m = slope_run.metrics
    assert m["cycles"] == m["ecu"]["cycles"] == round(T_SLOPE / 0.01)
    assert m["checksum_errors_total"] == 0 and m["lost_frames"] == 0
    assert m["latched"] is None and m["safe_state_events"] == 0 and m["ecu"]["state"] == "RUN"
    # the first 26 cycles held back (J1939: 250 ms after the claim), feedback taken all along
    assert m["cycles_held"] == 26
    assert m["frames_sent"] == 2 * (m["cycles"] - 26) and m["frames_received"] == 10 * m["cycles"]
    counts = m["controller_status_counts"]
    assert counts.get("ok", 0) >= 0.9 * m["cycles"] and "failed" not in counts
    bus = slope_run.plant.truth_metrics(after=SETTLED)
    direct = run_closed_loop(SLOPE, "kinematic", duration=T_SLOPE)
    rpy = np.degrees(direct.trajectory.rpy[direct.trajectory.t >= SETTLED])
    ref = {"roll_rms_deg": math.sqrt(np.mean(rpy[:, 0] ** 2)),
           "pitch_rms_deg": math.sqrt(np.mean(rpy[:, 1] ** 2)),
           "roll_max_deg": np.max(np.abs(rpy[:, 0])), "pitch_max_deg": np.max(np.abs(rpy[:, 1]))}
    for key in ("roll_rms_deg", "pitch_rms_deg"):  # the course targets, met by both
        assert bus[key] <= 0.5 and ref[key] <= 0.5, (key, bus, ref)
    for key in ("roll_max_deg", "pitch_max_deg"):
        assert bus[key] <= 2.0 and ref[key] <= 2.0, (key, bus, ref)
    # the levelling itself: 6 deg nose up at the start, level once settled
    tr = slope_run.plant.truth
    assert abs(np.degrees(tr.rpy[0, 1])) > 4.0
    # it drove up the slope as far as the direct loop (the operator's 0.2 m/s from 2 s)
    travelled = np.linalg.norm(tr.position_a[-1, :2] - tr.position_a[0, :2])
    direct_travel = np.linalg.norm(direct.trajectory.position_a[-1, :2]
                                   - direct.trajectory.position_a[0, :2])
    assert travelled == pytest.approx(direct_travel, rel=0.1) and travelled > 0.8


@pytest.mark.slow
def test_the_logged_engine_run_replays_bit_for_bit(slope_run):
    replay = replay_log(slope_run.log_path, PostureController(SLOPE))
    assert replay.commands_identical, replay.first_mismatch
    assert replay.held_cycles == 26  # rebuilt: the lockstep node had feedback in every one
    assert replay.cycles + replay.held_cycles == slope_run.metrics["cycles"]
    # the commands moved the legs (not a run of closed valves)
    assert np.max(np.abs(replay.spool_percent)) > 10.0


@pytest.mark.slow  # 3 s simulated
def test_controller_node_stopping_mid_run_closes_the_valves_and_stops_the_tracks():
    course = load_scenario("course")
    run = run_engine_sil(course, "kinematic", duration=3.5,
                         events=BusEvents(controller_silent_after=2.5))
    ecu = run.ecu
    t, state = ecu.trace_t[:ecu.k], ecu.trace_state[:ecu.k]
    t_last = ecu.last_command_at
    assert t_last == pytest.approx(2.49, abs=0.011)
    safe = np.flatnonzero((t > t_last) & (state != 1))
    t_safe = t[safe[0]]
    assert 0.19 < t_safe - t_last <= 0.25  # the 200 ms watchdog, to the cycle (lockstep)
    assert ecu.state == "SAFE_CMD_TIMEOUT"
    assert np.all(ecu.trace_spool[safe[0]:ecu.k] == 0.0)  # valves closed from then on
    tr = run.plant.truth
    k_safe = np.flatnonzero(tr.t > t_safe)[0]
    assert np.all(tr.alpha_rate_cmd[k_safe:] == 0.0)  # the plant's joint-rate command is 0
    rate = np.abs(tr.sprocket_rate)
    assert np.max(rate[k_safe - 1]) > 0.5  # it was driving
    assert np.all(np.diff(rate[k_safe - 1:], axis=0) <= 1e-12)  # only ever ramping down
    stopped = tr.t[np.flatnonzero(np.all(rate == 0.0, axis=1) & (tr.t > t_safe))[0]]
    assert stopped - t_safe <= 0.25 + 0.011  # 1 rad/s at 4 rad/s^2, one cycle
    # the legs held (within the oil column's give under the shifting load: the pressure
    # model's valves close with their lag), and the machine stayed upright
    assert np.ptp(tr.alpha[k_safe:], axis=0).max() < 1e-2
    assert np.max(np.abs(np.degrees(tr.rpy[:, :2]))) < 3.0


def test_the_controller_side_unwraps_the_sprocket_angles():
    codec, ep = FrameCodec(), ControllerEndpoint()
    true = np.array([6.0, 0.2, 3.0, 6.2])[None, :] + np.outer(np.arange(30), [0.05, -0.05,
                                                                               0.15, 0.0])
    for row in true:
        wrapped = np.mod(row, 2 * np.pi)
        ep.accept(codec.encode("SPROCKET_ENC", {f"Sprocket{i + 1}": float(x)
                                                for i, x in enumerate(wrapped)}))
        np.testing.assert_allclose(ep.beta, row, atol=1e-3)  # the signal's resolution


def test_engine_maps_spools_back_to_the_joint_rates_the_controller_asked_for():
    hw = EngineHardware(SLOPE, "kinematic")
    frame = hw.read()
    assert frame.valid == (True,) * 6  # the pressure model: every channel
    alpha = hw.state().alpha
    wanted = np.array([0.02, -0.03, 0.0, 0.05])
    spool = spool_from_joint_rate(hw.valve, hw.hydraulics, alpha, wanted)
    hw.write(ActuatorCommand(spool, np.full(4, 0.5)))
    hw.advance(0.01)
    np.testing.assert_allclose(hw.truth.alpha_rate_cmd[0], wanted, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(hw.truth.sprocket_rate[0], np.full(4, 0.5))
    f = hw.read()
    assert f.t == pytest.approx(0.01) and np.all(np.isfinite(f.gyro_b))
    # the IMU frame of one period averages its two 200 Hz samples: the noise falls
    gyro = []
    for _ in range(200):
        hw.write(ActuatorCommand.stop(safe=False))
        hw.advance(0.01)
        gyro.append(hw.read().gyro_b)
    spec = MACHINE.sensors
    white = spec.gyro_noise_density * math.sqrt(spec.imu_rate_hz)
    # differences of means of two samples: sqrt(2) * white / sqrt(2) (white * sqrt(2) without)
    assert 0.8 * white < np.std(np.diff(np.array(gyro)[100:, 0])) < 1.2 * white


def test_cli_sil_scenario_then_replay_with_its_controller(tmp_path, capsys):
    import json

    from quadcrawler.app.cli import main

    out = tmp_path / "sil"
    assert main(["sil", "slope", "--engine", "kinematic", "--duration", "1", "--out",
                 str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    for key in ("roll_rms_deg", "roll_max_deg", "pitch_rms_deg", "pitch_max_deg",
                "deadline_misses", "latency_p99_ms", "frames_sent", "frames_received",
                "checksum_errors", "safe_state_events"):
        assert key in m, key
    assert m["engine"] == "kinematic" and m["cycles"] == 100 and m["clock"] == "lockstep"
    assert (out / "bus.blf").is_file() and (out / "truth.csv").is_file()
    # the log's sidecar names the controller: no other argument needed
    side = json.loads((out / "bus.blf.json").read_text())
    assert side["written_by"] == "sil" and side["view"] == "bus"
    assert side["controller"]["kind"] == "posture"
    assert side["controller"]["scenario"]["name"] == "slope" and side["engine"] == "kinematic"
    assert main(["replay", str(out / "bus.blf"), "--out", str(tmp_path / "rp")]) == 0
    assert json.loads((tmp_path / "rp" / "metrics.json").read_text())["commands_identical"]
    assert main(["replay", str(out / "bus.blf"), "--scenario", "slope", "--out",
                 str(tmp_path / "rp")]) == 0  # naming what the sidecar says is fine
    capsys.readouterr()
    # naming another controller, or a log without its sidecar: one line, exit 2, no output
    assert main(["replay", str(out / "bus.blf"), "--scenario", "course", "--out",
                 str(tmp_path / "rp3")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bus.blf.json" in err[0] and "'slope'" in err[0]
    bare = tmp_path / "bare.blf"
    bare.write_bytes((out / "bus.blf").read_bytes())
    assert main(["replay", str(bare), "--out", str(tmp_path / "rp3")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no provenance sidecar" in err[0]
    assert not (tmp_path / "rp3").exists()
    assert main(["sil", "nosuchscenario", "--out", str(tmp_path / "bad")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()


# --------------------------------------------------------------------------- bus faults with
# the kinematic engine behind the ECU (the fake-plant versions: test_hardware_watchdog.py)

COURSE = load_scenario("course")
T_FAULT = 3.0
K_FAULT = 150  # ECU cycle the fault starts at (1.5 s: the machine is driving)


def _upright(run, limit_deg: float = 2.0) -> bool:
    return bool(np.max(np.abs(np.degrees(run.plant.truth.rpy[:, :2]))) < limit_deg)


@pytest.mark.slow  # 3 s simulated per fault
@pytest.mark.parametrize("kind, detected", [
    ("drop", lambda m: m["lost_frames"] == 1),
    ("duplicate", lambda m: m["repeated_frames"] == 1),
    ("corrupt", lambda m: m["checksum_errors"] == 1),
    ("delay", lambda m: any("feedback late by 5 cycles" in e for e in m["node_events"])),
])
def test_a_faulty_feedback_frame_from_the_engine_is_detected_and_survived(kind, detected):
    from quadcrawler.hardware.ecu import FeedbackFault

    run = run_engine_sil(COURSE, "kinematic", duration=T_FAULT,
                         events=BusEvents(feedback_fault=FeedbackFault(kind, cycle=K_FAULT)))
    m = run.metrics
    assert detected(m), (kind, m)
    # survived: nothing latched on either side, the controller kept stepping, the machine level
    assert m["latched"] is None and m["safe_state_events"] == 0 and m["ecu"]["state"] == "RUN"
    assert m["ecu"]["cycles"] == round(T_FAULT / 0.01)
    assert m["controller_status_counts"].get("ok", 0) >= 0.85 * m["ecu"]["cycles"]
    assert _upright(run)
    tr = run.plant.truth
    assert np.max(np.abs(tr.sprocket_rate[-1])) > 0.3  # still driving at the end
    if kind == "delay":  # five cycles without feedback, then the stalled ones taken at once:
        # one node cycle for each of the ECU's feedback cycles, none left queued
        assert m["cycles_without_feedback"] == 5
        assert m["cycles"] - m["cycles_without_feedback"] == m["ecu"]["cycles"]


@pytest.mark.slow
def test_deadman_released_stops_the_engine_within_the_stated_deceleration():
    release = 2.0
    run = run_engine_sil(COURSE, "kinematic", duration=T_FAULT,
                         events=BusEvents(deadman_release=release))
    m, ecu = run.metrics, run.ecu
    t, drive = ecu.trace_t[:ecu.k], np.abs(ecu.trace_drive[:ecu.k])
    v0 = np.max(drive[t < release][-1])
    assert v0 > 0.3  # it was driving
    after = drive[t >= release]
    assert np.all(np.diff(after, axis=0) <= 1e-12)  # only ever ramping down
    assert np.max(-np.diff(after, axis=0)) <= 4.0 * 0.01 + 1e-9  # 4 rad/s^2 (node and ECU)
    t_zero = t[t >= release][np.flatnonzero(np.all(after == 0.0, axis=1))[0]]
    assert t_zero - release <= v0 / 4.0 + 0.03
    assert np.all(ecu.trace_spool[np.flatnonzero(t >= release + 0.02)] == 0.0)  # valves closed
    assert m["latched"] is None and ecu.state == "RUN"  # a controlled stop, not a latch
    assert any("deadman released" in e for e in m["node_events"])
    assert _upright(run)


@pytest.mark.slow
def test_the_controller_bus_failing_is_a_clear_error_and_the_ecu_makes_the_machine_safe():
    run = run_engine_sil(COURSE, "kinematic", duration=T_FAULT,
                         events=BusEvents(bus_off_at=("controller", 2.0)))
    m, ecu = run.metrics, run.ecu
    assert m["error"].startswith("CAN bus error on the controller side")
    assert len(m["error"].splitlines()) == 1
    assert m["latched"] == "bus_error"
    # the ECU heard nothing more: its watchdog closed the valves and ramped the tracks down
    assert ecu.state == "SAFE_CMD_TIMEOUT"
    t, state = ecu.trace_t[:ecu.k], ecu.trace_state[:ecu.k]
    t_safe = t[np.flatnonzero((t > ecu.last_command_at) & (state != 1))[0]]
    assert t_safe - ecu.last_command_at <= 0.25
    k = np.flatnonzero(t >= t_safe)
    assert np.all(ecu.trace_spool[k] == 0.0)
    assert np.all(np.abs(ecu.trace_drive[k[-1]]) == 0.0)
    assert _upright(run)


@pytest.mark.slow
def test_the_ecu_bus_failing_is_a_clear_error_and_the_node_latches_safe():
    run = run_engine_sil(COURSE, "kinematic", duration=T_FAULT,
                         events=BusEvents(bus_off_at=("ecu", 2.0)))
    m = run.metrics
    assert m["ecu"]["error"].startswith("CAN bus error on the ECU side")
    assert run.ecu.state == "SAFE_CMD_TIMEOUT"
    assert m["latched"] == "feedback stale" and m["error"] is None
    assert _upright(run)


def test_replay_lists_the_dm1_codes_the_machine_broadcast(tmp_path):
    # the controller node falls silent at 0.5 s: the ECU's command watchdog trips and it
    # broadcasts the command-timeout DM1 (SPN 520208 FMI 9) once a second; the replay of the
    # log lists it under its key, from the ECU's address, after the last command (log time:
    # a lockstep run's log runs faster than the simulated clock)
    from quadcrawler.hardware.j1939 import FAULT_CODES
    from quadcrawler.hardware.posture import PostureController
    from quadcrawler.hardware.replay import replay_log
    from quadcrawler.hardware.sil import BusEvents, BusSetup, run_engine_sil

    sc = load_scenario("slope")
    log = tmp_path / "bus.blf"
    run_engine_sil(sc, "kinematic", duration=3.0, bus=BusSetup(log_path=log),
                   events=BusEvents(controller_silent_after=0.5))
    result = replay_log(log, PostureController(sc))
    codes = result.metrics()["dm1_codes"]
    timeout = next(c for c in FAULT_CODES if c.key == "ecu_cmd_timeout")
    mine = [c for c in codes if (c["spn"], c["fmi"]) == (timeout.spn, timeout.fmi)]
    assert len(mine) == 1 and mine[0]["source"] == "0x10" and mine[0]["key"] == timeout.key
    assert (result.held_cycles, result.cycles) == (26, 24)  # 50 cycles, the first 26 held
    assert mine[0]["first_s"] > result.time[-1]
    assert mine[0]["messages"] >= 2  # repeated each second while active
    assert all(d["key"] is not None for d in result.diagnostics)
