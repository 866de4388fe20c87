"""Calibration (issue 28): the log converted and read back, bad logs refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from quadcrawler.errors import InputError


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    from quadcrawler.hardware.sil import run_fake_sil

    path = tmp_path_factory.mktemp("log") / "run.blf"
    run_fake_sil(0.5, path)
    return path


def test_convert_mcap_reads_back_every_signal_with_its_unit(short_log, tmp_path):
    from mcap.reader import make_reader

    from quadcrawler.calibration.convert import convert_log
    from quadcrawler.calibration.log import decode_log

    out = tmp_path / "run.mcap"
    log, _ = convert_log(short_log, "mcap", out)
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {ch.topic: ch for ch in summary.channels.values()}
        schemas = summary.schemas
        counts = {}
        first = {}
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            first.setdefault(channel.topic, (schema, json.loads(message.data)))
    assert set(topics) == {f"/can/{n}" for n in log.messages}
    for name, msg in log.messages.items():
        assert counts[f"/can/{name}"] == msg.time.size
        schema, obj = first[f"/can/{name}"]
        assert schema.encoding == "jsonschema"
        props = json.loads(schema.data)["properties"]
        for sig, values in msg.signals.items():
            assert obj[sig] == pytest.approx(values[0])
            if msg.units[sig]:
                assert props[sig]["unit"] == msg.units[sig]
    assert schemas
    # the spool command's unit is the DBC's
    assert log.messages["VALVE_CMD"].units["Spool1"] == "%"
    assert decode_log(short_log).frames == log.frames


def test_convert_csv_one_file_per_message(short_log, tmp_path):
    from quadcrawler.calibration.convert import convert_log

    out = tmp_path / "csv"
    log, _ = convert_log(short_log, "csv", out)
    assert sorted(p.stem for p in out.iterdir()) == sorted(log.messages)
    rows = np.genfromtxt(out / "STROKE.csv", delimiter=",", skip_header=1)
    assert rows.shape[0] == log.messages["STROKE"].time.size
    head = (out / "STROKE.csv").read_text().splitlines()[0]
    assert "Stroke1 [m]" in head


def test_convert_bad_logs_write_nothing(short_log, tmp_path):
    from quadcrawler.app.cli import main

    bad = tmp_path / "bad.blf"
    bad.write_bytes(short_log.read_bytes()[:100])
    for log in (tmp_path / "missing.blf", bad):
        with pytest.raises(InputError):
            from quadcrawler.calibration.convert import convert_log

            convert_log(log, "mcap", tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()
    assert not any(p.name.startswith(".x.mcap") for p in tmp_path.iterdir())
    _ = main  # the CLI's convert is not wired yet
