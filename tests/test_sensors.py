"""Sensor models (issue 15): the ``[sensors]`` table, seeded noise laws, quantisation, IMU truth."""

from __future__ import annotations

import contextlib
import io
import math
import tomllib
from dataclasses import replace
from importlib import resources

import numpy as np
import pytest

from quadcrawler import load_machine, machine_from_dict
from quadcrawler.app.cli import main
from quadcrawler.constants import GRAVITY
from quadcrawler.errors import InputError
from quadcrawler.rotations import expm_so3, log_so3, rpy_to_matrix
from quadcrawler.sensor_spec import SENSOR_KEYS, SensorSpec
from quadcrawler.sensors import (
    SensorModel,
    frames_from_trajectory,
    imu_truth_from_trajectory,
    quantize,
)
from quadcrawler.trajectory import Trajectory

from conftest import dump_toml


def machine_dict() -> dict:
    text = (resources.files("quadcrawler") / "data" / "machines" / "default.toml").read_text()
    return tomllib.loads(text)


# --------------------------------------------------------------- the [sensors] table


def test_defaults_are_the_stated_datasheet_figures():
    s = load_machine("default").sensors
    assert s == SensorSpec()
    # ADIS16470: ARW 0.34 deg/sqrt(h), bias instability 8 deg/h, VRW 0.037 m/s/sqrt(h), 13 ug
    assert s.gyro_noise_density == pytest.approx(math.radians(0.34) / math.sqrt(3600.0))
    assert s.gyro_bias_instability == pytest.approx(math.radians(8.0) / 3600.0)
    assert s.accel_noise_density == pytest.approx(0.037 / math.sqrt(3600.0))
    assert s.accel_bias_instability == pytest.approx(13e-6 * 9.80665)
    assert s.imu_rate_hz == 200.0
    assert s.hip_encoder_resolution == pytest.approx(2 * math.pi / 65536)


def test_a_sensors_table_overrides_only_its_keys():
    data = machine_dict()
    data["sensors"] = {"gyro_noise_density": 2e-4, "sprocket_counts_per_rev": 1024}
    s = machine_from_dict(data).sensors
    assert s.gyro_noise_density == 2e-4 and s.sprocket_counts_per_rev == 1024
    assert s.accel_noise_density == SensorSpec().accel_noise_density


def test_bus_attitude_is_off_by_default_and_ssi2_on_request():
    assert SensorSpec().bus_attitude == "off"
    data = machine_dict()
    data["sensors"] = {"bus_attitude": "ssi2"}
    s = machine_from_dict(data).sensors
    assert s.bus_attitude == "ssi2" and s.scaled(2.0).bus_attitude == "ssi2"


def test_scaled_doubles_noise_and_coarsens_encoders():
    s, d = SensorSpec(), SensorSpec().scaled(2.0)
    assert d.gyro_noise_density == 2 * s.gyro_noise_density
    assert d.accel_bias == 2 * s.accel_bias
    assert d.hip_encoder_resolution == 2 * s.hip_encoder_resolution
    assert d.sprocket_counts_per_rev == s.sprocket_counts_per_rev // 2
    assert d.imu_rate_hz == s.imu_rate_hz and d.gyro_range == s.gyro_range


@pytest.mark.parametrize(
    ("change", "key", "needle"),
    [
        ({"gyro_noise_density": -1e-4}, "sensors.gyro_noise_density", "-0.0001"),
        ({"imu_rate_hz": 0.0}, "sensors.imu_rate_hz", "positive"),
        ({"accel_bias": "big"}, "sensors.accel_bias", "'big'"),
        ({"sprocket_counts_per_rev": 10.5}, "sensors.sprocket_counts_per_rev", "10.5"),
        ({"gyro_noise_densty": 1e-4}, "sensors.gyro_noise_densty", "did you mean"),
        ({"pressure_noise": math.inf}, "sensors.pressure_noise", "inf"),
        ({"accel_range": 5.0}, "sensors.accel_range", "1 g"),
        ({"bus_attitude": "ssi1"}, "sensors.bus_attitude", "'ssi1'"),
        ({"bus_attitude": 1}, "sensors.bus_attitude", "'off', 'ssi2'"),
    ],
)
def test_bad_sensor_values_raise_input_error_naming_the_key(change, key, needle):
    data = machine_dict()
    data["sensors"] = change
    with pytest.raises(InputError) as info:
        machine_from_dict(data, file="m.toml")
    text = str(info.value)
    assert f"'{key}'" in text and needle in text and "m.toml" in text


def test_every_key_is_validated():
    assert set(SENSOR_KEYS) == {f for f in SensorSpec.__dataclass_fields__}
    for name in SENSOR_KEYS:
        data = machine_dict()
        data["sensors"] = {name: -1}
        with pytest.raises(InputError, match=name):
            machine_from_dict(data)


def test_bad_sensors_key_through_the_command_exits_2_one_line(tmp_path):
    data = machine_dict()
    data["sensors"] = {"accel_noise_density": -0.5}
    (tmp_path / "m.toml").write_text(dump_toml(data))
    scenario = {
        "machine": "m.toml", "duration": 0.02, "dt": 0.01,
        "initial": {"alpha_deg": [60.0, 60.0, 60.0, 60.0]},
        "inputs": {"time": [0.0, 0.02], "alpha_rate_deg_s": [[0, 0, 0, 0], [0, 0, 0, 0]],
                   "sprocket": "coordinated", "forward_speed": [0.0, 0.0]},
    }
    (tmp_path / "s.toml").write_text(dump_toml(scenario))
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(["simulate", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o")])
        except SystemExit as exc:
            code = exc.code
    assert code == 2
    lines = err.getvalue().splitlines()
    assert len(lines) == 1 and "Traceback" not in err.getvalue()
    assert "m.toml" in lines[0] and "'sensors.accel_noise_density'" in lines[0]
    assert "-0.5" in lines[0]
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------- noise laws


def quiet(**over) -> SensorSpec:
    zero = dict(gyro_noise_density=0.0, gyro_bias_instability=0.0, gyro_bias=0.0,
                accel_noise_density=0.0, accel_bias_instability=0.0, accel_bias=0.0,
                stroke_noise=0.0, pressure_noise=0.0)
    zero.update(over)
    return replace(SensorSpec(), **zero)


def rest_samples(spec: SensorSpec, n: int, seed: int = 0):
    model = SensorModel(spec, np.random.default_rng(seed))
    f = np.array([0.0, 0.0, GRAVITY])
    frames = [model.sample(k * spec.dt, np.zeros(3), f, np.full(4, 1.0), np.zeros(4))
              for k in range(n)]
    return model, np.array([x.gyro_b for x in frames]), np.array([x.accel_b for x in frames])


def test_white_noise_has_the_density_times_root_rate():
    spec = quiet(gyro_noise_density=1e-3, accel_noise_density=2e-3)
    _, g, a = rest_samples(spec, 20000)
    n = g.size
    # sample std of n normal values: relative standard error 1/sqrt(2n) ~ 0.3 %
    assert np.std(g) == pytest.approx(1e-3 * math.sqrt(200.0), rel=5 / math.sqrt(2 * n))
    assert np.std(a - [0, 0, GRAVITY]) == pytest.approx(2e-3 * math.sqrt(200.0),
                                                        rel=5 / math.sqrt(2 * n))
    assert abs(np.mean(g)) < 5 * 1e-3 * math.sqrt(200.0) / math.sqrt(n)


def test_constant_bias_is_drawn_once_per_run_with_its_sigma():
    spec = quiet(gyro_bias=1e-2, accel_bias=3e-2)
    draws = []
    for seed in range(400):
        model, g, a = rest_samples(spec, 3, seed)
        assert np.allclose(g, model.gyro_bias_constant)  # constant over the run
        assert np.allclose(a - [0, 0, GRAVITY], model.accel_bias_constant)
        draws.append(np.r_[model.gyro_bias_constant / 1e-2, model.accel_bias_constant / 3e-2])
    d = np.array(draws).ravel()
    assert np.std(d) == pytest.approx(1.0, rel=5 / math.sqrt(2 * d.size))


@pytest.mark.slow  # long noise records; the white-noise test stays fast
def test_bias_instability_is_gauss_markov_with_its_sigma_and_correlation():
    sigma, tau = 1e-3, 0.5  # a short tau so that one run holds many correlation times
    spec = quiet(gyro_bias_instability=sigma, gyro_bias_time_constant=tau)
    _, g, _ = rest_samples(spec, 40000)
    phi = math.exp(-spec.dt / tau)
    x = g[:, 0]
    assert np.std(x) == pytest.approx(sigma, rel=0.1)  # 400 correlation times
    lag = 20
    rho = np.corrcoef(x[:-lag], x[lag:])[0, 1]
    assert rho == pytest.approx(phi**lag, abs=0.05)


def test_readings_saturate_at_the_range():
    spec = quiet()
    model = SensorModel(spec, np.random.default_rng(0))
    f = model.sample(0.0, np.array([100.0, 0, 0]), np.array([0, 0, 1e4]), np.ones(4),
                     np.zeros(4))
    assert f.gyro_b[0] == spec.gyro_range and f.accel_b[2] == spec.accel_range


def test_encoders_quantise():
    spec = SensorSpec()
    model = SensorModel(spec, np.random.default_rng(1))
    rng = np.random.default_rng(2)
    for _ in range(200):
        alpha, beta, stroke = rng.uniform(0.3, 1.4, 4), rng.uniform(-50, 50, 4), rng.uniform(
            0, 0.5, 4)
        f = model.sample(0.0, np.zeros(3), np.zeros(3), alpha, beta, stroke, np.full((4, 2), 1e6))
        res = spec.hip_encoder_resolution
        assert np.all(np.abs(f.alpha - alpha) <= res / 2 + 1e-15)
        assert np.allclose(f.alpha / res, np.round(f.alpha / res))
        step = 2 * math.pi / spec.sprocket_counts_per_rev
        assert np.all((beta - f.beta >= -1e-12) & (beta - f.beta < step + 1e-12))
        assert np.allclose(f.stroke / spec.stroke_resolution,
                           np.round(f.stroke / spec.stroke_resolution))
        assert np.all(np.abs(f.stroke - stroke) < 6 * spec.stroke_noise + spec.stroke_resolution)
        assert f.valid == (True, True, True, True, True, False)  # no drive torques given
    assert np.allclose(quantize([0.26, -0.24], 0.5), [0.5, 0.0])


def test_missing_pressure_and_stroke_sources_mark_the_channel_invalid():
    model = SensorModel(SensorSpec(), np.random.default_rng(0))
    f = model.sample(0.0, np.zeros(3), np.zeros(3), np.ones(4), np.zeros(4))
    assert f.valid == (True, True, False, True, False, False)
    assert np.all(f.drive_torque == 0.0)
    p = model.sample(0.0, np.zeros(3), np.zeros(3), np.ones(4), np.zeros(4),
                     pressure=np.full((4, 2), 1e9)).pressure
    assert np.all(p == SensorSpec().pressure_range)  # clipped at full scale
    d = model.sample(0.0, np.zeros(3), np.zeros(3), np.ones(4), np.zeros(4),
                     drive_torque=np.array([1e9, -1e9, 0.0, 1000.0]))
    assert d.valid[5]
    rng = SensorSpec().drive_torque_range
    assert d.drive_torque[0] == rng and d.drive_torque[1] == -rng  # clipped at full scale
    assert abs(d.drive_torque[3] - 1000.0) < 6 * SensorSpec().drive_torque_noise


def test_drive_torque_noise_does_not_move_the_other_channels_draws():
    a = SensorModel(SensorSpec(), np.random.default_rng(3))
    b = SensorModel(SensorSpec(), np.random.default_rng(3))
    for k in range(20):
        fa = a.sample(0.005 * k, np.zeros(3), np.zeros(3), np.ones(4), np.zeros(4),
                      np.zeros(4), np.full((4, 2), 1e6))
        fb = b.sample(0.005 * k, np.zeros(3), np.zeros(3), np.ones(4), np.zeros(4),
                      np.zeros(4), np.full((4, 2), 1e6), np.zeros(4))
        assert np.array_equal(fa.gyro_b, fb.gyro_b) and np.array_equal(fa.pressure, fb.pressure)
        assert fb.valid[5] and not fa.valid[5]
        assert np.any(fb.drive_torque != 0.0)  # its own noise


def test_same_seed_same_readings_other_seed_other():
    a = rest_samples(SensorSpec(), 50, seed=7)[1]
    b = rest_samples(SensorSpec(), 50, seed=7)[1]
    c = rest_samples(SensorSpec(), 50, seed=8)[1]
    assert np.array_equal(a, b) and not np.allclose(a, c)


# --------------------------------------------------------------- truth from a trajectory


def synthetic_trajectory(n=2001, dt=1e-3, acc=(0.3, -0.2, 0.1), rpy=(0.1, -0.05, 0.7)):
    t = np.arange(n) * dt
    acc = np.asarray(acc)
    p = 0.5 * t[:, None] ** 2 * acc
    w = np.array([0.01, -0.02, 0.03])
    R = rpy_to_matrix(np.asarray(rpy)) @ np.array([expm_so3(w * tk) for tk in t])
    twist = np.zeros((n, 6))
    twist[:, 3:] = w
    z4 = np.zeros((n, 4))
    return Trajectory(t, p, R, twist, z4 + 1.0, z4, z4, np.zeros(n), z4, z4), acc, R[0]


def test_specific_force_of_a_constant_acceleration_is_exact():
    traj, acc, _ = synthetic_trajectory()
    truth = imu_truth_from_trajectory(traj, 200.0)
    assert np.array_equal(truth.rows, np.arange(0, 2001, 5))
    inner = slice(2, -2)  # numpy.gradient is one-sided (first order) at the two ends
    want = np.einsum("nji,j->ni", truth.R_ab, acc + [0.0, 0.0, GRAVITY])
    assert np.allclose(truth.specific_force_b[inner], want[inner], atol=1e-9)
    # the attitude turns at a constant rate in {B}: the differenced rate is exact
    assert np.allclose(truth.gyro_b, [0.01, -0.02, 0.03], atol=1e-12)


def test_log_is_the_inverse_of_the_exponential():
    rng = np.random.default_rng(0)
    for w in [*rng.normal(0, 1, (20, 3)), np.array([1e-10, 0, 0]), np.zeros(3)]:
        assert np.allclose(log_so3(expm_so3(w)), w, atol=1e-12)


def test_attitude_gyro_agrees_with_the_twist_where_no_correction_acts():
    import quadcrawler as qc

    traj = qc.simulate(qc.load_scenario("roll")).trajectory
    truth = imu_truth_from_trajectory(traj, 200.0)
    assert np.abs(truth.gyro_b - traj.twist_b[truth.rows, 3:]).max() < 1e-4  # rad/s


def test_at_rest_the_accelerometer_reads_plus_g_up_in_b():
    traj, _, _ = synthetic_trajectory(acc=(0.0, 0.0, 0.0))
    truth = imu_truth_from_trajectory(traj, 200.0)
    want = np.einsum("nji,j->ni", truth.R_ab, [0.0, 0.0, GRAVITY])
    assert np.allclose(truth.specific_force_b, want, atol=1e-12)
    assert np.allclose(np.linalg.norm(truth.specific_force_b, axis=1), GRAVITY)


def test_a_sample_period_the_step_does_not_divide_is_refused():
    traj, _, _ = synthetic_trajectory()
    with pytest.raises(ValueError, match="does not divide"):
        imu_truth_from_trajectory(traj, 300.0)


def test_frames_from_a_kinematic_run():
    import quadcrawler as qc

    sc = qc.load_scenario("pitch")
    traj = qc.simulate(replace(sc, duration=1.0)).trajectory
    frames, truth = frames_from_trajectory(sc.machine, traj, np.random.default_rng(0))
    assert len(frames) == len(truth.t) == 201
    assert frames[0].valid == (True, True, True, True, False, False)  # strokes, no pressures
    hyd = sc.machine.hydraulics
    assert np.all((np.array([f.stroke for f in frames]) >= -1e-3)
                  & (np.array([f.stroke for f in frames]) <= (hyd.length_max - hyd.length_min)))


def test_the_noisy_example_machine_doubles_every_sensor_figure():
    """examples/noisy_sensors_machine.toml: the shipped machine, its [sensors] doubled."""
    import dataclasses
    from pathlib import Path

    from quadcrawler.machine import load_machine
    from quadcrawler.sensor_spec import SensorSpec

    path = Path(__file__).parents[1] / "examples" / "noisy_sensors_machine.toml"
    m = load_machine(path)
    want = SensorSpec().scaled(2.0)
    for f in dataclasses.fields(SensorSpec):
        if f.name == "bus_attitude":  # not a figure: the default, off
            assert m.sensors.bus_attitude == "off"
            continue
        assert getattr(m.sensors, f.name) == pytest.approx(getattr(want, f.name), rel=1e-12), f.name
    assert m.sensors.gyro_noise_density == pytest.approx(2 * SensorSpec().gyro_noise_density)
    assert m.total_mass == load_machine("default").total_mass  # only the sensors differ


@pytest.mark.parametrize("seed", range(3))
def test_compiled_sample_is_the_reference(seed):
    """``SensorModel.sample`` (compiled arithmetic) against ``sample_reference`` (NumPy)
    on twin models with the same seed: the same readings (to round-off), the same
    validity, the same random stream afterwards; missing channels, readings past the
    ranges and non-finite truth included."""
    from quadcrawler.machine import load_machine

    spec = load_machine("default").sensors
    a = SensorModel(spec, np.random.default_rng([seed, 7]))
    b = SensorModel(spec, np.random.default_rng([seed, 7]))
    rng = np.random.default_rng(100 + seed)
    for k in range(400):
        gyro = rng.normal(0.0, 0.2, 3) * (50.0 if k % 37 == 0 else 1.0)
        f = rng.normal(0.0, 2.0, 3) + [0.0, 0.0, 9.81]
        if k % 53 == 0:
            f[1] = np.nan
        alpha = rng.uniform(0.3, 1.3, 4)
        beta = rng.uniform(-20.0, 20.0, 4)
        stroke = rng.uniform(-0.01, 0.5, 4) if k % 3 else None
        p = rng.uniform(-1e5, 4e7, (4, 2)) if k % 4 else None
        d = rng.uniform(-3e4, 3e4, 4) if k % 5 else None
        fa = a.sample(0.005 * k, gyro, f, alpha, beta, stroke, p, d)
        fb = b.sample_reference(0.005 * k, gyro, f, alpha, beta, stroke, p, d)
        assert fa.valid == fb.valid and fa.t == fb.t
        for name in ("gyro_b", "accel_b", "alpha", "beta", "stroke", "pressure",
                     "drive_torque"):
            np.testing.assert_allclose(getattr(fa, name), getattr(fb, name), rtol=1e-14,
                                       atol=1e-12, equal_nan=True, err_msg=name)
    np.testing.assert_allclose(a.gyro_bias, b.gyro_bias, rtol=1e-14)
    assert a.rng.standard_normal() == b.rng.standard_normal()
