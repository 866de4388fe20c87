"""The controller node's fast path: the packed codec and endpoint against cantools and the
plain endpoint, the leg-by-leg valve map against the NumPy one, an allocation-free cycle,
the frozen collector, the real-time options, the latency from bus timestamps."""

from __future__ import annotations

import gc
import itertools
import math
import os
import tracemalloc
import uuid

import can
import numpy as np
import pytest

from quadcrawler.app.cli import main
from quadcrawler.hardware.actuators import drive_command, spool_from_joint_rate
from quadcrawler.hardware.can_bus import ControllerEndpoint, open_bus
from quadcrawler.hardware.codec import FrameCodec, PackedCodec
from quadcrawler.hardware.dbc import crc8_j1850
from quadcrawler.hardware.interface import ActuatorCommand
from quadcrawler.hardware.loop import paused_gc, realtime_setup
from quadcrawler.hardware.node import ControllerNode, command_latency
from quadcrawler.hardware.posture import PostureController, ValveMap
from quadcrawler.hardware.replay import read_log
from quadcrawler.hardware.sil import BusSetup, run_engine_sil
from quadcrawler.scenario import load_scenario

COURSE = load_scenario("course")


def _with_crc(payload: bytes) -> bytes:
    return payload[:7] + bytes([crc8_j1850(payload[:7])])


def test_packed_decoding_is_cantools_decoding_on_every_message():
    ref = FrameCodec()
    pc = PackedCodec(ref.db)
    rng = np.random.default_rng(3)
    patterns = [bytes(8), b"\xff" * 8, b"\x80" * 8, b"\x7f" * 8, b"\x55" * 8, b"\xaa" * 8]
    patterns += [rng.integers(0, 256, 8, dtype=np.uint8).tobytes() for _ in range(200)]
    for i, m in enumerate(ref.db.messages):
        assert pc.supports(m.name)
        assert pc.checked[i] == (m.name != "SSI2")  # the standard message: no counter, CRC
        out = [math.nan] * len(pc.signal_names[i])
        for raw in patterns:  # every bit pattern: signs, raw values past the DBC's min/max
            data = _with_crc(raw) if pc.checked[i] else raw
            d = ref.decode(can.Message(arbitration_id=m.frame_id, data=data,
                                       is_extended_id=True))
            assert d.status == "ok"
            counter = pc.decode_into(i, data, out)
            if pc.checked[i]:
                assert counter == d.counter == pc.counter(i, data)
            assert out == [d.values[s] for s in pc.signal_names[i]], (m.name, data.hex())


def test_packed_encoding_is_cantools_encoding_on_every_message_in_and_out_of_range():
    ref = FrameCodec()
    pc = PackedCodec(ref.db)
    rng = np.random.default_rng(4)
    for i, m in enumerate(ref.db.messages):
        names = pc.signal_names[i]
        sigs = {s.name: s for s in m.signals}
        cases = [[0.0] * len(names), [math.nan] * len(names), [math.inf] * len(names),
                 [-math.inf] * len(names), [1e9] * len(names), [-1e9] * len(names),
                 [sigs[n].minimum for n in names], [sigs[n].maximum for n in names]]
        for _ in range(60):
            cases.append([float(rng.uniform(1.2 * sigs[n].minimum - 1, 1.2 * sigs[n].maximum + 1))
                          for n in names])
        for values in cases:  # 68 frames: the alive counter wraps too
            a = ref.encode(m.name, dict(zip(names, values, strict=True)))
            b = pc.encode(i, values)
            assert (b.arbitration_id, bytes(b.data), b.is_extended_id) == (
                a.arbitration_id, bytes(a.data), True), (m.name, values)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The DBC's frames of a 4 s lockstep course on the kinematic engine, per controller
    cycle (the J1939 network frames, address claims, left out: the endpoints here have no
    network part)."""
    log = tmp_path_factory.mktemp("rt") / "bus.blf"
    run_engine_sil(COURSE, "kinematic", duration=4.0, bus=BusSetup(log_path=log))
    ep = ControllerEndpoint()
    known = {m.frame_id for m in ep.codec.db.messages}
    frames = sorted((f for f in read_log(log) if f.arbitration_id in known),
                    key=lambda f: f.timestamp)
    groups, pending = [], []
    for f in frames:
        if ep.is_command(f):
            if f.arbitration_id == ep.codec.frame_ids["VALVE_CMD"]:
                groups.append(pending)
                pending = []
        else:
            pending.append(f)
    # the cycles held back before the first command (the J1939 hold-off): one a burst
    status, first, held = ep.codec.frame_ids["ECU_STATUS"], groups[0], []
    while sum(f.arbitration_id == status for f in first) > 1:
        k = next(j for j, f in enumerate(first) if f.arbitration_id == status)
        held.append(first[:k + 1])
        first = first[k + 1:]
    assert len(held) >= 25  # 250 ms at 10 ms
    return held + [first] + groups[1:]


def _with_ssi2(groups):
    """The groups with the inclinometer's SSI2 frame before each ECU_STATUS (the ECU's
    rule, from the group's IMU_ACCEL), its figures of merit degraded in cycles 200-209 and
    no SSI2 at all in cycles 250-269 (stale after 10)."""
    from quadcrawler.hardware.ecu import ssi2_values

    codec = FrameCodec()
    status, accel = codec.frame_ids["ECU_STATUS"], codec.frame_ids["IMU_ACCEL"]
    out = []
    for k, g in enumerate(groups):
        g2, a = [], None
        for f in g:
            if f.arbitration_id == accel and codec.decode(f).status == "ok":
                a = codec.decode(f).values
            if f.arbitration_id == status and a is not None and not 250 <= k < 270:
                vals = ssi2_values([a["AccelX"], a["AccelY"], a["AccelZ"]], True)
                if 200 <= k < 210:
                    vals["RollFigureOfMerit"] = 1.0
                g2.append(codec.encode("SSI2", vals))
            g2.append(f)
        out.append(g2)
    return out


def _faulty(groups):
    """The recorded cycles with faults: a lost frame, a corrupted one, a repeat, an unknown
    identifier, and 14 cycles without hip frames near the end (stale: the node latches)."""
    out = []
    for k, g in enumerate(groups):
        g = list(g)
        if k == 40:
            g = g[1:]
        elif k == 60:
            f = g[2]
            g[2] = can.Message(arbitration_id=f.arbitration_id, is_extended_id=True,
                               data=bytes([f.data[0] ^ 1]) + bytes(f.data[1:]),
                               timestamp=f.timestamp)
        elif k == 80:
            g = [*g[:3], g[2], *g[3:]]
        elif k == 100:
            g = [can.Message(arbitration_id=0x18FFEE99, is_extended_id=True, data=bytes(8)), *g]
        hip = 0x10FF3210  # HIP_ENC
        if 350 <= k < 364:
            g = [f for f in g if f.arbitration_id != hip]
        out.append(g)
    return out


def test_packed_endpoint_and_node_agree_with_the_reference_on_recorded_frames(recorded):
    groups = _with_ssi2(_faulty(recorded))
    eps = [ControllerEndpoint(), ControllerEndpoint(reference=True)]
    assert not eps[0].reference and eps[1].reference
    ctrls = [PostureController(COURSE), PostureController(COURSE)]
    nodes = [ControllerNode(c) for c in ctrls]
    saw_flags = set()
    tilts = []
    for g in groups:
        bursts = [any([ep.accept(f) for f in g]) for ep in eps]
        assert bursts[0] == bursts[1]
        fa, fb = eps[0].feedback(), eps[1].feedback()
        assert (fa.ecu_state, fa.flags, fa.frame.valid, fa.frame.t) == (
            fb.ecu_state, fb.flags, fb.frame.valid, fb.frame.t)
        assert (fa.tilt is None) == (fb.tilt is None)
        if fa.tilt is not None:
            np.testing.assert_array_equal(fa.tilt, fb.tilt)
            # the inclinometer's tilt is the accelerometer's, to SSI2's resolution
            f = fa.frame.accel_b
            roll, pitch = math.atan2(f[1], f[2]), math.atan2(-f[0], math.hypot(f[1], f[2]))
            if any(f.arbitration_id == 0x0CF029E2 for f in g):  # this cycle's (else held)
                assert abs(fa.tilt[0] - roll) < 1e-6 and abs(fa.tilt[1] - pitch) < 1e-6
        tilts.append(fa.tilt is not None)
        saw_flags.update(fa.flags)
        for name in ("gyro_b", "accel_b", "alpha", "stroke", "beta", "pressure",
                     "drive_torque"):  # the same floats: the same operations in one process
            np.testing.assert_array_equal(getattr(fa.frame, name), getattr(fb.frame, name))
        assert eps[0].operator() == eps[1].operator()
        assert eps[0].any_stale() == bool(eps[1].stale())
        cmds = [n.cycle(ep, b) for n, ep, b in zip(nodes, eps, bursts, strict=True)]
        np.testing.assert_array_equal(cmds[0].spool_percent, cmds[1].spool_percent)
        np.testing.assert_array_equal(cmds[0].drive_rad_s, cmds[1].drive_rad_s)
        frames = [ep.encode(c) for ep, c in zip(eps, cmds, strict=True)]
        assert [bytes(f.data) for f in frames[0]] == [bytes(f.data) for f in frames[1]]
    for a in ("frames_received", "checksum_errors", "unknown_frames", "cycle", "ssi2_frames"):
        assert getattr(eps[0], a) == getattr(eps[1], a), a
    # SSI2 usable, but not while a figure of merit is degraded, nor once stale
    assert sum(tilts) > 300 and not any(tilts[200:210]) and all(tilts[190:200])
    assert all(tilts[250:260]) and not any(tilts[261:270]) and all(tilts[271:280])
    assert (eps[0].alive.lost, eps[0].alive.repeats) == (eps[1].alive.lost,
                                                          eps[1].alive.repeats) == (16, 1)
    # lost: the dropped frame, the corrupted one (skipped), the 14 hip frames left out
    assert eps[0].checksum_errors == 1 and eps[0].unknown_frames == 1
    assert "hip_enc_stale" in saw_flags  # the flags path was taken
    assert nodes[0].events == nodes[1].events and nodes[0].latched == "feedback stale"
    assert ctrls[0].estimates == ctrls[1].estimates and len(ctrls[0].estimates) > 300
    assert max(abs(np.degrees(r)) for _, r, _, _ in ctrls[0].estimates) < 5.0  # it controlled


def test_valve_map_is_the_numpy_mapping_leg_by_leg():
    ctrl = PostureController(COURSE)
    vm = ValveMap(ctrl.valve, ctrl.hydraulics)
    m = COURSE.machine
    rng = np.random.default_rng(5)
    zero = ctrl.valve.zero_flow / float(np.max(ctrl.hydraulics.cap_area))
    for k in range(400):
        alpha = rng.uniform(m.alpha_lower, m.alpha_upper)
        scale = [1e-6 * zero, 0.3, 3.0, 100.0][k % 4]  # below zero flow, linear, saturated
        rate = scale * rng.standard_normal(4)
        rate[k % 4] = 0.0
        want = spool_from_joint_rate(ctrl.valve, ctrl.hydraulics, alpha, rate)
        np.testing.assert_allclose(vm.spool(alpha, rate), want, rtol=1e-12, atol=1e-12)
        sprocket = 30.0 * rng.standard_normal(4)
        np.testing.assert_array_equal(vm.drive(sprocket), drive_command(ctrl.valve, sprocket))
    got = vm.spool(m.alpha_lower, np.array([math.nan, 0.1, -0.1, 0.0]))
    assert math.isnan(got[0]) and got[3] == 0.0 and got[1] > 0.0 > got[2]
    # one value by hand: the deadband offset plus the open part, cap side for + flow
    h, v = ctrl.hydraulics, ctrl.valve
    theta = float(h.theta0[1] + m.alpha_lower[1])
    length = math.sqrt(h.a[1] ** 2 + h.c[1] ** 2 - 2 * h.a[1] * h.c[1] * math.cos(theta))
    q = float(h.cap_area[1]) * h.a[1] * h.c[1] * math.sin(theta) / length * 0.1
    d = v.deadband_percent
    assert got[1] == pytest.approx(min(d + (100 - d) * q / v.max_flow, 100.0), rel=1e-12)


def test_the_node_cycle_allocates_nothing_that_outlives_it(recorded):
    """decode, estimator, controller, valve map, encode and send, after a warm-up: the
    package's own memory (tracemalloc, filtered to quadcrawler's files) does not grow, and
    the cycles leave no reference cycles behind (the collector is off while the node runs).

    Both snapshots follow a full collection, which also empties CPython's free lists (a
    freed float or small tuple stays allocated on its type's free list, up to 100 floats
    and 2000 tuples of each length: without the collection those show as growth, bounded
    but up to ~200 KiB). The bound, 2 KiB over 300 cycles: objects the cycle keeps
    replace ones of the same size (the latest Estimate, the cached BusFeedback and
    OperatorInput), which can move a few hundred bytes between the snapshots' lines; a
    leak of one float (24 B) per cycle would be 7 KiB."""
    ep = ControllerEndpoint()
    ctrl = PostureController(COURSE)
    node = ControllerNode(ctrl)
    bus = open_bus("virtual", f"rt-{uuid.uuid4().hex[:8]}")  # sends to no one
    try:
        def cycles(groups):
            for g in groups:
                burst = False
                for f in g:
                    burst = ep.accept(f) or burst
                cmd = node.cycle(ep, burst)
                for f in ep.encode(cmd):
                    bus.send(f)

        warm, measured = recorded[:100], recorded[100:400]
        assert len(measured) == 300
        with paused_gc():
            tracemalloc.start()
            try:
                cycles(warm)
                gc.collect()
                before = tracemalloc.take_snapshot()
                cycles(measured)
                gc.set_debug(gc.DEBUG_SAVEALL)  # unreachable cycles kept in gc.garbage
                try:
                    gc.collect()
                    garbage = list(gc.garbage)
                    gc.garbage.clear()
                finally:
                    gc.set_debug(0)
                after = tracemalloc.take_snapshot()
            finally:
                tracemalloc.stop()
    finally:
        bus.shutdown()
    mine = [tracemalloc.Filter(True, "*quadcrawler*")]
    diff = after.filter_traces(mine).compare_to(before.filter_traces(mine), "lineno")
    growth = sum(d.size_diff for d in diff)
    assert garbage == []
    assert growth <= 2048, [str(d) for d in diff[:5]]
    assert node.latched is None and ctrl.status_counts.get("ok", 0) > 250


def test_paused_gc_freezes_the_heap_and_restores_the_collector():
    assert gc.isenabled()
    with paused_gc():
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        with paused_gc():  # nested: the outer one's state stands
            assert not gc.isenabled()
        assert not gc.isenabled() and gc.get_freeze_count() > 0
    assert gc.isenabled() and gc.get_freeze_count() == 0


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux scheduling calls")
def test_realtime_setup_pins_or_warns_in_one_line_and_goes_on():
    before = os.sched_getaffinity(0)
    try:
        assert realtime_setup(cpu=min(before)) == []
        assert os.sched_getaffinity(0) == {min(before)}
        os.sched_setaffinity(0, before)
        warnings = realtime_setup(cpu=100_000, priority=0)  # no such core; FIFO needs >= 1
        assert len(warnings) == 2 and all("\n" not in w for w in warnings)
        assert "CPU 100000" in warnings[0] and "SCHED_FIFO 0" in warnings[1]
        assert os.sched_getaffinity(0) == before
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        os.sched_setaffinity(0, before)


def test_command_latency_from_bus_timestamps_by_hand():
    status, valve, drive = 0x10FF3F10, 0x0CFF1080, 0x0CFF1180

    def f(i, t):
        return can.Message(arbitration_id=i, is_extended_id=True, data=bytes(8), timestamp=t)

    frames = [f(status, 100.0), f(valve, 100.0003), f(drive, 100.0005),  # 0.5 ms
              f(status, 100.01),  # unanswered
              f(drive, 100.0207), f(status, 100.02), f(valve, 100.0204), f(drive, 100.0207)]
    m = command_latency(frames, status, {valve, drive})
    assert m["bus_cycles_answered"] == 2 and m["bus_cycles_unanswered"] == 1
    assert m["bus_latency_max_ms"] == pytest.approx(0.7)
    assert m["bus_latency_median_ms"] == pytest.approx(0.6)
    assert command_latency([], status, {valve})["bus_latency_p99_ms"] is None


@pytest.mark.parametrize("args, key", [(["--cpu", "-1"], "--cpu"),
                                       (["--realtime-priority", "0"], "--realtime-priority"),
                                       (["--realtime-priority", "100"], "--realtime-priority")])
@pytest.mark.parametrize("command", [["controller"],
                                     ["machine", "course", "--engine", "kinematic"]])
def test_cli_bus_processes_refuse_a_bad_core_or_priority(tmp_path, capsys, args, key, command):
    code = main([*command, "--bus", "virtual", "--channel", f"x-{tmp_path.name}", *args,
                 "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and key in err[0]
    assert not (tmp_path / "c").exists()


def test_frame_ids_used_here_are_the_shipped_ones():
    ids = FrameCodec().frame_ids
    assert (ids["ECU_STATUS"], ids["VALVE_CMD"], ids["DRIVE_CMD"], ids["HIP_ENC"]) == (
        0x10FF3F10, 0x0CFF1080, 0x0CFF1180, 0x10FF3210)
    assert list(itertools.islice(ids, 1)) == ["VALVE_CMD"]
    assert ActuatorCommand.stop().safe
