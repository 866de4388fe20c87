"""The kinematic simulator: contact kept, compiled path against the plain one,
fourth-order convergence on SO(3), joint limits, initial rest."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from quadcrawler import (
    ContactWarning,
    JointLimitWarning,
    initial_state,
    load_scenario,
    scenario_from_dict,
    simulate,
    simulate_reference,
)
from quadcrawler.kinematics import contact_gaps


def scenario_dict(**overrides):
    base = {
        "machine": "default",
        "duration": 0.3,
        "dt": 0.002,
        "initial": {"alpha_deg": [55, 62, 58, 65], "rpy_deg": [3, -2, 20], "position": [1, 2]},
        "inputs": {
            "time": [0.0, 0.1, 0.3],
            "alpha_rate_deg_s": [[5, -3, 2, 4], [-4, 6, 3, -2], [2, 2, -5, 1]],
            "sprocket_rate": [[0.5, 0.2, -0.1, 0.3], [0.1, 0.4, 0.3, -0.2], [0.2, 0.2, 0.2, 0.2]],
        },
    }
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            base[key] = {**base[key], **value}
        else:
            base[key] = value
    return base


@pytest.mark.parametrize("name", ["pitch", "roll", "heave", "drive"])
def test_coordinated_scenarios_keep_sprockets_at_height_r(name):
    """All four sprocket centres stay r above the flat ground within 1 mm over the run."""
    result = simulate(load_scenario(name))
    gap = result.trajectory.gap
    assert gap.shape == (result.scenario.n_steps + 1, 4)
    assert np.max(np.abs(gap)) < 1e-3
    assert result.events == ()


def test_pitch_and_roll_do_what_their_names_say():
    pitch = simulate(load_scenario("pitch")).trajectory.rpy
    roll = simulate(load_scenario("roll")).trajectory.rpy
    assert np.max(np.abs(np.degrees(pitch[:, 1]))) > 1.0 > np.max(np.abs(pitch[:, 0]))
    assert np.max(np.abs(np.degrees(roll[:, 0]))) > 1.0 > np.max(np.abs(roll[:, 1]))
    # front legs pushed down first -> nose up -> negative pitch (y left, z up)
    assert np.degrees(pitch[3000, 1]) < -1.0
    # left legs pushed down first -> left side up -> positive roll
    assert np.degrees(roll[3000, 0]) > 1.0
    # both come back to level at the end
    assert np.max(np.abs(pitch[-1])) < 1e-9 and np.max(np.abs(roll[-1])) < 1e-9


def test_heave_follows_the_leg_geometry_exactly():
    """Heave: z(t) - z(0) = l (sin alpha(t) - sin alpha(0)), platform level."""
    tr = simulate(load_scenario("heave")).trajectory
    dz = 1.2 * (np.sin(tr.alpha[:, 0]) - np.sin(tr.alpha[0, 0]))
    np.testing.assert_allclose(tr.position_a[:, 2] - tr.position_a[0, 2], dz, atol=1e-9)
    np.testing.assert_allclose(tr.rpy, 0.0, atol=1e-12)


@pytest.mark.parametrize("mode", ["given", "coordinated"])
def test_compiled_simulator_matches_the_reference(mode):
    data = scenario_dict()
    if mode == "coordinated":
        data["inputs"] = {
            "time": [0.0, 0.1, 0.3],
            "alpha_rate_deg_s": [[5, -3, 2, 4], [-4, 6, 3, -2], [2, 2, -5, 1]],
            "sprocket": "coordinated",
            "forward_speed": [0.0, 0.2, 0.1],
        }
    scenario = scenario_from_dict(data)
    fast = simulate(scenario).trajectory
    ref = simulate_reference(scenario)
    for name in ("position_a", "R_ab", "twist_b", "alpha", "alpha_rate", "sprocket_rate",
                 "residual", "beta", "gap"):
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), atol=1e-11,
                                   err_msg=name)


def test_attitude_stays_a_rotation():
    tr = simulate(scenario_from_dict(scenario_dict(duration=2.0))).trajectory
    RtR = np.einsum("nji,njk->nik", tr.R_ab, tr.R_ab)
    np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3), RtR.shape), atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(tr.R_ab), 1.0, atol=1e-13)


def test_fourth_order_convergence():
    """Halving dt shrinks the final pose error 16 times (RKMK4 on SO(3)).

    A second-order slip (the sign of the dexp^-1 term, say) would show as 4.
    """
    def final_pose(dt: float) -> np.ndarray:
        data = scenario_dict(duration=2.0, dt=dt)
        data["inputs"] = {
            "time": [0.0, 2.0],
            "alpha_rate_deg_s": [[8, -6, 4, 9], [-8, 6, 5, -4]],
            "sprocket_rate": [[3.0, 0.3, -2.5, 0.8], [0.2, 3.0, 0.5, -2.4]],
        }
        data["contact"] = {"correction": "none"}  # the integrator alone
        tr = simulate(scenario_from_dict(data)).trajectory
        return np.concatenate([tr.position_a[-1], tr.R_ab[-1].ravel()])

    exact = final_pose(0.005)
    e1 = np.max(np.abs(final_pose(0.2) - exact))
    e2 = np.max(np.abs(final_pose(0.1) - exact))
    assert e2 > 1e-11
    assert 14.0 < e1 / e2 < 18.0


def test_joint_limit_stops_the_joint_and_is_recorded():
    data = scenario_dict(duration=1.0, dt=0.001)
    data["initial"] = {"alpha_deg": [80, 80, 80, 80]}
    data["inputs"] = {
        "time": [0.0, 1.0],
        "alpha_rate_deg_s": [[10, 10, 10, 10], [10, 10, 10, 10]],
        "sprocket": "coordinated",
    }
    scenario = scenario_from_dict(data)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = simulate(scenario)
    assert any(issubclass(w.category, JointLimitWarning) for w in caught)
    alpha1 = np.degrees(result.trajectory.alpha[:, 0])
    assert np.max(alpha1) == pytest.approx(85.0, abs=1e-9)  # the machine's upper limit
    assert np.all(alpha1 <= 85.0 + 1e-9)
    assert sorted(e.leg for e in result.events) == [1, 2, 3, 4]
    for event in result.events:
        assert event.limit == "upper" and event.angle_deg == pytest.approx(85.0)
        assert event.t_start == pytest.approx(0.5, abs=2e-3)
        assert event.t_end == pytest.approx(1.0)
    metrics = result.metrics()
    assert metrics["time_at_joint_limits_s"] == pytest.approx(4 * 0.5, abs=8e-3)
    assert metrics["joint_limit_events"][0]["leg"] == 1
    # once held, the joint reports zero rate, and the crawlers keep contact
    held = result.trajectory.alpha[:, 0] == scenario.machine.alpha_upper[0]
    assert np.count_nonzero(held) > 400
    assert np.all(result.trajectory.alpha_rate[held, 0] == 0.0)
    assert np.max(np.abs(result.trajectory.gap)) < 1e-3


def test_initial_pose_rests_the_crawlers_on_the_ground():
    level = initial_state(load_scenario("pitch"))
    assert level.position_a[2] == pytest.approx(0.3 + 0.4 + 1.2 * np.sin(np.radians(60)))
    # unequal legs, not settled: the lowest crawler touches, the others hang above
    data = scenario_dict(initial={"alpha_deg": [60, 60, 60, 50], "rpy_deg": [0, 0, 0],
                                  "settle": False})
    with pytest.warns(ContactWarning, match="crawler"):
        gap = simulate(scenario_from_dict(data)).trajectory.gap[0]
    assert np.min(gap) == pytest.approx(0.0, abs=1e-12)
    assert gap[3] == pytest.approx(1.2 * (np.sin(np.radians(60)) - np.sin(np.radians(50))))
    # settled (the default): the platform tilts until all four rest on the ground
    data["initial"]["settle"] = True
    state = initial_state(scenario_from_dict(data))
    machine = load_scenario("pitch").machine
    np.testing.assert_allclose(contact_gaps(machine, state), 0.0, atol=1e-9)
    assert abs(state.rpy[0]) > 0.01 or abs(state.rpy[1]) > 0.01


def test_metrics_report_the_run():
    result = simulate(load_scenario("roll"))
    m = result.metrics()
    for key in ("duration_s", "max_abs_roll_deg", "max_abs_pitch_deg", "max_residual_m_s",
                "wall_time_s", "realtime_factor", "joint_limit_events"):
        assert key in m
    assert m["duration_s"] == pytest.approx(10.0)
    assert m["max_abs_roll_deg"] == pytest.approx(np.degrees(np.max(np.abs(
        result.trajectory.rpy[:, 0]))))
    # a roll with sprockets fixed laterally needs second-order lateral slip
    assert 1e-4 < m["max_residual_m_s"] < 1e-2
