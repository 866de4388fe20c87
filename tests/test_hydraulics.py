"""Hydraulic leg actuators: linkage geometry, flow limits, pump sharing, valve dynamics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadcrawler.errors import InputError
from quadcrawler.hydraulics.system import (
    LPM,
    CylinderBank,
    alpha_of_length,
    flow_demand,
    pump_flow_rows,
    share_pump_flow,
    stroke_jacobian,
    stroke_length,
)
from quadcrawler.machine import load_machine, machine_from_dict, machine_hydraulics

from conftest import default_machine_dict


@pytest.fixture(scope="module")
def machine():
    return load_machine("default")


@pytest.fixture(scope="module")
def hyd(machine):
    return machine.hydraulics




def test_stroke_length_by_hand(hyd):
    # platform pin (0.4, 0.75), leg pin 1.0 m along the link
    # alpha = 0: leg pin at (1, 0): L^2 = 0.6^2 + 0.75^2
    assert stroke_length(hyd, np.zeros(4)) == pytest.approx(np.full(4, math.sqrt(0.9225)))
    # alpha = 90 deg: leg pin at (0, -1): L^2 = 0.4^2 + 1.75^2 = 3.2225
    assert stroke_length(hyd, np.full(4, math.pi / 2)) == pytest.approx(
        np.full(4, math.sqrt(3.2225)))
    # triangle law at alpha = 90 deg: a = 0.85, c = 1, cos(theta) = -sin(atan2(0.75, 0.4))
    a, c = 0.85, 1.0
    cos_t = -0.75 / 0.85
    assert math.sqrt(a * a + c * c - 2 * a * c * cos_t) == pytest.approx(math.sqrt(3.2225))
    # dL/dalpha at 90 deg: a c sin(theta) / L, sin(theta) = cos(atan2(0.75, 0.4)) = 0.4 / 0.85
    assert stroke_jacobian(hyd, np.full(4, math.pi / 2))[0] == pytest.approx(
        0.85 * 1.0 * (0.4 / 0.85) / math.sqrt(3.2225))


def test_stroke_jacobian_matches_finite_differences(hyd):
    rng = np.random.default_rng(3)
    for _ in range(20):
        alpha = rng.uniform(math.radians(20), math.radians(85), 4)
        h = 1e-6
        fd = (stroke_length(hyd, alpha + h) - stroke_length(hyd, alpha - h)) / (2 * h)
        np.testing.assert_allclose(stroke_jacobian(hyd, alpha), fd, rtol=1e-7, atol=1e-9)
    # the inverse
    alpha = np.radians([25.0, 40.0, 60.0, 80.0])
    np.testing.assert_allclose(alpha_of_length(hyd, stroke_length(hyd, alpha)), alpha,
                               atol=1e-12)


def test_stroke_range_covers_alpha_limits(machine, hyd):
    lo = stroke_length(hyd, machine.alpha_lower)
    hi = stroke_length(hyd, machine.alpha_upper)
    assert np.all(hyd.length_min < lo) and np.all(hi < hyd.length_max)
    assert np.all(stroke_jacobian(hyd, np.linspace(machine.alpha_lower, machine.alpha_upper,
                                                   50)) > 0.0)


def test_extend_and_retract_speeds_differ(hyd):
    cyl = hyd.cylinders[0]
    # the shipped 80/56 mm cylinder with a 40 L/min valve
    assert cyl.cap_area == pytest.approx(math.pi * 0.08**2 / 4)
    assert cyl.rod_area == pytest.approx(math.pi * (0.08**2 - 0.056**2) / 4)
    assert cyl.extend_speed == pytest.approx(40 * LPM / cyl.cap_area)
    assert cyl.retract_speed == pytest.approx(40 * LPM / cyl.rod_area)
    assert cyl.retract_speed > 1.9 * cyl.extend_speed
    q = flow_demand(hyd, np.array([0.1, -0.1, 0.0, 0.05]))
    np.testing.assert_allclose(q, [0.1 * cyl.cap_area, -0.1 * cyl.rod_area, 0.0,
                                   0.05 * cyl.cap_area])


def test_flow_sharing_when_the_pump_saturates(hyd):
    # under the pump: delivered as asked
    small = hyd.max_flow[0] * np.array([0.4, -0.4, 0.2, 0.0])
    np.testing.assert_allclose(share_pump_flow(hyd, small), small)
    # each valve holds its own maximum first
    one = np.array([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(share_pump_flow(hyd, one), [hyd.max_flow[0], 0, 0, 0])
    # over the pump (3.5 valves' flow asked, 70 L/min delivered): the same fraction for all
    q = hyd.max_flow[0]
    big = np.array([q, -q, q, -0.5 * q])
    out = share_pump_flow(hyd, big)
    assert np.sum(np.abs(out)) == pytest.approx(hyd.pump_flow)
    np.testing.assert_allclose(out / big, np.full(4, hyd.pump_flow / (3.5 * q)))


def test_pump_rows_are_the_exact_pump_bound(hyd):
    rng = np.random.default_rng(5)
    for _ in range(50):
        alpha = rng.uniform(0.4, 1.4, 4)
        rate = rng.normal(0, 0.3, 4)
        g = stroke_jacobian(hyd, alpha)
        total = np.sum(np.abs(flow_demand(hyd, g * rate)))
        assert np.max(pump_flow_rows(hyd, g) @ rate) == pytest.approx(total)


def test_valve_dead_time_lag_and_stroke_end(machine, hyd):
    dt = 0.001
    bank = CylinderBank(hyd, (machine.alpha_lower, machine.alpha_upper), dt)
    alpha = np.radians([60.0] * 4)
    cmd = np.full(4, 0.1)
    rates = np.array([bank.step(alpha, cmd)[0] for _ in range(400)])
    n_dead = round(hyd.valve_dead_time / dt)
    assert np.all(rates[:n_dead] == 0.0) and rates[n_dead] > 0.0
    # first-order lag: 1 - 1/e of the step one time constant after the dead time
    k = n_dead + round(hyd.valve_time_constant / dt)
    assert rates[k] / 0.1 == pytest.approx(1 - math.exp(-1), abs=0.02)
    assert rates[-1] == pytest.approx(0.1, rel=1e-3)
    # the valve passes at most max_flow: a huge command gives the extend speed limit
    bank.reset()
    big = np.array([10.0, 0.0, 0.0, 0.0])
    for _ in range(500):
        r = bank.step(alpha, big)
    assert bank.flow[0] == pytest.approx(hyd.max_flow[0])
    assert r[0] == pytest.approx(hyd.extend_speed[0] / stroke_jacobian(hyd, alpha)[0])
    # at a stroke end (here the joint limit), pushing past stops it; pulling away does not
    bank.reset()
    top = machine.alpha_upper.copy()
    for _ in range(200):
        r = bank.step(top, np.full(4, 0.5))
    assert np.all(r == 0.0)
    for _ in range(200):
        r = bank.step(top, np.full(4, -0.5))
    assert np.all(r < 0.0)


def test_machine_without_hydraulics_gets_the_defaults(machine):
    data = default_machine_dict()
    del data["hydraulics"]
    m = machine_from_dict(data)
    a = np.radians([30.0, 45.0, 60.0, 75.0])
    np.testing.assert_allclose(stroke_length(m.hydraulics, a),
                               stroke_length(machine.hydraulics, a), atol=2e-4)
    assert machine_hydraulics(m) is m.hydraulics


def test_per_leg_cylinder_override():
    data = default_machine_dict()
    data["leg"][1]["cylinder"] = {"bore": 0.1}
    m = machine_from_dict(data)
    assert m.hydraulics.cylinders[1].bore == 0.1
    assert m.hydraulics.cylinders[0].bore == 0.08


@pytest.mark.parametrize(
    ("patch", "key"),
    [
        ({"hydraulics": {"pump_flow_lpm": -1.0}}, "hydraulics.pump_flow_lpm"),
        ({"hydraulics": {"pump_flowlpm": 1.0}}, "hydraulics.pump_flowlpm"),
        ({"hydraulics": {"cylinder": {"rod": 0.3}}}, "hydraulics.cylinder.rod"),
        ({"hydraulics": {"cylinder": {"platform_pin": [-0.8, 0.1]}}},
         "hydraulics.cylinder.platform_pin"),
        ({"hydraulics": {"cylinder": {"closed_length": 3.0}}},
         "hydraulics.cylinder.closed_length"),
        ({"hydraulics": {"valve_dead_time": float("nan")}}, "hydraulics.valve_dead_time"),
    ],
)
def test_bad_hydraulics_name_the_key(patch, key):
    data = default_machine_dict()
    for k, v in patch["hydraulics"].items():
        if isinstance(v, dict):
            data["hydraulics"][k].update(v)
        else:
            data["hydraulics"][k] = v
    with pytest.raises(InputError) as err:
        machine_from_dict(data, file="m.toml")
    assert err.value.key == key
    assert "m.toml" in str(err.value)


def test_hydraulics_of_a_machine_without_any_builds_the_defaults_from_its_legs(machine):
    import dataclasses

    from quadcrawler.hydraulics.system import hydraulics_of

    bare = dataclasses.replace(machine, hydraulics=None)
    hyd = hydraulics_of(bare)
    assert machine_hydraulics(bare).cylinders == hyd.cylinders
    a = np.radians([30.0, 45.0, 60.0, 75.0])
    np.testing.assert_allclose(stroke_length(hyd, a), stroke_length(machine.hydraulics, a),
                               atol=2e-4)
    assert hydraulics_of(machine) is machine.hydraulics
