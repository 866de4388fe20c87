"""J1939 network frames (NAME, address claim, DM1, BAM) by hand, and the nodes using them."""

from __future__ import annotations

import re
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadcrawler.app.cli import main
from quadcrawler.hardware.can_bus import CanHardware, ControllerEndpoint, open_bus
from quadcrawler.hardware.codec import FrameCodec, load_database
from quadcrawler.hardware.dbc import ECU_STATES, build_database
from quadcrawler.hardware.ecu import EcuEmulator
from quadcrawler.hardware.interface import FakeHydraulicPlant
from quadcrawler.hardware.j1939 import (
    DEFAULT_NAMES,
    FAULT_CODES,
    PGN_ADDRESS_CLAIMED,
    PGN_DM1,
    AddressClaim,
    BamReassembler,
    Dm1Sender,
    Dtc,
    Lamps,
    Name,
    address_claimed_frame,
    bam_frames,
    cannot_claim_frame,
    decode_dm1,
    decode_dm1_frames,
    dm1_frames,
    encode_dm1,
    fault_code_table,
    latch_fault_key,
    make_id,
    request_frame,
    source_addresses,
    split_id,
)
from quadcrawler.hardware.node import ControllerNode, HoldPostureController, ScriptedOperator

DOCS = Path(__file__).resolve().parent.parent / "docs" / "hardware.md"

names = st.builds(Name, st.integers(0, 2**21 - 1), st.integers(0, 2**11 - 1),
                  st.integers(0, 7), st.integers(0, 31), st.integers(0, 255),
                  st.integers(0, 127), st.integers(0, 15), st.integers(0, 7), st.booleans())
dtcs = st.builds(Dtc, st.integers(1, 2**19 - 1), st.integers(0, 31), st.integers(0, 127),
                 st.integers(0, 1))


# -- layouts by hand ----------------------------------------------------------------------
def test_name_bytes_by_hand_from_the_j1939_81_bit_layout():
    n = Name(identity_number=0x12345, manufacturer_code=0x123, ecu_instance=1,
             function_instance=2, function=0x81, vehicle_system=5, vehicle_system_instance=3,
             industry_group=3, arbitrary_address_capable=True)
    # identity bits 0-20, manufacturer 21-31: 0x12345 | 0x123 << 21 = 0x24612345;
    # byte 4: ECU instance (3 bits) | function instance << 3 = 0x11; byte 5: function;
    # byte 6: reserved bit 0, vehicle system << 1 = 0x0A; byte 7: instance | group << 4 | AAC << 7
    assert n.to_bytes() == bytes.fromhex("45236124" "11" "81" "0A" "B3")
    assert Name.from_bytes(n.to_bytes()) == n
    with pytest.raises(ValueError, match="identity_number"):
        Name(identity_number=2**21)


@settings(max_examples=200, deadline=None)
@given(names)
def test_name_round_trip_and_order_is_the_integer_value(n):
    assert Name.from_value(n.value) == n and Name.from_bytes(n.to_bytes()) == n
    assert n.value == int.from_bytes(n.to_bytes(), "little") and not (n.value >> 48) & 1


def test_identifiers_by_hand():
    assert make_id(6, PGN_ADDRESS_CLAIMED, 0x80) == 0x18EEFF80
    f = request_frame(PGN_ADDRESS_CLAIMED, 0x10)
    assert f.can_id == 0x18EAFF10 and f.data == bytes((0x00, 0xEE, 0x00))
    assert make_id(6, 0xEA00, 0x10, destination=0x80) == 0x18EA8010
    assert dm1_frames([Dtc(520192, 9)], 0x10)[0].can_id == 0x18FECA10
    assert cannot_claim_frame(DEFAULT_NAMES["ECU"]).can_id == 0x18EEFFFE
    # PDU1: the destination is not part of the PGN; PDU2: PS is
    assert split_id(0x18EA8010) == (6, 0xEA00, 0x80, 0x10)
    assert split_id(0x0CFF1080) == (3, 0xFF10, 0xFF, 0x80)
    assert split_id(0x1CFECA10)[1:] == (PGN_DM1, 0xFF, 0x10)  # priority 7: the same PGN


def test_dm1_bytes_by_hand_from_the_j1939_73_version_4_layout():
    # SPN 520192 = 0x7F000: bytes 00 F0, then SPN bits 16-18 (7) << 5 | FMI 9 = 0xE9,
    # then CM 0 << 7 | OC 1; lamps: red stop on = 01 in bits 6-5 -> 0x10, flash byte 0xFF
    data = encode_dm1([Dtc(520192, 9, 1)], Lamps(red_stop=1))
    assert data == bytes.fromhex("10FF" "00F0E901" "FFFF")
    assert encode_dm1([]) == bytes.fromhex("00FF" "00000000" "FFFF")  # no active faults
    assert Dtc(100, 1, 126, 1).to_bytes() == bytes((100, 0, 1, 0x80 | 126))
    lamps, d = decode_dm1(data)
    assert lamps == Lamps(red_stop=1) and d == [Dtc(520192, 9, 1)]
    assert decode_dm1(encode_dm1([])) == (Lamps(), [])


@settings(max_examples=100, deadline=None)
@given(st.lists(dtcs, min_size=1, max_size=40), st.integers(0, 253))
def test_dm1_over_one_frame_or_bam_round_trips(codes, source):
    frames = dm1_frames(codes, source, Lamps(amber_warning=1))
    if len(codes) == 1:
        assert len(frames) == 1 and len(frames[0].data) == 8
    else:
        size = 2 + 4 * len(codes)
        assert len(frames) == 1 + (size + 6) // 7
        assert all(len(f.data) == 8 for f in frames)
    rows = decode_dm1_frames([f.message(timestamp=0.01 * k) for k, f in enumerate(frames)])
    assert [(r[1], r[2], r[3], r[4]) for r in rows] == [(source, d.spn, d.fmi, d.oc)
                                                         for d in codes]


def test_bam_control_frame_by_hand_and_a_lost_packet_drops_the_transfer():
    data = encode_dm1([Dtc(520192, 9), Dtc(520193, 19), Dtc(520208, 9)])  # 14 bytes
    frames = bam_frames(PGN_DM1, 0x10, data)
    assert frames[0].can_id == 0x1CECFF10
    assert frames[0].data == bytes((32, 14, 0, 2, 0xFF, 0xCA, 0xFE, 0x00))
    assert [f.can_id for f in frames[1:]] == [0x1CEBFF10] * 2
    assert frames[1].data == bytes((1,)) + data[:7]
    assert frames[2].data == bytes((2,)) + data[7:14] + b""  # 7 bytes: no padding needed
    r = BamReassembler()
    assert r.feed(frames[0].can_id, frames[0].data, 0.0) is None
    assert r.feed(frames[1].can_id, frames[1].data, 0.05) is None
    assert r.feed(frames[2].can_id, frames[2].data, 0.10) == (PGN_DM1, 0x10, data)
    # packet 1 lost: packet 2 is out of sequence, the transfer is dropped
    r.feed(frames[0].can_id, frames[0].data, 1.0)
    assert r.feed(frames[2].can_id, frames[2].data, 1.1) is None and r.aborted == 1
    # a gap over T1 (750 ms) drops it too
    r.feed(frames[0].can_id, frames[0].data, 2.0)
    r.feed(frames[1].can_id, frames[1].data, 2.05)
    assert r.feed(frames[2].can_id, frames[2].data, 2.9) is None and r.aborted == 2
    assert decode_dm1_frames([frames[0].message(0.0), frames[2].message(0.1)]) == []


# -- the claim state machine --------------------------------------------------------------
def _claim_from(name, sa=0x80):
    f = address_claimed_frame(name, sa)
    _, pgn, da, src = split_id(f.can_id)
    return pgn, da, src, f.data


def test_claim_contention_lower_name_wins_identical_names_refused_in_the_window():
    me, lower, higher = Name(100), Name(50), Name(200)
    c = AddressClaim(me, 0x80)
    assert c.start(0.0)[0] == address_claimed_frame(me, 0x80)
    assert c.on_frame(*_claim_from(higher), 0.01) == [address_claimed_frame(me, 0x80)]
    assert c.state == "claiming"
    c.update(0.249)
    assert c.state == "claiming"
    c.update(0.25)
    assert c.state == "claimed" and c.may_transmit()
    # holding the address: an identical NAME is defended (the newcomer loses in its window)
    assert c.on_frame(*_claim_from(me), 1.0) == [address_claimed_frame(me, 0x80)]
    assert c.state == "claimed"
    # another address is none of its business
    assert c.on_frame(*_claim_from(lower, 0x81), 1.1) == []
    # a lower NAME takes the address even from a holder: Cannot Claim, stop
    assert c.on_frame(*_claim_from(lower), 1.2) == [cannot_claim_frame(me)]
    assert c.lost and not c.may_transmit() and c.lost_to == lower
    # a request for Address Claimed is answered with Cannot Claim once lost
    req = request_frame(PGN_ADDRESS_CLAIMED, 0x10)
    _, pgn, da, src = split_id(req.can_id)
    assert c.on_frame(pgn, da, src, req.data, 1.3) == [cannot_claim_frame(me)]
    # an identical NAME inside the window: the node cannot tell itself from the other
    d = AddressClaim(me, 0x80)
    d.start(0.0)
    assert d.on_frame(*_claim_from(me), 0.1) == [cannot_claim_frame(me)] and d.lost
    e = AddressClaim(me, 0x80)
    e.start(0.0)
    assert e.on_frame(pgn, da, src, req.data, 0.1) == [address_claimed_frame(me, 0x80)]


def test_dm1_sender_follows_the_j1939_73_rule():
    s = Dm1Sender(0x10)
    assert s.update(0.0, []) == []
    first = s.update(0.5, ["ecu_cmd_timeout"])  # on change: at once
    assert len(first) == 1 and decode_dm1(first[0].data)[1] == [Dtc(520208, 9, 1)]
    assert s.update(0.6, ["ecu_cmd_timeout"]) == []
    assert len(s.update(1.5, ["ecu_cmd_timeout"])) == 1  # once per second while active
    two = s.update(1.6, ["ecu_cmd_timeout", "ecu_hip_invalid"])  # a change: a BAM
    assert len(two) == 1 and split_id(two[0].can_id)[1] == 0xEC00
    assert s.update(1.62, ["ecu_cmd_timeout", "ecu_hip_invalid"]) == []
    assert len(s.update(1.65, ["ecu_cmd_timeout", "ecu_hip_invalid"])) == 1  # 50 ms apart
    assert len(s.update(1.70, ["ecu_cmd_timeout", "ecu_hip_invalid"])) == 1
    cleared = s.update(2.0, [])
    assert len(cleared) == 1 and cleared[0].data == encode_dm1([])  # "no active faults"
    assert s.update(3.5, []) == []  # once
    again = s.update(4.0, ["ecu_cmd_timeout"])
    assert decode_dm1(again[0].data)[1] == [Dtc(520208, 9, 2)]  # second occurrence


# -- the table ----------------------------------------------------------------------------
def test_fault_codes_are_proprietary_spns_with_standard_fmis_and_cover_the_latches():
    spns = [c.spn for c in FAULT_CODES]
    assert len(set(spns)) == len(spns) and all(520192 <= s <= 524287 for s in spns)
    assert {c.fmi for c in FAULT_CODES} <= {2, 7, 9, 12, 13, 14, 18, 19, 31}
    reasons = ["feedback stale", "VALVE_CMD: 3 checksum failures in a row",
               "HIP_ENC: alive counter stopped", "bus_error",
               "non-finite command from the controller", "controller safe state",
               "address claim lost"]
    keys = [latch_fault_key(r) for r in reasons]
    assert len(set(keys)) == len(keys)
    # every latch reason string the node uses is one of those (read from node.py itself)
    src = (Path(__file__).resolve().parent.parent / "src" / "quadcrawler" / "hardware"
           / "node.py").read_text()
    used = set(re.findall(r'latch\(ep\.cycle, f?"([^"]+)"', src))
    assert used and all(latch_fault_key(u.replace("{name}: {n} ", "X: 3 ").replace(
        "{name}: ", "X: ")) in keys for u in used), used
    from quadcrawler.hardware.j1939 import ecu_fault_keys
    for state in ECU_STATES.values():
        assert bool(ecu_fault_keys(state)) == (state not in ("INIT", "RUN")), state


def test_docs_list_the_fault_codes_as_generated():
    assert fault_code_table() in DOCS.read_text()


# -- addresses from the DBC, decoding by PGN and SA ---------------------------------------
def test_decoding_is_by_pgn_and_source_address_and_the_dbc_option_moves_the_nodes(tmp_path):
    db = load_database(_dbc(tmp_path, {"ECU": 0x20, "CONTROLLER": 0x81}))
    assert source_addresses(db) == {"CONTROLLER": 0x81, "ECU": 0x20, "OPERATOR": 0x30,
                                    "INCLINOMETER": 0xE2}
    codec = FrameCodec(db)
    frame = codec.encode("HIP_ENC", {"Hip1": 0.5})
    assert frame.arbitration_id == 0x10FF3220
    frame.arbitration_id = (frame.arbitration_id & 0x03FFFFFF) | (6 << 26)  # priority 6
    d = codec.decode(frame)
    assert d.status == "ok" and d.name == "HIP_ENC" and abs(d.values["Hip1"] - 0.5) < 1e-3
    frame.arbitration_id = 0x10FF3210  # the default ECU address: not this DBC's
    assert codec.decode(frame).status == "unknown"
    hw = CanHardware(can.Bus(interface="virtual", channel=f"t-{uuid.uuid4().hex[:8]}"),
                     ControllerEndpoint(db))
    assert hw.network.claim.address == 0x81
    hw.bus.shutdown()


def test_cli_dbc_writes_other_source_addresses_and_refuses_bad_ones(tmp_path, capsys):
    out = tmp_path / "m.dbc"
    assert main(["dbc", "-o", str(out), "--ecu-address", "0x20", "--controller-address",
                 "129"]) == 0
    assert source_addresses(load_database(out))["ECU"] == 0x20
    capsys.readouterr()
    assert main(["dbc", "-o", str(out), "--ecu-address", "0xFE"]) == 2
    assert main(["dbc", "-o", str(out), "--ecu-address", "0x30"]) == 2  # the operator's
    assert main(["dbc", "-o", str(out), "--ecu-address", "twenty"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("quadcrawler: error: ") for e in err)


def _dbc(tmp_path, addresses) -> Path:
    p = tmp_path / "other.dbc"
    p.write_text(build_database(addresses).as_dbc_string())
    return p


# -- nodes on one virtual bus (stepped in turn, one process) ------------------------------
class _Bench:
    """An ECU with the fake plant, an operator and controllers on one virtual bus, stepped
    every 10 ms in turn (simulated clock), with a listener recording every frame."""

    def __init__(self, db=None):
        from quadcrawler.machine import load_machine

        self.channel = f"j1939-{uuid.uuid4().hex[:8]}"
        machine = load_machine("default")
        self.buses = [open_bus("virtual", self.channel) for _ in range(2)]
        self.log_bus = open_bus("virtual", self.channel)
        self.buses.append(self.log_bus)
        self.db = db
        self.ecu = EcuEmulator(FakeHydraulicPlant.for_machine(machine), self.buses[0], db=db,
                               trace_cycles=1000)
        self.op_codec = FrameCodec(db)
        self.op = ScriptedOperator(np.array([0.0]), np.array([0.0]), np.array([0.0]),
                                   np.array([True]))
        self.machine = machine
        self.controllers: list[tuple[CanHardware, ControllerNode]] = []
        self.log: list[can.Message] = []
        self.t = 0.0

    def add_controller(self, name=None):
        bus = open_bus("virtual", self.channel)
        self.buses.append(bus)
        hw = CanHardware(bus, ControllerEndpoint(self.db), name=name)
        node = ControllerNode(HoldPostureController.for_machine(self.machine))
        hw.serve_network(self.t, [], start=True)
        self.controllers.append((hw, node))
        return hw, node

    def step(self, cycles=1):
        for _ in range(cycles):
            self.buses[1].send(self.op_codec.encode("OPERATOR_CMD", self.op.values(self.t)))
            self.ecu.cycle(self.t)
            for hw, node in self.controllers:
                if hw.network.lost:
                    continue  # stopped
                import time
                arrival = hw.wait_feedback(time.monotonic() + 0.05)
                hw.write(node.cycle(hw.endpoint, arrival is not None))
                if not hw.serve_network(self.t, node.fault_keys()):
                    node.latch(hw.endpoint.cycle, "address claim lost")
            while (m := self.log_bus.recv(timeout=0.0)) is not None:
                self.log.append(m)
            self.t += 0.01

    def close(self):
        for b in self.buses:
            b.shutdown()


@pytest.mark.parametrize("second", ["same NAME", "higher NAME", "lower NAME"])
def test_a_second_controller_on_the_address_is_detected_and_refused(second):
    first_name = DEFAULT_NAMES["CONTROLLER"]
    other = {"same NAME": first_name,
             "higher NAME": Name(identity_number=2, function=130, industry_group=3),
             "lower NAME": Name(identity_number=0, function=130, industry_group=3)}[second]
    bench = _Bench()
    try:
        a_hw, a_node = bench.add_controller()
        bench.step(50)  # A claimed and running
        assert a_hw.network.claim.state == "claimed" and a_node.latched is None
        assert bench.ecu.state == "RUN"
        sent_before = a_hw.frames_sent
        b_hw, b_node = bench.add_controller(other)
        bench.step(40)
        loser, winner = ((a_hw, a_node), (b_hw, b_node)) if second == "lower NAME" else \
            ((b_hw, b_node), (a_hw, a_node))
        assert loser[0].network.lost and loser[1].latched == "address claim lost"
        assert not winner[0].network.lost and winner[1].latched is None
        # both controllers saw it: the loser lost it, the winner defended or took it
        assert any("defended" in e for _, e in winner[0].network.events) or second == \
            "lower NAME"
        assert any("lost to" in e for _, e in loser[0].network.events)
        # the ECU saw the Cannot Claim (and a contention where the NAMEs differ)
        ecu_events = [e for _, e in bench.ecu.network.events]
        assert any(e.startswith("cannot claim") for e in ecu_events), ecu_events
        if second != "same NAME":
            assert any("contended" in e for e in ecu_events), ecu_events
        # the Cannot Claim is on the bus. A losing second controller sent no command frame
        # at all (the J1939 hold-off: nothing but its claim until it stood 250 ms); a
        # running one that loses to a lower NAME sent one command cycle more (the claim
        # is handled after that cycle's send)
        assert any(m.arbitration_id == 0x18EEFFFE for m in bench.log)
        after = loser[0].frames_sent - (sent_before if loser[0] is a_hw else 0)
        assert after == (2 if loser[0] is a_hw else 0), after
        assert b_hw.cycles_held >= 1 and (b_node.cycles_held >= 1)
        # the contention is broadcast as a DM1 by the nodes that saw it
        dm1 = decode_dm1_frames(bench.log)
        contended = [r for r in dm1 if r[2] == 520199]
        assert {r[1] for r in contended} >= {0x10}
    finally:
        bench.close()


def test_dm1_of_a_command_timeout_and_its_clearing_decoded_from_the_bus_log():
    bench = _Bench()
    try:
        bench.add_controller()
        bench.step(50)
        bench.controllers.clear()  # the controller falls silent at 0.5 s
        bench.step(150)
        assert bench.ecu.state == "SAFE_CMD_TIMEOUT"
        rows = decode_dm1_frames(bench.log)
        timeout = [r for r in rows if r[1] == 0x10 and (r[2], r[3]) == (520208, 9)]
        assert timeout and timeout[0][4] == 1
        # once per second while active (1.5 s of log: the first and one repeat)
        assert len(timeout) == 2
        lamps = [decode_dm1(m.data)[0] for m in bench.log if m.arbitration_id == 0x18FECA10]
        assert lamps[0].red_stop == 1
        # the controller's own DM1: none, it never latched
        assert not [r for r in rows if r[1] == 0x80]
    finally:
        bench.close()


def test_the_node_broadcasts_its_latch_and_other_addresses_work_end_to_end(tmp_path):
    db = load_database(_dbc(tmp_path, {"ECU": 0x20, "CONTROLLER": 0x81}))
    bench = _Bench(db)
    try:
        hw, node = bench.add_controller()
        bench.step(30)
        assert bench.ecu.state == "RUN" and node.latched is None
        assert hw.endpoint.feedback().usable and hw.endpoint.unknown_frames == 0
        feedback_ids = {m.arbitration_id & 0xFF for m in bench.log
                        if (m.arbitration_id >> 8) & 0xFFFF in range(0xFF30, 0xFF40)}
        assert feedback_ids == {0x20}
        node.latch(hw.endpoint.cycle, "feedback stale")  # as the supervisor would
        bench.step(5)
        rows = decode_dm1_frames(bench.log)
        assert (0x81, 520192, 9) in {(r[1], r[2], r[3]) for r in rows}
        claims = {m.arbitration_id for m in bench.log if m.arbitration_id >> 8 & 0xFFFF == 0xEEFF}
        assert claims == {0x18EEFF20, 0x18EEFF81}
    finally:
        bench.close()


@pytest.mark.slow  # 2 s of the course on the kinematic engine, lockstep
def test_the_course_runs_on_a_dbc_with_other_source_addresses(tmp_path):
    from quadcrawler.hardware.replay import read_log
    from quadcrawler.hardware.sil import BusSetup, run_engine_sil
    from quadcrawler.scenario import load_scenario

    dbc = _dbc(tmp_path, {"ECU": 0x20, "CONTROLLER": 0x81})
    run = run_engine_sil(load_scenario("course"), "kinematic", duration=2.0,
                         bus=BusSetup(log_path=tmp_path / "bus.blf", dbc=dbc))
    m = run.metrics
    assert m["latched"] is None and m["ecu"]["state"] == "RUN" and m["error"] is None
    assert m["checksum_errors_total"] == 0 and m["cycles"] >= 190
    frames = read_log(tmp_path / "bus.blf")
    sources = {f.arbitration_id & 0xFF for f in frames}
    assert sources == {0x20, 0x81, 0x30, 0xFE}  # 0xFE: the controller's claim request
    assert run.ecu.network.claim.state == "claimed"


def test_the_controller_holds_its_commands_250_ms_after_its_claim_and_the_ecu_waits():
    """J1939-81: a node at 0x80 (128-247) sends nothing but network frames until its claim
    has stood 250 ms; the ECU (0x10) may send at once and stays in INIT meanwhile."""
    bench = _Bench()
    try:
        hw, node = bench.add_controller()  # the claim at t = 0
        sent = []
        for _ in range(30):
            bench.step()
            sent.append(hw.frames_sent)
        # cycles at t = 0, 0.01, ..., 0.25 held (the claim stands from the poll at 0.25 s)
        first = next(k for k, n in enumerate(sent) if n > 0)
        assert first == 26 and 0.01 * first >= 0.25 and sent[first] == 2
        assert hw.cycles_held == node.cycles_held == 26
        assert bench.ecu.trace_state[25] == 0 and bench.ecu.state == "RUN"  # INIT, then RUN
        ids = [m.arbitration_id for m in bench.log]
        k_cmd = ids.index(0x0CFF1080)
        assert [i for i in ids[:k_cmd] if i & 0xFF == 0x80] == [0x18EEFF80]  # its claim only
        assert ids.count(0x10FF3F10) > 25 and ids.index(0x10FF3F10) < k_cmd  # ECU at once
    finally:
        bench.close()


def test_dm1_waits_for_the_end_of_the_hold_off():
    from quadcrawler.hardware.j1939 import J1939Node

    net = J1939Node(DEFAULT_NAMES["CONTROLLER"], 0x80)
    net.start(0.0)
    assert net.claim.holding and net.poll(0.1, ["node_feedback_stale"]) == []
    out = net.poll(0.25, ["node_feedback_stale"])
    assert not net.claim.holding and [f.can_id for f in out] == [0x18FECA80]
    ecu = J1939Node(DEFAULT_NAMES["ECU"], 0x10)
    ecu.start(0.0)
    assert not ecu.claim.holding and len(ecu.poll(0.0, ["ecu_cmd_timeout"])) == 1


def test_the_ecu_sends_ssi2_from_its_accelerometer_reading_before_ecu_status():
    import math

    from quadcrawler.machine import load_machine

    channel = f"ssi2-{uuid.uuid4().hex[:8]}"
    ecu_bus, rx = open_bus("virtual", channel), open_bus("virtual", channel)
    try:
        plant = FakeHydraulicPlant.for_machine(load_machine("default"))
        ecu = EcuEmulator(plant, ecu_bus, bus_attitude="ssi2", trace_cycles=10)
        assert ecu.ssi2 and not EcuEmulator(plant, ecu_bus, trace_cycles=10).ssi2  # default off
        ecu.cycle(0.0)
        frames = []
        while (m := rx.recv(timeout=0.0)) is not None:
            frames.append(m)
        ids = [f.arbitration_id for f in frames]
        k = ids.index(0x0CF029E2)
        assert ids[k + 1] == 0x10FF3F10  # SSI2, then ECU_STATUS
        codec = FrameCodec()
        accel = codec.decode(frames[ids.index(0x10FF3110)]).values
        ssi2 = codec.decode(frames[k]).values
        fx, fy, fz = (plant.read().accel_b[i] for i in range(3))
        roll, pitch = math.atan2(fy, fz), math.atan2(-fx, math.hypot(fy, fz))
        assert abs(ssi2["RollAngleExtRange"] - math.degrees(roll)) <= 1 / 32768
        assert abs(ssi2["PitchAngleExtRange"] + math.degrees(pitch)) <= 1 / 32768
        assert abs(accel["AccelZ"] - fz) <= 1e-3
        with pytest.raises(ValueError, match="bus_attitude"):
            EcuEmulator(plant, ecu_bus, bus_attitude="ssi1")
    finally:
        ecu_bus.shutdown()
        rx.shutdown()
