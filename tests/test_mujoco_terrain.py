"""The same terrain in the MuJoCo plant (plant side)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

pytestmark = pytest.mark.mujoco

from quadcrawler.contact import initial_state  # noqa: E402
from quadcrawler.engines.kinematic.simulator import simulate  # noqa: E402
from quadcrawler.engines.mujoco.build import build_plant, export_mjcf, terrain_rest_state  # noqa: E402
from quadcrawler.engines.mujoco.ground import ground_heights  # noqa: E402
from quadcrawler.engines.mujoco.run import simulate_mujoco  # noqa: E402
from quadcrawler.engines.mujoco.settings import PlantSettings  # noqa: E402
from quadcrawler.kinematics import sprocket_positions  # noqa: E402
from quadcrawler.machine import load_machine  # noqa: E402
from quadcrawler.scenario import scenario_from_dict  # noqa: E402
from quadcrawler.terrain import (  # noqa: E402
    HeightmapTerrain,
    SlopeTerrain,
    StepTerrain,
    rough_terrain,
)

ZERO = [0.0, 0.0, 0.0, 0.0]


def _ray_heights(model: object, xy: np.ndarray) -> np.ndarray:
    """Ground heights of a plain MuJoCo model (machine lifted out of the way)."""
    data = mujoco.MjData(model)
    data.qpos[2] = 1000.0
    mujoco.mj_forward(model, data)
    gid = np.zeros(1, dtype=np.int32)
    out = []
    for x, y in xy:
        d = mujoco.mj_ray(model, data, np.array([x, y, 100.0]), np.array([0.0, 0.0, -1.0]),
                          None, 1, -1, gid)
        out.append(100.0 - d if d >= 0 else np.nan)
    return np.array(out)


def test_hfield_rows_columns_and_heights_match_the_terrain():
    """heights[j, i] at (origin_x + i cell, origin_y + j cell): an asymmetric
    random map (non-square, offset origin, border not level, so a held-edge
    band and the level frame are exercised too), checked by vertical rays."""
    rng = np.random.default_rng(11)
    heights = rng.uniform(-0.06, 0.1, size=(9, 14))  # ny, nx
    terrain = HeightmapTerrain(heights, cell=0.5, origin=(-2.0, 1.5))
    m = load_machine("default")
    settings = PlantSettings(hfield_margin=3.0)
    plant = build_plant(m, terrain_rest_state(m, terrain, xy_a=(1.0, 3.5)), settings,
                        terrain=terrain)
    info = plant.ground
    assert info["representation"].startswith("hfield")
    assert info["border_margin_m"] >= 3.0
    assert info["max_interpolation_error_m"] <= settings.hfield_max_error
    # Random points over the grid and the held-edge band around it.
    x0, x1, y0, y1 = terrain.extent
    pts = rng.uniform([x0 - 3.0, y0 - 3.0], [x1 + 3.0, y1 + 3.0], size=(400, 2))
    err = ground_heights(plant, pts) - terrain.height(pts)
    assert np.max(np.abs(err)) < 2e-4  # m (bound 1e-4 plus float32 elevation data)
    # The grid nodes themselves (exact up to float32 data).
    jj, ii = np.meshgrid(np.arange(9), np.arange(14), indexing="ij")
    nodes = np.column_stack([-2.0 + 0.5 * ii.ravel(), 1.5 + 0.5 * jj.ravel()])
    np.testing.assert_allclose(ground_heights(plant, nodes), heights.ravel(), atol=1e-5)


def test_rough_terrain_hfield_and_level_frame():
    terrain = rough_terrain(7, 0.08, 3.0, (40.0, 12.0))
    m = load_machine("default")
    plant = build_plant(m, terrain_rest_state(m, terrain, xy_a=(-10.0, 0.0)), terrain=terrain)
    rng = np.random.default_rng(5)
    pts = rng.uniform([-25.0, -9.0], [25.0, 9.0], size=(600, 2))  # field and frame
    err = ground_heights(plant, pts) - terrain.height(pts)
    assert np.max(np.abs(err)) < 2e-4  # m


@pytest.mark.parametrize("heading_deg", [0.0, 35.0])
def test_slope_plane_normal_and_heights_are_exact(heading_deg: float):
    terrain = SlopeTerrain(math.radians(6.0), math.radians(heading_deg))
    m = load_machine("default")
    plant = build_plant(m, terrain_rest_state(m, terrain), terrain=terrain)
    data = mujoco.MjData(plant.model)
    mujoco.mj_forward(plant.model, data)
    gid = mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    n_mj = data.geom_xmat[gid].reshape(3, 3)[:, 2]
    np.testing.assert_allclose(n_mj, terrain.normal(np.zeros(2)), atol=1e-12)
    xy = np.column_stack([np.linspace(-15.0, 15.0, 301), np.linspace(4.0, -6.0, 301)])
    np.testing.assert_allclose(ground_heights(plant, xy), terrain.height(xy), atol=1e-9)


@pytest.mark.parametrize(("height", "ramp"), [(0.15, 0.3), (-0.2, 0.5), (0.1, 0.0)])
def test_step_geoms_are_exact_along_a_line(height: float, ramp: float):
    terrain = StepTerrain(3.0, height, ramp)
    m = load_machine("default")
    plant = build_plant(m, terrain=terrain)
    x = np.linspace(-5.0, 12.0, 1701)
    x = x[np.abs(x - 3.0) > 1e-6]  # the sharp edge itself is ambiguous
    xy = np.column_stack([x, np.full_like(x, 0.7)])
    np.testing.assert_allclose(ground_heights(plant, xy), terrain.height(xy), atol=1e-9)


def test_crawlers_are_built_on_their_patch_planes():
    """On the slope each crawler frame is its contact frame: z along the normal."""
    terrain = SlopeTerrain(math.radians(6.0), 0.0)
    m = load_machine("default")
    st = terrain_rest_state(m, terrain)
    plant = build_plant(m, st, terrain=terrain)
    data = mujoco.MjData(plant.model)
    mujoco.mj_forward(plant.model, data)
    n = terrain.normal(np.zeros(2))
    for k in range(1, 5):
        bid = mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_BODY, f"crawler{k}")
        np.testing.assert_allclose(data.xmat[bid].reshape(3, 3)[:, 2], n, atol=1e-12)
    s_a = st.position_a + sprocket_positions(m, st.alpha) @ st.R_ab.T
    gap = (s_a[:, 2] - terrain.height(s_a[:, :2])) * n[2] - m.sprocket_radii
    np.testing.assert_allclose(gap, 0.0, atol=1e-9)


def _slope_stand(duration: float) -> object:
    return scenario_from_dict({
        "name": "slope_stand", "duration": duration, "dt": 0.002,
        "initial": {"alpha_deg": [50.0] * 4},
        "terrain": {"kind": "slope", "grade_deg": 6.0},
        "inputs": {"time": [0.0, duration], "alpha_rate_deg_s": [ZERO, ZERO],
                   "sprocket_rate": [ZERO, ZERO]},
    })


CREEP_BOUND_M = 1.0e-3
"""m in 2 s on the 6 deg slope: the issue's 0.5 mm/s creep limit under a
tangential load of sin 6 deg = 10 % of the weight (the shear law's Dahl state
stops where its stress balances the load: no creep; MuJoCo's soft friction
crept at 0.26 mm/s)."""


def test_machine_standing_on_a_6deg_slope_does_not_slide():
    sc = _slope_stand(2.0)
    res = simulate_mujoco(sc)
    tr = res.trajectory
    info = res.extra_metrics["mujoco"]
    st0 = initial_state(sc)
    # Settling moved little: the shear displacement j that builds the downhill
    # load from rest, tau / tau_max = 1 - exp(-j / K) = tan(grade) / mu
    # (Janosi-Hanamoto), plus 1.5 mm for the servos' sag and the normal
    # penetration (0.8 mm on level ground).
    s = PlantSettings()
    ratio = math.tan(math.radians(6.0)) / s.friction
    shear = -s.shear.rigid_shear_modulus * math.log(1.0 - ratio)
    assert np.linalg.norm(tr.position_a[0] - st0.position_a) < shear + 1.5e-3
    creep = np.linalg.norm(tr.position_a[-1, :2] - tr.position_a[0, :2])
    assert creep < CREEP_BOUND_M
    i1 = np.searchsorted(tr.t, tr.t[-1] - 1.0)
    speed = np.linalg.norm(tr.position_a[-1, :2] - tr.position_a[i1, :2]) / (tr.t[-1] - tr.t[i1])
    assert speed < 0.5e-3  # m/s over the last second
    assert np.max(np.abs(tr.gap)) < 5e-4  # resting on the slope
    assert np.max(np.abs(np.degrees(tr.rpy[:, 1] - tr.rpy[0, 1]))) < 0.05
    assert min(info["min_crawler_normal_alignment"]) > 0.9999
    assert info["steps_at_iteration_cap"] == 0 and info["finite"]


def test_short_step_crossing_stays_upright_with_crawlers_down():
    """A 0.1 m step with a 0.3 m ramp, crossed by the front crawlers in 6 s.

    Only commands drive the plant (its legs hold their commanded angles), so the
    model it is held to corrects the pose only (contact ``"pose"``), not the legs.
    """
    sc = scenario_from_dict({
        "name": "short_step", "duration": 6.0, "dt": 0.002,
        "initial": {"alpha_deg": [60.0] * 4},
        "terrain": {"kind": "step", "x": 2.9, "height": 0.1, "ramp": 0.3},
        "contact": {"correction": "pose"},
        "inputs": {"time": [0.0, 0.5, 6.0], "alpha_rate_deg_s": [ZERO, ZERO, ZERO],
                   "sprocket": "coordinated", "forward_speed": [0.0, 0.3, 0.3]},
    })
    kin = simulate(sc)
    res = simulate_mujoco(sc)
    assert np.max(np.abs(res.trajectory.alpha - res.trajectory.alpha[0])) < 2e-3  # rad: held
    tr = res.trajectory
    info = res.extra_metrics["mujoco"]
    assert info["finite"] and not info["mujoco_warnings"]
    assert info["steps_at_iteration_cap"] == 0
    assert info["min_platform_up_z"] > math.cos(math.radians(5.0))  # upright
    assert min(info["min_crawler_normal_alignment"]) > math.cos(math.radians(15.0))
    assert np.max(np.abs(tr.gap)) < 0.04  # m: all crawlers near the ground
    assert np.all(np.abs(tr.gap[-1]) < 2e-3)  # and on it at the end
    # The front crawlers climbed: the platform rose as the model says.
    assert abs(tr.position_a[-1, 2] - kin.trajectory.position_a[-1, 2]) < 0.01
    assert abs(tr.position_a[-1, 0] - kin.trajectory.position_a[-1, 0]) < 0.15


@pytest.mark.parametrize("kind", ["rough", "step"])
def test_exported_mjcf_with_terrain_loads_in_plain_mujoco(tmp_path: Path, kind: str):
    m = load_machine("default")
    if kind == "rough":
        terrain = rough_terrain(3, 0.1, 2.0, (10.0, 6.0))
    else:
        terrain = StepTerrain(3.0, 0.15, 0.3)
    path = export_mjcf(m, tmp_path / "plant.xml", terrain=terrain)
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.nu == 8
    rng = np.random.default_rng(2)
    pts = rng.uniform([-8.0, -5.0], [8.0, 5.0], size=(200, 2))
    err = _ray_heights(model, pts) - terrain.height(pts)
    assert np.max(np.abs(err)) < 2e-4
    data = mujoco.MjData(model)
    hips = [model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"hip{i}")]
            for i in range(1, 5)]
    data.ctrl[:4] = model.qpos0[hips]
    for _ in range(200):
        mujoco.mj_step(model, data)
    assert np.all(np.isfinite(data.qpos))
    assert abs(data.qpos[2] - model.qpos0[2]) < 5e-3  # it stands on its crawlers


def test_export_of_a_scenario_starts_at_its_initial_state(tmp_path: Path):
    sc = _slope_stand(1.0)
    path = export_mjcf(sc.machine, tmp_path / "slope.xml", scenario=sc)
    model = mujoco.MjModel.from_xml_path(str(path))
    # MJCF numbers carry 6 significant digits.
    np.testing.assert_allclose(model.qpos0[:3], initial_state(sc).position_a, atol=1e-5)
