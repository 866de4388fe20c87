"""An independent multibody plant of the crawler machine, in MuJoCo.

The plant is built from the same :class:`~quadcrawler.machine.Machine` the
kinematic model uses, but it knows nothing of the model's equations: it is a
rigid multibody system on soft contacts, driven by servos and tracks, and its
platform twist is *measured* from the free body. It verifies the paper's
differential-kinematic model (SPEC section 2) the way the paper uses its
multibody software.

Plant (one MuJoCo model, built with :class:`mujoco.MjSpec`):

- ``platform``: a free body whose frame is {B} (origin at the platform centre
  of gravity), with ``machine.platform_mass`` and ``machine.platform_inertia_b``;
- ``leg<i>``: a body at the hip h_i on a hinge ``hip<i>`` about d_i y_B, so
  that the joint angle is alpha_i and increasing it pushes the crawler down
  (SPEC section 1); the link's mass sits at the link's midpoint;
- ``crawler<i>``: a body at the sprocket centre s_i (the axle) on two passive
  hinges, ``pitch<i>`` and ``roll<i>``, so it conforms to the ground; its
  contact box is centred on the axle with half-height r_i, so the patch lies
  r_i below the sprocket centre (SPEC section 1);
- each hip is driven by a servo (a position actuator with velocity
  feed-forward on a second actuator, total torque limited by the joint's
  ``actuatorfrcrange``) that follows alpha_cmd(t), the integral of the
  commanded joint rates;
- each track drives at r_i beta_dot_i, either as an ideal belt (the contact
  box's ``surfacevel``, track model ``"surfacevel"``) or as rollers on
  ``intvelocity`` actuators (track model ``"rollers"``).

All quantities are SI (m, kg, s, rad, N, N m).
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .kinematics import sprocket_positions
from .machine import Machine
from .state import State
from .terrain import FlatTerrain, Terrain

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

    from .scenario import Scenario
    from .simulate import SimulationResult

__all__ = [
    "TRACK_MODELS",
    "MujocoPlant",
    "PlantSettings",
    "build_plant",
    "export_mjcf",
    "plant_realtime_factor",
    "rest_state",
    "simulate_mujoco",
]

GRAVITY = 9.81
"""Gravitational acceleration used by the plant, m/s^2."""

TRACK_MODELS = ("surfacevel", "rollers")
"""Track drive models: an ideal belt (geom ``surfacevel``), or rollers."""

_SURFACEVEL_SEED = 1e-9
"""m/s: a non-zero initial belt speed so that MuJoCo compiles the model with
``flg_surfacevel`` set (the flag is fixed at compile time)."""


@dataclass(frozen=True)
class PlantSettings:
    """Solver, contact, servo and track settings of the plant.

    Attributes
    ----------
    timestep : float, s
        Plant integration step (the output rows at the scenario's dt are
        interpolated from the plant's steps where the two differ).
    integrator : str
        MuJoCo integrator (``"implicitfast"``: servo damping implicit).
    solver : str
        Constraint solver (``"newton"``).
    iterations : int
        Solver iteration cap per step.
    ls_iterations : int
        Line-search iteration cap.
    tolerance : float
        Solver tolerance (relative cost improvement and gradient).
    cone : str
        Friction cone, ``"elliptic"`` or ``"pyramidal"``.
    impratio : float
        Ratio of frictional to normal constraint impedance; > 1 makes the
        friction stiffer, so a track under normal load does not creep.
    friction : float
        Coulomb friction coefficient between track and ground.
    contact_solref : tuple of float
        (time constant s, damping ratio) of the contacts.
    contact_solimp : tuple of float
        MuJoCo ``solimp`` of the contacts.
    track_model : str
        ``"surfacevel"`` or ``"rollers"`` (see :data:`TRACK_MODELS`).
    n_rollers : int
        Rollers per track (track model ``"rollers"``).
    roller_kp : float, N m/rad
        Stiffness of each roller's ``intvelocity`` actuator.
    servo_bandwidth : float, rad/s
        Natural frequency of a hip servo against the leg's own inertia about
        the hip plus a quarter of the platform mass at the link's tip; sets
        kp.
    servo_damping_ratio : float
        Sets kv from kp and the same inertia.
    servo_torque_factor : float
        Torque limit of each hip servo as a multiple of the hip moment of the
        whole machine's weight at the link length (m g l_i).
    passive_damping : float, N m s/rad
        Damping of the crawler's passive pitch and roll joints.
    passive_armature : float, kg m^2
        Armature of the crawler's passive joints (conditioning).
    settle_time : float, s
        Settling phase with zero inputs before t = 0.
    """

    timestep: float = 0.002
    integrator: str = "implicitfast"
    solver: str = "newton"
    iterations: int = 100
    ls_iterations: int = 50
    tolerance: float = 1e-10
    cone: str = "elliptic"
    impratio: float = 1.0
    friction: float = 0.8
    contact_solref: tuple[float, float] = (0.02, 1.0)
    contact_solimp: tuple[float, ...] = (0.95, 0.99, 0.001, 0.5, 2.0)
    track_model: str = "surfacevel"
    n_rollers: int = 5
    roller_kp: float = 5e5
    servo_bandwidth: float = 60.0
    servo_damping_ratio: float = 1.0
    servo_torque_factor: float = 2.0
    passive_damping: float = 200.0
    passive_armature: float = 5.0
    settle_time: float = 1.0

    def __post_init__(self) -> None:
        if self.track_model not in TRACK_MODELS:
            raise ValueError(f"track_model must be one of {TRACK_MODELS}, got {self.track_model!r}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"cone must be 'elliptic' or 'pyramidal', got {self.cone!r}")
        if not self.timestep > 0.0 or not self.iterations >= 1 or self.n_rollers < 2:
            raise ValueError("timestep must be > 0, iterations >= 1, n_rollers >= 2")


@dataclass(frozen=True, eq=False)
class MujocoPlant:
    """A compiled plant and the indices to drive and read it.

    The :class:`mujoco.MjModel` is the only mutable part (its belt speeds
    ``geom_surfacevel`` are the track inputs of the ``"surfacevel"`` model).

    Attributes
    ----------
    machine : Machine
    settings : PlantSettings
    model : mujoco.MjModel
    spec : mujoco.MjSpec
        The specification it was compiled from (for MJCF export).
    rest : State
        The state the plant was built in (its ``qpos0``).
    servo_kp, servo_kv, torque_limit : ndarray, shape (4,)
        Hip servo gains (N m/rad, N m s/rad) and torque limits (N m).
    hip_qpos, hip_dof : ndarray of int, shape (4,)
        qpos and dof addresses of the hips.
    act_pos, act_vel : ndarray of int, shape (4,)
        Actuator indices of the hip position and velocity servos.
    act_roller : ndarray of int, shape (4, n_rollers)
        Actuator indices of the rollers (empty for ``"surfacevel"``).
    roller_radius : float, m
    track_geoms : ndarray of int, shape (4,)
        Contact box geoms of the crawlers.
    sensor_slices : dict of str to slice
        Where each recorded quantity lies in ``sensordata``.
    """

    machine: Machine
    settings: PlantSettings
    model: Any
    spec: Any
    rest: State
    servo_kp: np.ndarray
    servo_kv: np.ndarray
    torque_limit: np.ndarray
    hip_qpos: np.ndarray
    hip_dof: np.ndarray
    act_pos: np.ndarray
    act_vel: np.ndarray
    act_roller: np.ndarray
    roller_radius: float
    track_geoms: np.ndarray
    sensor_slices: dict[str, slice] = field(default_factory=dict)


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


def _axis_angle_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.array([math.cos(angle / 2.0), *(math.sin(angle / 2.0) * axis)])


def _matrix_quat(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    return q


def _rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, dtype=float)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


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
        crawlers are built level (their passive joints at zero).
    settings : PlantSettings, optional
    terrain : Terrain, optional
        Only flat terrain is supported (a plane at its height).

    Returns
    -------
    mujoco.MjSpec
    """
    import mujoco

    s = PlantSettings() if settings is None else settings
    state = rest_state(machine) if state is None else state
    terrain = FlatTerrain() if terrain is None else terrain
    if not isinstance(terrain, FlatTerrain):
        raise NotImplementedError(
            f"the MuJoCo plant supports flat terrain only, not {terrain.kind}"
        )
    kp, kv, lim = _servo_gains(machine, s)

    spec = mujoco.MjSpec()
    spec.modelname = f"quadcrawler_{machine.name}"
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

    vis = spec.visual
    vis.global_.offwidth = 1280
    vis.global_.offheight = 720
    vis.headlight.ambient = [0.35, 0.35, 0.35]
    vis.headlight.diffuse = [0.6, 0.6, 0.6]

    size_ext = float(max(machine.platform_size)) * 20.0
    ground = spec.worldbody.add_geom(
        name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[size_ext, size_ext, 0.1],
        pos=[0.0, 0.0, terrain.height_m], rgba=[0.55, 0.6, 0.5, 1.0],
    )
    ground.friction = [s.friction, 0.005, 0.0001]
    ground.condim = 3
    ground.solref = list(s.contact_solref)
    ground.solimp = list(s.contact_solimp)
    spec.worldbody.add_light(name="sun", pos=[0.0, 0.0, 12.0], dir=[0.2, 0.3, -1.0],
                             diffuse=[0.6, 0.6, 0.6])

    plat = spec.worldbody.add_body(name="platform", pos=state.position_a.tolist(),
                                   quat=_matrix_quat(state.R_ab).tolist())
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
    plat.add_camera(name="chase", pos=[-3.0 * half[0] - 4.0, -3.0 * half[1] - 5.0, 4.0],
                    xyaxes=[0.78, -0.63, 0.0, 0.25, 0.31, 0.92],
                    mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)

    for i, leg in enumerate(machine.legs):
        n = i + 1
        d = float(leg.direction)
        alpha0 = float(state.alpha[i])
        e = float(state.outrigger[i])
        R_leg = _rot_axis([0.0, d, 0.0], alpha0)  # leg frame in {B} at alpha0
        body = plat.add_body(name=f"leg{n}", pos=leg.hip_b.tolist(),
                             quat=_axis_angle_quat([0.0, d, 0.0], alpha0).tolist())
        hip = body.add_joint(name=f"hip{n}", type=mujoco.mjtJoint.mjJNT_HINGE,
                             axis=[0.0, d, 0.0], ref=alpha0)
        hip.range = [leg.alpha_limits[0], leg.alpha_limits[1]]
        hip.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        hip.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
        hip.actfrcrange = [-lim[i], lim[i]]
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

        # Crawler frame: level (z up in {A}), x along x_B's horizontal part.
        R_a_leg = state.R_ab @ R_leg
        x_b = state.R_ab[:, 0]
        x_h = np.array([x_b[0], x_b[1], 0.0])
        x_h = x_h / np.linalg.norm(x_h) if np.linalg.norm(x_h) > 1e-9 else np.array([1.0, 0, 0])
        R_a_c = np.column_stack([x_h, np.cross([0.0, 0.0, 1.0], x_h), [0.0, 0.0, 1.0]])
        R_leg_c = R_a_leg.T @ R_a_c
        cr = body.add_body(name=f"crawler{n}", pos=tip.tolist(),
                           quat=_matrix_quat(R_leg_c).tolist())
        for jname, axis in ((f"pitch{n}", [0.0, 1.0, 0.0]), (f"roll{n}", [1.0, 0.0, 0.0])):
            j = cr.add_joint(name=jname, type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis)
            j.damping = [s.passive_damping, 0.0, 0.0]
            j.armature = s.passive_armature
        r = leg.sprocket_radius
        L, W = leg.crawler_length, leg.crawler_width
        m_roll = 0.02 * leg.crawler_mass if s.track_model == "rollers" else 0.0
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
        if s.track_model == "surfacevel":
            box.friction = [s.friction, 0.005, 0.0001]
            box.condim = 3
            box.solref = list(s.contact_solref)
            box.solimp = list(s.contact_solimp)
            box.surfacevel = [_SURFACEVEL_SEED, 0.0, 0.0, 0.0, 0.0, 0.0]
        else:
            box.contype = 0
            box.conaffinity = 0
            rr = min(0.5 * L / s.n_rollers, 0.8 * r)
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
                g.condim = 3
                g.solref = list(s.contact_solref)
                g.solimp = list(s.contact_solimp)

    # Sensors: everything recorded per step comes from one sensordata copy.
    def sensor(name: str, kind: Any, obj: str, objtype: Any) -> None:
        spec.add_sensor(name=name, type=kind, objname=obj, objtype=objtype)

    site = mujoco.mjtObj.mjOBJ_SITE
    st = mujoco.mjtSensor
    sensor("base_pos", st.mjSENS_FRAMEPOS, "platform_origin", site)
    sensor("base_quat", st.mjSENS_FRAMEQUAT, "platform_origin", site)
    sensor("base_linvel", st.mjSENS_FRAMELINVEL, "platform_origin", site)
    sensor("base_angvel", st.mjSENS_FRAMEANGVEL, "platform_origin", site)
    for n in range(1, 5):
        sensor(f"patch_vel{n}", st.mjSENS_FRAMELINVEL, f"patch{n}", site)
        sensor(f"track_x{n}", st.mjSENS_FRAMEXAXIS, f"sprocket{n}", site)
        sensor(f"sprocket_pos{n}", st.mjSENS_FRAMEPOS, f"sprocket{n}", site)
    for n in range(1, 5):
        spec.add_sensor(name=f"alpha{n}", type=st.mjSENS_JOINTPOS, objname=f"hip{n}",
                        objtype=mujoco.mjtObj.mjOBJ_JOINT)
    for n in range(1, 5):
        spec.add_sensor(name=f"hip_torque{n}", type=st.mjSENS_JOINTACTFRC, objname=f"hip{n}",
                        objtype=mujoco.mjtObj.mjOBJ_JOINT)

    # Hip servos: kp (alpha_cmd - alpha) + kv (alpha_dot_cmd - alpha_dot); ctrl 0..3 are
    # the commanded angles, 4..7 the commanded rates.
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
    if s.track_model == "rollers":
        for i in range(4):
            for k in range(s.n_rollers):
                a = spec.add_actuator(name=f"roller{i + 1}_{k}", target=f"roller{i + 1}_{k}",
                                      trntype=mujoco.mjtTrn.mjTRN_JOINT)
                a.set_to_intvelocity(kp=float(s.roller_kp), dampratio=1.0)
                a.actlimited = mujoco.mjtLimited.mjLIMITED_TRUE
                a.actrange = [-1e7, 1e7]
                a.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
    return spec


def build_plant(
    machine: Machine,
    state: State | None = None,
    settings: PlantSettings | None = None,
    terrain: Terrain | None = None,
) -> MujocoPlant:
    """Compile the plant; see :func:`build_spec` for the parameters."""
    import mujoco

    s = PlantSettings() if settings is None else settings
    state = rest_state(machine) if state is None else state
    spec = build_spec(machine, state, s, terrain)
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
        if s.track_model == "rollers"
        else np.zeros((4, 0), dtype=int)
    )
    roller_radius = 0.0
    if s.track_model == "rollers":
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
    )


def export_mjcf(
    machine: Machine,
    path: str | Path,
    *,
    settings: PlantSettings | None = None,
    state: State | None = None,
) -> Path:
    """Write the plant of ``machine`` as an MJCF file.

    The file loads in plain MuJoCo (``mujoco.MjModel.from_xml_path``); its
    ``qpos0`` is ``state`` (default :func:`rest_state`: level, crawlers
    resting on the ground at z = 0, joints mid-range), hip ``qpos`` equal
    alpha_i, and ctrl of ``servo_pos<i>`` is the commanded alpha_i (rad),
    of ``servo_vel<i>`` its rate (rad/s). Track speeds are the geoms'
    ``surfacevel`` x components (m/s, = -r_i beta_dot_i) or the rollers'
    ``intvelocity`` controls (rad/s).

    Returns
    -------
    Path
        The file written.
    """
    plant = build_plant(machine, state, settings)
    xml = plant.spec.to_xml()
    out = Path(path)
    out.write_text(xml, encoding="utf-8")
    return out


# ---------------------------------------------------------------------------
# Running it


def _plant_grid(scenario: Scenario, h0: float) -> tuple[float, int]:
    """Plant step (s) and plant steps of the run, on a grid that holds every
    ``k``-th output row (or every output row ``k`` plant steps apart)."""
    dt, n = scenario.dt, scenario.n_steps
    if dt <= h0:
        k = max(1, int(round(h0 / dt)))
        while n % k:
            k -= 1
        return dt * k, n // k
    k = int(math.ceil(dt / h0 - 1e-9))
    return dt / k, n * k


def _cumulative(t: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """Trapezoidal integral of ``rate`` (n, m) over ``t`` (n,), starting at zero."""
    inc = 0.5 * (rate[1:] + rate[:-1]) * np.diff(t)[:, None]
    return np.vstack([np.zeros((1, rate.shape[1])), np.cumsum(inc, axis=0)])


def simulate_mujoco(
    scenario: Scenario,
    *,
    progress: bool = False,
    alpha_profile: np.ndarray | None = None,
    sprocket_profile: np.ndarray | None = None,
    settings: PlantSettings | None = None,
) -> SimulationResult:
    """Run a scenario on the MuJoCo plant.

    Parameters
    ----------
    scenario : Scenario
        Machine, initial pose (:func:`quadcrawler.simulate.initial_state`),
        terrain and inputs.
    progress : bool
        Show a progress bar on stderr for runs longer than a second.
    alpha_profile : ndarray, shape (n_steps + 1, 4), rad/s, optional
        Joint rates at the output rows t = k dt (linear in between). Default:
        the scenario's inputs, or, for coordinated sprocket rates, the rates
        the kinematic run applied (``simulate(scenario).trajectory.alpha_rate``).
    sprocket_profile : ndarray, shape (n_steps + 1, 4), rad/s, optional
        Sprocket rates at the output rows. Default: the scenario's given
        rates, or, for coordinated ones, the kinematic run's
        ``trajectory.sprocket_rate`` (fed open loop).
    settings : PlantSettings, optional

    Returns
    -------
    SimulationResult
        Trajectory (engine ``"mujoco"``) with rows at t = k dt: the pose and
        twist measured from the free platform body (twist in {B}), alpha
        measured at the hips, the commanded rates, ``residual`` the norm of
        the four patches' measured slip velocities (m/s), ``gap`` the
        sprocket-centre height above the ground minus r (m). ``extra_metrics``
        holds the solver convergence, plant settings and slip statistics.
    """
    import mujoco

    from .simulate import SimulationResult, initial_state, simulate

    s = PlantSettings() if settings is None else settings
    m = scenario.machine
    inp = scenario.inputs
    n_out = scenario.n_steps + 1
    t_out = np.arange(n_out) * scenario.dt
    if alpha_profile is None or sprocket_profile is None:
        if inp.sprocket == "coordinated":
            kin = simulate(scenario).trajectory
            kin_ar, kin_br = kin.alpha_rate, kin.sprocket_rate
        else:
            kin_ar = np.column_stack([np.interp(t_out, inp.time, inp.alpha_rate[:, i])
                                      for i in range(4)])
            kin_br = np.column_stack([np.interp(t_out, inp.time, inp.sprocket_rate[:, i])
                                      for i in range(4)])
        alpha_profile = kin_ar if alpha_profile is None else alpha_profile
        sprocket_profile = kin_br if sprocket_profile is None else sprocket_profile
    alpha_profile = np.asarray(alpha_profile, dtype=float)
    sprocket_profile = np.asarray(sprocket_profile, dtype=float)
    if alpha_profile.shape != (n_out, 4) or sprocket_profile.shape != (n_out, 4):
        raise ValueError(f"alpha_profile and sprocket_profile must have shape ({n_out}, 4)")

    st0 = initial_state(scenario)
    plant = build_plant(m, st0, s, scenario.terrain)
    model = plant.model
    data = mujoco.MjData(model)
    h, n_plant = _plant_grid(scenario, s.timestep)
    model.opt.timestep = h

    # Commands per plant step j (applied from t_j to t_j + h): rates at the
    # step's midpoint, the position target at its end.
    t_plant = np.arange(n_plant + 1) * h
    t_mid = t_plant[:-1] + 0.5 * h
    alpha_cmd_out = st0.alpha + _cumulative(t_out, alpha_profile)
    alpha_cmd_out = np.clip(alpha_cmd_out, m.alpha_lower, m.alpha_upper)
    ar_cmd = np.column_stack([np.interp(t_mid, t_out, alpha_profile[:, i]) for i in range(4)])
    a_cmd = np.column_stack([np.interp(t_plant[1:], t_out, alpha_cmd_out[:, i])
                             for i in range(4)])
    br_cmd = np.column_stack([np.interp(t_mid, t_out, sprocket_profile[:, i]) for i in range(4)])
    radii = m.sprocket_radii
    track_speed = br_cmd * radii  # m/s, along +x of each crawler

    n_settle = int(round(s.settle_time / h))
    nsens = model.nsensor and int(model.nsensordata)
    sens = np.zeros((n_plant + 1, nsens))
    niter = np.zeros(n_plant + 1 + n_settle, dtype=np.int32)
    improvement = np.zeros(n_plant + 1 + n_settle)
    gradient = np.zeros(n_plant + 1 + n_settle)
    nefc = np.zeros(n_plant + 1 + n_settle, dtype=np.int32)
    ctrl_hold = np.zeros(model.nu)
    ctrl_hold[plant.act_pos] = st0.alpha
    surf = model.geom_surfacevel
    tg = plant.track_geoms
    rollers = plant.act_roller

    def set_tracks(speed: np.ndarray) -> None:
        if rollers.size:
            data.ctrl[rollers] = (speed / plant.roller_radius)[:, None]
        else:
            surf[tg, 0] = -speed + _SURFACEVEL_SEED

    def solver_stats(j: int) -> None:
        it = int(data.solver_niter[0])
        niter[j] = it
        nefc[j] = data.nefc
        if it > 0:
            stat = data.solver[it - 1]
            improvement[j] = stat.improvement
            gradient[j] = stat.gradient

    start = _time.perf_counter()
    # Settling: servos hold alpha0, tracks stopped.
    data.ctrl[:] = ctrl_hold
    set_tracks(np.zeros(4))
    # First half without friction, so the servo sag spreads the legs freely
    # instead of pre-loading the patches sideways; then with friction.
    friction = model.geom_friction[:, 0].copy()
    model.geom_friction[:, 0] = 0.0
    for j in range(n_settle):
        if j == n_settle // 2:
            model.geom_friction[:, 0] = friction
            data.qvel[:] = 0.0
        mujoco.mj_step(model, data)
        solver_stats(j)
    model.geom_friction[:, 0] = friction
    settle_speed = float(np.linalg.norm(data.qvel[:6]))
    data.time = 0.0

    bar = None
    pos_ids, vel_ids = plant.act_pos, plant.act_vel
    ctrl = data.ctrl
    step = mujoco.mj_step
    for j in range(n_plant + 1):
        if j < n_plant:
            ctrl[pos_ids] = a_cmd[j]
            ctrl[vel_ids] = ar_cmd[j]
            set_tracks(track_speed[j])
        else:  # last row: forward only, for the sensors at the end time
            mujoco.mj_forward(model, data)
            sens[j] = data.sensordata
            break
        step(model, data)
        sens[j] = data.sensordata  # sensors of the state at t_j
        solver_stats(n_settle + j)
        if progress and j % 2000 == 1999:
            if bar is None and (_time.perf_counter() - start) * n_plant / j > 1.0:
                bar = _progress(n_plant)
            if bar is not None:
                bar[0].update(bar[1], completed=j)
    if bar is not None:
        bar[0].stop()
    wall = _time.perf_counter() - start

    traj, slip = _trajectory_from_sensors(
        plant, sens, t_plant, h, t_out, alpha_profile, sprocket_profile, track_speed
    )
    cap = s.iterations
    extra = {
        "mujoco": {
            "version": mujoco.__version__,
            "track_model": s.track_model,
            "timestep_s": h,
            "plant_steps": int(n_plant),
            "settle_time_s": n_settle * h,
            "platform_speed_after_settling": settle_speed,
            "solver": s.solver,
            "integrator": s.integrator,
            "cone": s.cone,
            "impratio": s.impratio,
            "friction": s.friction,
            "iteration_cap": cap,
            "tolerance": s.tolerance,
            "max_solver_iterations": int(niter.max()),
            "mean_solver_iterations": float(niter.mean()),
            "steps_at_iteration_cap": int(np.sum(niter >= cap)),
            "max_final_improvement": float(improvement.max()),
            "max_final_gradient": float(gradient.max()),
            "max_constraint_rows": int(nefc.max()),
            "max_slip_m_s": float(slip["max"]),
            "rms_slip_m_s": float(slip["rms"]),
            "max_longitudinal_slip_m_s": slip["max_long"].tolist(),
            "max_lateral_slip_m_s": slip["max_lat"].tolist(),
            "max_hip_torque_Nm": slip["max_torque"].tolist(),
            "hip_torque_limit_Nm": plant.torque_limit.tolist(),
            "max_alpha_tracking_error_rad": slip["max_alpha_err"],
            "servo_kp_Nm_per_rad": plant.servo_kp.tolist(),
            "servo_kv_Nms_per_rad": plant.servo_kv.tolist(),
            "plant_wall_time_s": wall,
            "plant_realtime_factor": scenario.duration / wall if wall > 0 else None,
            "settings": asdict(s),
        }
    }
    return SimulationResult(scenario, traj, (), wall, extra_metrics=extra)


def _trajectory_from_sensors(
    plant: MujocoPlant,
    sens: np.ndarray,
    t_plant: np.ndarray,
    h: float,
    t_out: np.ndarray,
    alpha_profile: np.ndarray,
    sprocket_profile: np.ndarray,
    track_speed: np.ndarray,
) -> tuple[Any, dict[str, Any]]:
    """Rows at the output times from the per-step sensor record.

    Positions are sampled at the plant's steps t_j. MuJoCo's semi-implicit
    step makes the velocity of state j the mean over (t_j - h, t_j), so
    velocities (twist, slip) are placed at t_j - h/2 before interpolation.
    """
    from scipy.spatial.transform import Rotation, Slerp

    from .trajectory import Trajectory

    m = plant.machine
    sl = plant.sensor_slices
    pos = sens[:, sl["base_pos"]]
    quat = sens[:, sl["base_quat"]]  # w, x, y, z
    rot = Rotation.from_quat(quat[:, [1, 2, 3, 0]])
    R = rot.as_matrix()
    v_a = sens[:, sl["base_linvel"]]
    w_a = sens[:, sl["base_angvel"]]
    v_b = np.einsum("nji,nj->ni", R, v_a)
    w_b = np.einsum("nji,nj->ni", R, w_a)
    alpha = np.column_stack([sens[:, sl[f"alpha{n}"]][:, 0] for n in range(1, 5)])
    torque = np.column_stack([sens[:, sl[f"hip_torque{n}"]][:, 0] for n in range(1, 5)])
    gap = np.column_stack(
        [sens[:, sl[f"sprocket_pos{n}"]][:, 2] for n in range(1, 5)]
    ) - m.sprocket_radii  # flat ground at the plant's plane (height added below)
    # Slip of each patch: its velocity minus the belt's ground-contact speed.
    # The velocity of state j came from the step j-1 command.
    speed_prev = np.vstack([np.zeros((1, 4)), track_speed])[: sens.shape[0]]
    slip = np.zeros((sens.shape[0], 4, 2))
    for i, n in enumerate(range(1, 5)):
        vp = sens[:, sl[f"patch_vel{n}"]]
        xc = sens[:, sl[f"track_x{n}"]]
        xc_h = xc.copy()
        xc_h[:, 2] = 0.0
        xc_h /= np.linalg.norm(xc_h, axis=1)[:, None]
        yc_h = np.column_stack([-xc_h[:, 1], xc_h[:, 0]])
        rel = vp - speed_prev[:, i : i + 1] * xc
        slip[:, i, 0] = np.einsum("nj,nj->n", rel[:, :2], xc_h[:, :2])
        slip[:, i, 1] = np.einsum("nj,nj->n", rel[:, :2], yc_h)
    slip_norm = np.sqrt(np.sum(slip**2, axis=(1, 2)))

    t_vel = t_plant - 0.5 * h
    t_vel[0] = 0.0  # the state at t = 0 is at rest after settling

    def at(t_src: np.ndarray, y: np.ndarray) -> np.ndarray:
        y2 = y.reshape(y.shape[0], -1)
        out = np.column_stack([np.interp(t_out, t_src, y2[:, c]) for c in range(y2.shape[1])])
        return out.reshape((t_out.size, *y.shape[1:]))

    R_out = Slerp(t_plant, rot)(np.clip(t_out, t_plant[0], t_plant[-1])).as_matrix()
    twist = at(t_vel, np.column_stack([v_b, w_b]))
    traj = Trajectory(
        t=t_out.copy(),
        position_a=at(t_plant, pos),
        R_ab=R_out,
        twist_b=twist,
        alpha=at(t_plant, alpha),
        alpha_rate=alpha_profile.copy(),
        sprocket_rate=sprocket_profile.copy(),
        residual=at(t_vel, slip_norm),
        beta=plant.rest.beta + _cumulative(t_out, sprocket_profile),
        gap=at(t_plant, gap) - _ground_height(plant),
        engine="mujoco",
    )
    alpha_cmd = plant.rest.alpha + _cumulative(t_out, alpha_profile)
    info = {
        "max": float(slip_norm.max()),
        "rms": float(np.sqrt(np.mean(slip_norm**2))),
        "max_long": np.abs(slip[:, :, 0]).max(axis=0),
        "max_lat": np.abs(slip[:, :, 1]).max(axis=0),
        "max_torque": np.abs(torque).max(axis=0),
        "max_alpha_err": float(np.abs(traj.alpha - np.clip(alpha_cmd, m.alpha_lower,
                                                           m.alpha_upper)).max()),
    }
    return traj, info


def _ground_height(plant: MujocoPlant) -> float:
    import mujoco

    gid = mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    return float(plant.model.geom_pos[gid, 2])


def _progress(total: int):
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn("mujoco"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                   TimeRemainingColumn(), transient=True)
    bar.start()
    return bar, bar.add_task("plant", total=total)


def plant_realtime_factor(
    scenario: Scenario | None = None, *, settings: PlantSettings | None = None
) -> float:
    """Simulated seconds per wall-clock second of the plant on one core.

    Parameters
    ----------
    scenario : Scenario, optional
        Default: the shipped ``pitch`` scenario.
    settings : PlantSettings, optional

    Returns
    -------
    float
        ``(settling + duration) / wall time`` of the stepping loop, settling
        phase included, model compilation and the kinematic pre-run excluded.
    """
    from .scenario import load_scenario
    from .simulate import simulate

    scenario = load_scenario("pitch") if scenario is None else scenario
    s = PlantSettings() if settings is None else settings
    kin = simulate(scenario).trajectory
    res = simulate_mujoco(scenario, alpha_profile=kin.alpha_rate,
                          sprocket_profile=kin.sprocket_rate, settings=s)
    info = res.extra_metrics["mujoco"]
    return (scenario.duration + info["settle_time_s"]) / info["plant_wall_time_s"]

