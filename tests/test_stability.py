"""Static rollover stability: hand values, invariants, fast path against plain path.

Hand values are for the shipped default machine (8000 kg platform, four
200 kg links and 600 kg crawlers, hips at (+-1.5, +-1, -0.4) m, 1.2 m links,
r = 0.3 m, patches 1.2 m x 0.4 m) at alpha = 60 deg, level, on flat ground.
"""

from __future__ import annotations

import copy
import itertools
import json
import math

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from quadcrawler import State, load_machine, machine_from_dict, sprocket_positions
from quadcrawler._files import read_toml, resolve
from quadcrawler.app.stability_report import format_table, stability_report
from quadcrawler.constants import GRAVITY
from quadcrawler.rotations import rpy_to_matrix
from quadcrawler.stability.analysis import (
    outrigger_sweep,
    rest_on_terrain,
    stability_analysis,
    tilt_sweep,
)
from quadcrawler.stability.fast import stability_margins
from quadcrawler.stability.measures import ExternalForce, tilted_gravity
from quadcrawler.stability.support import (
    DIRECTIONS,
    center_of_gravity_b,
    mass_model,
    support_polygon,
)

from conftest import random_machine, random_state

SIN60 = math.sqrt(3.0) / 2.0
M_TOTAL = 8000.0 + 4 * 200.0 + 4 * 600.0  # kg
# CoG z in {B}: links at the midpoint (z = -0.4 - 0.6 sin 60), crawlers at the sprocket
COG_Z_B = (800.0 * (-0.4 - 0.6 * SIN60) + 2400.0 * (-0.4 - 1.2 * SIN60)) / M_TOTAL
GROUND_Z_B = -0.4 - 1.2 * SIN60 - 0.3  # patch plane, r below the sprocket centres
H_COG = COG_Z_B - GROUND_Z_B  # CoG height above the ground, m (= 1.36514)
HALF_TRACK = 1.0 + 0.2  # m: hip y + half crawler width
HALF_BASE = 1.5 + 1.2 * 0.5 + 0.6  # m: hip x + l cos 60 + half crawler length


def default_dict() -> dict:
    return read_toml(resolve("default", "machine"))


def machine_with_payload(mass: float, position_b: list[float]):
    data = copy.deepcopy(default_dict())
    data["payload"] = {"mass": mass, "position": position_b}
    return machine_from_dict(data)


def grounded(machine, alpha_front, alpha_rear, yaw=0.0, xy=(0.0, 0.0), outrigger=None):
    """A state with all four crawlers on flat ground: legs paired, pitched level."""
    s_b = State.from_rpy(machine, [alpha_front, alpha_front, alpha_rear, alpha_rear],
                         outrigger=outrigger)
    s = sprocket_positions(machine, s_b.alpha, s_b.outrigger)
    pitch = math.atan2(s[0, 2] - s[2, 2], s[0, 0] - s[2, 0])
    state = State.from_rpy(machine, s_b.alpha, [0.0, pitch, yaw], [xy[0], xy[1], 0.0],
                           outrigger=s_b.outrigger)
    state = rest_on_terrain(machine, state)
    return state


def world_moved(state: State, yaw: float, shift: np.ndarray) -> State:
    Rz = rpy_to_matrix(np.array([0.0, 0.0, yaw]))
    return State(Rz @ state.position_a + shift, Rz @ state.R_ab, state.alpha, state.beta,
                 state.outrigger)


# ------------------------------------------------------------------------ hand values


def test_hand_values_default_level():
    m = load_machine("default")
    state = rest_on_terrain(m, State.from_rpy(m, np.radians([60.0] * 4)))
    r = stability_analysis(m, state)

    assert r.mass.total_mass == pytest.approx(M_TOTAL)
    np.testing.assert_allclose(r.mass.cog_b, [0.0, 0.0, COG_Z_B], atol=1e-12)
    assert COG_Z_B == pytest.approx(-0.374093, abs=1e-6)
    np.testing.assert_allclose(r.mass.cog_a, [0.0, 0.0, H_COG], atol=1e-12)
    assert H_COG == pytest.approx(1.365137, abs=1e-6)
    np.testing.assert_allclose(r.polygon.contact_gaps_m, 0.0, atol=1e-12)
    assert r.flags == ()

    # polygon: the rectangle [-2.7, 2.7] x [-1.2, 1.2] on the ground, CCW from (-2.7, -1.2)
    expected = [[-2.7, -1.2, 0], [2.7, -1.2, 0], [2.7, 1.2, 0], [-2.7, 1.2, 0]]
    np.testing.assert_allclose(r.polygon.vertices_a, expected, atol=1e-12)
    assert r.polygon.vertex_legs.tolist() == [3, 1, 0, 2]  # rear-right, front-right, ...

    # static margin: the side edge, 1.2 m
    assert r.static_margin_m == pytest.approx(HALF_TRACK, abs=1e-12)
    np.testing.assert_allclose(r.static.edge_margins_m, [1.2, 2.7, 1.2, 2.7], atol=1e-12)
    assert set(r.critical_edge.legs) in ({2, 4}, {1, 3})
    assert r.status == "stable"

    # tip-over angles: atan(half track / CoG height), atan(half base / CoG height)
    lateral = math.atan(HALF_TRACK / H_COG)
    longitudinal = math.atan(HALF_BASE / H_COG)
    assert math.degrees(lateral) == pytest.approx(41.3165, abs=1e-4)
    assert math.degrees(longitudinal) == pytest.approx(63.1785, abs=1e-4)
    tip = r.tipover
    assert tip.left == pytest.approx(lateral, abs=1e-12)
    assert tip.right == pytest.approx(lateral, abs=1e-12)
    assert tip.forward == pytest.approx(longitudinal, abs=1e-12)
    assert tip.backward == pytest.approx(longitudinal, abs=1e-12)

    # NESM: the CoG swings about the side edge on a circle of radius sqrt(1.2^2 + h^2)
    assert r.nesm_m == pytest.approx(math.hypot(HALF_TRACK, H_COG) - H_COG, abs=1e-12)
    assert r.nesm_m == pytest.approx(0.452444, abs=1e-6)

    # FASM: theta = atan(1.2 / h), ||d|| = 1.2, ||f_r|| = M g
    assert r.fasm == pytest.approx(M_TOTAL * GRAVITY * HALF_TRACK * lateral, rel=1e-12)
    np.testing.assert_allclose(r.force_angle.net_force_a, [0, 0, -M_TOTAL * GRAVITY])

    fast = stability_margins(m, state)
    assert fast.static_margin_m == pytest.approx(r.static_margin_m, abs=1e-12)
    assert fast.fasm == pytest.approx(r.fasm, rel=1e-12)
    assert fast.nesm_m == pytest.approx(r.nesm_m, abs=1e-12)
    assert fast.critical_edge.index == r.critical_edge.index


def test_hand_values_lateral_acceleration_and_external_force():
    m = load_machine("default")
    state = rest_on_terrain(m, State.from_rpy(m, np.radians([60.0] * 4)))
    lateral = math.atan(HALF_TRACK / H_COG)
    # accelerating to the right (-y): the inertial force leans the net force to the left
    a = 2.0
    r = stability_analysis(m, state, acceleration_a=np.array([0.0, -a, 0.0]))
    f = M_TOTAL * math.hypot(a, GRAVITY)
    theta_left = lateral - math.atan(a / GRAVITY)
    arm = math.hypot(HALF_TRACK, H_COG) * math.sin(theta_left)  # axis to the force line
    assert r.fasm == pytest.approx(theta_left * arm * f, rel=1e-10)
    assert set(r.force_angle.critical_edge.legs) == {1, 3}  # the left edge
    fast = stability_margins(m, state, acceleration_a=np.array([0.0, -a, 0.0]))
    assert fast.fasm == pytest.approx(r.fasm, rel=1e-12)
    # static margin, NESM and tip-over angles are gravity-only
    r0 = stability_analysis(m, state)
    assert r.static_margin_m == pytest.approx(r0.static_margin_m)
    assert r.nesm_m == pytest.approx(r0.nesm_m)

    # a downward load at the CoG only adds weight: angles kept, beta scaled
    load = 20000.0
    ext = ExternalForce([0.0, 0.0, -load], r0.mass.cog_a)
    r2 = stability_analysis(m, state, external_force=ext)
    np.testing.assert_allclose(r2.force_angle.angles_rad, r0.force_angle.angles_rad, atol=1e-12)
    assert r2.fasm == pytest.approx(r0.fasm * (M_TOTAL * GRAVITY + load) / (M_TOTAL * GRAVITY))
    # a sideways push high up on a tool, to the left: the left edge loses margin
    push = ExternalForce.at_body_point(state, [0.0, 5000.0, 0.0], [0.0, 0.0, 2.0])
    r3 = stability_analysis(m, state, external_force=push)
    assert r3.fasm < r0.fasm
    assert set(r3.force_angle.critical_edge.legs) == {1, 3}


# ------------------------------------------------------------------------- invariants


def test_fast_path_matches_plain_path(machine_and_rng):
    machine, rng = machine_and_rng
    for _ in range(20):
        state = random_state(machine, rng)
        acc = rng.normal(0.0, 2.0, 3)
        plain = stability_analysis(machine, state, acceleration_a=acc)
        fast = stability_margins(machine, state, acceleration_a=acc)
        assert fast.n_edges == len(plain.polygon.vertices_a)
        assert fast.static_margin_m == pytest.approx(plain.static_margin_m, abs=1e-10)
        assert fast.fasm == pytest.approx(plain.fasm, rel=1e-9, abs=1e-6)
        assert fast.nesm_m == pytest.approx(plain.nesm_m, abs=1e-10)
        margins = np.sort(plain.static.edge_margins_m)
        if margins[1] - margins[0] > 1e-6:  # unambiguous critical edge
            np.testing.assert_allclose(fast.critical_edge.start_a,
                                       plain.critical_edge.start_a, atol=1e-10)
            assert fast.critical_edge.legs == plain.critical_edge.legs


def test_yaw_and_translation_of_the_world_change_no_margin(machine_and_rng):
    machine, rng = machine_and_rng
    for _ in range(10):
        state = random_state(machine, rng)
        moved = world_moved(state, rng.uniform(-np.pi, np.pi), rng.uniform(-50, 50, 3))
        a, b = stability_analysis(machine, state), stability_analysis(machine, moved)
        assert b.static_margin_m == pytest.approx(a.static_margin_m, abs=1e-9)
        assert b.fasm == pytest.approx(a.fasm, rel=1e-9)
        assert b.nesm_m == pytest.approx(a.nesm_m, abs=1e-9)
        np.testing.assert_allclose(b.tipover.as_array(), a.tipover.as_array(), atol=1e-9)
        assert len(b.polygon.vertices_a) == len(a.polygon.vertices_a)
        fa, fb = stability_margins(machine, state), stability_margins(machine, moved)
        assert fb.static_margin_m == pytest.approx(fa.static_margin_m, abs=1e-9)


def test_support_polygon_is_ccw_and_holds_every_corner(machine_and_rng):
    machine, rng = machine_and_rng
    state = random_state(machine, rng)
    poly = support_polygon(machine, state)
    v = poly.vertices_a[:, :2]
    w = np.roll(v, -1, axis=0)
    area = 0.5 * np.sum(v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1])
    assert area > 0.0
    u = (w - v) / np.linalg.norm(w - v, axis=1)[:, None]
    for c in poly.patch_corners_a.reshape(-1, 3)[:, :2]:
        rel = c - v
        assert np.all(u[:, 0] * rel[:, 1] - u[:, 1] * rel[:, 0] >= -1e-9)
    # each patch: its length along x_B projected on the (flat) ground, r below the sprocket
    for i, leg in enumerate(machine.legs):
        c = poly.patch_corners_a[i]
        assert np.linalg.norm(c[1] - c[0]) == pytest.approx(leg.crawler_length)
        assert np.linalg.norm(c[3] - c[0]) == pytest.approx(leg.crawler_width)
        x_h = state.R_ab[:2, 0] / np.linalg.norm(state.R_ab[:2, 0])
        np.testing.assert_allclose((c[1] - c[0])[:2] / leg.crawler_length, x_h, atol=1e-12)


def test_mass_model_matches_vectorised_cog(machine_and_rng):
    machine, rng = machine_and_rng
    alpha = rng.uniform(machine.alpha_lower, machine.alpha_upper, (5, 4))
    e = rng.uniform(0.0, 0.5, (5, 4))
    cogs = center_of_gravity_b(machine, alpha, e)
    for k in range(5):
        mm = mass_model(machine, State.from_rpy(machine, alpha[k], outrigger=e[k]))
        np.testing.assert_allclose(mm.cog_b, cogs[k], atol=1e-12)
        assert mm.total_mass == pytest.approx(machine.total_mass)
        np.testing.assert_allclose(mm.masses @ mm.positions_b / mm.total_mass, cogs[k])


def test_symmetric_machine_has_equal_left_and_right_tipover_angles():
    m = load_machine("default")
    rng = np.random.default_rng(7)
    for _ in range(10):
        af, ar = rng.uniform(np.radians(25), np.radians(80), 2)
        e = rng.uniform(0.0, 0.5, 2)
        state = State.from_rpy(m, [af, af, ar, ar], [0.0, rng.uniform(-0.3, 0.3),
                               rng.uniform(-np.pi, np.pi)], rng.uniform(-5, 5, 3),
                               outrigger=[e[0], e[0], e[1], e[1]])
        r = stability_analysis(m, state)
        assert r.tipover.left == pytest.approx(r.tipover.right, abs=1e-9)
        lat = r.static.edge_margins_m
        assert r.mass.cog_b[1] == pytest.approx(0.0, abs=1e-12)
        assert np.min(lat) >= 0.0 and r.static_margin_m > 0.0


def test_wider_outriggers_widen_the_lateral_margin_and_angles():
    m = load_machine("default")
    state = grounded(m, math.radians(60), math.radians(60))
    sweep = outrigger_sweep(m, state, np.linspace(0.0, 0.5, 11))
    assert np.all(np.diff(sweep.track_width_m) > 0.0)
    np.testing.assert_allclose(sweep.track_width_m, 2.0 + 2.0 * np.linspace(0, 0.5, 11))
    assert np.all(np.diff(sweep.lateral_margin_m) > 0.0)
    np.testing.assert_allclose(sweep.lateral_margin_m, 1.2 + np.linspace(0, 0.5, 11), atol=1e-12)
    assert np.all(np.diff(sweep.static_margin_m) > 0.0)  # the side edge is the critical one
    for j in (DIRECTIONS.index("left"), DIRECTIONS.index("right")):
        assert np.all(np.diff(sweep.tipover_rad[:, j]) > 0.0)
    # fore-aft angles don't depend on the track (the CoG height is unchanged)
    np.testing.assert_allclose(sweep.tipover_rad[:, 0], sweep.tipover_rad[0, 0], atol=1e-12)
    np.testing.assert_allclose(sweep.tipover_rad[:, 2],
                               np.arctan((1.2 + np.linspace(0, 0.5, 11)) / H_COG), atol=1e-12)


# ------------------------------------------------------ tip-over angles by bisection


def _margin_under_gravity(corners: np.ndarray, cog: np.ndarray, g: np.ndarray) -> float:
    """Reference: min signed distance of the CoG line from the hull edges seen along g."""
    up = -g / np.linalg.norm(g)
    e1 = np.cross(up, [0.3, 0.7, 0.1])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    basis = np.stack([e1, e2], axis=1)
    hull = ConvexHull(corners @ basis)
    return float(-np.max(hull.equations[:, :2] @ (cog @ basis) + hull.equations[:, 2]))


def _bisect_tipover(corners, cog, R_ab, direction, tol_deg=1e-5) -> float:
    lo, hi = 0.0, math.radians(89.0)
    assert _margin_under_gravity(corners, cog, tilted_gravity(R_ab, direction, lo)) > 0.0
    if _margin_under_gravity(corners, cog, tilted_gravity(R_ab, direction, hi)) > 0.0:
        return math.inf
    while hi - lo > math.radians(tol_deg):
        mid = 0.5 * (lo + hi)
        if _margin_under_gravity(corners, cog, tilted_gravity(R_ab, direction, mid)) > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("payload", [(0.0, [0, 0, 0]), (3000.0, [0.8, 0.6, 1.0]),
                                     (2000.0, [-1.0, -0.7, 0.5])])
def test_closed_form_tipover_angles_agree_with_bisection(payload):
    m = machine_with_payload(*payload)
    rng = np.random.default_rng(42)
    for _ in range(4):
        af, ar = rng.uniform(np.radians(25), np.radians(80), 2)
        e = rng.uniform(0.0, 0.5, 4)
        state = grounded(m, af, ar, yaw=rng.uniform(-np.pi, np.pi), xy=rng.uniform(-9, 9, 2),
                         outrigger=e)
        r = stability_analysis(m, state)
        np.testing.assert_allclose(r.polygon.contact_gaps_m, 0.0, atol=1e-9)
        corners = r.polygon.patch_corners_a.reshape(-1, 3)
        for j, d in enumerate(DIRECTIONS):
            ref = _bisect_tipover(corners, r.mass.cog_a, state.R_ab, d)
            closed = r.tipover.as_array()[j]
            if math.isinf(ref):
                assert closed > math.radians(89.0)
            else:
                assert math.degrees(abs(closed - ref)) < 0.01


def _first_crossing(corners, cog, R_ab, direction, tol_deg=1e-5) -> float:
    """Reference: scan in 0.5 deg steps for the first sign change, then bisect."""
    grid = np.radians(np.arange(0.0, 89.01, 0.5))
    vals = [_margin_under_gravity(corners, cog, tilted_gravity(R_ab, direction, t))
            for t in grid]
    assert vals[0] > 0.0
    out = np.flatnonzero(np.array(vals) <= 0.0)
    if len(out) == 0:
        return math.inf
    lo, hi = grid[out[0] - 1], grid[out[0]]
    while hi - lo > math.radians(tol_deg):
        mid = 0.5 * (lo + hi)
        if _margin_under_gravity(corners, cog, tilted_gravity(R_ab, direction, mid)) > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@pytest.mark.parametrize(  # seconds a seed (bisections of the tilt): one in the edit loop
    "machine_and_rng", [0, *(pytest.param(k, marks=pytest.mark.slow) for k in range(1, 5))],
    ids=lambda k: f"seed{k}", indirect=True)
def test_tipover_angles_with_crawlers_at_different_heights(machine_and_rng):
    """Random machines and attitudes: the contact corners are not coplanar, so a tilt
    changes which corners bound the polygon; the closed form considers every pair."""
    machine, rng = machine_and_rng
    checked = 0
    while checked < 3:
        state = random_state(machine, rng, tilt_deg=10.0)
        r = stability_analysis(machine, state)
        if r.static_margin_m <= 1e-3:
            continue
        checked += 1
        corners = r.polygon.patch_corners_a.reshape(-1, 3)
        for j, d in enumerate(DIRECTIONS):
            ref = _first_crossing(corners, r.mass.cog_a, state.R_ab, d)
            closed = r.tipover.as_array()[j]
            if math.isinf(ref):
                assert closed > math.radians(89.0)
            else:
                assert math.degrees(abs(closed - ref)) < 0.01


def test_tilt_sweep_crosses_zero_at_the_tipover_angle():
    m = machine_with_payload(3000.0, [0.5, 0.5, 1.0])
    state = grounded(m, math.radians(50), math.radians(70), yaw=0.7)
    sweep = tilt_sweep(m, state)
    assert np.all(sweep.margins_m[:, 0] > 0)
    for j in range(4):
        angle = sweep.tipover.as_array()[j]
        k = int(np.argmax(sweep.margins_m[j] < 0.0))
        assert k > 0
        assert sweep.tilts_rad[k - 1] <= angle <= sweep.tilts_rad[k] + 1e-12
    # at zero tilt the sweep's margin is the static margin
    r = stability_analysis(m, state)
    np.testing.assert_allclose(sweep.margins_m[:, 0], r.static_margin_m, atol=1e-9)


def test_fasm_is_static_margin_times_weight_factor_on_flat_ground():
    """Flat ground, all four crawlers down, no inertia: per edge, f_r is vertical and
    normal to the (horizontal) axis, so ||d_i|| = static margin s_i and
    theta_i = atan(s_i / h) with h the CoG height above the ground:
    beta_i = (M g atan(s_i / h)) s_i, the minimum at the static margin's edge."""
    rng = np.random.default_rng(3)
    for payload in [(0.0, [0, 0, 0]), (2500.0, [0.9, -0.5, 0.8])]:
        m = machine_with_payload(*payload)
        for _ in range(5):
            af, ar = rng.uniform(np.radians(25), np.radians(80), 2)
            state = grounded(m, af, ar, yaw=rng.uniform(-3, 3), outrigger=rng.uniform(0, .5, 4))
            r = stability_analysis(m, state)
            h = r.mass.cog_a[2] - r.polygon.vertices_a[0, 2]
            s = r.static.edge_margins_m
            weight = m.total_mass * GRAVITY
            np.testing.assert_allclose(r.force_angle.edge_values, weight * s * np.arctan(s / h),
                                       rtol=1e-10)
            np.testing.assert_allclose(r.force_angle.moment_arms_m, s, rtol=1e-10)
            assert r.fasm == pytest.approx(weight * r.static_margin_m
                                           * math.atan(r.static_margin_m / h), rel=1e-10)
            assert r.force_angle.critical_edge.index == r.critical_edge.index


# ---------------------------------------------------------------- outside and output


def test_cog_outside_the_polygon_gives_negative_margins():
    m = machine_with_payload(20000.0, [0.0, 3.0, 0.0])  # heavy load far out to the left
    state = rest_on_terrain(m, State.from_rpy(m, np.radians([60.0] * 4)))
    r = stability_analysis(m, state)
    cog_y = r.mass.cog_a[1]
    assert cog_y > HALF_TRACK
    assert r.static_margin_m == pytest.approx(HALF_TRACK - cog_y, abs=1e-12)
    assert set(r.critical_edge.legs) == {1, 3}
    assert r.status == "unstable"
    assert r.fasm < 0.0 and r.nesm_m < 0.0
    assert "fasm_negative" in r.flags
    assert r.tipover.left < 0.0  # it needs a tilt to the right to stand
    fast = stability_margins(m, state)
    assert fast.static_margin_m == pytest.approx(r.static_margin_m, abs=1e-12)
    assert fast.fasm == pytest.approx(r.fasm, rel=1e-10)
    assert fast.nesm_m == pytest.approx(r.nesm_m, abs=1e-12)

    # beyond a corner: minus the distance to that corner
    m2 = machine_with_payload(40000.0, [4.0, 3.0, 0.0])
    state2 = rest_on_terrain(m2, State.from_rpy(m2, np.radians([60.0] * 4)))
    r2 = stability_analysis(m2, state2)
    cog = r2.mass.cog_a[:2]
    assert cog[0] > HALF_BASE and cog[1] > HALF_TRACK
    assert r2.static_margin_m == pytest.approx(-math.hypot(cog[0] - HALF_BASE,
                                                           cog[1] - HALF_TRACK), abs=1e-12)
    assert stability_margins(m2, state2).static_margin_m == pytest.approx(r2.static_margin_m)


def test_stability_report_writes_json_and_plots(tmp_path):
    m = load_machine("default")
    state = rest_on_terrain(m, State.from_rpy(m, np.radians([60.0] * 4)))
    out = tmp_path / "stab"
    data = stability_report(m, state, out_dir=out)
    written = json.loads((out / "stability.json").read_text())
    assert written == json.loads(json.dumps(data))
    for key in ("support_polygon", "cog", "static_margin_m", "fasm", "nesm_m",
                "critical_edge", "tipover_angles_deg"):
        assert key in written
    assert set(written["tipover_angles_deg"]) == {"forward", "backward", "left", "right"}
    assert written["tipover_angles_deg"]["left"] == pytest.approx(
        math.degrees(math.atan(HALF_TRACK / H_COG)))
    assert written["static_margin_m"] == pytest.approx(1.2)
    assert len(written["support_polygon"]) == 4
    assert all(len(p) == 3 for p in written["support_polygon"])
    for name in written["files"]:
        assert (out / name).stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stab"]  # nothing left beside it

    table = format_table(stability_analysis(m, state))
    assert "static margin" in table and "1.200" in table and "41.32" in table
    assert "\x1b[" not in table  # plain text


def test_bad_arguments_raise():
    m = load_machine("default")
    state = State.from_rpy(m, np.radians([60.0] * 4))
    with pytest.raises(ValueError, match="acceleration_a"):
        stability_analysis(m, state, acceleration_a=[0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="force_a"):
        ExternalForce([1.0, 2.0], [0.0, 0.0, 0.0])


def test_random_machines_ungrounded_state_is_flagged():
    rng = np.random.default_rng(11)
    m = random_machine(rng)
    state = State.from_rpy(m, [m.alpha_upper[0] - 0.05, m.alpha_lower[1] + 0.05,
                               m.alpha_lower[2] + 0.05, m.alpha_lower[3] + 0.05])
    r = stability_analysis(m, rest_on_terrain(m, state))
    assert any(f.endswith("_off_ground") for f in r.flags)
    assert np.min(r.polygon.contact_gaps_m) == pytest.approx(0.0, abs=1e-12)


def test_force_angle_measure_falls_as_the_centre_of_gravity_rises():
    """A payload carried higher (same mass, same plan position) lowers the FASM,
    the NESM and the tip-over angles; the static margin (a plan-view measure) stays."""
    import dataclasses as dc

    from quadcrawler.stability.measures import (
        energy_stability_margin,
        force_angle_stability,
        static_margin,
    )

    base = load_machine("default")
    fasm, nesm, margin = [], [], []
    for z in (0.0, 0.5, 1.0, 2.0, 4.0):
        m = dc.replace(base, payload_mass=2000.0, payload_position_b=np.array([0.0, 0.0, z]))
        state = State.from_rpy(m, np.radians([60] * 4), position_a=[0, 0, 1.739])
        fasm.append(force_angle_stability(m, state).beta)
        nesm.append(energy_stability_margin(m, state).nesm_m)
        margin.append(static_margin(m, state).margin_m)
    assert all(a > b for a, b in itertools.pairwise(fasm))
    assert all(a > b for a, b in itertools.pairwise(nesm))
    np.testing.assert_allclose(margin, margin[0], atol=1e-12)


# ------------------------------------------------------- axle support, fast path, roll-over


def test_fast_axle_margin_matches_the_plain_axle_polygon(machine_and_rng):
    # the compiled kernel with the axle support against the plain hull of the sprocket
    # centres (support_polygon(..., "axle")) and the plain static margin of it
    from quadcrawler.stability.measures import static_of_polygon

    machine, rng = machine_and_rng
    for _ in range(20):
        state = random_state(machine, rng)
        fast = stability_margins(machine, state, support="axle")
        poly = support_polygon(machine, state, support="axle")
        plain = static_of_polygon(poly, mass_model(machine, state).cog_a)
        assert fast.support == "axle" and fast.n_edges == len(poly.vertices_a)
        assert fast.static_margin_m == pytest.approx(plain.margin_m, abs=1e-10)


def test_axle_margin_on_level_ground_by_hand():
    # level ground, alpha = 60 deg: the sprocket centres at y = +-1.0 m, x = +-(1.5 + 0.6)
    # (the patch polygon's 1.2 m less W / 2 = 0.2 m), the CoG at the centre
    m = load_machine("default")
    state = rest_on_terrain(m, State.from_rpy(m, np.radians([60.0] * 4)))
    patch = stability_margins(m, state)
    axle = stability_margins(m, state, support="axle")
    assert patch.static_margin_m == pytest.approx(HALF_TRACK, abs=1e-12)
    assert axle.static_margin_m == pytest.approx(1.0, abs=1e-12)
    # the crawlers' own roll-over limit on level ground: atan(W / 2r) = atan(0.2 / 0.3)
    assert math.degrees(axle.roll_over_margin_rad) == pytest.approx(33.690067525979785,
                                                                    abs=1e-9)
    with pytest.raises(ValueError, match="support"):
        stability_margins(m, state, support="wheels")


def test_roll_over_kernel_matches_the_plain_form(machine_and_rng):
    # the compiled roll-over margin against the NumPy one, on random attitudes and normals
    from quadcrawler import _params
    from quadcrawler._stability_kernels import roll_over_kernel
    from quadcrawler.stability.fast import roll_over_margin

    machine, rng = machine_and_rng
    P = _params.machine_params(machine)
    for _ in range(20):
        R = rpy_to_matrix(rng.uniform(-0.5, 0.5, 3))
        n = np.array([rng.uniform(-0.6, 0.6, 4), rng.uniform(-0.6, 0.6, 4), np.ones(4)]).T
        n /= np.linalg.norm(n, axis=1)[:, None]
        assert roll_over_kernel(R, n, P) == pytest.approx(roll_over_margin(R, n, P),
                                                          abs=1e-12)


@pytest.mark.parametrize("support", ["axle", "patch"])
def test_margins_along_a_run_match_state_by_state(machine_and_rng, support):
    # the one-call margins of a run (the passive machine's) against stability_margins of
    # each state, on a sloped and a stepped terrain and on flat ground (random states of
    # a random machine; one outrigger setting for the run)
    from quadcrawler.stability.fast import margins_along_run
    from quadcrawler.terrain import SlopeTerrain, StepTerrain

    machine, rng = machine_and_rng
    states = [random_state(machine, rng) for _ in range(12)]
    e = states[0].outrigger
    states = [State(s.position_a, s.R_ab, s.alpha, s.beta, e) for s in states]
    for terrain in (None, SlopeTerrain(math.radians(12.0), math.radians(30.0)),
                    StepTerrain(0.2, 0.15, 0.3)):
        static, roll = margins_along_run(
            machine, np.array([s.position_a for s in states]),
            np.array([s.R_ab for s in states]), np.array([s.alpha for s in states]), e,
            terrain, support=support)
        for k, s in enumerate(states):
            one = stability_margins(machine, s, terrain, support=support)
            assert static[k] == pytest.approx(one.static_margin_m, abs=1e-10)
            assert roll[k] == pytest.approx(one.roll_over_margin_rad, abs=1e-10)
    with pytest.raises(ValueError, match="support"):
        margins_along_run(machine, np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 4)), e,
                          support="wheels")
