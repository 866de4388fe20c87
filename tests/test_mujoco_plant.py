"""The MuJoCo plant against the kinematic model."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported

from pathlib import Path

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

pytestmark = pytest.mark.mujoco

from quadcrawler.engines.kinematic.simulator import simulate  # noqa: E402
from quadcrawler.engines.mujoco.build import build_plant, export_mjcf, rest_state  # noqa: E402
from quadcrawler.engines.mujoco.run import simulate_mujoco  # noqa: E402
from quadcrawler.kinematics import sprocket_positions  # noqa: E402
from quadcrawler.machine import load_machine  # noqa: E402
from quadcrawler.scenario import scenario_from_dict  # noqa: E402
from quadcrawler.state import State  # noqa: E402
from quadcrawler.verification.comparison import NRMSE_TARGET, compare_runs  # noqa: E402


def _scenario(machine: str, rates: list[list[float]], *, duration: float = 3.0,
              alpha: float = 60.0, forward: float = 0.0) -> object:
    """A short coordinated scenario: ramp up, hold, ramp down (rates in deg/s)."""
    zero = [0.0, 0.0, 0.0, 0.0]
    return scenario_from_dict({
        "name": "short",
        "machine": machine,
        "duration": duration,
        "dt": 0.002,
        "initial": {"alpha_deg": [alpha] * 4},
        "inputs": {
            "time": [0.0, 0.3, 0.8, 1.8, 2.3, duration],
            "alpha_rate_deg_s": [zero, zero, rates, rates, zero, zero],
            "sprocket": "coordinated",
            "forward_speed": [0.0, 0.0, forward, forward, 0.0, 0.0],
        },
    })


def _check_agreement(scenario: object) -> dict:
    kin = simulate(scenario)
    mbd = simulate_mujoco(scenario, alpha_profile=kin.trajectory.alpha_rate,
                          sprocket_profile=kin.trajectory.sprocket_rate)
    case = compare_runs("short", "coordinated", kin, mbd)
    judged = {k: v for k, v in case.channels.items() if v.gated}
    assert judged, "the scenario must move the platform enough to judge a channel"
    for name, m in judged.items():
        assert m.nrmse <= NRMSE_TARGET, f"{name}: nrmse {m.nrmse:.4f} > {NRMSE_TARGET}"
        assert m.correlation is not None and m.correlation > 0.99, name
    info = mbd.extra_metrics["mujoco"]
    assert info["steps_at_iteration_cap"] == 0
    assert info["max_final_gradient"] < 1e-3
    return case.channels


def test_plant_stands_still_without_drift_or_slip():
    sc = _scenario("default", [0.0, 0.0, 0.0, 0.0], duration=2.5)
    res = simulate_mujoco(sc)
    tr = res.trajectory
    assert np.max(np.abs(tr.twist_b)) < 1e-5  # m/s, rad/s
    assert np.max(np.abs(tr.position_a[-1] - tr.position_a[0])) < 1e-5  # m
    assert np.max(tr.residual) < 1e-5  # m/s of slip
    assert np.max(np.abs(tr.gap)) < 5e-4  # resting on the ground: only contact penetration


def test_hip_sign_and_sprocket_positions_match_the_kinematics():
    """Increasing alpha pushes the crawler down; sprocket sites sit at s_i (conventions, 1)."""
    m = load_machine("default")
    plant = build_plant(m)
    data = mujoco.MjData(plant.model)
    rng = np.random.default_rng(3)
    pid = mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_BODY, "platform")
    for _ in range(5):
        alpha = rng.uniform(m.alpha_lower, m.alpha_upper)
        data.qpos[:] = plant.model.qpos0
        data.qpos[plant.hip_qpos] = alpha
        mujoco.mj_kinematics(plant.model, data)
        R = data.xmat[pid].reshape(3, 3)
        got = np.array([
            R.T @ (data.site_xpos[mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_SITE,
                                                    f"sprocket{i}")] - data.xpos[pid])
            for i in range(1, 5)
        ])
        np.testing.assert_allclose(got, sprocket_positions(m, alpha), atol=1e-9)
    # in the plant, d z_sprocket / d alpha < 0 in {B}: increasing alpha pushes the crawler down
    sites = [mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_SITE, f"sprocket{i}")
             for i in range(1, 5)]

    def plant_sprocket_z(alpha):
        data.qpos[:] = plant.model.qpos0
        data.qpos[plant.hip_qpos] = alpha
        mujoco.mj_kinematics(plant.model, data)
        R = data.xmat[pid].reshape(3, 3)
        return np.array([(R.T @ (data.site_xpos[k] - data.xpos[pid]))[2] for k in sites])

    a0 = rest_state(m).alpha
    for i in range(4):
        da = np.zeros(4)
        da[i] = 0.01
        dz = plant_sprocket_z(a0 + da) - plant_sprocket_z(a0)
        assert dz[i] < -1e-3  # m: about -l_i cos(alpha_i) * 0.01
        assert np.all(np.abs(np.delete(dz, i)) < 1e-12)  # the other legs do not move


def test_plant_agrees_with_model_on_short_pitch():
    channels = _check_agreement(_scenario("default", [5.0, 5.0, -5.0, -5.0]))
    assert channels["wy"].gated


def test_plant_agrees_with_model_on_short_roll():
    channels = _check_agreement(_scenario("default", [4.0, -4.0, 4.0, -4.0]))
    assert channels["wx"].gated and channels["vy"].gated


def test_exported_mjcf_loads_in_plain_mujoco(tmp_path: Path):
    m = load_machine("default")
    path = export_mjcf(m, tmp_path / "plant.xml")
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.nu == 8  # a position and a velocity servo per hip
    assert model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert model.opt.iterations >= 50
    assert 0.001 <= model.opt.timestep <= 0.003
    np.testing.assert_allclose(np.sum(model.body_mass), m.total_mass, rtol=1e-12)
    hips = [model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"hip{i}")]
            for i in range(1, 5)]
    np.testing.assert_allclose(model.qpos0[hips], rest_state(m).alpha, atol=1e-6)
    data = mujoco.MjData(model)
    data.ctrl[:4] = rest_state(m).alpha
    for _ in range(200):
        mujoco.mj_step(model, data)
    assert np.all(np.isfinite(data.qpos))
    assert abs(data.qpos[2] - model.qpos0[2]) < 5e-3  # it stands on its crawlers


def test_one_frame_renders_headless(tmp_path: Path):
    from quadcrawler.engines.mujoco.render import gl_backend_available, render_video

    backend = gl_backend_available()
    if backend is None:
        pytest.skip("no headless OpenGL backend (EGL or OSMesa) is available here")
    sc = _scenario("default", [5.0, 5.0, -5.0, -5.0], duration=2.5)
    res = simulate(sc)
    out = render_video(res, None, tmp_path / "still.png", width=160, height=120)
    import imageio.v3 as iio

    img = iio.imread(out.still)
    assert img.shape == (120, 160, 3)
    assert img.std() > 5.0  # not a blank frame


_USER_MACHINE = """
name = "user"
[platform]
mass = 5000.0
size = [3.0, 1.6, 0.6]
[crawler]
sprocket_radius = 0.25
length = 1.0
width = 0.45
mass = 400.0
[[leg]]
hip = [1.1, 0.7, -0.3]
link_length = 1.0
direction = "backward"
alpha_limits_deg = [15.0, 85.0]
[[leg]]
hip = [1.2, -0.8, -0.218084795571]
link_length = 1.1
direction = "forward"
alpha_limits_deg = [15.0, 85.0]
[[leg]]
hip = [-1.3, 0.75, -0.381915204429]
link_length = 0.9
direction = "backward"
alpha_limits_deg = [15.0, 85.0]
[[leg]]
hip = [-1.0, -0.7, -0.3]
link_length = 1.0
direction = "forward"
alpha_limits_deg = [15.0, 85.0]
link_mass = 150.0
"""


def test_user_machine_plant_behaves_as_the_model_predicts(tmp_path: Path):
    """Different hips, link lengths and leg directions; heave with a pitch.

    The hip heights are chosen so that all four crawlers touch the ground at
    alpha = 55 deg (the model assumes four contacts).
    """
    path = tmp_path / "user.toml"
    path.write_text(_USER_MACHINE)
    m = load_machine(path)
    alpha0 = np.radians([55.0] * 4)
    s_b = sprocket_positions(m, alpha0)
    # Joint rates that keep all four sprocket centres at their height for a
    # wanted heave vz and pitch rate wy (z rows of paper eq. 6, w = (0, wy, 0)).
    vz, wy = 0.008, -0.025
    rates = (vz - wy * s_b[:, 0]) / (m.link_lengths * np.cos(alpha0))
    sc = _scenario(str(path), np.degrees(rates).tolist(), alpha=55.0)
    channels = _check_agreement(sc)
    assert channels["wy"].gated and channels["vz"].gated


def test_state_roundtrip_of_rest_pose():
    m = load_machine("default")
    st = rest_state(m)
    assert isinstance(st, State)
    s = sprocket_positions(m, st.alpha)
    np.testing.assert_allclose(st.position_a[2] + s[:, 2], m.sprocket_radii)
