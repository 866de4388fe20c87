"""The hardware interface's frames and the actuator mapping (spool <-> flow <-> joint rate)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from quadcrawler import InputError, load_machine
from quadcrawler.hardware import (
    ActuatorCommand,
    FakeHydraulicPlant,
    SensorFrame,
    ValveParams,
    flow_from_spool,
    joint_rate_from_spool,
    spool_from_flow,
    spool_from_joint_rate,
)
from quadcrawler.hardware.actuators import (
    LPM,
    drive_command,
    load_valve_params,
    valve_params_from_dict,
)
from quadcrawler.machine import machine_hydraulics

MACHINE = load_machine("default")
HYD = machine_hydraulics(MACHINE)
PARAMS = ValveParams(deadband_percent=8.0, rated_flow=250 * LPM, flow_gain=0.9)


def test_flow_of_spool_worked_by_hand():
    # u = 54 %: (54 - 8) / 92 = 0.5 of the full flow 0.9 * 250 l/min = 112.5 l/min
    q = flow_from_spool(PARAMS, np.array([54.0, -54.0, 8.0, 100.0]))
    np.testing.assert_allclose(q / LPM, [112.5, -112.5, 0.0, 225.0], rtol=1e-12)


def test_inverse_of_forward_is_identity_outside_the_deadband():
    rng = np.random.default_rng(16)
    for _ in range(50):
        u = rng.uniform(PARAMS.deadband_percent + 1e-6, 100.0, 4) * rng.choice([-1, 1], 4)
        np.testing.assert_allclose(spool_from_flow(PARAMS, flow_from_spool(PARAMS, u)), u,
                                   rtol=0, atol=1e-9)
        alpha = rng.uniform(MACHINE.alpha_lower + 0.05, MACHINE.alpha_upper - 0.05)
        rate = joint_rate_from_spool(PARAMS, HYD, alpha, u)
        np.testing.assert_allclose(spool_from_joint_rate(PARAMS, HYD, alpha, rate), u, atol=1e-9)
        np.testing.assert_allclose(joint_rate_from_spool(
            PARAMS, HYD, alpha, spool_from_joint_rate(PARAMS, HYD, alpha, rate)), rate,
            rtol=1e-9, atol=1e-12)


def test_mapping_is_monotone_and_bounded():
    u = np.linspace(-120.0, 120.0, 2401)
    q = np.array([flow_from_spool(PARAMS, np.full(4, x))[0] for x in u])
    assert np.all(np.diff(q) >= 0.0)
    assert np.max(np.abs(q)) == pytest.approx(PARAMS.max_flow)
    assert np.all(q[np.abs(u) <= PARAMS.deadband_percent] == 0.0)
    flows = np.linspace(-2.0, 2.0, 801) * PARAMS.max_flow
    spool = np.array([spool_from_flow(PARAMS, np.full(4, x))[0] for x in flows])
    assert np.all(np.diff(spool) >= 0.0) and np.max(np.abs(spool)) == 100.0
    # deadband compensation: the smallest flow worth commanding opens past the deadband
    small = spool_from_flow(PARAMS, np.array([2 * PARAMS.zero_flow, -2 * PARAMS.zero_flow,
                                              0.5 * PARAMS.zero_flow, 0.0]))
    assert small[0] > PARAMS.deadband_percent and small[1] < -PARAMS.deadband_percent
    assert small[2] == 0.0 and small[3] == 0.0


def test_joint_rate_goes_through_cylinder_speed_and_the_right_chamber():
    alpha = np.radians([40.0, 50.0, 60.0, 70.0])
    rate = np.array([0.05, -0.05, 0.02, -0.02])
    dl = (np.sqrt(HYD.a**2 + HYD.c**2 - 2 * HYD.a * HYD.c * np.cos(HYD.theta0 + alpha + 1e-7))
          - np.sqrt(HYD.a**2 + HYD.c**2 - 2 * HYD.a * HYD.c * np.cos(HYD.theta0 + alpha
                                                                    - 1e-7))) / 2e-7
    speed = dl * rate
    area = np.where(speed >= 0, HYD.cap_area, HYD.rod_area)
    d = PARAMS.deadband_percent
    want = np.sign(speed) * (d + (100 - d) * np.abs(area * speed) / PARAMS.max_flow)
    np.testing.assert_allclose(spool_from_joint_rate(PARAMS, HYD, alpha, rate), want, rtol=1e-6)


def test_drive_command_is_held_to_the_limit():
    out = drive_command(PARAMS, np.array([1.0, -1.0, 100.0, -100.0]))
    np.testing.assert_array_equal(out, [1.0, -1.0, 15.0, -15.0])


def test_valve_table_is_validated_with_key_and_value():
    p = valve_params_from_dict({"deadband_percent": 3, "rated_flow_lpm": 200, "flow_gain": 1.1})
    assert p.deadband_percent == 3 and p.rated_flow == pytest.approx(200 * LPM)
    assert p.flow_gain == 1.1
    with pytest.raises(InputError, match=r"valve\.deadband_percent.*below 50"):
        valve_params_from_dict({"deadband_percent": 60})
    with pytest.raises(InputError, match=r"valve\.rated_flow_lpm.*positive"):
        valve_params_from_dict({"rated_flow_lpm": -1})
    with pytest.raises(InputError, match=r"unknown key.*did you mean .flow_gain."):
        valve_params_from_dict({"flow_gian": 1.0})


def test_frames_are_frozen_with_shapes():
    cmd = ActuatorCommand(np.ones(4), np.zeros(4))
    with pytest.raises(ValueError):
        cmd.spool_percent[0] = 2.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cmd.safe = True
    with pytest.raises(ValueError):
        ActuatorCommand(np.ones(3), np.zeros(4))
    from quadcrawler.hardware import empty_frame
    from quadcrawler.sensors import SensorFrame as ControlFrame

    assert SensorFrame is ControlFrame  # one sensor-frame type: the estimator reads the bus's
    frame = empty_frame()
    assert not any(frame.valid) and frame.pressure.shape == (4, 2)


def test_fake_plant_integrates_the_inverse_mapping():
    plant = FakeHydraulicPlant.for_machine(MACHINE, valve=PARAMS)
    a0 = plant.read().alpha.copy()
    spool = np.array([30.0, -30.0, 0.0, 5.0])  # the last two inside the deadband
    plant.write(ActuatorCommand(spool, np.array([1.0, 1.0, -1.0, 0.0])))
    for _ in range(10):
        plant.advance(0.001)
    f = plant.read()
    a = a0.copy()  # the plain explicit Euler steps the plant documents
    for _ in range(10):
        a = a + joint_rate_from_spool(PARAMS, HYD, a, spool) * 0.001
    np.testing.assert_allclose(f.alpha, a, rtol=0, atol=1e-12)
    rate = joint_rate_from_spool(PARAMS, HYD, a0, spool)
    np.testing.assert_allclose(f.alpha - a0, rate * 0.01, rtol=0.02)  # nearly constant
    assert f.alpha[2] == a0[2] and f.alpha[3] == a0[3]
    assert f.alpha[0] > a0[0] and f.stroke[0] > FakeHydraulicPlant.for_machine(
        MACHINE).read().stroke[0]
    np.testing.assert_allclose(f.accel_b, [0, 0, 9.81])
    assert np.all((f.beta >= 0) & (f.beta < 2 * np.pi))
    assert f.t == pytest.approx(0.01)


def test_valve_table_from_a_toml_file(tmp_path):
    good = tmp_path / "valve.toml"
    good.write_text("[valve]\ndeadband_percent = 7.5\nrated_flow_lpm = 120\n")
    p = load_valve_params(good)
    assert p.deadband_percent == 7.5 and p.rated_flow == pytest.approx(120 * LPM)
    bad = tmp_path / "bad.toml"
    bad.write_text("[valve]\nflow_gain = 0\n")
    with pytest.raises(InputError, match=r"bad\.toml: key 'valve\.flow_gain': must be positive"):
        load_valve_params(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("[valve\n")
    with pytest.raises(InputError, match="malformed TOML"):
        load_valve_params(broken)


def test_valve_defaults_from_the_machine_hydraulics():
    p = ValveParams.for_hydraulics(HYD)
    assert p.rated_flow == pytest.approx(float(np.min(HYD.max_flow)))
    circuit = getattr(HYD, "circuit", None)
    if circuit is not None:
        assert p.deadband_percent == pytest.approx(100 * circuit.spool_deadband)
    assert p.zero_flow < p.rated_flow
    u = np.array([50.0, -50.0, 100.0, 0.0])
    np.testing.assert_allclose(spool_from_flow(p, flow_from_spool(p, u)), u, atol=1e-9)
