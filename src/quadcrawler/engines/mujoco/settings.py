"""Settings of the MuJoCo plant (time step, contact, servos, tracks).
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["CONTACT_MODELS", "TRACK_MODELS", "PlantSettings", "ShearLawSettings"]

TRACK_MODELS = ("surfacevel", "rollers")
"""Track drive models: an ideal belt (geom ``surfacevel``), or rollers."""

CONTACT_MODELS = ("shear", "friction", "frictionless")
"""Track-ground contact: the shear law of :mod:`quadcrawler.engines.mujoco.track_contact`
(default), MuJoCo's soft Coulomb friction (condim 3), or frictionless MuJoCo
contacts (condim 1, normal force only; the speed baseline)."""

SURFACEVEL_SEED = 1e-9
"""m/s: a non-zero initial belt speed so that MuJoCo compiles the model with
``flg_surfacevel`` set (the flag is fixed at compile time)."""


@dataclass(frozen=True)
class ShearLawSettings:
    """Parameters of the shear-law contact (plant side).

    Attributes
    ----------
    n_long, n_lat : int
        Segments along and across each track.
    rigid_stiffness : float, Pa/m
        k_r: pressure per metre of penetration of rigid ground (0.3 mm under
        the default machine's 57 kPa track pressure). The forces are explicit
        in the step, so k_r is capped where a crawler's pitch or roll mode on
        its contact would reach ``stability_factor / h`` (see
        :func:`~quadcrawler.engines.mujoco.track_contact.stable_rigid_stiffness`).
    rigid_shear_modulus : float, m
        K of the track on rigid ground (shear displacement of the pads and
        grousers at which 1 - 1/e of mu p is reached; 1 cm, Wong's order for
        firm ground; 3 mm made a light crawler's roll ring).
    stability_factor : float
        Largest omega h of a crawler's contact pitch/roll mode (explicit
        forces; semi-implicit Euler is stable below 2).
    normal_damping_time : float, s
        t_n of the normal damping ``t_n k_loc d_dot``.
    shear_damping_time : float, s
        t_s of the shear damping.
    n_shear : int
        Shear-state nodes per segment along the track: the shear displacement
        is transported along the track (it enters at the leading end with none),
        and the segment's shear stress is the mean of its nodes' (8 per 0.2 m
        segment: Janosi-Hanamoto's thrust at slip within 0.3 % of Wong's closed
        form, docs/verification.md).
    compaction_travel : float, m
        K_c: travel in one direction over which the compaction resistance
        builds, ``R = R_c (1 - exp(-s / K_c))`` after travel s from rest (a
        rate-independent Dahl state: R_c at any speed once the track has
        travelled a few K_c; 1 mm: 95 % after 3 mm).
    """

    n_long: int = 6
    n_lat: int = 2
    rigid_stiffness: float = 2e8
    rigid_shear_modulus: float = 0.01
    normal_damping_time: float = 0.004
    shear_damping_time: float = 0.01
    n_shear: int = 8
    compaction_travel: float = 0.001
    stability_factor: float = 0.9

    def __post_init__(self) -> None:
        if self.n_long < 2 or self.n_lat < 1 or self.n_shear < 1:
            raise ValueError("n_long must be >= 2, n_lat >= 1 and n_shear >= 1")
        if not self.compaction_travel > 0:
            raise ValueError("compaction_travel must be > 0")
        if not (self.rigid_stiffness > 0 and self.rigid_shear_modulus > 0):
            raise ValueError("rigid_stiffness and rigid_shear_modulus must be > 0")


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
    contact_model : str
        One of :data:`CONTACT_MODELS`. With ``"shear"`` the track boxes do
        not collide in MuJoCo; the track-ground forces (normal and shear,
        per segment) come from
        :class:`quadcrawler.engines.mujoco.track_contact.ShearContact` between
        ``mj_step1`` and ``mj_step2``, and the belt speed enters the shear
        law (``track_model`` is then unused).
    shear : ShearLawSettings
        Parameters of the shear-law contact.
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
    contact_model: str = "shear"
    shear: ShearLawSettings = field(default_factory=ShearLawSettings)

    def __post_init__(self) -> None:
        if self.contact_model not in CONTACT_MODELS:
            raise ValueError(f"contact_model must be one of {CONTACT_MODELS}, "
                             f"got {self.contact_model!r}")
        if self.track_model not in TRACK_MODELS:
            raise ValueError(f"track_model must be one of {TRACK_MODELS}, got {self.track_model!r}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"cone must be 'elliptic' or 'pyramidal', got {self.cone!r}")
        if not self.timestep > 0.0 or not self.iterations >= 1 or self.n_rollers < 2:
            raise ValueError("timestep must be > 0, iterations >= 1, n_rollers >= 2")
