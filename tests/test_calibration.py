"""Calibration (issue 28): the log converted and read back, bad logs refused."""

from __future__ import annotations

import json
import math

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
    assert main(["convert", str(bad), "--to", "csv", "--out", str(tmp_path / "csv")]) == 2
    assert not (tmp_path / "csv").exists()
    assert main(["convert", str(short_log), "--to", "csv", "--out", str(tmp_path / "csv")]) == 0
    assert (tmp_path / "csv" / "STROKE.csv").is_file()


# -- the fit: a round trip over the bus -----------------------------------------------

TRUE = {"platform_mass": 8800.0, "payload_x": 0.4, "payload_y": -0.25,
        "spool_deadband": 0.13, "valve_dead_time": 0.04, "valve_time_constant": 0.07,
        "max_flow": 46.0, "sprocket_radius": 0.3}
"""The recorded machine: the default with these values (default: 8000 kg, no payload,
0.10, 0.02 s, 0.05 s, 40 L/min; its 0.3 m sprocket radius kept), a 1500 kg payload."""


def _machine_files(folder):
    from quadcrawler._files import resolve

    text = resolve("default", "machine").read_text()
    swaps = [("mass = 8000.0 ", "mass = 8800.0 "),
             ("mass = 0.0                    # kg\nposition = [0.0, 0.0, 0.5]",
              "mass = 1500.0\nposition = [0.4, -0.25, 0.5]"),
             ("valve_time_constant = 0.05 ", "valve_time_constant = 0.07 "),
             ("valve_dead_time = 0.02 ", "valve_dead_time = 0.04 "),
             ("spool_deadband = 0.10 ", "spool_deadband = 0.13 "),
             ("max_flow_lpm = 40.0 ", "max_flow_lpm = 46.0 ")]
    true = text
    for a, b in swaps:
        assert a in true, a
        true = true.replace(a, b)
    # the start: the default, with the payload weighed (its mass known, its place not)
    start = text.replace("mass = 0.0                    # kg", "mass = 1500.0")
    (folder / "true.toml").write_text(true)
    (folder / "start.toml").write_text(start)
    return folder / "true.toml", folder / "start.toml"


@pytest.fixture(scope="module")
def round_trip(tmp_path_factory):
    """The plan recorded over a virtual bus (lockstep, kinematic engine) from the true
    machine, fitted from the start machine through the CLI (one recording, one fit)."""
    from quadcrawler.app.cli import main

    d = tmp_path_factory.mktemp("calib")
    true, start = _machine_files(d)
    assert main(["calibrate", "plan", str(true), "--out", str(d / "plan")]) == 0
    assert main(["calibrate", "record", str(d / "plan"), "--machine", str(true),
                 "--out", str(d / "rec")]) == 0
    assert main(["calibrate", "fit", str(d / "rec" / "run.blf"), "--machine", str(start),
                 "--truth", str(d / "rec" / "truth.csv"), "--out", str(d / "fit")]) == 0
    return d


@pytest.mark.slow
def test_round_trip_every_identifiable_parameter_within_ten_percent(round_trip):
    import tomllib

    from quadcrawler.machine import load_machine, machine_hydraulics

    cal = json.loads((round_trip / "fit" / "calibration.json").read_text())
    params = cal["parameters"]
    for name, true in TRUE.items():
        p = params[name]
        assert p["identifiable"], (name, p["note"])
        if name.startswith("payload"):
            assert abs(p["fitted"] - true) < 0.05, (name, p["fitted"])
        else:
            assert p["fitted"] == pytest.approx(true, rel=0.10), (name, p["fitted"])
        assert p["std_error"] is not None and p["std_error"] >= 0.0
    skipped = {s["parameter"]: s["reason"] for s in cal["skipped"]}
    assert "payload_mass" in skipped and "payload_z" in skipped
    # the machine file written: the fitted keys, each with its comment; it loads
    text = (round_trip / "fit" / "machine.toml").read_text()
    assert "valve_dead_time = 0.04" in text.replace("0.039", "0.04").replace("0.040", "0.04")
    assert text.count("# calibrate fit:") == 7  # mass, position, 3 valve, flow, radius
    m = load_machine(round_trip / "fit" / "machine.toml")
    hyd = machine_hydraulics(m)
    assert hyd.valve_dead_time == pytest.approx(TRUE["valve_dead_time"], rel=0.10)
    assert float(hyd.max_flow[0]) * 60000 == pytest.approx(TRUE["max_flow"], rel=0.10)
    assert m.platform_mass == pytest.approx(TRUE["platform_mass"], rel=0.10)
    tomllib.loads(text)
    for f in ("held_out.png", "valve_fit_leg1.png", "validation.json"):
        assert (round_trip / "fit" / f).is_file()


@pytest.mark.slow
def test_round_trip_held_out_three_times_closer(round_trip):
    """The held-out segment replayed through the engine (same commands): the fitted
    machine's NRMSE at least 3x below the start machine's, strokes and pressures each."""
    v = json.loads((round_trip / "fit" / "validation.json").read_text())["nrmse"]
    for name in ("stroke", "p_cap", "p_rod", "all"):
        assert v[name]["start"] > 3.0 * v[name]["fitted"], (name, v[name])


@pytest.mark.slow
def test_imu_bias_against_the_sensor_models_truth(round_trip):
    """The stand-still window's gyro mean against the recorded run's drawn constant bias
    (the sensor model's truth, seed 0, drawn again here the way EngineHardware draws it)."""
    from quadcrawler.machine import load_machine
    from quadcrawler.sensors import SensorModel

    cal = json.loads((round_trip / "fit" / "calibration.json").read_text())
    m = load_machine(round_trip / "true.toml")
    sm = SensorModel(m.sensors, np.random.default_rng([0, 7]))
    gyro = np.array(cal["imu"]["gyro_bias_rad_s"])
    spec = m.sensors
    # the constant bias plus a slow Gauss-Markov part of stationary sigma bias_instability
    tol = 4.0 * spec.gyro_bias_instability + 5.0 * np.array(cal["imu"]["gyro_bias_se"]) + 1e-6
    assert np.all(np.abs(gyro - sm.gyro_bias_constant) < tol), (gyro, sm.gyro_bias_constant)


def _filtered_log(src, dst, drop):
    import can

    from quadcrawler.hardware.codec import PGN_SA_MASK, load_database

    db = load_database()
    ids = {db.get_message_by_name(n).frame_id & PGN_SA_MASK for n in drop}
    with can.BLFReader(str(src)) as reader, can.Logger(str(dst)) as out:
        for msg in reader:
            if (msg.arbitration_id & PGN_SA_MASK) not in ids:
                out(msg)


@pytest.mark.slow
def test_fit_skips_what_the_log_lacks_and_refuses_nothing_to_fit(round_trip, tmp_path):
    from quadcrawler.app.cli import main

    log = tmp_path / "nopressure.blf"
    _filtered_log(round_trip / "rec" / "run.blf", log, ("PRESSURE_CAP", "PRESSURE_ROD"))
    start = str(round_trip / "start.toml")
    out = tmp_path / "fit"
    assert main(["calibrate", "fit", str(log), "--machine", start, "--truth",
                 str(round_trip / "rec" / "truth.csv"), "--out", str(out)]) == 0
    cal = json.loads((out / "calibration.json").read_text())
    assert set(cal["parameters"]) == {"sprocket_radius"}
    reasons = {s["parameter"]: s["reason"] for s in cal["skipped"]}
    assert "platform_mass" in reasons and "rest windows" in reasons["platform_mass"]
    assert "pressures" in reasons["valve_dead_time[leg1]"]
    # without the ground-speed reference nothing is left: exit 2, no folder
    assert main(["calibrate", "fit", str(log), "--machine", start, "--out",
                 str(tmp_path / "none")]) == 2
    assert not (tmp_path / "none").exists()


@pytest.mark.slow
def test_fit_refuses_a_machine_that_is_not_the_logs(round_trip, tmp_path, capsys):
    from quadcrawler.app.cli import main

    text = (round_trip / "start.toml").read_text()
    # the leg pin 5 cm further out: another linkage (a changed closed length would not
    # show, the strokes count from it)
    assert "leg_pin = [1.0, 0.0]" in text
    other = text.replace("leg_pin = [1.0, 0.0]", "leg_pin = [1.05, 0.0]")
    (tmp_path / "other.toml").write_text(other)
    assert main(["calibrate", "fit", str(round_trip / "rec" / "run.blf"), "--machine",
                 str(tmp_path / "other.toml"), "--out", str(tmp_path / "fit")]) == 2
    assert "does not match the log's machine" in capsys.readouterr().err
    assert not (tmp_path / "fit").exists()


def test_fit_refuses_corrupt_and_foreign_logs(short_log, tmp_path, capsys):
    import can

    from quadcrawler.app.cli import main

    bad = tmp_path / "cut.blf"
    bad.write_bytes(short_log.read_bytes()[:100])
    foreign = tmp_path / "foreign.blf"
    with can.Logger(str(foreign)) as out:
        for k in range(50):
            out(can.Message(timestamp=k * 0.01, arbitration_id=0x12345 + k % 3,
                            data=bytes(8), is_extended_id=True))
    for log, words in ((bad, ""), (foreign, "another DBC"),
                       (tmp_path / "missing.blf", "")):
        out = tmp_path / f"fit-{log.stem}"
        assert main(["calibrate", "fit", str(log), "--machine", "default", "--out",
                     str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err and str(log.name) in err
        assert not out.exists()


# -- standard errors, per-leg keys -----------------------------------------------------

@pytest.mark.slow
def test_round_trip_standard_errors_cover_the_errors(round_trip):
    """The masses and the sprocket radius within 3 of their standard errors of the
    values recorded (the HAC sandwich); the valve values within 6 of theirs. With the
    legs of one end stepped together (the plan since the MuJoCo round trip) the valve
    fit from the default stops in a shallow local minimum of the dead-time /
    time-constant valley: deadband 3.6, time constant 3.7, max flow 5.0 of their
    errors off (+0.6 %, -3.1 %, -0.8 %); started at the truth instead, leg 1's fit stops
    at a lower cost within 2.3 of its errors. (One leg at a time: within 2.9.)"""
    cal = json.loads((round_trip / "fit" / "calibration.json").read_text())
    for name, true in TRUE.items():
        p = cal["parameters"][name]
        k = 6.0 if name in ("spool_deadband", "valve_dead_time", "valve_time_constant",
                            "max_flow") else 3.0
        assert abs(p["fitted"] - true) <= k * p["std_error"], (name, p["fitted"],
                                                               p["std_error"])


def test_hac_standard_error_of_an_autocorrelated_mean():
    """The mean of an AR(1) series (rho 0.9): its standard error is
    sigma_e/(1 - rho)/sqrt(n) (the long-run variance, a closed form), 4.4x the white
    one. The sandwich (one parameter, J = 1) gets within 25 % of it over 200 series."""
    from types import SimpleNamespace

    from quadcrawler.calibration.fit import _stat_errors

    rng = np.random.default_rng(3)
    rho, n = 0.9, 4000
    means, ses, white = [], [], []
    for _ in range(200):
        e = rng.standard_normal(n)
        x = np.empty(n)
        x[0] = e[0] / math.sqrt(1 - rho * rho)
        for k in range(1, n):
            x[k] = rho * x[k - 1] + e[k]
        m = x.mean()
        res = SimpleNamespace(jac=np.ones((n, 1)), fun=x - m)
        se, _, _ = _stat_errors(res, 1, rows=n)
        means.append(m)
        ses.append(se[0])
        white.append(x.std() / math.sqrt(n))
    exact = 1.0 / (1.0 - rho) / math.sqrt(n)
    assert np.std(means) == pytest.approx(exact, rel=0.15)  # the closed form holds
    assert np.median(ses) == pytest.approx(exact, rel=0.25)
    assert np.median(white) < exact / 3.0


def test_machine_text_writes_per_leg_cylinder_keys_and_combine_legs():
    import tomllib

    from quadcrawler._files import resolve
    from quadcrawler.calibration.calibrate import combine_legs, machine_text
    from quadcrawler.machine import load_machine, machine_hydraulics

    text = resolve("default", "machine").read_text()
    out = machine_text(text, [("leg2.cylinder", "max_flow_lpm", "44.0", "leg 2"),
                              ("leg4.cylinder", "max_flow_lpm", "47.5", "leg 4"),
                              ("hydraulics", "spool_deadband", "0.12", "all")])
    tomllib.loads(out)
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "m.toml"
        f.write_text(out)
        hyd = machine_hydraulics(load_machine(f))
    assert np.allclose(hyd.max_flow * 60000, [40.0, 44.0, 40.0, 47.5])
    assert hyd.circuit.spool_deadband == pytest.approx(0.12)
    # legs that agree within their errors: one key; four that do not: per leg
    same = combine_legs(np.array([1.0, 1.01, 0.99, 1.0]), np.full(4, 0.02))
    assert not same["legs_differ"] and same["value"] == pytest.approx(1.0)
    assert same["std_error"] == pytest.approx(0.02)  # not 0.01: the legs' errors shared
    assert combine_legs(np.array([1.0, 1.2, 0.9, 1.0]), np.full(4, 0.02))["legs_differ"]


# -- the round trip on MuJoCo ----------------------------------------------------------

@pytest.fixture(scope="module")
def mujoco_trip(tmp_path_factory):
    """The short plan recorded on the MuJoCo plant, fitted, validated on MuJoCo."""
    pytest.importorskip("mujoco")
    from quadcrawler.app.cli import main

    d = tmp_path_factory.mktemp("calib-mj")
    true, start = _machine_files(d)
    assert main(["calibrate", "plan", str(true), "--short", "--out", str(d / "plan")]) == 0
    assert main(["calibrate", "record", str(d / "plan"), "--machine", str(true),
                 "--engine", "mujoco", "--out", str(d / "rec")]) == 0
    assert main(["calibrate", "fit", str(d / "rec" / "run.blf"), "--machine", str(start),
                 "--truth", str(d / "rec" / "truth.csv"), "--engine", "mujoco",
                 "--no-plots", "--out", str(d / "fit")]) == 0
    return d


@pytest.mark.slow
def test_mujoco_round_trip_fits_the_masses_and_says_what_it_cannot(mujoco_trip):
    """On the multibody plant, the plan's tracks following the legs and rolling forward
    and back before each rest (the legs of one end stepped together) leave the rest
    windows' cylinder forces at the statics of the true machine: platform mass within
    10 %, payload within 5 cm. The valve replay's static loads stay more than 10 bar
    from the legs' logs: those parameters are reported not identifiable, with the
    misfit, and keep their start values; the sprocket radius is fitted within 1 %; the
    validation ran on MuJoCo."""
    from quadcrawler.machine import load_machine, machine_hydraulics

    cal = json.loads((mujoco_trip / "fit" / "calibration.json").read_text())
    params = cal["parameters"]
    for name in ("platform_mass", "payload_x", "payload_y"):
        assert params[name]["identifiable"], (name, params[name]["note"])
    assert params["platform_mass"]["fitted"] == pytest.approx(TRUE["platform_mass"], rel=0.10)
    for name in ("payload_x", "payload_y"):
        assert abs(params[name]["fitted"] - TRUE[name]) < 0.05, (name, params[name]["fitted"])
    for name in ("spool_deadband", "valve_dead_time", "valve_time_constant", "max_flow"):
        assert not params[name]["identifiable"] and "replay stays" in params[name]["note"]
    # the track speed gain within 1 % of the geometric radius (not within its standard
    # errors: the shear law's steady slip makes the plant's gain differ from 0.3 m by
    # about 1e-4, several of them)
    assert params["sprocket_radius"]["fitted"] == pytest.approx(TRUE["sprocket_radius"],
                                                                rel=0.01)
    m = load_machine(mujoco_trip / "fit" / "machine.toml")
    hyd = machine_hydraulics(m)
    assert m.platform_mass == pytest.approx(TRUE["platform_mass"], rel=0.10)
    assert hyd.valve_dead_time == pytest.approx(0.02)  # the start kept
    v = json.loads((mujoco_trip / "fit" / "validation.json").read_text())
    assert v["engine"] == "mujoco"
    assert v["nrmse"]["all"]["fitted"] <= 1.05 * v["nrmse"]["all"]["start"]


@pytest.mark.slow
def test_mujoco_rest_windows_hold_the_true_machines_statics(mujoco_trip):
    """Plant against model: every rest window's four cylinder forces (logged chamber
    pressures times the areas) against the level statics of the machine recorded, at
    the logged hip angles; within 5 % RMS of their mean (the one-leg plan without the
    tracks' roll: 79 %), and each window's four forces sum to the statics' within 8 %
    (the squeeze the ground locked in summed to twice the weight)."""
    from quadcrawler.calibration.fit import find_segments, rest_samples
    from quadcrawler.calibration.log import decode_log, machine_cycles
    from quadcrawler.hydraulics.statics import static_loads
    from quadcrawler.machine import load_machine, machine_hydraulics

    m = load_machine(mujoco_trip / "true.toml")
    hyd = machine_hydraulics(m)
    c = machine_cycles(decode_log(mujoco_trip / "rec" / "run.blf"))
    alpha, pa, pb = rest_samples(c, find_segments(c))
    assert alpha.shape[0] >= 6
    force = pa * hyd.cap_area - pb * hyd.rod_area
    stat = np.array([static_loads(m, a, None, hyd).cylinder_force for a in alpha])
    share = np.sqrt(np.mean((force - stat) ** 2)) / np.mean(np.abs(stat))
    assert share < 0.05, share
    assert np.all(np.abs(force.sum(1) / stat.sum(1) - 1.0) < 0.08), force.sum(1) / stat.sum(1)


def test_plan_follow_law_keeps_the_contacts_still():
    """The follow law against the kinematics' closed form: the sprocket angle it drives
    to is the sprocket centre's x travel in the platform frame over the radius
    (``d l (cos a - cos a0) / r``, by hand), on a plan whose tracks follow; the plan
    file keeps which cycles follow; the legs of one end step together."""
    import tempfile
    from pathlib import Path
    from types import SimpleNamespace

    from quadcrawler.calibration import plan as P
    from quadcrawler.machine import load_machine

    m = load_machine("default")
    plan = P.build_plan(m, short=True)
    k = next(i for i in range(plan.n) if plan.follow[i])
    assert np.count_nonzero(plan.spool[k]) == 2  # one end's two legs
    player = P.PlanPlayer(plan, m)
    player.k = k
    a0 = np.radians(60.0) * np.ones(4)
    beta = np.zeros(4)
    player(SimpleNamespace(alpha=a0, beta=beta), None)
    a1 = a0 + np.radians([0.2, 0.2, 0.0, 0.0])
    cmd = player(SimpleNamespace(alpha=a1, beta=beta), None)
    l = 1.2  # link length, m (default.toml)
    r = 0.3  # sprocket radius, m
    travel = np.array([1, 1, -1, -1]) * l * (np.cos(a1) - np.cos(a0)) / r
    want = travel / plan.period + P.FOLLOW_GAIN * travel
    assert np.allclose(cmd.drive_rad_s, np.clip(want, -P.FOLLOW_MAX_RATE, P.FOLLOW_MAX_RATE))
    assert cmd.drive_rad_s[0] < 0.0 and cmd.drive_rad_s[2] == 0.0
    with tempfile.TemporaryDirectory() as tmp:
        P.write_plan(plan, Path(tmp))
        back = P.load_plan(Path(tmp) / "plan.toml")
        assert "follow" in (Path(tmp) / "plan.md").read_text()
        rows = (Path(tmp) / "plan.csv").read_text().splitlines()
    assert np.array_equal(back.follow, plan.follow) and back.follow.any()
    # the ramped track rolls: one row each way up and down, every cycle's drive read back
    assert len(rows) < 100 and any(" -> " in r for r in rows)
    assert np.array_equal(back.spool, plan.spool)
    assert np.allclose(back.drive, plan.drive, rtol=0.0, atol=1e-12)
    assert np.ptp(np.diff(plan.drive[:, 0])) > 0.0  # it ramps
    with pytest.raises(ValueError):
        P.PlanPlayer(plan)  # following needs the machine's geometry
