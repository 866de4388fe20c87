"""Track drive torques: the thrust term of the crawler loads, and the plant's torques.

The chamber pressures hold each leg against the ground's whole force on its
crawler, the track's thrust included; the drive torques take that share out
(:func:`quadcrawler.control.estimator.crawler_loads`). Checked by virtual work
through finite differences of the leg's kinematics, and on the MuJoCo plant in a
skid-steer turn against the contact's own normal forces.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadcrawler.constants import GRAVITY
from quadcrawler.control.estimator import crawler_loads
from quadcrawler.hydraulics.system import stroke_length
from quadcrawler.kinematics import sprocket_positions
from quadcrawler.machine import machine_hydraulics
from quadcrawler.scenario import load_scenario

MACHINE = load_scenario("course").machine


def _pressures_holding(alpha: np.ndarray, normal: np.ndarray, thrust: np.ndarray) -> np.ndarray:
    """Chamber pressures whose cylinder forces hold the links against a ground force
    (thrust along x_B, normal along z_B) at each axle: by virtual work, the cylinder's
    F dL = -f . ds for a small joint motion, both by central differences."""
    hyd = machine_hydraulics(MACHINE)
    h = 1e-6
    p = np.zeros((4, 2))
    for i in range(4):
        up, dn = alpha.copy(), alpha.copy()
        up[i] += h
        dn[i] -= h
        ds = (sprocket_positions(MACHINE, up)[i] - sprocket_positions(MACHINE, dn)[i]) / (2 * h)
        dL = (stroke_length(hyd, up)[i] - stroke_length(hyd, dn)[i]) / (2 * h)
        force = -(thrust[i] * ds[0] + normal[i] * ds[2]) / dL
        if force >= 0:
            p[i, 0] = force / hyd.cap_area[i]
        else:
            p[i, 1] = -force / hyd.rod_area[i]
    return p


@settings(max_examples=40, deadline=None)
@given(alpha_deg=st.lists(st.floats(25.0, 80.0), min_size=4, max_size=4),
       normal=st.lists(st.floats(0.0, 6e4), min_size=4, max_size=4),
       thrust=st.lists(st.floats(-1.5e4, 1.5e4), min_size=4, max_size=4))
def test_loads_from_pressures_and_drive_torques_match_virtual_work(alpha_deg, normal, thrust):
    alpha = np.radians(alpha_deg)
    normal, thrust = np.array(normal), np.array(thrust)
    p = _pressures_holding(alpha, normal, thrust)
    weight = np.array([lg.crawler_mass + 0.5 * lg.link_mass for lg in MACHINE.legs]) * GRAVITY
    tau = thrust * MACHINE.sprocket_radii
    got = crawler_loads(MACHINE, alpha, p, tau) - weight
    np.testing.assert_allclose(got, normal, rtol=0, atol=1e-4 * (1e4 + np.abs(thrust).max()))
    # without the drive torques the thrust reads as load: d tan(alpha) T on each crawler
    bare = crawler_loads(MACHINE, alpha, p) - weight
    np.testing.assert_allclose(bare - normal, MACHINE.directions * np.tan(alpha) * thrust,
                               rtol=1e-6, atol=1e-3)


def test_a_turns_thrusts_read_as_warp_without_the_drive_torques():
    # left tracks push, right ones brake: in legs 1 4 against 2 3 (the warp pattern)
    alpha = np.radians([60.0, 60.0, 60.0, 60.0])
    normal = np.full(4, 2.5e4)
    thrust = np.array([4e3, -4e3, 4e3, -4e3])  # FL, FR, RL, RR
    p = _pressures_holding(alpha, normal, thrust)
    bare = crawler_loads(MACHINE, alpha, p)
    warp = bare[0] - bare[1] - bare[2] + bare[3]
    assert warp == pytest.approx(4 * np.tan(alpha[0]) * 4e3, rel=1e-6)
    fixed = crawler_loads(MACHINE, alpha, p, thrust * MACHINE.sprocket_radii)
    assert abs(fixed[0] - fixed[1] - fixed[2] + fixed[3]) < 1e-3


@pytest.mark.mujoco
def test_plant_drive_torques_take_a_turns_thrust_out_of_the_loads():
    """MuJoCo, oil drive, shear-law contact, a skid-steer turn on flat ground: the loads
    from pressures and drive torques against the contact's normal forces, warp part."""
    pytest.importorskip("mujoco")
    from quadcrawler.control.closed_loop import skid_steer_rates
    from quadcrawler.engines.mujoco.closed_loop import ClosedLoopPlant

    sc = load_scenario("turn")
    plant = ClosedLoopPlant(sc, drive="oil")
    plant.start_sampling(0.005)
    rates = skid_steer_rates(sc.machine, 0.3, np.radians(6.0))
    warp_true, warp_fixed, warp_bare, tau = [], [], [], []
    for k in range(300):  # 3 s
        plant.step(np.zeros(4), rates, 0.01)
        if k < 150:
            continue
        s = plant.samples[-1]
        n = plant.contact.track_out[:, 1]
        w = np.array([1.0, -1.0, -1.0, 1.0])
        warp_true.append(w @ n)
        warp_fixed.append(w @ crawler_loads(sc.machine, s.alpha, s.pressure, s.drive_torque))
        warp_bare.append(w @ crawler_loads(sc.machine, s.alpha, s.pressure))
        tau.append(s.drive_torque)
    tau = np.array(tau)
    # a left turn: the right tracks push, the left ones brake
    left = sc.machine.sides > 0
    assert np.mean(tau[:, ~left]) - np.mean(tau[:, left]) > 1e3
    err_fixed = abs(np.mean(warp_fixed) - np.mean(warp_true))
    err_bare = abs(np.mean(warp_bare) - np.mean(warp_true))
    quarter = 0.25 * sc.machine.total_mass * GRAVITY
    assert err_fixed < 0.1 * quarter and err_fixed < 0.3 * err_bare, (err_fixed, err_bare)


def test_estimator_uses_drive_torques_only_while_fresh():
    from quadcrawler.contact import initial_state
    from quadcrawler.control.estimator import Estimator, EstimatorSettings
    from quadcrawler.sensors import SensorFrame

    alpha = initial_state(load_scenario("course")).alpha
    est = Estimator(MACHINE, EstimatorSettings(drive_max_age=5))
    p = np.full((4, 2), 5e6)
    tau = np.array([3000.0, -3000.0, 3000.0, -3000.0])

    def frame(k, drive_ok):
        return SensorFrame(0.005 * (k + 1), np.zeros(3), np.array([0.0, 0.0, GRAVITY]), alpha,
                           np.full(4, 0.2), np.zeros(4), p,
                           (True, True, True, True, True, drive_ok), tau)

    e = est.step(frame(0, False))
    assert not e.thrust_compensated
    np.testing.assert_allclose(e.crawler_load, crawler_loads(MACHINE, alpha, p))
    e = est.step(frame(1, True))
    assert e.thrust_compensated
    np.testing.assert_allclose(e.crawler_load, crawler_loads(MACHINE, alpha, p, tau))
    np.testing.assert_array_equal(e.drive_torque, tau)
    for k in range(2, 7):  # five samples without: still the last torques
        e = est.step(frame(k, False))
        assert e.thrust_compensated and e.accepted[5] is False
    e = est.step(frame(7, False))  # the sixth: stale, the loads hold the thrust again
    assert not e.thrust_compensated
    np.testing.assert_allclose(e.crawler_load, crawler_loads(MACHINE, alpha, p))
    # out of range: rejected like a missing reading
    e = est.step(replace_drive(frame(8, True), np.full(4, 1e9)))
    assert e.accepted[5] is False and not e.thrust_compensated


def replace_drive(frame, tau):
    import dataclasses

    return dataclasses.replace(frame, drive_torque=tau)
