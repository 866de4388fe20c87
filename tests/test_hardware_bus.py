"""Both nodes in real time on python-can's virtual bus: the loop's counters, faults, replay.

Each run is 1-2 s of bus time. Timing is asserted with generous bounds (the
machine is shared); the targets (no deadline misses, p99 latency <= 5 ms)
are printed by ``quadcrawler sil`` and belong to the benchmarks.
"""

from __future__ import annotations

import json

import can
import numpy as np
import pytest

from quadcrawler import InputError, load_machine
from quadcrawler.app.cli import main
from quadcrawler.hardware import FakeHydraulicPlant
from quadcrawler.hardware.can_bus import open_bus
from quadcrawler.hardware.node import HoldPostureController, ScriptedOperator
from quadcrawler.hardware.replay import read_log, replay_log
from quadcrawler.hardware.sil import BusEvents, BusSetup, run_bus

MACHINE = load_machine("default")


def _operator(release: float | None = None) -> ScriptedOperator:
    t = [0.0, 0.3] + ([] if release is None else [release])
    n = len(t)
    return ScriptedOperator(np.array(t), np.array([0.0] + [0.3] * (n - 1)),
                            np.array([0.0] + [0.05] * (n - 1)),
                            np.array([True, True, False][:n]))


def _run(duration: float, **kw):
    run = run_bus(FakeHydraulicPlant.for_machine(MACHINE),
                  HoldPostureController.for_machine(MACHINE), duration, **kw)
    if run.ecu_loop.deadline_misses >= 15:  # slots skipped: the process stood still >= 150 ms
        pytest.skip(f"machine too loaded for a real-time run: the ECU loop missed "
                    f"{run.ecu_loop.deadline_misses} of {run.ecu_loop.cycles} slots")
    return run


@pytest.mark.slow  # real-time bus run (wall clock)
@pytest.mark.parametrize("suffix", ["blf", "asc"])
def test_a_run_counts_its_frames_and_replays_bit_for_bit(tmp_path, suffix):
    log = tmp_path / f"bus.{suffix}"
    # a channel name ending in digits: python-can would log it as channel 12345678
    run = _run(1.5, operator=_operator(), bus=BusSetup(log_path=log, channel="qc-test-12345678"))
    m = run.metrics()
    assert m["log_errors"] == 0, m["log_error"]
    c = m["cycles"]
    assert 100 <= c <= 151 and 50 <= m["rate_hz"] <= 110  # 100 Hz, loaded machine
    held = m["cycles_held"]  # J1939: no commands for 250 ms after the claim
    assert 20 <= held <= 30 and m["frames_sent"] == 2 * (c - held)
    assert m["frames_received"] >= 10 * (c - 10)  # 9 feedback + 1 operator frame a cycle
    assert m["checksum_errors"] == 0 and m["lost_frames"] == 0 and m["latched"] is None
    assert 0 < m["latency_median_ms"] <= m["latency_p99_ms"] <= m["latency_max_ms"] < 100
    assert m["ecu"]["state"] == "RUN" and m["ecu"]["frames_received"] >= 2 * (c - held) - 4
    frames = sorted(read_log(log), key=lambda f: f.timestamp)
    # and the J1939 network frames: the three address claims (ECU, controller, operator),
    # the controller's Request for Address Claimed (from the null address) and the ECU's
    # and the operator's answers to it (claims again); no fault, so no DM1
    claims = [f for f in frames if (f.arbitration_id >> 8) & 0xFFFF == 0xEEFF]
    requests = [f for f in frames if f.arbitration_id == 0x18EAFFFE]
    assert {f.arbitration_id for f in claims} == {0x18EEFF10, 0x18EEFF80, 0x18EEFF30}
    assert len(requests) == 1 and bytes(requests[0].data) == bytes([0x00, 0xEE, 0x00])
    assert 3 <= len(claims) <= 5  # the answers may fall before the others' first claims
    assert len(frames) == (m["frames_sent"] + m["ecu"]["frames_sent"] + m["ecu"]["cycles"]
                           + len(claims) + len(requests))
    assert all(f.is_extended_id for f in frames)
    replay = replay_log(log, HoldPostureController.for_machine(MACHINE))
    # the held cycles rebuilt from the feedback before the first command (a held cycle
    # that got no feedback leaves no trace in the log: at most those are missing)
    assert replay.commands_identical and replay.cycles == c - held
    assert held - m["cycles_without_feedback"] <= replay.held_cycles <= held
    assert replay.metrics()["commands_identical"] is True
    # the logger's queue may get a command before the status frame it answers (virtual
    # puts a frame in the receivers' queues one by one): replay goes by bus timestamps
    status = [i for i, f in enumerate(frames) if f.arbitration_id == 0x10FF3F10]
    j = status[held + 2]  # commanding, before the operator drives at 0.3 s: a lag would show
    assert frames[j + 1].arbitration_id == 0x0CFF1080  # VALVE_CMD answers it
    swapped = frames[:j] + [frames[j + 1], frames[j + 2], frames[j]] + frames[j + 3:]
    reordered = tmp_path / f"reordered.{suffix}"
    with can.Logger(str(reordered)) as writer:
        for f in swapped:
            writer(f)
    assert replay_log(reordered, HoldPostureController.for_machine(MACHINE)).commands_identical
    # the comparison can fail: one recorded drive frame changed -> exactly one mismatch
    drive_id = 0x0CFF1180  # DRIVE_CMD: priority 3, PGN 0xFF11, source address 0x80
    k = [i for i, f in enumerate(frames) if f.arbitration_id == drive_id][40]
    frames[k].data = bytearray(frames[k].data)
    frames[k].data[0] ^= 0x04
    tampered = tmp_path / f"tampered.{suffix}"
    with can.Logger(str(tampered)) as writer:
        for f in frames:
            writer(f)
    bad = replay_log(tampered, HoldPostureController.for_machine(MACHINE))
    assert not bad.commands_identical and bad.mismatches == 1
    assert bad.first_mismatch["id"] == "0x0CFF1180"


@pytest.mark.slow  # real-time bus run (wall clock)
def test_controller_going_silent_closes_the_valves_and_stops_the_tracks(tmp_path):
    run = _run(1.6, operator=_operator(), events=BusEvents(controller_silent_after=1.0))
    ecu = run.ecu
    t, state = ecu.trace_t[:ecu.k], ecu.trace_state[:ecu.k]
    t_last = ecu.last_command_at
    safe = np.flatnonzero((t > t_last) & (state != 1))
    assert safe.size, "the ECU never left RUN"
    assert 0.19 < t[safe[0]] - t_last <= 0.25 + 0.05  # 200 ms watchdog, one cycle, load margin
    assert ecu.state == "SAFE_CMD_TIMEOUT"
    assert np.all(ecu.trace_spool[safe[0]:ecu.k] == 0.0)
    drive = np.abs(ecu.trace_drive[safe[0]:ecu.k])
    assert np.all(np.diff(drive, axis=0) <= 1e-12)  # only ever ramping down
    assert np.max(drive[0]) > 0.5 and np.all(drive[-1] < np.max(drive[0]))


@pytest.mark.slow  # real-time bus run (wall clock)
def test_deadman_release_stops_the_tracks_within_the_stated_deceleration():
    run = _run(1.6, operator=_operator(release=0.8))
    ecu = run.ecu
    t = ecu.trace_t[:ecu.k] - ecu.trace_t[0]
    drive = np.abs(ecu.trace_drive[:ecu.k])
    v0 = drive[(t > 0.6) & (t < 0.8)].max(axis=0)  # per leg (a turn: they differ)
    assert np.all(v0 > 0.5)
    later = t > 0.8 + 0.05
    # never faster than the stated 4 rad/s^2 (two 10 ms cycles of phase margin)
    assert np.all(drive[later] >= v0 - 4.0 * (t[later] - 0.8 + 0.02)[:, None] - 1e-9)
    assert np.all(drive[t > 0.8 + v0.max() / 4.0 + 0.15] == 0.0)
    assert run.node.latched is None and ecu.state == "RUN" and run.node.stopping


def test_bus_shut_down_under_the_controller_is_a_clear_error_and_a_safe_state():
    run = _run(1.5, operator=_operator(), events=BusEvents(bus_off_at=("controller", 0.7)))
    m = run.metrics()
    assert m["latched"] == "bus_error"
    assert m["error"].startswith("CAN bus error on the controller side")
    assert run.ecu.state == "SAFE_CMD_TIMEOUT" and np.all(run.ecu.spool == 0.0)


def test_unknown_interface_or_missing_channel_is_one_input_error():
    with pytest.raises(InputError, match="key '--bus': unknown CAN interface"):
        open_bus("no-such-interface", "x")
    with pytest.raises(InputError, match="did you mean 'virtual'"):
        open_bus("virtuall", "x")
    with pytest.raises(InputError, match="key '--channel'") as info:  # no such device here
        open_bus("socketcan", "qcnosuch0")
    assert "\n" not in info.value.one_line()


def test_cli_sil_then_replay(tmp_path, capsys):
    out = tmp_path / "sil"
    assert main(["sil", "--duration", "1", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    for key in ("deadline_misses", "latency_p99_ms", "frames_sent", "frames_received",
                "checksum_errors"):
        assert key in m
    assert (out / "bus.blf").is_file()
    assert main(["replay", str(out / "bus.blf"), "--out", str(tmp_path / "rp")]) == 0
    r = json.loads((tmp_path / "rp" / "metrics.json").read_text())
    assert r["commands_identical"] is True and r["frames"] > 0
    assert (tmp_path / "rp" / "commands.png").stat().st_size > 1000
    capsys.readouterr()
    bad = tmp_path / "bad.blf"
    bad.write_bytes(b"LOGG" + bytes(200))
    assert main(["replay", str(bad), "--out", str(tmp_path / "rp2")]) == 2
    assert main(["sil", "--bus", "nope", "--channel", "x", "--out", str(tmp_path / "s2")]) == 2
    (tmp_path / "bad.dbc").write_text("BO_ this is not a dbc\n")
    assert main(["replay", str(out / "bus.blf"), "--dbc", str(tmp_path / "bad.dbc"),
                 "--out", str(tmp_path / "rp3")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("quadcrawler: error: ") for e in err)
    assert "bad.dbc: not a valid DBC file" in err[2]
    assert not (tmp_path / "rp2").exists() and not (tmp_path / "s2").exists()


@pytest.mark.slow  # real-time bus run (wall clock)
def test_cli_controller_alone_against_an_ecu_elsewhere_on_the_bus(tmp_path, capsys):
    import threading
    import uuid

    from quadcrawler.hardware.codec import FrameCodec
    from quadcrawler.hardware.ecu import EcuEmulator
    from quadcrawler.hardware.loop import run_fixed_rate

    channel = f"ecu-{uuid.uuid4().hex[:8]}"
    ecu_bus, op_bus = open_bus("virtual", channel), open_bus("virtual", channel)
    ecu = EcuEmulator(FakeHydraulicPlant.for_machine(MACHINE), ecu_bus, trace_cycles=400)
    codec, op = FrameCodec(), _operator()

    done = threading.Event()  # the controller has ended

    def machine(now, k):
        op_bus.send(codec.encode("OPERATOR_CMD", op.values(0.01 * k)))
        go_on = ecu.cycle(now)
        return go_on and not (done.is_set() and ecu.state == "SAFE_CMD_TIMEOUT")

    # the ECU elsewhere runs on after the controller, as a machine on a bench does, until
    # its watchdog has closed the valves (a fixed 2 s run ended before a controller that
    # compiled its kernels first had run); the controller must end after its --duration
    # although the ECU goes on sending
    thread = threading.Thread(target=run_fixed_rate, args=(machine, 0.01, 120.0))
    thread.start()
    try:
        out = tmp_path / "ctl"
        code = main(["controller", "--bus", "virtual", "--channel", channel, "--duration",
                     "1.2", "--out", str(out)])
    finally:
        done.set()
        thread.join()
        ecu_bus.shutdown()
        op_bus.shutdown()
    assert code == 0, capsys.readouterr().err
    m = json.loads((out / "metrics.json").read_text())
    held = m["cycles_held"]  # J1939: no commands for 250 ms after the claim
    assert m["latched"] is None and m["cycles"] >= 80 and m["frames_sent"] == 2 * (
        m["cycles"] - held) and 20 <= held <= 80  # 25 at 100 Hz; more where a late node caught up
    assert m["cycles_without_feedback"] <= 3  # the first cycle or two, before the ECU answers
    assert ecu.frames_received >= 2 * (m["cycles"] - held) - 4
    # RUN while the node ran; after it ended (the ECU runs on) the watchdog closed the valves
    t, st = ecu.trace_t[:ecu.k], ecu.trace_state[:ecu.k]
    during = (t > t[np.argmax(st == 1)]) & (t <= ecu.last_command_at)
    assert during.sum() >= 70 and np.all(st[during] == 1)
    assert ecu.state == "SAFE_CMD_TIMEOUT" and ecu.safe_since - ecu.last_command_at > 0.19
    # the node's own log (what it took off its bus, in that order, its sends marked as sent)
    side = json.loads((out / "bus.blf.json").read_text())
    assert side["view"] == "node" and side["controller"]["kind"] == "stand-in"
    replay = replay_log(out / "bus.blf", HoldPostureController.for_machine(MACHINE),
                        view="node")
    assert replay.commands_identical and replay.cycles == m["cycles"] - held
    assert held - m["cycles_without_feedback"] <= replay.held_cycles <= held
    assert main(["controller", "--bus", "nosuch", "--channel", "x", "--out",
                 str(tmp_path / "c2")]) == 2


def test_bus_events_name_a_side_and_run_bus_refuses_what_it_cannot_do():
    with pytest.raises(ValueError, match="'controller' or 'ecu'"):
        BusEvents(bus_off_at=("operator", 1.0))
    plant = FakeHydraulicPlant.for_machine(MACHINE)
    ctrl = HoldPostureController.for_machine(MACHINE)
    for events in (BusEvents(bus_off_at=("ecu", 1.0)), BusEvents(deadman_release=1.0)):
        with pytest.raises(ValueError, match="run_bus"):
            run_bus(plant, ctrl, 1.0, events=events)


def test_a_second_machine_on_a_channel_is_refused_and_a_bad_interface_exits_2(tmp_path, capsys):
    import threading
    import uuid

    from quadcrawler.hardware.codec import FrameCodec
    from quadcrawler.hardware.machine_node import check_no_other_machine

    channel = f"m-{uuid.uuid4().hex[:8]}"
    check_no_other_machine("virtual", channel, listen=0.05)  # a quiet channel is fine
    bus, codec, stop = open_bus("virtual", channel), FrameCodec(), threading.Event()
    status = {"EcuTime": 0.0, "EcuState": 1.0, "CmdChecksumErrors": 0.0, "ValvesClosed": 1.0,
              "ImuValid": 1.0, "HipValid": 1.0, "StrokeValid": 1.0, "SprocketValid": 1.0,
              "PressureValid": 1.0, "DriveValid": 1.0}

    def other_machine() -> None:
        while not stop.wait(0.01):
            bus.send(codec.encode("ECU_STATUS", status))

    thread = threading.Thread(target=other_machine)
    thread.start()
    try:
        with pytest.raises(InputError, match="another machine"):
            check_no_other_machine("virtual", channel, listen=0.3)
    finally:
        stop.set()
        thread.join()
        bus.shutdown()
    assert main(["machine", "course", "--bus", "nosuch", "--channel", "x", "--out",
                 str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--bus" in err[0] and not (tmp_path / "m").exists()


def test_udp_multicast_bus_sees_only_the_other_nodes_frames():
    # python-can's udp_multicast bus receives its own frames back (the group's loopback);
    # open_bus drops them by count, so a node sees what it would on CAN, and a second node
    # sending the very same frame (a clone on the same address) is still seen once
    import random

    import can

    from quadcrawler.hardware.can_bus import open_bus

    group = f"239.74.{random.randrange(1, 250)}.{random.randrange(1, 250)}"
    port = random.randrange(40000, 60000)
    a, b = (open_bus("udp_multicast", group, port=port) for _ in range(2))
    try:
        frame = can.Message(arbitration_id=0x18EEFF80, data=bytes(range(8)), is_extended_id=True)
        a.send(frame)
        got = b.recv(1.0)
        assert got is not None and bytes(got.data) == bytes(range(8))
        assert a.recv(0.3) is None  # its own frame, dropped
        a.send(frame)
        b.send(frame)  # the clone's frame: equal to a's
        seen_a = [m for m in iter(lambda: a.recv(0.3), None)]
        seen_b = [m for m in iter(lambda: b.recv(0.3), None)]
        assert len(seen_a) == 1 and len(seen_b) == 1  # each sees the other's one frame
    finally:
        a.shutdown()
        b.shutdown()
