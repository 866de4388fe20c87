"""Watchdogs on both sides of the bus, in lockstep (one thread, a stated clock): deterministic.

The ECU emulator and the controller node each have their own python-can
``virtual`` bus object on one channel and share nothing but frames; the test
steps them in turn at 10 ms, so every threshold is checked to the cycle.
"""

from __future__ import annotations

import dataclasses
import time
import uuid

import can
import numpy as np
import pytest

from quadcrawler import load_machine
from quadcrawler.hardware import ActuatorCommand, FakeHydraulicPlant
from quadcrawler.hardware.can_bus import CanHardware, ControllerEndpoint
from quadcrawler.hardware.codec import FrameCodec
from quadcrawler.hardware.ecu import EcuEmulator, EcuSettings, FeedbackFault
from quadcrawler.hardware.node import ControllerNode, HoldPostureController, ScriptedOperator

MACHINE = load_machine("default")
T = 0.01


@pytest.fixture
def buses():
    channel = f"test-{uuid.uuid4().hex[:8]}"
    made = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    yield made
    for b in made:
        b.shutdown()


def _driving(v: float = 0.3, release: float | None = None) -> ScriptedOperator:
    t = [0.0] if release is None else [0.0, release]
    return ScriptedOperator(np.array(t), np.full(len(t), v), np.zeros(len(t)),
                            np.array([True, False][:len(t)]))


class Lockstep:
    """ECU, operator and controller node stepped in turn; the controller catches up on
    queued feedback cycles as the real-time node does."""

    def __init__(self, buses, fault=None, operator=None, ecu_settings=None) -> None:
        ecu_bus, ctl_bus, op_bus = buses
        self.plant = FakeHydraulicPlant.for_machine(MACHINE)
        self.ecu = EcuEmulator(self.plant, ecu_bus, ecu_settings, fault, trace_cycles=1000)
        self.hw = CanHardware(ctl_bus)
        self.node = ControllerNode(HoldPostureController.for_machine(MACHINE))
        self.op_bus = op_bus
        self.op_codec = FrameCodec()
        self.operator = operator or _driving(0.0)
        self.k = 0
        self.sent_cycles = 0

    def step(self, n: int = 1, send: bool = True) -> None:
        for _ in range(n):
            t = self.k * T
            self.op_bus.send(self.op_codec.encode("OPERATOR_CMD", self.operator.values(t)))
            self.ecu.cycle(t)
            got = False
            while self.hw.wait_feedback(time.monotonic()) is not None:
                got = True
                self._command(True, send)
            if not got:
                self._command(False, send)
            self.k += 1

    def _command(self, burst: bool, send: bool) -> None:
        cmd = self.node.cycle(self.hw.endpoint, burst)
        if send:
            self.hw.write(cmd)
            self.sent_cycles += 1


def test_ecu_closes_valves_and_ramps_tracks_when_commands_stop(buses):
    run = Lockstep(buses, operator=_driving(0.3))
    run.step(100)
    ecu = run.ecu
    assert ecu.state == "RUN" and np.all(ecu.drive == pytest.approx(1.0, abs=0.01))  # 0.3/0.3
    t_last = ecu.last_command_at
    run.step(60, send=False)
    trace_t, state = ecu.trace_t[:ecu.k], ecu.trace_state[:ecu.k]
    safe = np.flatnonzero((trace_t > t_last) & (state != 1))
    t_safe = trace_t[safe[0]]
    assert 0.2 < t_safe - t_last <= 0.25  # detected on the first cycle past 200 ms
    assert ecu.state == "SAFE_CMD_TIMEOUT"
    after = slice(safe[0], ecu.k)
    assert np.all(ecu.trace_spool[after] == 0.0)
    drive = ecu.trace_drive[after, 0]
    steps = -np.diff(drive)
    assert np.all(steps >= 0.0) and np.max(steps) <= EcuSettings().track_deceleration * T + 1e-12
    stop_at = np.flatnonzero(drive == 0.0)[0]
    assert trace_t[safe[0] + stop_at] - t_safe == pytest.approx(1.0 / 4.0, abs=2 * T)
    assert ecu.trace_rate[ecu.k - 1, 0] < 0.1 * ecu.trace_rate[safe[0], 0]  # the plant slows


def test_ecu_latches_on_a_stopped_alive_counter_and_on_repeated_checksum_errors(buses):
    ecu_bus, tx, _ = buses
    ecu = EcuEmulator(FakeHydraulicPlant.for_machine(MACHINE), ecu_bus)
    ep = ControllerEndpoint()
    cmd = ActuatorCommand(np.zeros(4), np.zeros(4))
    for k in range(5):
        for f in ep.encode(cmd):
            tx.send(f)
        ecu.cycle(k * T)
    assert ecu.state == "RUN"
    frozen = ep.encode(cmd)
    for k in range(5, 9):  # the same frames again: counters stopped (fresher than 200 ms)
        for f in frozen:
            tx.send(f)
        ecu.cycle(k * T)
    assert ecu.state == "SAFE_ALIVE"
    # re-armed by fresh, all-zero commands for 100 ms; then 3 corrupted frames latch again
    for k in range(9, 25):
        for f in ep.encode(cmd):
            tx.send(f)
        ecu.cycle(k * T)
    assert ecu.state == "RUN"
    for k in range(25, 28):
        valve, drive = ep.encode(cmd)
        valve.data = bytes([valve.data[0] ^ 0x80]) + bytes(valve.data[1:])
        tx.send(valve)
        tx.send(drive)
        ecu.cycle(k * T)
        assert ecu.state == ("SAFE_CHECKSUM" if k == 27 else "RUN")
    assert ecu.checksum_errors == 3


def test_ecu_obeys_the_safe_stop_bit(buses):
    ecu_bus, tx, _ = buses
    ecu = EcuEmulator(FakeHydraulicPlant.for_machine(MACHINE), ecu_bus)
    ep = ControllerEndpoint()
    for k in range(3):
        for f in ep.encode(ActuatorCommand(np.full(4, 20.0), np.ones(4))):
            tx.send(f)
        ecu.cycle(k * T)
    assert ecu.state == "RUN" and ecu.spool[0] == pytest.approx(20.0)
    for f in ep.encode(ActuatorCommand(np.full(4, 20.0), np.ones(4), safe=True)):
        tx.send(f)
    ecu.cycle(3 * T)
    assert ecu.state == "SAFE_STOP_REQUEST" and np.all(ecu.spool == 0.0)


@pytest.mark.parametrize("kind, detected", [
    ("drop", lambda r: r.hw.endpoint.alive.lost == 1),
    ("duplicate", lambda r: r.hw.endpoint.alive.repeats == 1),
    ("corrupt", lambda r: r.hw.endpoint.checksum_errors == 1),
    ("delay", lambda r: r.node.max_cycles_without_feedback == 5
     and any("late by 5" in e for _, e in r.node.events)),
])
def test_a_faulty_feedback_frame_is_detected_and_survived(buses, kind, detected):
    run = Lockstep(buses, fault=FeedbackFault(kind, cycle=50), operator=_driving(0.3))
    run.step(120)
    assert detected(run), kind
    assert run.node.latched is None and run.ecu.state == "RUN"
    assert run.hw.endpoint.feedback().usable and all(run.hw.endpoint.sensor_frame().valid)
    np.testing.assert_allclose(run.plant.alpha, np.radians(60.0), atol=1e-3)  # posture held
    assert np.all(run.ecu.drive == pytest.approx(1.0, abs=0.01))


def test_a_fault_free_run_detects_nothing(buses):
    run = Lockstep(buses, operator=_driving(0.3))
    run.step(120)
    ep = run.hw.endpoint
    assert (ep.alive.lost, ep.alive.repeats, ep.checksum_errors) == (0, 0, 0)
    assert run.node.max_cycles_without_feedback == 0 and run.node.latched is None


@pytest.mark.parametrize("fault, reason", [
    (FeedbackFault("corrupt", cycle=50, cycles=3), "HIP_ENC: 3 checksum failures in a row"),
    (FeedbackFault("freeze_counter", cycle=50), "HIP_ENC: alive counter stopped"),
    (FeedbackFault("drop", cycle=50, cycles=100), "feedback stale"),
])
def test_the_controller_latches_its_safe_state(buses, fault, reason):
    run = Lockstep(buses, fault=fault, operator=_driving(0.3))
    run.step(80)
    assert run.node.latched == reason
    assert run.ecu.state == "SAFE_STOP_REQUEST"  # the controller's SafeStop reached the ECU
    assert np.all(run.ecu.spool == 0.0)
    run.step(40)
    assert np.all(run.ecu.drive == 0.0)  # ramped down


def test_deadman_released_is_a_controlled_stop_at_the_stated_deceleration(buses):
    run = Lockstep(buses, operator=_driving(0.3, release=0.6))
    run.step(100)
    ecu = run.ecu
    t, drive = ecu.trace_t[:ecu.k], ecu.trace_drive[:ecu.k, 0]
    before = drive[t < 0.6]
    assert before[-1] == pytest.approx(1.0, abs=0.01)
    after = drive[t >= 0.6]
    steps = -np.diff(after)
    assert np.all(steps >= -1e-12) and np.max(steps) <= 4.0 * T + 0.005 + 1e-9  # 4 rad/s^2
    t_zero = t[t >= 0.6][np.flatnonzero(after == 0.0)[0]]
    assert t_zero - 0.6 <= 1.0 / 4.0 + 3 * T
    assert run.node.latched is None and ecu.state == "RUN" and run.node.stopping
    assert np.all(ecu.spool == 0.0)


class _FailingImu(FakeHydraulicPlant):
    """The fake plant whose sensors report not valid from 0.5 s."""

    def read(self):
        frame = super().read()
        ok = bool(self.time < 0.5)
        return dataclasses.replace(frame, valid=(ok, True, True, True, True))


def test_sensors_flagged_invalid_make_a_controlled_stop_without_calling_the_controller(buses):
    run = Lockstep(buses, operator=_driving(0.3))
    plant = _FailingImu(run.plant.hydraulics, run.plant.alpha_limits, run.plant.alpha0)
    run.ecu.plant = run.plant = plant
    calls = []
    inner = run.node.controller
    run.node.controller = lambda f, op: calls.append(f.valid[0]) or inner(f, op)
    run.step(100)
    assert all(calls) and len(calls) < 60
    assert run.node.stopping and run.node.latched is None
    assert any("sensors not valid: imu_invalid" in e for _, e in run.node.events)
    assert np.all(run.ecu.spool == 0.0) and np.all(run.ecu.drive == 0.0)


def test_bus_shut_down_under_the_ecu_is_a_clear_error_and_both_sides_go_safe(buses):
    run = Lockstep(buses, operator=_driving(0.3))
    run.step(30)
    buses[0].shutdown()
    assert run.ecu.cycle(run.k * T) is False
    assert run.ecu.error.startswith("CAN bus error on the ECU side")
    assert run.ecu.state == "SAFE_CMD_TIMEOUT"
    for _ in range(12):  # the controller hears nothing more
        run.node.cycle(run.hw.endpoint, run.hw.wait_feedback(time.monotonic()) is not None)
    assert run.node.latched == "feedback stale"


def test_a_non_finite_command_never_reaches_the_bus(buses):
    """A controller that answers NaN: the node latches and sends the stop instead."""
    from types import SimpleNamespace

    run = Lockstep(buses, operator=_driving(0.3))
    inner = run.node.controller
    calls = []

    def nan_after_30(frame, op):
        calls.append(frame.t)
        if len(calls) < 30:
            return inner(frame, op)
        return SimpleNamespace(spool_percent=np.full(4, np.nan), drive_rad_s=np.zeros(4))

    run.node.controller = nan_after_30
    run.step(60)
    assert run.node.latched == "non-finite command from the controller"
    assert run.ecu.state == "SAFE_STOP_REQUEST" and np.all(run.ecu.spool == 0.0)
    assert np.all(np.isfinite(run.ecu.spool)) and np.all(np.isfinite(run.ecu.drive))
    with pytest.raises(ValueError, match="must be finite"):
        ActuatorCommand(np.array([0.0, np.inf, 0.0, 0.0]), np.zeros(4))
