"""The shipped DBC: what the generator makes now, J1939 identifiers, counters and checksums."""

from __future__ import annotations

import itertools
import subprocess
import sys

import cantools
import numpy as np
import pytest

from quadcrawler import InputError
from quadcrawler.app.cli import main
from quadcrawler.hardware.codec import AliveMonitor, FrameCodec, load_database
from quadcrawler.hardware.dbc import (
    CHECKSUM_START,
    COUNTER_START,
    MESSAGES,
    SOURCE_ADDRESS,
    build_database,
    crc8_j1850,
    shipped_dbc_path,
)


def _summary(db) -> dict:
    out = {}
    for m in db.messages:
        out[m.name] = (m.frame_id, m.length, m.is_extended_frame, m.cycle_time, tuple(m.senders),
                       tuple((s.name, s.start, s.length, s.byte_order, s.is_signed,
                              float(s.scale), float(s.offset), s.minimum, s.maximum, s.unit)
                             for s in m.signals))
    return out


def test_shipped_dbc_is_what_the_generator_makes_now():
    shipped = cantools.database.load_file(str(shipped_dbc_path()))
    rebuilt = cantools.database.load_string(build_database().as_dbc_string(), "dbc")
    assert _summary(shipped) == _summary(rebuilt)
    assert len(shipped.messages) == 13


def test_identifiers_follow_the_j1939_layout():
    db = load_database()
    for spec in MESSAGES:
        m = db.get_message_by_name(spec.name)
        fid = m.frame_id
        assert m.is_extended_frame and fid < 2**29
        assert fid >> 26 == spec.priority
        pgn = (fid >> 8) & 0x3FFFF
        assert fid & 0xFF == SOURCE_ADDRESS[spec.sender]
        assert m.cycle_time == 10
        sig = {s.name: s for s in m.signals}
        if spec.name == "SSI2":  # the standard one: J1939-71 PGN 61481, no counter or CRC
            assert (pgn, fid, spec.checked) == (61481, 0x0CF029E2, False)
            assert "AliveCounter" not in sig and "Checksum" not in sig
            continue
        assert pgn == 0xFF00 + spec.group_extension  # proprietary B, PDU2
        assert (sig["AliveCounter"].start, sig["AliveCounter"].length) == (COUNTER_START, 4)
        assert (sig["Checksum"].start, sig["Checksum"].length) == (CHECKSUM_START, 8)
        starts = sorted((s.start, s.start + s.length) for s in m.signals)
        assert all(a[1] <= b[0] for a, b in itertools.pairwise(starts)), spec.name
    assert {m.name for m in db.messages} >= {"VALVE_CMD", "DRIVE_CMD", "OPERATOR_CMD",
                                             "ECU_STATUS", "PRESSURE_ROD"}


def test_crc8_check_value_and_every_single_bit_flip_detected():
    assert crc8_j1850(b"123456789") == 0x4B  # the catalogued check value of CRC-8/SAE-J1850
    codec = FrameCodec()
    frame = codec.encode("HIP_ENC", {"Hip1": 1.0, "Hip2": -0.5, "Hip3": 0.25, "Hip4": 3.0})
    assert codec.decode(frame).status == "ok"
    for bit in range(64):
        data = bytearray(frame.data)
        data[bit // 8] ^= 1 << (bit % 8)
        frame.data = data
        assert codec.decode(frame).status == "checksum", bit
        data[bit // 8] ^= 1 << (bit % 8)
        frame.data = data


def test_encode_decode_round_trip_within_resolution_and_range():
    codec = FrameCodec()
    rng = np.random.default_rng(3)
    for _ in range(20):
        spool = rng.uniform(-100, 100, 4)
        frame = codec.encode("VALVE_CMD", {f"Spool{i + 1}": spool[i] for i in range(4)})
        d = codec.decode(frame)
        assert d.status == "ok" and frame.is_extended_id and len(frame.data) == 8
        got = np.array([d.values[f"Spool{i + 1}"] for i in range(4)])
        assert np.max(np.abs(got - spool)) <= 0.025 + 1e-9  # half the 0.05 % step
    d = codec.decode(codec.encode("DRIVE_CMD", {"Drive1": 1e6, "Drive2": float("nan")}))
    assert d.values["Drive1"] == pytest.approx(4095 * 0.005) and d.values["Drive2"] == 0.0


def test_alive_counter_wraps_and_repeats_and_jumps_are_told_apart():
    codec = FrameCodec()
    counters = [codec.decode(codec.encode("STROKE", {})).counter for _ in range(20)]
    assert counters == [k % 16 for k in range(20)]
    mon = AliveMonitor()
    seq = [14, 15, 0, 0, 1, 4, 5]
    assert [mon.check("X", c) for c in seq] == ["next", "next", "next", "repeat", "next", "jump",
                                               "next"]
    assert (mon.repeats, mon.jumps, mon.lost) == (1, 1, 2)


def test_cli_writes_the_dbc_and_refuses_a_bad_path(tmp_path, capsys):
    out = tmp_path / "sub" / "q.dbc"
    assert main(["dbc", "-o", str(out)]) == 0
    assert _summary(cantools.database.load_file(str(out))) == _summary(load_database())
    assert main(["dbc", "-o", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a folder" in err[0]


def test_malformed_or_incomplete_dbc_is_an_input_error(tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ this is not a dbc\n")
    with pytest.raises(InputError, match=r"bad\.dbc: not a valid DBC file"):
        load_database(bad)
    with pytest.raises(InputError, match="no such file"):
        load_database(tmp_path / "missing.dbc")
    text = build_database().as_dbc_string()
    lines = [ln for ln in text.splitlines() if "SG_ Checksum" not in ln]
    partial = tmp_path / "partial.dbc"
    partial.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"key 'VALVE_CMD\.Checksum'"):
        load_database(partial)


def test_import_quadcrawler_loads_neither_can_nor_cantools():
    code = ("import sys, quadcrawler, quadcrawler.hardware, quadcrawler.hardware.dbc; "
            "print([m for m in ('can', 'cantools') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"


def test_docs_list_every_frame_with_its_identifier():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "hardware.md").read_text()
    for m in load_database().messages:
        assert f"`{m.name}` | `0x{m.frame_id:08X}`" in text, m.name


def test_single_pass_encoding_is_the_two_pass_strict_one():
    """The codec's single-pass encoding (values clamped, the CRC written into byte 7)
    gives the bytes of cantools' strict two-pass encoding on every message, for values
    inside and outside their signals' ranges and NaN."""
    import numpy as np

    from quadcrawler.hardware.codec import FrameCodec

    fast, ref = FrameCodec(), FrameCodec()
    assert all(v for k, v in fast._crc_in_byte7.items() if k != "SSI2")
    ref._crc_in_byte7 = {k: False for k in ref._crc_in_byte7}
    rng = np.random.default_rng(0)
    for name, ranges in fast._ranges.items():
        for k in range(60):
            vals = {}
            for sig, lo, hi in ranges:
                if lo is None or hi is None:
                    continue
                span = abs(hi - lo) + 1.0
                vals[sig] = float("nan") if k % 17 == 0 else float(
                    rng.uniform(lo - 0.2 * span, hi + 0.2 * span))
            a, b = fast.encode(name, vals), ref.encode(name, vals)
            assert bytes(a.data) == bytes(b.data), (name, vals)
            assert fast.decode(a).status == "ok"


def test_ssi2_frame_by_hand_and_decoded_on_both_endpoint_paths():
    """SSI2 (J1939-71 PGN 61481) for roll 5 deg, pitch -3 deg (SAE J670: nose down), by
    hand: pitch raw (-3 + 250) * 32768 = 8093696 = 0x7B8000, bytes 00 80 7B; roll raw
    255 * 32768 = 0x7F8000, bytes 00 80 7F; byte 7: pitch compensation 3 (bits 0-1),
    pitch figure of merit 0, roll compensation 3 (bits 4-5), roll figure of merit 0 =
    0x33; byte 8: latency 0. Identifier: priority 3, PGN 0xF029, source 0xE2."""
    import math

    import can

    from quadcrawler.hardware.can_bus import ControllerEndpoint

    want = bytes.fromhex("00807B00807F3300")
    codec = FrameCodec()
    f = codec.encode("SSI2", {"PitchAngleExtRange": -3.0, "RollAngleExtRange": 5.0,
                              "PitchCompensation": 3, "RollCompensation": 3,
                              "PitchFigureOfMerit": 0, "RollFigureOfMerit": 0,
                              "MeasurementLatency": 0.0})
    assert (f.arbitration_id, bytes(f.data)) == (0x0CF029E2, want)
    d = codec.decode(can.Message(arbitration_id=0x18F029E2, data=want, is_extended_id=True))
    assert (d.name, d.status, d.counter) == ("SSI2", "ok", -1)  # any priority; no counter
    assert d.values["RollAngleExtRange"] == 5.0 and d.values["PitchAngleExtRange"] == -3.0
    status = codec.encode("ECU_STATUS", {"EcuState": 1})
    for reference in (False, True):
        ep = ControllerEndpoint(reference=reference)
        assert ep.feedback().tilt is None
        ep.accept(can.Message(arbitration_id=0x0CF029E2, data=want, is_extended_id=True))
        assert ep.checksum_errors == 0 and ep.ssi2_frames == 1
        ep.accept(status)
        tilt = ep.feedback().tilt  # the project's convention: + roll lifts the left side,
        assert tilt[0] == math.radians(5.0) and tilt[1] == math.radians(3.0)  # + pitch down
    # the figure of merit not 0 (byte 7 bit 6: roll degraded): no tilt
    ep = ControllerEndpoint()
    ep.accept(can.Message(arbitration_id=0x0CF029E2, data=want[:6] + b"\x73\x00",
                          is_extended_id=True))
    ep.accept(status)
    assert ep.feedback().tilt is None


def test_a_dbc_without_ssi2_loads_and_one_with_a_broken_ssi2_does_not(tmp_path):
    db = build_database()
    text = db.as_dbc_string()
    keep = [ln for ln in text.splitlines() if "PitchAngleExtRange" not in ln]
    p = tmp_path / "no_pitch.dbc"
    p.write_text("\n".join(keep) + "\n")
    with pytest.raises(InputError, match=r"key 'SSI2\.PitchAngleExtRange'"):
        load_database(p)
    from cantools.database.can import Database

    other = Database(messages=[m for m in db.messages if m.name != "SSI2"], nodes=db.nodes)
    q = tmp_path / "no_ssi2.dbc"
    q.write_text(other.as_dbc_string())
    assert "SSI2" not in {m.name for m in load_database(q).messages}
