"""DM1 of injected faults: the node's fault monitor, the ECU's valve check, the sensor
guards, the operator's address claim, and ``sil --fault`` (issue 27 item 4)."""

from __future__ import annotations

import uuid
from types import SimpleNamespace

import pytest

from quadcrawler.app.cli import main
from quadcrawler.control.faults import FaultEvent
from quadcrawler.hardware.j1939 import (
    FAULT_CODES,
    VALVE_STUCK_WINDOW,
    Name,
    address_claimed_frame,
    decode_dm1_frames,
    monitor_fault_keys,
)

CODE = {c.key: c for c in FAULT_CODES}


def _sim_time(log, codec):
    """Each frame's ECU time (s): the EcuTime of the last ECU_STATUS before it in the log
    (the lockstep run's wall stamps say nothing of the simulated clock)."""
    out, t = {}, None
    for m in log:
        d = codec.decode(m)
        if d.name == "ECU_STATUS" and d.status == "ok":
            t = d.values["EcuTime"]
        out[id(m)] = t
    return out


def test_monitor_detections_map_to_their_codes_and_a_dropout_clears_on_recovery():
    ev = [FaultEvent(1.0, "stuck_cylinder", 2), FaultEvent(1.1, "sensor_dropout", None),
          FaultEvent(1.2, "pump_unloaded", 2), FaultEvent(1.3, "sensor_recovered", None)]
    assert monitor_fault_keys(ev[:2]) == ["monitor_stuck_cylinder_2", "monitor_sensor_dropout"]
    assert monitor_fault_keys(ev) == ["monitor_stuck_cylinder_2", "monitor_pump_unloaded"]
    c = CODE["monitor_stuck_cylinder_2"]
    assert (c.spn, c.fmi, c.sender, c.lamp) == (520257, 7, "CONTROLLER", "stop")


def test_the_ecu_valve_check_by_hand():
    from quadcrawler.hardware.ecu import ValveCheck

    # deadband 10 %, 60 L/min rated (1e-3 m^3/s), cap 5e-3 m^2, rod 2.5e-3 m^2:
    # a spool at 55 % passes 0.5e-3 m^3/s, 0.1 m/s extending; at -55 % 0.2 m/s retracting
    valve = SimpleNamespace(deadband_percent=10.0, max_flow=1e-3)
    hyd = SimpleNamespace(cap_area=[5e-3] * 4, rod_area=[2.5e-3] * 4)
    v = ValveCheck(valve, hyd)
    dt, x = 0.01, [0.1, 0.1, 0.1, 0.1]
    spool = [55.0, 55.0, -55.0, 5.0]  # leg 4 inside the deadband: never judged
    v.update(0.0, spool, dt, x, True)
    for k in range(1, 31):
        t = k * dt
        x = [0.1, 0.1 + 0.1 * t, 0.1 + 0.2 * t, 0.1]  # leg 1 still, 2 follows, 3 wrong way
        v.update(t, spool, dt, x, True)
        if t < VALVE_STUCK_WINDOW - 1e-9:
            assert not v.any_stuck
    assert v.stuck == [True, False, True, False], v.events
    # leg 1 follows again in the next window: cleared
    for k in range(31, 61):
        t = k * dt
        v.update(t, spool, dt, [0.1 + 0.1 * (t - 0.3), 0.1 + 0.1 * t, 0.1 + 0.2 * t, 0.1],
                 True)
    assert v.stuck == [False, False, True, False]
    assert next(e for _, e in v.events).startswith("valve 1 stuck: stroke 0.0 mm of 30.0 mm")


def test_the_operator_station_claims_0x30_and_stops_on_a_lost_claim():
    import can

    from quadcrawler.hardware.ecu import OperatorStation
    from quadcrawler.hardware.node import ScriptedOperator

    ch = f"op-{uuid.uuid4().hex[:8]}"
    a, b = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        import numpy as np

        op = ScriptedOperator(np.array([0.0]), np.array([0.0]), np.array([0.0]),
                              np.array([True]))
        st = OperatorStation(op, a)
        st.cycle(0.0)
        first = [b.recv(0.1) for _ in range(2)]
        assert first[0].arbitration_id == 0x18EEFF30  # its claim, then its frame
        assert first[1].arbitration_id & 0xFF == 0x30
        lower = Name(identity_number=0, function=131, industry_group=3)
        b.send(address_claimed_frame(lower, 0x30).message())
        st.cycle(0.01)
        st.cycle(0.02)
        assert st.network.lost and st.frames_sent == 2  # the frame of 0.01 s went out
    finally:
        a.shutdown()
        b.shutdown()


def test_sil_fault_option_refuses_bad_references(tmp_path, capsys):
    assert main(["sil", "course", "--engine", "kinematic", "--out", str(tmp_path / "o"),
                 "--fault", "spool_closed_fr"]) == 2
    assert main(["sil", "course", "--engine", "kinematic", "--out", str(tmp_path / "o"),
                 "--fault", "faults_hydraulic:nope"]) == 2
    assert main(["sil", "--out", str(tmp_path / "o"), "--fault",
                 "faults_hydraulic:spool_closed_fr"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "faults.nope" in err[1] and "spool_closed_fr" in err[1], err


def test_a_guard_reject_is_broadcast_and_cleared(tmp_path):
    from quadcrawler.hardware.codec import FrameCodec
    from quadcrawler.hardware.ecu import FeedbackFault
    from quadcrawler.hardware.replay import read_log
    from quadcrawler.hardware.sil import BusEvents, BusSetup, run_engine_sil
    from quadcrawler.scenario import load_scenario

    ff = FeedbackFault("out_of_range", cycle=120, cycles=5, message="HIP_ENC")
    run = run_engine_sil(load_scenario("course"), "kinematic", duration=1.6,
                         bus=BusSetup(log_path=tmp_path / "bus.blf"),
                         events=BusEvents(feedback_fault=ff))
    assert run.metrics["latched"] is None
    log = read_log(tmp_path / "bus.blf")
    rows = decode_dm1_frames(log)
    when = _sim_time(log, FrameCodec())
    by_t = {float(m.timestamp): when[id(m)] for m in log}
    hip = CODE["guard_hip"]
    got = [(by_t[r[0]], r[2:4]) for r in rows if r[1] == 0x80]
    # HIP_ENC at full scale in ECU cycles 120-124 (sent at 1.21-1.25 s): the third reject
    # is the cycle of 1.23 s; its DM1 goes out after that node cycle; then the clearing
    assert got[0][1] == (hip.spn, hip.fmi) and abs(got[0][0] - 1.23) < 0.015, got
    assert got[1][1] == (0, 0) and 1.25 <= got[1][0] <= 1.27, got
    claims = {m.arbitration_id for m in log if (m.arbitration_id >> 8) & 0xFFFF == 0xEEFF}
    assert claims == {0x18EEFF10, 0x18EEFF30, 0x18EEFF80}  # the operator claims too


@pytest.mark.slow  # 3.2 s of the course, lockstep, kinematic engine on the pressure model
def test_a_stuck_spool_is_detected_and_its_dm1_is_in_the_bus_log(tmp_path):
    from quadcrawler._files import read_toml, resolve
    from quadcrawler.control.faults import fault_from_dict
    from quadcrawler.hardware.codec import FrameCodec
    from quadcrawler.hardware.replay import read_log
    from quadcrawler.hardware.sil import BusSetup, run_engine_sil
    from quadcrawler.scenario import load_scenario

    # the campaign's own fault (faults_hydraulic:spool_closed_fr), moved to t0 = 1.5 s
    t0 = 1.5
    table = read_toml(resolve("faults_hydraulic", "sweep"))["faults"]["spool_closed_fr"]
    fault = fault_from_dict("spool_closed_fr", {**table, "t_start": t0})
    run = run_engine_sil(load_scenario("course"), "kinematic", duration=3.2,
                         bus=BusSetup(log_path=tmp_path / "bus.blf"), faults=(fault,))
    events = run.metrics["fault_events"]
    assert events and events[0]["kind"] == "stuck_cylinder" and events[0]["leg"] == 2, events
    t_detect = events[0]["t_s"]
    # the pressure model's oil balance on the bus (its hip resolution filtered out):
    # measured 1.01 s (the direct loop at this onset: 1.49 s, the window still filling)
    assert events[0].get("evidence", {}).get("check") == "oil_balance", events
    assert t0 < t_detect <= t0 + 1.5
    assert run.controller.monitor.pressure and run.controller.monitor.resolution == 0.0008
    log = read_log(tmp_path / "bus.blf")
    when = _sim_time(log, FrameCodec())
    by_t = {float(m.timestamp): when[id(m)] for m in log}
    rows = [(by_t[r[0]], *r[1:]) for r in decode_dm1_frames(log)]
    code = CODE["monitor_stuck_cylinder_2"]
    mine = [r for r in rows if r[1] == 0x80 and (r[2], r[3]) == (code.spn, code.fmi)]
    assert mine, rows
    # broadcast after the node cycle that detected it (the ECU time of that feedback)
    assert abs(mine[0][0] - t_detect) < 0.015, (mine[0], t_detect)
    assert not [r for r in rows if r[1] == 0x80 and r[0] < t0]  # no false alarm before
    # and the replay of the log lists it, under its key, from the controller's address
    from quadcrawler.hardware.replay import replay_log

    replayed = replay_log(tmp_path / "bus.blf", run.controller)
    listed = [c for c in replayed.metrics()["dm1_codes"] if c["key"] == code.key]
    assert len(listed) == 1 and listed[0]["source"] == "0x80", replayed.metrics()["dm1_codes"]


def test_the_hip_tracker_gains_are_the_steady_state_kalman_filter():
    """``alpha_beta_gains`` (Kalata's closed form) against the Riccati recursion of the
    constant-velocity joint with white acceleration, iterated to its fixed point."""
    import numpy as np

    from quadcrawler.control.faults.detection import alpha_beta_gains

    for q, acc, dt in ((0.0008, 3.0, 0.01), (2 * np.pi / 2**16, 3.0, 0.01), (0.001, 0.5, 0.02)):
        F = np.array([[1.0, dt], [0.0, 1.0]])
        G = np.array([[0.5 * dt * dt], [dt]])
        Q = acc**2 * (G @ G.T)
        R = q * q / 12.0
        P = np.eye(2)
        for _ in range(20000):
            Pm = F @ P @ F.T + Q
            K = Pm[:, 0] / (Pm[0, 0] + R)
            P = (np.eye(2) - np.outer(K, [1.0, 0.0])) @ Pm
        g, h = alpha_beta_gains(q, acc, dt)
        assert g == pytest.approx(K[0], rel=1e-6) and h == pytest.approx(K[1] * dt, rel=1e-6)
    g, h = alpha_beta_gains(0.0008, 3.0, 0.01)  # the bus's: docs/control.md
    assert (round(g, 2), round(h, 2)) == (0.79, 0.59)
