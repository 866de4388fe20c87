"""Offscreen 3D view of a run: an MP4 and a still PNG, rendered on the CPU.

The view replays a trajectory (from either engine) on the MuJoCo plant of
the run's machine: the platform pose and the joint angles come from the
trajectory's rows, the crawlers are posed level on the ground. Rendering is
headless through EGL (Mesa's software rasteriser works) or OSMesa; the
backend is ``$MUJOCO_GL`` when that names one of them, else EGL, then
OSMesa. MP4 files are written with ``imageio`` and its ``imageio-ffmpeg``
plugin (a bundled ffmpeg binary).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..result import SimulationResult

if TYPE_CHECKING:
    from ...scenario import Scenario
    from ...trajectory import Trajectory

__all__ = ["GL_BACKENDS", "RenderResult", "gl_backend_available", "render_frames", "render_video"]

GL_BACKENDS = ("egl", "osmesa")
"""Headless OpenGL backends tried, in order (``$MUJOCO_GL`` first if it names one)."""


@dataclass(frozen=True)
class RenderResult:
    """What :func:`render_video` wrote.

    Attributes
    ----------
    video : Path or None
        The MP4 file (None if not asked for).
    still : Path or None
        The PNG file (None if not asked for).
    frames : int
        Frames in the video.
    fps : float
        Frames per second.
    backend : str
        OpenGL backend used (``"egl"`` or ``"osmesa"``).
    still_time_s : float
        Trajectory time shown in the still, s.
    """

    video: Path | None
    still: Path | None
    frames: int
    fps: float
    backend: str
    still_time_s: float


def _backend_order() -> list[str]:
    env = os.environ.get("MUJOCO_GL", "").lower().strip()
    order = [env] if env in GL_BACKENDS else []
    return order + [b for b in GL_BACKENDS if b not in order]


def _make_context(backend: str, width: int, height: int) -> Any:
    if backend == "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        from mujoco.egl import GLContext
    else:
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        from mujoco.osmesa import GLContext
    return GLContext(width, height)


@contextmanager
def _gl_context(width: int, height: int) -> Iterator[tuple[Any, str]]:
    errors = []
    for backend in _backend_order():
        try:
            ctx = _make_context(backend, width, height)
            ctx.make_current()
        except Exception as exc:
            errors.append(f"{backend}: {type(exc).__name__}: {exc}")
            continue
        try:
            yield ctx, backend
        finally:
            ctx.free()
        return
    raise RuntimeError("no headless OpenGL backend is available (" + "; ".join(errors) + ")")


def gl_backend_available() -> str | None:
    """The headless backend that works here, or None (tries a 16 x 16 context)."""
    try:
        with _gl_context(16, 16) as (_, backend):
            return backend
    except RuntimeError:
        return None


def _passive_angles(
    R_leg_c0: np.ndarray, R_a_leg: np.ndarray, R_a_c: np.ndarray
) -> tuple[float, float]:
    """Pitch and roll of the crawler's passive joints that give it the attitude R_a_c."""
    M = R_leg_c0.T @ R_a_leg.T @ R_a_c  # = Ry(theta) Rx(phi)
    theta = math.atan2(-M[2, 0], M[0, 0])
    phi = math.atan2(-M[1, 2], M[1, 1])
    return theta, phi


def _level_frame(R_ab: np.ndarray) -> np.ndarray:
    x = np.array([R_ab[0, 0], R_ab[1, 0], 0.0])
    n = np.linalg.norm(x)
    x = x / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    return np.column_stack([x, np.cross([0.0, 0.0, 1.0], x), [0.0, 0.0, 1.0]])


def _qpos_rows(plant: Any, traj: Trajectory, rows: np.ndarray) -> np.ndarray:
    """Plant qpos for the given trajectory rows (crawlers level on the ground)."""
    import mujoco

    from ...rotations import axis_angle_matrix

    model = plant.model
    m = plant.machine
    jid = {n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in
           [f"{k}{i}" for k in ("pitch", "roll") for i in range(1, 5)]}
    bid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"crawler{i}") for i in range(1, 5)]
    R_leg_c0 = []
    for b in bid:
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, model.body_quat[b])
        R_leg_c0.append(R.reshape(3, 3))
    out = np.tile(model.qpos0, (rows.size, 1))
    for r_i, k in enumerate(rows):
        R_ab = traj.R_ab[k]
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(R_ab).ravel())
        out[r_i, 0:3] = traj.position_a[k]
        out[r_i, 3:7] = q
        out[r_i, plant.hip_qpos] = traj.alpha[k]
        R_a_c = _level_frame(R_ab)
        for i in range(4):
            d = float(m.legs[i].direction)
            R_a_leg = R_ab @ axis_angle_matrix([0.0, d, 0.0], float(traj.alpha[k, i]))
            theta, phi = _passive_angles(R_leg_c0[i], R_a_leg, R_a_c)
            out[r_i, model.jnt_qposadr[jid[f"pitch{i + 1}"]]] = theta
            out[r_i, model.jnt_qposadr[jid[f"roll{i + 1}"]]] = phi
    return out


def render_frames(
    result: SimulationResult,
    times: np.ndarray,
    *,
    width: int = 640,
    height: int = 360,
) -> tuple[np.ndarray, str]:
    """Render the run at the given times.

    Parameters
    ----------
    result : SimulationResult
        A run of either engine.
    times : ndarray, shape (k,), s
        Times to show (the nearest trajectory rows are used).
    width, height : int, pixels

    Returns
    -------
    frames : ndarray, shape (k, height, width, 3), uint8
    backend : str
    """
    import mujoco

    from ...state import State
    from .build import build_plant

    traj = result.trajectory
    m = result.scenario.machine
    state0 = State(traj.position_a[0], traj.R_ab[0], traj.alpha[0],
                   outrigger=result.scenario.initial_outrigger)
    plant = build_plant(m, state0, terrain=result.scenario.terrain)
    model = plant.model
    model.vis.global_.offwidth = max(width, int(model.vis.global_.offwidth))
    model.vis.global_.offheight = max(height, int(model.vis.global_.offheight))
    data = mujoco.MjData(model)
    rows = np.clip(np.searchsorted(traj.t, np.asarray(times, dtype=float)), 0, traj.t.size - 1)
    qpos = _qpos_rows(plant, traj, rows)

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance = 2.2 * float(max(m.platform_size)) + 2.0
    cam.azimuth = 140.0
    cam.elevation = -18.0
    opt = mujoco.MjvOption()
    frames = np.zeros((rows.size, height, width, 3), dtype=np.uint8)
    with _gl_context(width, height) as (_, backend):
        scene = mujoco.MjvScene(model, maxgeom=2000)
        con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
        viewport = mujoco.MjrRect(0, 0, width, height)
        buf = np.zeros((height, width, 3), dtype=np.uint8)
        try:
            for f in range(rows.size):
                data.qpos[:] = qpos[f]
                mujoco.mj_kinematics(model, data)
                cam.lookat[:] = data.qpos[0:3] - np.array([0.0, 0.0, 0.4])
                mujoco.mjv_updateScene(model, data, opt, None, cam,
                                       mujoco.mjtCatBit.mjCAT_ALL, scene)
                mujoco.mjr_render(viewport, scene, con)
                label = f"{traj.engine}  t = {traj.t[rows[f]]:5.2f} s"
                mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT,
                                   viewport, label, "", con)
                mujoco.mjr_readPixels(buf, None, viewport, con)
                frames[f] = buf[::-1]
        finally:
            con.free()
    return frames, backend


def render_video(
    result_or_scenario: SimulationResult | Scenario,
    path_mp4: str | Path | None,
    still_png: str | Path | None,
    *,
    fps: float = 15.0,
    width: int = 640,
    height: int = 360,
    still_time: float | None = None,
) -> RenderResult:
    """Render a run to an MP4 video and a still PNG, offscreen on the CPU.

    Parameters
    ----------
    result_or_scenario : SimulationResult or Scenario
        A finished run (either engine), or a scenario, which is then run on
        the MuJoCo plant first.
    path_mp4 : str or Path or None
        Video file to write (None: no video).
    still_png : str or Path or None
        Still image to write (None: no still).
    fps : float
        Video frame rate (frames sample the trajectory at 1/fps).
    width, height : int, pixels
    still_time : float, s, optional
        Time of the still (default: when the platform is furthest from its
        initial attitude and height).

    Returns
    -------
    RenderResult

    Raises
    ------
    RuntimeError
        If no headless OpenGL backend is available (see :data:`GL_BACKENDS`).
    ImportError
        If a video is asked for and ``imageio`` with ``imageio-ffmpeg`` is
        not installed.
    """
    from ..result import SimulationResult

    if isinstance(result_or_scenario, SimulationResult):
        result = result_or_scenario
    else:
        from .run import simulate_mujoco

        result = simulate_mujoco(result_or_scenario)
    traj = result.trajectory
    t_end = float(traj.t[-1])
    if still_time is None:
        rpy = traj.rpy
        score = np.abs(rpy[:, 0] - rpy[0, 0]) + np.abs(rpy[:, 1] - rpy[0, 1]) + np.abs(
            traj.position_a[:, 2] - traj.position_a[0, 2]
        )
        still_time = float(traj.t[int(np.argmax(score))])
    times = np.arange(0.0, t_end + 0.5 / fps, 1.0 / fps) if path_mp4 is not None else np.zeros(0)
    all_times = np.concatenate([times, [still_time]])
    frames, backend = render_frames(result, all_times, width=width, height=height)
    import imageio.v3 as iio

    video = None
    if path_mp4 is not None:
        video = Path(path_mp4)
        _write_mp4(video, frames[:-1], fps)
    still = None
    if still_png is not None:
        still = Path(still_png)
        iio.imwrite(still, frames[-1])
    return RenderResult(video, still, int(times.size), float(fps), backend, float(still_time))


def _write_mp4(path: Path, frames: np.ndarray, fps: float) -> None:
    import imageio.v2 as imageio

    with imageio.get_writer(str(path), fps=fps, codec="libx264", format="FFMPEG",
                            pixelformat="yuv420p", macro_block_size=8) as writer:
        for frame in frames:
            writer.append_data(frame)
