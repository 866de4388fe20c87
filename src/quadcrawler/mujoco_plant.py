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
  ``intvelocity`` actuators (track model ``"rollers"``);
- ``ground*``: the scenario's terrain (:func:`add_ground`): planes and boxes
  where those are exact (flat, slope, step), a height field for height maps
  and rough terrain.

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
from .terrain import FlatTerrain, HeightmapTerrain, SlopeTerrain, StepTerrain, Terrain

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

    from .scenario import Scenario
    from .simulate import SimulationResult

__all__ = [
    "TRACK_MODELS",
    "ClosedLoopPlant",
    "MujocoPlant",
    "PlantReading",
    "PlantSettings",
    "build_plant",
    "export_mjcf",
    "ground_heights",
    "plant_realtime_factor",
    "rest_state",
    "simulate_mujoco",
    "terrain_rest_state",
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
    hfield_max_error : float, m
        Largest height difference allowed between MuJoCo's triangulated
        height field and the terrain's bilinear interpolation: the grid is
        refined (each cell split k x k, heights from the terrain) until the
        bound max|z00 + z11 - z01 - z10| / (4 k^2) meets it.
    hfield_max_cells : int
        Largest refined height field (cells); caps the refinement.
    hfield_min_cell : float, m
        The refinement never splits a cell below this size. MuJoCo's
        height-field collision keeps at most ``mjMAXCONPAIR`` (50) contacts
        per geom pair; with cells much smaller than a crawler's footprint the
        contacts under a crawler are cut off, so it sinks into the field and
        the plant blows up (the passive machine on ``course`` with 5 cm cells
        sank through the field on the cross slope). So the bound
        ``hfield_max_error`` holds only where it needs cells no smaller than
        this; ``max_interpolation_error_m`` reports the bound reached.
    hfield_margin : float, m
        For a height map whose border is not level: width of the border
        band (edge heights held, as :class:`~quadcrawler.terrain.HeightmapTerrain`
        does) added around the field before the level frame takes over.
    ground_extent : float, m
        Half-size of the ground pieces around the course (planes are
        infinite for contacts; boxes and frames reach this far).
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
    hfield_max_error: float = 1e-4
    hfield_max_cells: int = 4_000_000
    hfield_min_cell: float = 0.0
    hfield_margin: float = 10.0
    ground_extent: float = 80.0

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
    terrain : Terrain
        The ground the plant was built on.
    ground : dict
        How it was built (:func:`add_ground`).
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
    terrain: Terrain = field(default_factory=FlatTerrain)
    ground: dict[str, Any] = field(default_factory=dict)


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


# ---------------------------------------------------------------------------
# The ground


_GROUND_RGBA = [0.55, 0.6, 0.5, 1.0]
_BOX_DEPTH = 1.0
"""m: how far the ground boxes reach below the lowest ground height."""


def _ground_geom(spec: Any, s: PlantSettings, name: str, **kw: Any) -> Any:
    g = spec.worldbody.add_geom(name=name, rgba=list(_GROUND_RGBA), **kw)
    g.friction = [s.friction, 0.005, 0.0001]
    g.condim = 3
    g.solref = list(s.contact_solref)
    g.solimp = list(s.contact_solimp)
    return g


def _ground_box(spec: Any, s: PlantSettings, name: str, x: tuple[float, float],
                y: tuple[float, float], top: float, bottom: float) -> Any:
    """An axis-aligned ground box spanning x, y (m) from ``bottom`` to ``top``."""
    import mujoco

    return _ground_geom(
        spec, s, name, type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.5 * (x[1] - x[0]), 0.5 * (y[1] - y[0]), 0.5 * (top - bottom)],
        pos=[0.5 * (x[0] + x[1]), 0.5 * (y[0] + y[1]), 0.5 * (top + bottom)],
    )


def add_ground(spec: Any, terrain: Terrain, settings: PlantSettings | None = None
               ) -> dict[str, Any]:
    """Build ``terrain`` as world geoms of ``spec`` (all named ``ground*``).

    - flat: a plane at the height (exact);
    - slope: a plane through the origin, normal ``terrain.normal`` (exact);
    - step: a plane at the lower level, an axis-aligned box for the upper
      level and, for ``ramp > 0``, a box tilted to the ramp's grade whose top
      face joins the two levels (exact: the corners lie on the terrain's
      edges);
    - heightmap, rough: a MuJoCo ``hfield`` on the terrain's grid, each cell
      split k x k with heights from ``terrain.height`` (bilinear), so that
      MuJoCo's two triangles per cell stay within
      ``settings.hfield_max_error`` of the bilinear surface; a field whose
      border is not level gets a band of ``settings.hfield_margin`` with the
      edge heights held; around it, four boxes with their top at the border
      height (0 for rough terrain) reach ``settings.ground_extent``.

    Returns
    -------
    dict
        ``kind``, ``representation``, ``geoms`` (names) and, for a height
        field, ``hfield_shape`` (nrow, ncol), ``refinement`` k and
        ``max_interpolation_error_m`` (the bound above).
    """
    import mujoco

    s = PlantSettings() if settings is None else settings
    F = s.ground_extent
    geom_t = mujoco.mjtGeom
    info: dict[str, Any] = {"kind": terrain.kind}
    if isinstance(terrain, FlatTerrain):
        _ground_geom(spec, s, "ground", type=geom_t.mjGEOM_PLANE, size=[F, F, 0.1],
                     pos=[0.0, 0.0, terrain.height_m])
        info.update(representation="plane", geoms=["ground"])
    elif isinstance(terrain, SlopeTerrain):
        n = terrain.normal(np.zeros(2))
        _ground_geom(spec, s, "ground", type=geom_t.mjGEOM_PLANE, size=[F, F, 0.1],
                     pos=[0.0, 0.0, float(terrain.height(np.zeros(2)))],
                     quat=_vector_quat(n).tolist())
        info.update(representation="tilted plane", geoms=["ground"])
    elif isinstance(terrain, StepTerrain):
        x0, h, ramp = float(terrain.x0), float(terrain.height_m), float(terrain.ramp)
        lo, hi = min(0.0, h), max(0.0, h)
        _ground_geom(spec, s, "ground", type=geom_t.mjGEOM_PLANE, size=[F, F, 0.1],
                     pos=[0.0, 0.0, lo])
        geoms = ["ground"]
        if h != 0.0:
            xs = (x0 + ramp, x0 + ramp + 2.0 * F) if h > 0.0 else (x0 - 2.0 * F, x0)
            _ground_box(spec, s, "ground_upper", xs, (-F, F), hi, lo - _BOX_DEPTH)
            geoms.append("ground_upper")
            if ramp > 0.0:
                theta = math.atan2(h, ramp)
                n = np.array([-math.sin(theta), 0.0, math.cos(theta)])
                mid = np.array([x0 + 0.5 * ramp, 0.0, 0.5 * h]) - 0.5 * _BOX_DEPTH * n
                _ground_geom(spec, s, "ground_ramp", type=geom_t.mjGEOM_BOX,
                             size=[0.5 * math.hypot(ramp, h), F, 0.5 * _BOX_DEPTH],
                             pos=mid.tolist(), quat=_vector_quat(n).tolist())
                geoms.append("ground_ramp")
        info.update(representation="plane and boxes", geoms=geoms)
    elif isinstance(terrain, HeightmapTerrain):
        info.update(_add_hfield(spec, terrain, s))
    else:
        raise NotImplementedError(f"the MuJoCo plant cannot build terrain {terrain.kind!r}")
    return info


def _vector_quat(n: np.ndarray) -> np.ndarray:
    """Quaternion of the smallest rotation taking world z to the unit vector ``n``."""
    n = np.asarray(n, dtype=float) / np.linalg.norm(n)
    axis = np.cross([0.0, 0.0, 1.0], n)
    sa = float(np.linalg.norm(axis))
    if sa < 1e-15:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return _axis_angle_quat(axis, math.atan2(sa, float(n[2])))


def _add_hfield(spec: Any, terrain: HeightmapTerrain, s: PlantSettings) -> dict[str, Any]:
    import mujoco

    F = s.ground_extent
    z = np.asarray(terrain.heights, dtype=float)
    cell = float(terrain.cell)
    ox, oy = float(terrain.origin[0]), float(terrain.origin[1])
    edge = np.concatenate([z[0], z[-1], z[:, 0], z[:, -1]])
    pad = 0
    if np.ptp(edge) > 1e-12:  # not level: hold the edge heights over a margin
        pad = int(math.ceil(s.hfield_margin / cell))
    ny, nx = z.shape[0] + 2 * pad, z.shape[1] + 2 * pad
    ox, oy = ox - pad * cell, oy - pad * cell
    zp = np.pad(z, pad, mode="edge") if pad else z
    twist = np.abs(zp[1:, 1:] + zp[:-1, :-1] - zp[1:, :-1] - zp[:-1, 1:])
    w = float(twist.max()) if twist.size else 0.0
    k = max(1, int(math.ceil(math.sqrt(w / (4.0 * s.hfield_max_error))))) if w > 0 else 1
    while k > 1 and ((nx - 1) * k + 1) * ((ny - 1) * k + 1) > s.hfield_max_cells:
        k -= 1
    if s.hfield_min_cell > 0.0:
        k = max(1, min(k, int(cell / s.hfield_min_cell + 1e-9)))
    ncol, nrow = (nx - 1) * k + 1, (ny - 1) * k + 1
    xs = ox + np.arange(ncol) * (cell / k)
    ys = oy + np.arange(nrow) * (cell / k)
    X, Y = np.meshgrid(xs, ys)  # rows along y (MuJoCo's first row is at y = -size[1])
    zf = terrain.height(np.stack([X, Y], axis=-1))
    zmin, zmax = float(zf.min()), float(zf.max())
    zrange = max(zmax - zmin, 1e-9)
    rx, ry = 0.5 * (ncol - 1) * cell / k, 0.5 * (nrow - 1) * cell / k
    spec.add_hfield(name="terrain", nrow=nrow, ncol=ncol,
                    size=[rx, ry, zrange, _BOX_DEPTH],
                    userdata=((zf - zmin) / zrange).ravel().tolist())
    _ground_geom(spec, s, "ground", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain",
                 pos=[ox + rx, oy + ry, zmin])
    # The level frame around the field, its top at the (lowest) border height.
    border = float(np.concatenate([zf[0], zf[-1], zf[:, 0], zf[:, -1]]).min())
    x0, x1, y0, y1 = ox, ox + 2.0 * rx, oy, oy + 2.0 * ry
    bottom = min(zmin, border) - _BOX_DEPTH
    frame = {
        "ground_frame_xlo": ((x0 - F, x0), (y0 - F, y1 + F)),
        "ground_frame_xhi": ((x1, x1 + F), (y0 - F, y1 + F)),
        "ground_frame_ylo": ((x0, x1), (y0 - F, y0)),
        "ground_frame_yhi": ((x0, x1), (y1, y1 + F)),
    }
    for name, (bx, by) in frame.items():
        _ground_box(spec, s, name, bx, by, border, bottom)
    if w > 0 and k > 1:
        err = w / (4.0 * k * k)
    else:
        err = w / 4.0
    return {
        "representation": "hfield and level frame",
        "geoms": ["ground", *frame],
        "hfield_shape": [nrow, ncol],
        "refinement": k,
        "border_margin_m": pad * cell,
        "border_height_m": border,
        "max_interpolation_error_m": err,
    }


def ground_heights(plant: MujocoPlant, xy_a: np.ndarray) -> np.ndarray:
    """Height of the plant's ground under world points, by vertical rays (``mj_ray``).

    The machine is lifted out of the way (1 km up) before casting.

    Parameters
    ----------
    plant : MujocoPlant
    xy_a : ndarray, shape (n, 2), m, in {A}

    Returns
    -------
    ndarray, shape (n,), m
        The first surface hit from 100 m above (NaN where none is).
    """
    import mujoco

    model = plant.model
    data = mujoco.MjData(model)
    data.qpos[2] = 1000.0
    mujoco.mj_forward(model, data)
    xy = np.asarray(xy_a, dtype=float).reshape(-1, 2)
    top = 100.0
    out = np.full(xy.shape[0], np.nan)
    gid = np.zeros(1, dtype=np.int32)
    down = np.array([0.0, 0.0, -1.0])
    for k, (x, y) in enumerate(xy):
        d = mujoco.mj_ray(model, data, np.array([x, y, top]), down, None, 1, -1, gid)
        if d >= 0:
            out[k] = top - d
    return out


def _crawler_frames(machine: Machine, state: State, terrain: Terrain) -> np.ndarray:
    """Contact frames {C_i} in {A} of the four patches at ``state``, shape (4, 3, 3)."""
    from .kinematics import contact_planes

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
    :func:`quadcrawler.simulate.initial_state` (raised until the lowest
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
    from .contact import project_to_contact
    from .simulate import SETTLE_ITERATIONS, SETTLE_TOL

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
    """:func:`build_spec` and the description of the ground (:func:`add_ground`)."""
    import mujoco

    s = PlantSettings() if settings is None else settings
    state = rest_state(machine) if state is None else state
    terrain = FlatTerrain() if terrain is None else terrain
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

    ground = add_ground(spec, terrain, s)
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

    R_a_c_all = _crawler_frames(machine, state, terrain)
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

        # Crawler frame: the contact frame {C_i} of its patch plane (SPEC 1).
        R_a_leg = state.R_ab @ R_leg
        R_leg_c = R_a_leg.T @ R_a_c_all[i]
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
        sensor(f"track_z{n}", st.mjSENS_FRAMEZAXIS, f"sprocket{n}", site)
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
    return spec, ground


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
        terrain=terrain,
        ground=ground,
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
    state : State, optional
        Default: :func:`quadcrawler.simulate.initial_state` of ``scenario``;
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
            from .simulate import initial_state

            state = initial_state(scenario)
        elif terrain is not None and not isinstance(terrain, FlatTerrain):
            state = terrain_rest_state(machine, terrain)
        elif isinstance(terrain, FlatTerrain) and terrain.height_m != 0.0:
            state = terrain_rest_state(machine, terrain)
    plant = build_plant(machine, state, settings, terrain)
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
    alpha_target: np.ndarray | None = None,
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
        Joint rates at the output rows t = k dt (linear in between), the
        servos' velocity feed-forward. Default: the scenario's inputs; with
        ``alpha_target``, its time derivative.
    sprocket_profile : ndarray, shape (n_steps + 1, 4), rad/s, optional
        Sprocket rates at the output rows. Default: the scenario's given
        rates, or, for coordinated ones, the kinematic run's
        ``trajectory.sprocket_rate`` (fed open loop).
    alpha_target : ndarray, shape (n_steps + 1, 4), rad, optional
        Joint angles the servos follow at the output rows. Default: the
        integral of ``alpha_profile`` from the initial angles; but for
        coordinated sprocket rates with neither ``alpha_profile`` nor
        ``alpha_target`` given, the kinematic run's joint angles
        (``simulate(scenario).trajectory.alpha``), which include the legs'
        position-level contact correction on uneven ground (contact
        ``"pose_and_legs"``: the legs follow the terrain there; the plant's
        legs follow their commands exactly), so that both engines move the
        legs alike.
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
    if sprocket_profile is None or (alpha_profile is None and alpha_target is None):
        if inp.sprocket == "coordinated":
            kin = simulate(scenario).trajectory
            kin_ar, kin_br = kin.alpha_rate, kin.sprocket_rate
            if alpha_profile is None and alpha_target is None:
                alpha_target = kin.alpha
        else:
            kin_ar = np.column_stack([np.interp(t_out, inp.time, inp.alpha_rate[:, i])
                                      for i in range(4)])
            kin_br = np.column_stack([np.interp(t_out, inp.time, inp.sprocket_rate[:, i])
                                      for i in range(4)])
        if alpha_profile is None and alpha_target is None:
            alpha_profile = kin_ar
        sprocket_profile = kin_br if sprocket_profile is None else sprocket_profile
    if alpha_target is not None:
        alpha_target = np.asarray(alpha_target, dtype=float)
        if alpha_target.shape != (n_out, 4):
            raise ValueError(f"alpha_target must have shape ({n_out}, 4)")
        if alpha_profile is None:
            alpha_profile = np.gradient(alpha_target, t_out, axis=0)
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
    if alpha_target is None:
        alpha_cmd_out = st0.alpha + _cumulative(t_out, alpha_profile)
    else:
        alpha_cmd_out = alpha_target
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
    # On flat ground the first half runs without friction, so the servo sag
    # spreads the legs freely instead of pre-loading the patches sideways;
    # then with friction. On any other ground friction holds the machine
    # from the start (it would slide down a slope or into a hollow).
    friction = model.geom_friction[:, 0].copy()
    frictionless = isinstance(scenario.terrain, FlatTerrain)
    if frictionless:
        model.geom_friction[:, 0] = 0.0
    for j in range(n_settle):
        if frictionless and j == n_settle // 2:
            model.geom_friction[:, 0] = friction
            data.qvel[:] = 0.0
        mujoco.mj_step(model, data)
        solver_stats(j)
    model.geom_friction[:, 0] = friction
    settle_speed = float(np.linalg.norm(data.qvel[:6]))
    settle_shift = (data.qpos[:3] - st0.position_a).tolist()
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

    warn_counts = {
        mujoco.mjtWarning(k).name: int(data.warning[k].number)
        for k in range(len(data.warning)) if int(data.warning[k].number) > 0
    }
    traj, slip = _trajectory_from_sensors(
        plant, sens, t_plant, h, t_out, alpha_profile, sprocket_profile, track_speed,
        alpha_cmd_out,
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
            "platform_shift_in_settling_m": settle_shift,
            "terrain": dict(plant.ground),
            "legs_follow": "kinematic joint angles" if alpha_target is not None
            else "integral of joint rates",
            "mujoco_warnings": warn_counts,
            "finite": bool(np.all(np.isfinite(sens))),
            "min_platform_up_z": slip["min_up"],
            "min_crawler_normal_alignment": slip["min_align"].tolist(),
            "max_abs_gap_m": float(np.max(np.abs(traj.gap))),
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
    alpha_cmd: np.ndarray,
) -> tuple[Any, dict[str, Any]]:
    """Rows at the output times from the per-step sensor record.

    Positions are sampled at the plant's steps t_j. MuJoCo's semi-implicit
    step makes the velocity of state j the mean over (t_j - h, t_j), so
    velocities (twist, slip) are placed at t_j - h/2 before interpolation.
    ``gap`` is measured as the kinematic model does: the sprocket centre's
    distance from its patch's support plane (``terrain.patch`` under the
    measured sprocket position and platform heading), minus r.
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
    sprockets = np.stack([sens[:, sl[f"sprocket_pos{n}"]] for n in range(1, 5)], axis=1)
    headings = R[:, :2, 0] / np.maximum(np.linalg.norm(R[:, :2, 0], axis=1), 1e-9)[:, None]
    ns = sprockets.shape[0]
    plane_h, plane_n = plant.terrain.patch(
        sprockets[:, :, :2].reshape(-1, 2), np.repeat(headings, 4, axis=0),
        np.tile(m.crawler_lengths, ns), np.tile(m.crawler_widths, ns),
    )
    plane_h = plane_h.reshape(ns, 4)
    plane_n = plane_n.reshape(ns, 4, 3)
    gap = (sprockets[:, :, 2] - plane_h) * plane_n[:, :, 2] - m.sprocket_radii
    track_z = np.stack([sens[:, sl[f"track_z{n}"]] for n in range(1, 5)], axis=1)
    align = np.einsum("nij,nij->ni", track_z, plane_n)
    # Slip of each patch: its velocity minus the belt's ground-contact speed.
    # The velocity of state j came from the step j-1 command.
    speed_prev = np.vstack([np.zeros((1, 4)), track_speed])[: sens.shape[0]]
    # Components along the crawler's own x and y (it conforms to the ground).
    slip = np.zeros((sens.shape[0], 4, 2))
    for i, n in enumerate(range(1, 5)):
        vp = sens[:, sl[f"patch_vel{n}"]]
        xc = sens[:, sl[f"track_x{n}"]]
        yc = np.cross(track_z[:, i], xc)
        rel = vp - speed_prev[:, i : i + 1] * xc
        slip[:, i, 0] = np.einsum("nj,nj->n", rel, xc)
        slip[:, i, 1] = np.einsum("nj,nj->n", rel, yc)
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
        gap=at(t_plant, gap),
        engine="mujoco",
    )
    info = {
        "max": float(slip_norm.max()),
        "rms": float(np.sqrt(np.mean(slip_norm**2))),
        "max_long": np.abs(slip[:, :, 0]).max(axis=0),
        "max_lat": np.abs(slip[:, :, 1]).max(axis=0),
        "max_torque": np.abs(torque).max(axis=0),
        "max_alpha_err": float(np.abs(traj.alpha - alpha_cmd).max()),
        "min_up": float(R[:, 2, 2].min()),
        "min_align": align.min(axis=0),
    }
    return traj, info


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



# ---------------------------------------------------------------------------
# Closed loop: the plant stepped through the hydraulic cylinders


@dataclass(frozen=True, eq=False)
class PlantReading:
    """What the plant reports after a step (all measured from the multibody state).

    Attributes
    ----------
    t : float, s
    state : State
        Pose of {B} (the free platform body), hip angles alpha (sensors).
    twist_b : ndarray, shape (6,)
        [v (m/s); w (rad/s)] of {B}, in {B}.
    alpha_rate : ndarray, shape (4,), rad/s
        Joint rates the cylinders delivered in the last plant step.
    stroke : ndarray, shape (4,), m
        Piston positions ``L(alpha) - closed_length`` at the measured angles.
    flow : ndarray, shape (4,), m^3/s
        Flows delivered in the last plant step (+ extending).
    gap : ndarray, shape (4,), m
        Sprocket centre above its patch's support plane, minus r.
    slip : float, m/s
        Norm of the four patches' slip velocities (as ``residual`` of
        :func:`simulate_mujoco`).
    """

    t: float
    state: State
    twist_b: np.ndarray
    alpha_rate: np.ndarray
    stroke: np.ndarray
    flow: np.ndarray
    gap: np.ndarray
    slip: float


CLOSED_LOOP_MIN_CELL = 0.1
"""``hfield_min_cell`` (m) of the closed-loop plant's default settings (see
:class:`PlantSettings`): with the 5 cm cells the finer bound asks for, the
passive machine sank through the course's field on the cross slope."""


class ClosedLoopPlant:
    """The MuJoCo plant of a scenario, stepped command by command.

    Each hip is a servo on the position of its hydraulic cylinder: the
    cylinder model (:class:`quadcrawler.hydraulics.CylinderBank`: valve dead
    time and lag, per-valve and shared pump flow, stroke ends) turns the
    joint-rate command into the rate the oil delivers; the hip servo follows
    the cylinder's position (the integral of that rate, within the stroke and
    joint limits) with that rate as velocity feed-forward, its stiffness
    standing for the oil column's. So the plant has the same limits as the
    controller's model of it.

    Build, settle (:func:`simulate_mujoco`'s settling phase: servos holding
    the initial angles, tracks stopped), then :meth:`step`.

    Parameters
    ----------
    scenario : Scenario
        Machine, terrain and initial pose (:func:`quadcrawler.simulate.initial_state`).
    settings : PlantSettings, optional
    """

    def __init__(self, scenario: Scenario, settings: PlantSettings | None = None) -> None:
        import mujoco

        from .hydraulics import CylinderBank
        from .machine import machine_hydraulics
        from .simulate import initial_state

        self.scenario = scenario
        self.settings = (PlantSettings(hfield_min_cell=CLOSED_LOOP_MIN_CELL) if settings is None
                         else settings)
        m = scenario.machine
        self.machine = m
        self.hydraulics = machine_hydraulics(m)
        st0 = initial_state(scenario)
        self.initial = st0
        self.plant = build_plant(m, st0, self.settings, scenario.terrain)
        self.model = self.plant.model
        self.data = mujoco.MjData(self.model)
        self.h = float(self.model.opt.timestep)
        self.bank = CylinderBank(self.hydraulics, (m.alpha_lower, m.alpha_upper), self.h)
        self._mj = mujoco
        self.injector = None  # a quadcrawler.faults.FaultInjector, set by the closed loop
        self.reset()

    def reset(self) -> PlantReading:
        """Back to the built pose, settle, and read; time restarts at 0."""
        mujoco = self._mj
        model, data, plant = self.model, self.data, self.plant
        mujoco.mj_resetData(model, data)
        self.bank.reset()
        self.alpha_target = self.initial.alpha.copy()
        data.ctrl[:] = 0.0
        data.ctrl[plant.act_pos] = self.alpha_target
        self._set_tracks(np.zeros(4))
        friction = model.geom_friction[:, 0].copy()
        frictionless = isinstance(self.scenario.terrain, FlatTerrain)
        n_settle = int(round(self.settings.settle_time / self.h))
        if frictionless:
            model.geom_friction[:, 0] = 0.0
        for j in range(n_settle):
            if frictionless and j == n_settle // 2:
                model.geom_friction[:, 0] = friction
                data.qvel[:] = 0.0
            mujoco.mj_step(model, data)
        model.geom_friction[:, 0] = friction
        data.time = 0.0
        self._ar = np.zeros(4)
        mujoco.mj_forward(model, data)
        return self.read()

    def _set_tracks(self, speed: np.ndarray) -> None:
        plant = self.plant
        if plant.act_roller.size:
            self.data.ctrl[plant.act_roller] = (speed / plant.roller_radius)[:, None]
        else:
            self.model.geom_surfacevel[plant.track_geoms, 0] = -speed + _SURFACEVEL_SEED

    def step(self, alpha_rate_cmd: np.ndarray, sprocket_rate_cmd: np.ndarray,
             duration: float) -> PlantReading:
        """Hold the commands for ``duration`` (s, whole plant steps) and read.

        Parameters
        ----------
        alpha_rate_cmd : ndarray, shape (4,), rad/s
            Joint-rate command to the valves.
        sprocket_rate_cmd : ndarray, shape (4,), rad/s
            Track drive command (track speed r_i beta_dot_i).
        duration : float, s
        """
        mujoco = self._mj
        plant, data, m = self.plant, self.data, self.machine
        n = max(1, int(round(duration / self.h)))
        inj = self.injector
        br = np.asarray(sprocket_rate_cmd, dtype=float)
        if inj is not None:  # a stopped track: its surface speed 0 for the whole command
            br = inj.sprocket_rates(float(data.time), br)
        self._set_tracks(br * m.sprocket_radii)
        cmd = np.asarray(alpha_rate_cmd, dtype=float)
        lo, hi = m.alpha_lower, m.alpha_upper
        for _ in range(n):
            ar = self.bank.step(self.alpha_target, cmd)
            if inj is not None:  # a stuck or leaking cylinder
                ar = inj.joint_rates(float(data.time), ar, self.bank.flow)
            self.alpha_target = np.clip(self.alpha_target + ar * self.h, lo, hi)
            data.ctrl[plant.act_pos] = self.alpha_target
            data.ctrl[plant.act_vel] = ar
            mujoco.mj_step(self.model, data)
            self._ar = ar
        mujoco.mj_forward(self.model, data)
        return self.read()

    def read(self) -> PlantReading:
        """The plant's current reading."""
        from scipy.spatial.transform import Rotation

        from .hydraulics import stroke_length

        plant, data, m = self.plant, self.data, self.machine
        sl = plant.sensor_slices
        sens = data.sensordata
        pos = sens[sl["base_pos"]].copy()
        q = sens[sl["base_quat"]]
        R = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        v_b = R.T @ sens[sl["base_linvel"]]
        w_b = R.T @ sens[sl["base_angvel"]]
        alpha = np.array([sens[sl[f"alpha{n}"]][0] for n in range(1, 5)])
        state = State(pos, R, alpha, outrigger=self.initial.outrigger)
        sprockets = np.array([sens[sl[f"sprocket_pos{n}"]] for n in range(1, 5)])
        head = R[:2, 0] / max(float(np.linalg.norm(R[:2, 0])), 1e-9)
        ph, pn = plant.terrain.patch(sprockets[:, :2], np.tile(head, (4, 1)), m.crawler_lengths,
                                     m.crawler_widths)
        gap = (sprockets[:, 2] - ph) * pn[:, 2] - m.sprocket_radii
        speed = self.bank.flow  # delivered flows of the last step
        slip2 = 0.0
        track = np.asarray(-self.model.geom_surfacevel[plant.track_geoms, 0] + _SURFACEVEL_SEED)
        for i, n in enumerate(range(1, 5)):
            vp = sens[sl[f"patch_vel{n}"]]
            xc = sens[sl[f"track_x{n}"]]
            zc = sens[sl[f"track_z{n}"]]
            rel = vp - track[i] * xc
            slip2 += float(rel @ xc) ** 2 + float(rel @ np.cross(zc, xc)) ** 2
        stroke = stroke_length(self.hydraulics, alpha) - self.hydraulics.length_min
        return PlantReading(float(data.time), state, np.concatenate([v_b, w_b]),
                            self._ar.copy(), stroke, speed.copy(), gap, math.sqrt(slip2))
