"""An independent multibody plant of the crawler machine, in MuJoCo.

The plant is built from the same :class:`~quadcrawler.machine.Machine` the
kinematic model uses, but it knows nothing of the model's equations: it is a
rigid multibody system on soft contacts, driven by servos and tracks, and its
platform twist is *measured* from the free body. It verifies the paper's
differential-kinematic model (docs/conventions.md section 2) the way the paper uses its
multibody software.

Plant (one MuJoCo model, built with :class:`mujoco.MjSpec`):

- ``platform``: a free body whose frame is {B} (origin at the platform centre
  of gravity), with ``machine.platform_mass`` and ``machine.platform_inertia_b``;
- ``leg<i>``: a body at the hip h_i on a hinge ``hip<i>`` about d_i y_B, so
  that the joint angle is alpha_i and increasing it pushes the crawler down
  (docs/conventions.md section 1); the link's mass sits at the link's midpoint;
- ``crawler<i>``: a body at the sprocket centre s_i (the axle) on two passive
  hinges, ``pitch<i>`` and ``roll<i>``, so it conforms to the ground; its
  contact box is centred on the axle with half-height r_i, so the patch lies
  r_i below the sprocket centre (docs/conventions.md section 1);
- each hip is driven by a servo (a position actuator with velocity
  feed-forward on a second actuator, total torque limited by the joint's
  ``actuatorfrcrange``) that follows alpha_cmd(t), the integral of the
  commanded joint rates;
- each track drives at r_i beta_dot_i, either as an ideal belt (the contact
  box's ``surfacevel``, track model ``"surfacevel"``) or as rollers on
  ``intvelocity`` actuators (track model ``"rollers"``);
- ``ground*``: the scenario's terrain (:func:`add_ground`): planes and boxes
  where those are exact (flat, slope, step), a height field for height maps
  and rough terrain.

All quantities are SI (m, kg, s, rad, N, N m).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...constants import GRAVITY
from ...kinematics import sprocket_positions
from ...machine import Machine
from ...rotations import axis_angle_matrix, axis_angle_quat, matrix_to_quat
from ...soil import RIGID, Soil
from ...state import State
from ...terrain import FlatTerrain, Terrain
from .ground import add_ground
from .plant import MujocoPlant
from .settings import SURFACEVEL_SEED, PlantSettings

if TYPE_CHECKING:
    import mujoco

    from ...scenario import Scenario

__all__ = ["MujocoPlant", "build_plant", "export_mjcf", "rest_state", "terrain_rest_state"]

PAYLOAD_RADIUS = 0.3
"""m: the payload body is a solid sphere of this radius (inertia only; it does not
collide)."""


# ---------------------------------------------------------------------------
# Building the plant


def rest_state(machine: Machine, alpha: np.ndarray | None = None) -> State:
    """A level state with the crawlers resting on flat ground at z = 0.

    Parameters
    ----------
    machine : Machine
    alpha : ndarray, shape (4,), rad, optional
        Joint angles (default: the middle of each leg's limits).
    """
    if alpha is None:
        alpha = 0.5 * (machine.alpha_lower + machine.alpha_upper)
    alpha = np.asarray(alpha, dtype=float)
    s_b = sprocket_positions(machine, alpha)
    z = float(np.max(machine.sprocket_radii - s_b[:, 2]))
    return State(position_a=np.array([0.0, 0.0, z]), R_ab=np.eye(3), alpha=alpha,
                 outrigger=machine.outriggers)


def _servo_gains(machine: Machine, s: PlantSettings) -> tuple[np.ndarray, ...]:
    """kp (N m/rad), kv (N m s/rad) and torque limits (N m) of the hip servos."""
    kp, kv, lim = np.zeros(4), np.zeros(4), np.zeros(4)
    for i, leg in enumerate(machine.legs):
        l = leg.link_length
        inertia = (
            leg.link_mass * l * l / 3.0
            + leg.crawler_mass * l * l
            + 0.25 * machine.platform_mass * l * l
        )
        kp[i] = inertia * s.servo_bandwidth**2
        kv[i] = 2.0 * s.servo_damping_ratio * inertia * s.servo_bandwidth
        lim[i] = s.servo_torque_factor * machine.total_mass * GRAVITY * l
    return kp, kv, lim


def _crawler_frames(machine: Machine, state: State, terrain: Terrain) -> np.ndarray:
    """Contact frames {C_i} in {A} of the four patches at ``state``, shape (4, 3, 3)."""
    from ...kinematics import contact_planes

    _, _, normals = contact_planes(machine, state, terrain)
    x_b = state.R_ab[:, 0]
    out = np.zeros((4, 3, 3))
    for i in range(4):
        z = normals[i] / np.linalg.norm(normals[i])
        x = x_b - np.dot(x_b, z) * z
        if np.linalg.norm(x) < 1e-9:
            y_b = state.R_ab[:, 1]
            y = y_b - np.dot(y_b, z) * z
            x = np.cross(y, z)
        x = x / np.linalg.norm(x)
        out[i] = np.column_stack([x, np.cross(z, x), z])
    return out


def terrain_rest_state(
    machine: Machine, terrain: Terrain, alpha: np.ndarray | None = None,
    xy_a: tuple[float, float] = (0.0, 0.0),
) -> State:
    """A state resting on ``terrain`` at ``xy_a``: the pose of
    :func:`quadcrawler.contact.initial_state` (raised until the lowest
    crawler touches, then settled by
    :func:`quadcrawler.contact.project_to_contact`), yaw 0.

    Parameters
    ----------
    machine : Machine
    terrain : Terrain
    alpha : ndarray, shape (4,), rad, optional
        Joint angles to start from (default mid-range).
    xy_a : (float, float), m
        Where {B} stands.
    """
    from ...contact import SETTLE_ITERATIONS, SETTLE_TOL, project_to_contact

    st = rest_state(machine, alpha)
    s_b = sprocket_positions(machine, st.alpha, st.outrigger)
    xy = np.asarray(xy_a, dtype=float)
    ground = terrain.height(xy + s_b[:, :2])
    z = float(np.max(ground + machine.sprocket_radii - s_b[:, 2]))
    st = State(np.array([xy[0], xy[1], z]), np.eye(3), st.alpha, outrigger=st.outrigger)
    st, _ = project_to_contact(machine, st, terrain, "pose_and_legs", SETTLE_ITERATIONS,
                               SETTLE_TOL)
    return st


def build_spec(
    machine: Machine,
    state: State | None = None,
    settings: PlantSettings | None = None,
    terrain: Terrain | None = None,
) -> mujoco.MjSpec:
    """The plant's :class:`mujoco.MjSpec`, posed at ``state`` (its ``qpos0``).

    Parameters
    ----------
    machine : Machine
    state : State, optional
        Pose the model is built in (default :func:`rest_state`). The hip
        joints get ``ref = alpha_i``, so ``qpos`` of a hip *is* alpha_i; the
        crawlers are built resting on their patch planes (their passive
        joints at zero): each crawler frame is the contact frame {C_i} of
        its patch's support plane (``terrain.patch``, as in the kinematic
        model): z along the plane's normal, x along x_B projected onto it.
    settings : PlantSettings, optional
    terrain : Terrain, optional
        The ground (default flat at z = 0), built by :func:`add_ground`.

    Returns
    -------
    mujoco.MjSpec
    """
    return _build_spec(machine, state, settings, terrain)[0]


def _build_spec(
    machine: Machine,
    state: State | None = None,
    settings: PlantSettings | None = None,
    terrain: Terrain | None = None,
) -> tuple[mujoco.MjSpec, dict[str, Any]]:
    """:func:`build_spec` and the description of the ground (:func:`add_ground`).

    The model in named parts, added in this order (the order fixes the body,
    geom, sensor and actuator indices): the options and compiler, the visual
    defaults, the ground and the light, the platform (with the payload and the
    chase camera), per leg its link and crawler (with its track contact), the
    sensors, the actuators.
    """
    import mujoco

    s = PlantSettings() if settings is None else settings
    state = rest_state(machine) if state is None else state
    terrain = FlatTerrain() if terrain is None else terrain
    kp, kv, lim = _servo_gains(machine, s)

    spec = mujoco.MjSpec()
    spec.modelname = f"quadcrawler_{machine.name}"
    _set_options(spec, s)
    _set_visual(spec)
    ground = add_ground(spec, terrain, s)
    spec.worldbody.add_light(name="sun", pos=[0.0, 0.0, 12.0], dir=[0.2, 0.3, -1.0],
                             diffuse=[0.6, 0.6, 0.6])
    plat = _add_platform(spec, machine, state)
    R_a_c_all = _crawler_frames(machine, state, terrain)
    for i, leg in enumerate(machine.legs):
        body, tip, R_a_leg = _add_leg(plat, leg, i, state, float(lim[i]))
        cr, box = _add_crawler(body, leg, i + 1, tip, R_a_leg.T @ R_a_c_all[i], s)
        _set_track_contact(cr, box, leg, i + 1, s)
    _add_sensors(spec)
    _add_actuators(spec, kp, kv, s)
    return spec, ground


def _has_rollers(s: PlantSettings) -> bool:
    """Whether the tracks are rollers on ``intvelocity`` actuators (not a belt, not the
    shear law)."""
    return s.track_model == "rollers" and s.contact_model != "shear"


def _set_options(spec: Any, s: PlantSettings) -> None:
    """Compiler flags (explicit inertias, radians) and the solver options of ``s``."""
    import mujoco

    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.compiler.autolimits = True
    spec.compiler.degree = False
    opt = spec.option
    opt.timestep = s.timestep
    opt.gravity = [0.0, 0.0, -GRAVITY]
    opt.integrator = {
        "euler": mujoco.mjtIntegrator.mjINT_EULER,
        "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
        "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
        "rk4": mujoco.mjtIntegrator.mjINT_RK4,
    }[s.integrator]
    opt.solver = {
        "newton": mujoco.mjtSolver.mjSOL_NEWTON,
        "cg": mujoco.mjtSolver.mjSOL_CG,
        "pgs": mujoco.mjtSolver.mjSOL_PGS,
    }[s.solver]
    opt.iterations = s.iterations
    opt.ls_iterations = s.ls_iterations
    opt.tolerance = s.tolerance
    opt.cone = (
        mujoco.mjtCone.mjCONE_ELLIPTIC if s.cone == "elliptic" else mujoco.mjtCone.mjCONE_PYRAMIDAL
    )
    opt.impratio = s.impratio
    # One island (the platform ties every body together); stats in slot 0.
    opt.disableflags = int(opt.disableflags) | int(mujoco.mjtDisableBit.mjDSBL_ISLAND)


def _set_visual(spec: Any) -> None:
    """Offscreen frame size (1280 x 720 px) and the head light."""
    vis = spec.visual
    vis.global_.offwidth = 1280
    vis.global_.offheight = 720
    vis.headlight.ambient = [0.35, 0.35, 0.35]
    vis.headlight.diffuse = [0.6, 0.6, 0.6]


def _add_platform(spec: Any, machine: Machine, state: State) -> Any:
    """The free platform body at ``state`` (frame {B}, mass and inertia of the machine
    file), its box, the ``platform_origin`` site, the payload and the chase camera.

    Returns
    -------
    mujoco.MjsBody
        The platform body.
    """
    import mujoco

    plat = spec.worldbody.add_body(name="platform", pos=state.position_a.tolist(),
                                   quat=matrix_to_quat(state.R_ab).tolist())
    plat.add_freejoint(name="platform_free")
    plat.explicitinertial = True
    plat.mass = machine.platform_mass
    plat.ipos = [0.0, 0.0, 0.0]
    plat.fullinertia = [
        *np.diag(machine.platform_inertia_b),
        machine.platform_inertia_b[0, 1], machine.platform_inertia_b[0, 2],
        machine.platform_inertia_b[1, 2],
    ]
    half = 0.5 * np.asarray(machine.platform_size)
    plat.add_geom(name="platform_box", type=mujoco.mjtGeom.mjGEOM_BOX, size=half.tolist(),
                  contype=0, conaffinity=0, rgba=[0.85, 0.6, 0.15, 1.0])
    plat.add_site(name="platform_origin", pos=[0.0, 0.0, 0.0])
    if machine.payload_mass > 0.0:  # the machine file's payload, a body at its position
        _add_payload(plat, machine)
    plat.add_camera(name="chase", pos=[-3.0 * half[0] - 4.0, -3.0 * half[1] - 5.0, 4.0],
                    xyaxes=[0.78, -0.63, 0.0, 0.25, 0.31, 0.92],
                    mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)
    return plat


def _add_payload(plat: Any, machine: Machine) -> None:
    """The payload: a non-colliding solid sphere (radius :data:`PAYLOAD_RADIUS`) at
    ``machine.payload_position_b`` in {B}."""
    import mujoco

    load = plat.add_body(name="payload", pos=machine.payload_position_b.tolist())
    load.explicitinertial = True
    load.mass = machine.payload_mass
    load.ipos = [0.0, 0.0, 0.0]
    ip = 0.4 * machine.payload_mass * PAYLOAD_RADIUS**2  # a solid sphere
    load.inertia = [ip, ip, ip]
    load.add_geom(name="payload", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                  size=[PAYLOAD_RADIUS, 0.0, 0.0], contype=0, conaffinity=0,
                  rgba=[0.3, 0.5, 0.8, 1.0])


def _add_leg(plat: Any, leg: Any, i: int, state: State, torque_limit: float
             ) -> tuple[Any, np.ndarray, np.ndarray]:
    """Leg ``i`` (0-based): body ``leg<i+1>`` at the hip on hinge ``hip<i+1>`` about
    d_i y_B (``ref`` = alpha_i of ``state``, so its qpos is alpha_i), its link's mass
    at the link's midpoint, hip torque limited to ``torque_limit`` (N m).

    Returns
    -------
    body : mujoco.MjsBody
    tip : ndarray, shape (3,), m
        The sprocket centre in the leg frame.
    R_a_leg : ndarray, shape (3, 3)
        The leg frame in {A} at ``state``.
    """
    import mujoco

    n = i + 1
    d = float(leg.direction)
    alpha0 = float(state.alpha[i])
    e = float(state.outrigger[i])
    R_leg = axis_angle_matrix([0.0, d, 0.0], alpha0)  # leg frame in {B} at alpha0
    body = plat.add_body(name=f"leg{n}", pos=leg.hip_b.tolist(),
                         quat=axis_angle_quat([0.0, d, 0.0], alpha0).tolist())
    hip = body.add_joint(name=f"hip{n}", type=mujoco.mjtJoint.mjJNT_HINGE,
                         axis=[0.0, d, 0.0], ref=alpha0)
    hip.range = [leg.alpha_limits[0], leg.alpha_limits[1]]
    hip.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    hip.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
    hip.actfrcrange = [-torque_limit, torque_limit]
    hip.armature = 1.0
    l = leg.link_length
    tip = np.array([d * l, leg.side * e, 0.0])  # sprocket centre, leg frame
    body.explicitinertial = True
    body.mass = leg.link_mass
    body.ipos = (0.5 * tip).tolist()
    rod = leg.link_mass * l * l / 12.0
    body.inertia = [max(rod * 1e-2, 1e-3), rod, rod]
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    body.add_geom(name=f"link{n}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                  fromto=[0.0, 0.0, 0.0, *tip.tolist()], size=[0.08, 0, 0],
                  contype=0, conaffinity=0, rgba=[0.3, 0.3, 0.35, 1.0])
    return body, tip, state.R_ab @ R_leg


def _add_crawler(body: Any, leg: Any, n: int, tip: np.ndarray, R_leg_c: np.ndarray,
                 s: PlantSettings) -> tuple[Any, Any]:
    """Crawler ``n`` (1-based) at the sprocket centre ``tip`` of its leg body, oriented
    ``R_leg_c`` (its contact frame {C_n} in the leg frame, docs/conventions.md section
    1), on passive hinges ``pitch<n>`` and ``roll<n>``; its sites ``sprocket<n>`` and
    ``patch<n>`` (r below), its contact box ``track<n>`` and the sprocket disc.

    Returns
    -------
    crawler : mujoco.MjsBody
    box : mujoco.MjsGeom
        The track's contact box (its contact is set by :func:`_set_track_contact`).
    """
    import mujoco

    cr = body.add_body(name=f"crawler{n}", pos=tip.tolist(),
                       quat=matrix_to_quat(R_leg_c).tolist())
    for jname, axis in ((f"pitch{n}", [0.0, 1.0, 0.0]), (f"roll{n}", [1.0, 0.0, 0.0])):
        j = cr.add_joint(name=jname, type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis)
        j.damping = [s.passive_damping, 0.0, 0.0]
        j.armature = s.passive_armature
    r = leg.sprocket_radius
    L, W = leg.crawler_length, leg.crawler_width
    m_roll = _roller_mass(leg, s)
    m_body = leg.crawler_mass - s.n_rollers * m_roll if m_roll else leg.crawler_mass
    cr.explicitinertial = True
    cr.mass = m_body
    cr.ipos = [0.0, 0.0, 0.0]
    cr.inertia = [m_body / 12.0 * (W * W + 4 * r * r), m_body / 12.0 * (L * L + 4 * r * r),
                  m_body / 12.0 * (L * L + W * W)]
    cr.add_site(name=f"sprocket{n}", pos=[0.0, 0.0, 0.0])
    cr.add_site(name=f"patch{n}", pos=[0.0, 0.0, -r])
    box = cr.add_geom(name=f"track{n}", type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=[0.5 * L, 0.5 * W, r], rgba=[0.12, 0.12, 0.12, 1.0])
    cr.add_geom(name=f"sprocket_disc{n}", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                size=[0.6 * r, 0.5 * W + 0.02, 0], quat=[0.7071068, 0.7071068, 0.0, 0.0],
                contype=0, conaffinity=0, rgba=[0.75, 0.2, 0.15, 1.0])
    return cr, box


def _roller_mass(leg: Any, s: PlantSettings) -> float:
    """Mass of one roller, kg: 2 % of the crawler's with rollers, else 0."""
    return 0.02 * leg.crawler_mass if _has_rollers(s) else 0.0


def _set_track_contact(cr: Any, box: Any, leg: Any, n: int, s: PlantSettings) -> None:
    """How track ``n`` touches the ground: no MuJoCo contact (the shear law of
    :mod:`quadcrawler.engines.mujoco.track_contact`), the box (frictionless, or with
    friction and a belt ``surfacevel``), or rollers under a non-colliding box."""
    if s.contact_model == "shear":  # forces from quadcrawler.engines.mujoco.track_contact
        box.contype = 0
        box.conaffinity = 0
    elif s.contact_model == "frictionless" and s.track_model == "surfacevel":
        box.condim = 1
        box.solref = list(s.contact_solref)
        box.solimp = list(s.contact_solimp)
    elif s.track_model == "surfacevel":
        box.friction = [s.friction, 0.005, 0.0001]
        box.condim = 3
        box.solref = list(s.contact_solref)
        box.solimp = list(s.contact_solimp)
        box.surfacevel = [SURFACEVEL_SEED, 0.0, 0.0, 0.0, 0.0, 0.0]
    else:
        box.contype = 0
        box.conaffinity = 0
        _add_rollers(cr, leg, n, s)


def _add_rollers(cr: Any, leg: Any, n: int, s: PlantSettings) -> None:
    """``s.n_rollers`` rollers ``roller<n>_<k>`` on hinges along crawler ``n``'s track,
    their cylinders touching the ground where the box's bottom would."""
    import mujoco

    r = leg.sprocket_radius
    L, W = leg.crawler_length, leg.crawler_width
    m_roll = _roller_mass(leg, s)
    rr = min(0.5 * L / s.n_rollers, 0.8 * r)
    condim = 1 if s.contact_model == "frictionless" else 3
    xs = np.linspace(-0.5 * L + rr, 0.5 * L - rr, s.n_rollers)
    for k, xk in enumerate(xs):
        rb = cr.add_body(name=f"roller{n}_{k}", pos=[float(xk), 0.0, -(r - rr)])
        rb.add_joint(name=f"roller{n}_{k}", type=mujoco.mjtJoint.mjJNT_HINGE,
                     axis=[0.0, 1.0, 0.0])
        rb.explicitinertial = True
        rb.mass = m_roll
        ic = m_roll * rr * rr / 2.0
        rb.inertia = [ic, ic, ic]
        g = rb.add_geom(name=f"roller{n}_{k}", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                        size=[rr, 0.5 * W, 0], quat=[0.7071068, 0.7071068, 0.0, 0.0],
                        rgba=[0.2, 0.2, 0.2, 1.0])
        g.friction = [s.friction, 0.005, 0.0001]
        g.condim = condim
        g.solref = list(s.contact_solref)
        g.solimp = list(s.contact_solimp)


def _add_sensors(spec: Any) -> None:
    """Everything recorded per step, in one ``sensordata`` copy: the platform's pose and
    twist and the IMU at ``platform_origin``; per crawler the patch velocity, the track
    axes and the sprocket position; per hip alpha, its rate and the actuator torque."""
    import mujoco

    def sensor(name: str, kind: Any, obj: str, objtype: Any) -> None:
        spec.add_sensor(name=name, type=kind, objname=obj, objtype=objtype)

    site = mujoco.mjtObj.mjOBJ_SITE
    st = mujoco.mjtSensor
    sensor("base_pos", st.mjSENS_FRAMEPOS, "platform_origin", site)
    sensor("base_quat", st.mjSENS_FRAMEQUAT, "platform_origin", site)
    sensor("base_linvel", st.mjSENS_FRAMELINVEL, "platform_origin", site)
    sensor("base_angvel", st.mjSENS_FRAMEANGVEL, "platform_origin", site)
    # the IMU at the {B} origin, axes along {B}: MuJoCo's gyro (angular velocity in the
    # site frame) and accelerometer (specific force: +g up at rest)
    sensor("imu_gyro", st.mjSENS_GYRO, "platform_origin", site)
    sensor("imu_accel", st.mjSENS_ACCELEROMETER, "platform_origin", site)
    for n in range(1, 5):
        sensor(f"patch_vel{n}", st.mjSENS_FRAMELINVEL, f"patch{n}", site)
        sensor(f"track_x{n}", st.mjSENS_FRAMEXAXIS, f"sprocket{n}", site)
        sensor(f"track_z{n}", st.mjSENS_FRAMEZAXIS, f"sprocket{n}", site)
        sensor(f"sprocket_pos{n}", st.mjSENS_FRAMEPOS, f"sprocket{n}", site)
    joint = mujoco.mjtObj.mjOBJ_JOINT
    for prefix, kind in (("alpha", st.mjSENS_JOINTPOS), ("alpha_rate", st.mjSENS_JOINTVEL),
                         ("hip_torque", st.mjSENS_JOINTACTFRC)):
        for n in range(1, 5):
            sensor(f"{prefix}{n}", kind, f"hip{n}", joint)


def _add_actuators(spec: Any, kp: np.ndarray, kv: np.ndarray, s: PlantSettings) -> None:
    """Hip servos kp (alpha_cmd - alpha) + kv (alpha_dot_cmd - alpha_dot): ctrl 0..3 the
    commanded angles (rad), 4..7 the commanded rates (rad/s); then the rollers'
    ``intvelocity`` actuators (rad/s), if any."""
    import mujoco

    for i in range(4):
        n = i + 1
        a = spec.add_actuator(name=f"servo_pos{n}", target=f"hip{n}",
                              trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=float(kp[i]))
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
    for i in range(4):
        n = i + 1
        b = spec.add_actuator(name=f"servo_vel{n}", target=f"hip{n}",
                              trntype=mujoco.mjtTrn.mjTRN_JOINT)
        b.set_to_velocity(kv=float(kv[i]))
        b.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
    if _has_rollers(s):
        for i in range(4):
            for k in range(s.n_rollers):
                a = spec.add_actuator(name=f"roller{i + 1}_{k}", target=f"roller{i + 1}_{k}",
                                      trntype=mujoco.mjtTrn.mjTRN_JOINT)
                a.set_to_intvelocity(kp=float(s.roller_kp), dampratio=1.0)
                a.actlimited = mujoco.mjtLimited.mjLIMITED_TRUE
                a.actrange = [-1e7, 1e7]
                a.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE


def build_plant(
    machine: Machine,
    state: State | None = None,
    settings: PlantSettings | None = None,
    terrain: Terrain | None = None,
    soil: Soil | None = None,
) -> MujocoPlant:
    """Compile the plant; see :func:`build_spec` for the parameters.

    ``soil`` (default rigid) is the ground the shear-law contact uses.
    """
    import mujoco

    s = PlantSettings() if settings is None else settings
    state = rest_state(machine) if state is None else state
    terrain = FlatTerrain() if terrain is None else terrain
    spec, ground = _build_spec(machine, state, s, terrain)
    model = spec.compile()
    kp, kv, lim = _servo_gains(machine, s)

    def jid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

    def aid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)

    hips = [jid(f"hip{n}") for n in range(1, 5)]
    slices: dict[str, slice] = {}
    for k in range(model.nsensor):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, k)
        adr, dim = int(model.sensor_adr[k]), int(model.sensor_dim[k])
        slices[name] = slice(adr, adr + dim)
    rollers = (
        np.array([[aid(f"roller{n}_{k}") for k in range(s.n_rollers)] for n in range(1, 5)])
        if _has_rollers(s)
        else np.zeros((4, 0), dtype=int)
    )
    roller_radius = 0.0
    if _has_rollers(s):
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "roller1_0")
        roller_radius = float(model.geom_size[gid, 0])
    return MujocoPlant(
        machine=machine,
        settings=s,
        model=model,
        spec=spec,
        rest=state,
        servo_kp=kp,
        servo_kv=kv,
        torque_limit=lim,
        hip_qpos=np.array([model.jnt_qposadr[j] for j in hips]),
        hip_dof=np.array([model.jnt_dofadr[j] for j in hips]),
        act_pos=np.array([aid(f"servo_pos{n}") for n in range(1, 5)]),
        act_vel=np.array([aid(f"servo_vel{n}") for n in range(1, 5)]),
        act_roller=rollers,
        roller_radius=roller_radius,
        track_geoms=np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"track{n}") for n in range(1, 5)]
        ),
        sensor_slices=slices,
        terrain=terrain,
        ground=ground,
        soil=RIGID if soil is None else soil,
    )


def export_mjcf(
    machine: Machine,
    path: str | Path,
    *,
    settings: PlantSettings | None = None,
    state: State | None = None,
    terrain: Terrain | None = None,
    scenario: Scenario | None = None,
) -> Path:
    """Write the plant of ``machine`` as an MJCF file.

    The file loads in plain MuJoCo (``mujoco.MjModel.from_xml_path``); its
    ``qpos0`` is ``state``, hip ``qpos`` equal alpha_i, and ctrl of
    ``servo_pos<i>`` is the commanded alpha_i (rad), of ``servo_vel<i>`` its
    rate (rad/s). Track speeds are the geoms' ``surfacevel`` x components
    (m/s, = -r_i beta_dot_i) or the rollers' ``intvelocity`` controls (rad/s).

    Parameters
    ----------
    machine : Machine
    path : str or Path
    settings : PlantSettings, optional
        Default: the plant's settings with ``contact_model="friction"``: the
        shear-law track contact is computed outside MuJoCo
        (:mod:`quadcrawler.engines.mujoco.track_contact`), so a standalone file
        carries MuJoCo's Coulomb friction on the track boxes instead.
    state : State, optional
        Default: :func:`quadcrawler.contact.initial_state` of ``scenario``;
        else :func:`terrain_rest_state` on ``terrain``; else
        :func:`rest_state` (level, crawlers on flat ground at z = 0, joints
        mid-range).
    terrain : Terrain, optional
        The ground written with the machine (default: the scenario's, else
        flat at z = 0). A height field's elevation data is written inline
        (``<hfield elevation=...>``), so the file stands alone.
    scenario : Scenario, optional
        Gives the default ``terrain`` and ``state``.

    Returns
    -------
    Path
        The file written.
    """
    if terrain is None and scenario is not None:
        terrain = scenario.terrain
    if state is None:
        if scenario is not None:
            from ...contact import initial_state

            state = initial_state(scenario)
        elif terrain is not None and not isinstance(terrain, FlatTerrain):
            state = terrain_rest_state(machine, terrain)
        elif isinstance(terrain, FlatTerrain) and terrain.height_m != 0.0:
            state = terrain_rest_state(machine, terrain)
    if settings is None:  # the shear law lives outside MJCF: export MuJoCo's friction
        settings = PlantSettings(contact_model="friction")
    plant = build_plant(machine, state, settings, terrain)
    xml = plant.spec.to_xml()
    out = Path(path)
    out.write_text(xml, encoding="utf-8")
    return out
