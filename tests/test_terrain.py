"""Terrain kinds, contact on slopes by hand, the drift bound, bad terrain files."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from quadcrawler import (
    SlopeTerrain,
    StepTerrain,
    constraint_jacobians,
    initial_state,
    load_scenario,
    scenario_from_dict,
    simulate,
)
from quadcrawler.app.cli import main
from quadcrawler.kinematics import contact_gaps
from quadcrawler.terrain import HeightmapTerrain, rough_terrain

from test_simulate import scenario_dict


def test_slope_height_and_normal_by_hand():
    g, h = np.radians(10.0), np.radians(30.0)
    t = SlopeTerrain(g, h)
    # uphill along (cos h, sin h): z = tan g (x cos h + y sin h)
    assert t.height([[2.0, 1.0]])[0] == pytest.approx(np.tan(g) * (2 * np.cos(h) + np.sin(h)))
    n = t.normal([[5.0, -3.0]])[0]
    np.testing.assert_allclose(n, [-np.sin(g) * np.cos(h), -np.sin(g) * np.sin(h), np.cos(g)],
                               atol=1e-15)
    # the support plane under any patch of a plane is the plane itself
    hp, npatch = t.patch([[1.0, 2.0]], [[0.6, 0.8]], 1.2, 0.4)
    assert hp[0] == pytest.approx(t.height([[1.0, 2.0]])[0])
    np.testing.assert_allclose(npatch[0], t.normal([[1.0, 2.0]])[0], atol=1e-15)


@pytest.mark.parametrize("yaw_deg", [0.0, 35.0, 90.0, 180.0])
def test_machine_settled_on_a_slope_by_hand(yaw_deg):
    """Settled on a 6 deg slope with equal legs, the platform lies parallel to the ground:
    z_B = n, every C_R_B is the identity, and L is the level-ground L."""
    data = scenario_dict(initial={"alpha_deg": [60] * 4, "rpy_deg": [0, 0, yaw_deg]})
    data["terrain"] = {"kind": "slope", "grade_deg": 6.0, "heading_deg": 0.0}
    scenario = scenario_from_dict(data)
    state = initial_state(scenario)
    machine = scenario.machine
    np.testing.assert_allclose(contact_gaps(machine, state, scenario.terrain), 0.0, atol=1e-9)
    n = np.array([-np.sin(np.radians(6)), 0.0, np.cos(np.radians(6))])
    np.testing.assert_allclose(state.R_ab[:, 2], n, atol=1e-9)
    np.testing.assert_allclose(state.alpha, np.radians(60.0), atol=1e-9)  # legs untouched
    jac = constraint_jacobians(machine, state, scenario.terrain)
    np.testing.assert_allclose(jac.R_cb, np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-9)
    level = dataclasses.replace(scenario, terrain=load_scenario("pitch").terrain)
    flat = constraint_jacobians(machine, initial_state(level))
    np.testing.assert_allclose(jac.L, flat.L, atol=1e-9)
    np.testing.assert_allclose(jac.J_star, flat.J_star, atol=1e-9)
    # nose up when facing uphill: pitch = -6 deg
    if yaw_deg == 0.0:
        assert np.degrees(state.rpy[1]) == pytest.approx(-6.0, abs=1e-6)


def test_step_profile_and_patch_plane():
    step = StepTerrain(1.0, 0.2, 0.5)
    np.testing.assert_allclose(step.height([[0.0, 0], [1.25, 0], [1.5, 0], [9, 0]]),
                               [0.0, 0.1, 0.2, 0.2])
    np.testing.assert_allclose(step.normal([[1.2, 0.0]])[0],
                               np.array([-0.4, 0.0, 1.0]) / np.hypot(0.4, 1.0))
    # far from the edge the patch plane is the ground; across it, it tilts and rests on top
    h, n = step.patch([[-3.0, 0.0], [1.25, 0.0]], [[1.0, 0.0], [1.0, 0.0]], 1.2, 0.4)
    assert h[0] == 0.0 and n[0, 2] == 1.0
    assert n[1, 0] < 0.0 and 0.1 <= h[1] <= 0.2


def test_heightmap_rows_run_along_y_and_interpolate():
    z = np.arange(12.0).reshape(3, 4)  # 3 rows (y), 4 columns (x)
    t = HeightmapTerrain(z, 0.5, (10.0, 20.0))
    assert t.height([[10.0, 20.0]])[0] == 0.0
    assert t.height([[11.5, 20.0]])[0] == 3.0  # last column of row 0
    assert t.height([[10.0, 21.0]])[0] == 8.0  # first column of row 2
    assert t.height([[10.25, 20.25]])[0] == pytest.approx((0 + 1 + 4 + 5) / 4)
    assert t.height([[-50.0, -50.0]])[0] == 0.0  # held at the edge
    # gradient: dz/dx = 1 per 0.5 m, dz/dy = 4 per 0.5 m
    n = t.normal([[10.6, 20.3]])[0]
    np.testing.assert_allclose(n, np.array([-2.0, -8.0, 1.0]) / np.sqrt(69.0))


def test_rough_terrain_is_reproducible_and_bounded():
    a = rough_terrain(3, 0.1, 2.0, (20.0, 10.0))
    b = rough_terrain(3, 0.1, 2.0, (20.0, 10.0))
    c = rough_terrain(4, 0.1, 2.0, (20.0, 10.0))
    np.testing.assert_array_equal(a.heights, b.heights)
    assert not np.array_equal(a.heights, c.heights)
    assert np.max(np.abs(a.heights)) == pytest.approx(0.1)
    assert np.all(a.heights[0] == 0.0) and np.all(a.heights[:, -1] == 0.0)  # faded border


@pytest.mark.slow  # a minute of simulated time
def test_no_drift_over_60_s_of_rough_terrain():
    """The shipped 60 s rough-terrain drive keeps every sprocket centre r from the ground
    within 1 mm (position-level correction; contact.py)."""
    result = simulate(load_scenario("rough"))
    assert result.scenario.duration == 60.0
    assert np.max(np.abs(result.trajectory.gap)) < 1e-3
    assert result.trajectory.position_a[-1, 0] > 5.0  # it drove across
    # without the correction the same drive leaves the ground by centimetres
    loose = simulate(dataclasses.replace(result.scenario, correction="none", duration=20.0))
    assert np.max(np.abs(loose.trajectory.gap)) > 1e-2


def test_shipped_terrain_scenarios_keep_contact():
    for name in ("slope", "step"):
        result = simulate(load_scenario(name))
        assert np.max(np.abs(result.trajectory.gap)) < 1e-3, name
    slope = simulate(load_scenario("slope")).trajectory
    # levelling: starts nose up with the 6 deg slope, ends within 1 deg of level
    assert np.degrees(slope.rpy[0, 1]) == pytest.approx(-6.0, abs=1e-3)
    assert abs(np.degrees(slope.rpy[-1, 1])) < 1.0


def _terrain_case(tmp_path, terrain):
    data = scenario_dict(duration=0.01, dt=0.005)
    data["terrain"] = terrain
    lines = []
    import json

    def toml_value(v):
        return json.dumps(v)

    for key in ("machine", "duration", "dt"):
        lines.append(f"{key} = {toml_value(data[key])}")
    for table in ("initial", "terrain", "inputs"):
        lines.append(f"[{table}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in data[table].items()]
    path = tmp_path / "s.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(
    ("terrain", "make", "key"),
    [
        ({"kind": "heightmap", "file": "missing.npy", "cell": 0.5}, None, "terrain.file"),
        ({"kind": "heightmap", "file": "z.npy", "cell": 0.5}, np.zeros(10), "terrain.file"),
        ({"kind": "heightmap", "file": "z.npy", "cell": 0.5},
         np.array([[0.0, np.nan], [0.0, 0.0]]), "terrain.file"),
        ({"kind": "heightmap", "file": "z.npy", "cell": 0.0}, np.zeros((4, 4)), "terrain.cell"),
        ({"kind": "heightmap", "file": "z.npy", "cell": -1.0}, np.zeros((4, 4)), "terrain.cell"),
        ({"kind": "heightmap", "file": "z.txt", "cell": 0.5}, b"1 2 3", "terrain.file"),
        ({"kind": "heightmap", "file": "z.npy", "cell": 0.5}, b"\x93NUMPY garbage", "terrain.file"),
        ({"kind": "heightmap", "file": "z.png", "cell": 0.5}, b"\x89PNG\r\n\x1a\n broken",
         "terrain.file"),
        ({"kind": "slope", "grade_deg": 75.0}, None, "terrain.grade_deg"),
        ({"kind": "rough", "seed": -1, "amplitude": 0.1, "wavelength": 2, "size": [10, 10]},
         None, "terrain.seed"),
        ({"kind": "rough", "seed": 1, "amplitude": 0.1, "wavelength": 0.001,
          "size": [100, 100]}, None, "terrain.size"),
        ({"kind": "step", "x": 1.0, "height": 0.2, "ramp": -0.5}, None, "terrain.ramp"),
        ({"kind": "lava"}, None, "terrain.kind"),
        ({"kind": "slope", "grade_deg": 5, "heding_deg": 0}, None, "terrain.heding_deg"),
    ],
)
def test_bad_terrain_exits_2_and_writes_nothing(tmp_path, capsys, terrain, make, key):
    if make is not None:
        target = tmp_path / terrain["file"]
        if isinstance(make, bytes):
            target.write_bytes(make)
        else:
            np.save(target, make)
    path = _terrain_case(tmp_path, terrain)
    out = tmp_path / "out"
    assert main(["simulate", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0] and "s.toml" in err[0], err
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".out")] == []


def test_heightmap_png_16_bit(tmp_path):
    from PIL import Image

    z = (np.arange(20, dtype=np.uint16).reshape(4, 5) * 1000)
    Image.fromarray(z).save(tmp_path / "z.png")
    path = _terrain_case(tmp_path, {"kind": "heightmap", "file": "z.png", "cell": 1.0,
                                    "origin": [0.0, 0.0], "scale": 1e-4})
    from quadcrawler import load_scenario as load

    terrain = load(path).terrain
    assert terrain.heights.shape == (4, 5)
    assert terrain.height([[4.0, 3.0]])[0] == pytest.approx(19 * 1000 * 1e-4)


@pytest.mark.parametrize("name", ["rough", "step", "slope"])
def test_few_point_queries_equal_the_batched_kernels(name, monkeypatch):
    """Up to SCALAR_QUERY_MAX points go through the single-point kernels: bit for bit."""
    import quadcrawler.terrain as terrain_module
    from quadcrawler.scenario import load_scenario

    terr = load_scenario(name).terrain
    rng = np.random.default_rng(7)
    xy = rng.uniform(-3.0, 3.0, (terrain_module.SCALAR_QUERY_MAX, 2))
    hd = rng.standard_normal(xy.shape)
    hd /= np.linalg.norm(hd, axis=1)[:, None]
    few = (*terr.patch(xy, hd, 1.2, 0.4), terr.height(xy), terr.normal(xy))
    monkeypatch.setattr(terrain_module, "SCALAR_QUERY_MAX", 0)  # every query batched
    batched = (*terr.patch(xy, hd, 1.2, 0.4), terr.height(xy), terr.normal(xy))
    for a, b in zip(few, batched, strict=True):
        assert np.array_equal(a, b)
