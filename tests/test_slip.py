"""Forward models that account for slip: loads, weights, limits, compiled = reference."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from quadcrawler import State, forward_twist, pack_rates, scenario_from_dict, simulate
from quadcrawler.constants import GRAVITY
from quadcrawler.engines.kinematic.reference import simulate_reference
from quadcrawler.slip import ForwardModel, contact_loads, forward_twist_model
from quadcrawler.stability import center_of_gravity_b

from conftest import random_state
from test_simulate import scenario_dict


def level(machine, rpy=(0.0, 0.0, 0.0)):
    return State.from_rpy(machine, np.radians([60] * 4), rpy, [0, 0, 1.739])


def test_loads_balance_the_weight(machine_and_rng):
    machine, rng = machine_and_rng
    for _ in range(10):
        state = random_state(machine, rng, tilt_deg=8.0)
        loads = contact_loads(machine, state)
        assert np.all(loads >= 0.0)
        assert loads.sum() == pytest.approx(machine.total_mass * GRAVITY)
        from quadcrawler.kinematics import contact_planes

        s_a, _, n = contact_planes(machine, state)
        patches = s_a - machine.sprocket_radii[:, None] * n
        cog = state.position_a + state.R_ab @ center_of_gravity_b(machine, state.alpha,
                                                                   state.outrigger)
        inside = np.all(loads > 0.0)
        if inside:  # no lift-off: the loads' moment about the CoG vanishes
            np.testing.assert_allclose(loads @ (patches[:, :2] - cog[:2]), 0.0, atol=1e-6)


def test_loads_by_symmetry_and_tilt(default_machine):
    loads = contact_loads(default_machine, level(default_machine))
    np.testing.assert_allclose(loads, default_machine.total_mass * GRAVITY / 4)
    # the whole machine tipped nose down (positive pitch): the CoG, 1.07 m above the
    # sprocket centres, moves forward over the patches, the front crawlers carry more
    nose_down = contact_loads(default_machine, level(default_machine, (0.0, 0.1, 0.0)))
    assert nose_down[0] > nose_down[2] and nose_down[1] > nose_down[3]
    np.testing.assert_allclose(nose_down[0], nose_down[1])


def test_consistent_inputs_give_the_same_twist_in_every_model(default_machine):
    """Weights only decide where slip goes: without slip all models agree."""
    state = level(default_machine, (0.02, -0.03, 0.4))
    from quadcrawler import coordinated_sprocket_rates

    coord = coordinated_sprocket_rates(default_machine, state, np.radians([4, 4, -4, -4]), 0.2)
    plain = forward_twist(default_machine, state, coord.q_dot)
    for kind in ("load-weighted", "slip"):
        sol = forward_twist_model(default_machine, state, coord.q_dot,
                                  ForwardModel(kind, 0.0, 0.2))
        np.testing.assert_allclose(sol.twist, plain.twist, atol=1e-12)
        assert sol.residual_norm < 1e-12


def test_skid_steer_limits(default_machine):
    """Tracks at 0.6 and 0.3 m/s (left, right), legs still, level, tracks at y = +-1 m."""
    state = level(default_machine)
    q = pack_rates(np.zeros(4), [2.0, 1.0, 2.0, 1.0])
    # lateral creep free: the yaw rate of ideal skid steering, (V_r - V_l) / track width
    free = forward_twist_model(default_machine, state, q, ForwardModel("slip", 0.0, 1e-9))
    assert free.twist[5] == pytest.approx((0.3 - 0.6) / 2.0, rel=1e-6)
    assert free.twist[0] == pytest.approx(0.45, rel=1e-9)
    # a slip ratio scales every track speed
    slipping = forward_twist_model(default_machine, state, q, ForwardModel("slip", 0.2, 1e-9))
    np.testing.assert_allclose(slipping.twist, 0.8 * free.twist, atol=1e-9)
    # stiffer lateral creep resists the turn: the yaw rate shrinks, and isotropic creep
    # on equal loads is the paper's plain least squares
    yaw = [forward_twist_model(default_machine, state, q, ForwardModel("slip", 0.0, k)).twist[5]
           for k in (0.01, 0.1, 1.0, 10.0)]
    assert all(abs(a) > abs(b) for a, b in itertools.pairwise(yaw))
    plain = forward_twist(default_machine, state, q).twist[5]
    assert yaw[2] == pytest.approx(plain, rel=1e-9)


@pytest.mark.parametrize("kind", ["load-weighted", "slip"])
def test_compiled_forward_models_match_the_reference(kind):
    scenario = scenario_from_dict(scenario_dict())
    scenario = dataclasses.replace(scenario, forward_model=ForwardModel(kind, 0.1, 0.3))
    fast = simulate(scenario).trajectory
    ref = simulate_reference(scenario)
    for name in ("position_a", "R_ab", "twist_b", "alpha", "residual", "gap"):
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), atol=1e-10,
                                   err_msg=name)


def test_scenario_model_table():
    data = scenario_dict()
    data["model"] = {"forward": "slip", "slip_ratio": 0.05, "lateral_ratio": 0.4}
    scenario = scenario_from_dict(data)
    assert scenario.forward_model == ForwardModel("slip", 0.05, 0.4)
    assert simulate(scenario).metrics()["forward_model"]["kind"] == "slip"
    with pytest.raises(Exception, match=r"model\.forward"):
        scenario_from_dict({**data, "model": {"forward": "magic"}})


@pytest.mark.parametrize("model", [ForwardModel("slip", 0.06, 0.35),
                                   ForwardModel("load-weighted")])
def test_the_fit_residual_agrees_with_the_reference_model_twists(model):
    """identify_slip evaluates its residual from the rows' Jacobians and loads kept once
    (identify._RowSystems): the same twists as model_twists (forward_twist_model per row)."""
    from quadcrawler import load_scenario
    from quadcrawler.identify import Measurements, _RowSystems, model_twists
    from quadcrawler.state import pack_rates

    scenario = dataclasses.replace(load_scenario("turn"), duration=1.0)
    tr = simulate(scenario).trajectory
    data = Measurements(tr.t, tr.position_a, tr.rpy, tr.alpha,
                        pack_rates(tr.alpha_rate, tr.sprocket_rate), tr.twist_b).subsample(40)
    want = model_twists(scenario.machine, data, model, scenario.terrain)
    got = _RowSystems(scenario.machine, data, scenario.terrain, None).twists(model)
    assert np.abs(want).max() > 0.01  # the machine moves: not a comparison of zeros
    np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-13)


@pytest.mark.slow
def test_identification_recovers_known_parameters(tmp_path):
    """Twists generated by a slip model with known parameters are fitted back."""
    from quadcrawler import load_scenario
    from quadcrawler.identify import identify_slip, load_measurements

    truth = ForwardModel("slip", 0.06, 0.35)
    scenario = dataclasses.replace(load_scenario("turn"), duration=4.0, forward_model=truth)
    run = simulate(scenario)
    path = tmp_path / "trajectory.csv"
    run.trajectory.write_csv(path)
    result = identify_slip(scenario.machine, load_measurements(path), scenario.terrain)
    assert result.converged
    assert result.model.slip_ratio == pytest.approx(0.06, abs=1e-4)
    assert result.model.lateral_ratio == pytest.approx(0.35, rel=1e-3)
    assert result.rmse_fitted["wz"] < 1e-5 < result.rmse_plain["wz"]


@pytest.mark.slow
def test_identify_command(tmp_path):
    from quadcrawler import load_scenario
    from quadcrawler.app.cli import main

    scenario = dataclasses.replace(load_scenario("turn"), duration=2.0,
                                   forward_model=ForwardModel("slip", 0.02, 2.0))
    path = tmp_path / "run.csv"
    simulate(scenario).trajectory.write_csv(path)
    assert main(["identify", str(path), "--scenario", "turn", "--out", str(tmp_path / "id")]) == 0
    import json

    fitted = json.loads((tmp_path / "id" / "identified.json").read_text())
    assert fitted["lateral_ratio"] == pytest.approx(2.0, rel=1e-2)
    assert 'forward = "slip"' in (tmp_path / "id" / "model.toml").read_text()
    # a CSV without the trajectory columns is refused with exit 2, nothing written
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x\n0,1\n")
    assert main(["identify", str(bad), "--scenario", "turn", "--out", str(tmp_path / "b")]) == 2
    assert not (tmp_path / "b").exists()
