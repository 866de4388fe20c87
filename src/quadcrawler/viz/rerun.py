"""A run as a Rerun recording (``.rrd``): the 3D scene and the plots on one timeline.

The recording is for looking; ``trajectory.csv`` and ``metrics.json`` stay the
canonical outputs. :func:`write_recording` writes one or more *tracks* (a run
each, on its own entity tree: ``run``; ``controlled`` and ``passive``;
``model/<case>`` and ``plant/<case>``) into one file, atomically. Rerun is
imported inside the functions (``pip install -e ".[viz]"``, pinned to one
minor version: a recording is only promised to open in the next viewer).

Timelines: ``time`` (s, from the CSV's ``t``) and ``row`` (the CSV row index).
Entities of a track with root ``R`` (frames and units in the names; {A} is the
world frame of docs/conventions.md):

- ``R/world/terrain``: the scenario's terrain as a mesh (static);
- ``R/world/platform``: the pose of {B} (translation and rotation in {A}),
  ``R/world/platform/box`` the platform box in {B};
- ``R/world/legs``: a line from each hip to its sprocket centre;
- ``R/world/crawlers``: a box per crawler (length x width x 2 r, centred on the
  axle), turned to the contact frame of the support plane under its patch;
- ``R/world/contacts``, ``R/world/normals``: patch centres and terrain normals;
- ``R/world/support_polygon``, ``R/world/cog_ground``: the support polygon and
  the vertical projection of the centre of gravity, coloured by the static margin;
- ``R/events``: joint-limit, interlock and fault events as text logs at their times;
- ``R/plots/...``: twist (``vx_m_s`` .. ``wz_rad_s``), attitude and height with
  their references, joint angles, sprocket rates, cylinder strokes and flows,
  margins (static, FASM, NESM), per-track slip, estimator error where the CSV
  has ``<name>_est`` columns.

The 3D scene is decimated to :data:`SCENE_RATE_HZ` (and the margins with it,
they need the support polygon); the plots keep every row up to
:data:`SCALAR_RATE_HZ`. What was kept is logged under ``meta/recording`` and
returned in :class:`RecordingSummary`.
"""

from __future__ import annotations

import json
import math
import os
import time as _time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..scenario import Scenario
from ..terrain import FlatTerrain, HeightmapTerrain, SlopeTerrain, StepTerrain, Terrain
from .rerun_read import EntityData, read_recording
from .scene import (
    NORMAL_LENGTH_M,
    SceneFrames,
    decimate,
    leg_columns,
    scene_frames,
    track_slip,
)

__all__ = [
    "SCALAR_RATE_HZ",
    "SCENE_RATE_HZ",
    "EntityData",
    "RecordingSummary",
    "Track",
    "check_recording_path",
    "comparison_tracks",
    "open_viewer",
    "read_recording",
    "recording_blueprint",
    "require_rerun",
    "side_by_side",
    "terrain_mesh",
    "track_from_result",
    "write_recording",
]

SCENE_RATE_HZ = 50.0
"""Rate of the 3D scene and of the stability margins in a recording, Hz."""

SCALAR_RATE_HZ = 200.0
"""Highest rate of the plots, Hz (a 1 kHz run keeps every 5th row; the CSV keeps them all)."""

TERRAIN_CELL_M = 0.1
"""Grid spacing of the terrain mesh, m (a height map keeps its own cells when coarser)."""

TERRAIN_MAX_VERTICES = 250_000
"""Largest terrain mesh; the grid is coarsened to fit."""

TERRAIN_BORDER_M = 4.0
"""Terrain drawn this far beyond the ground the machine covered, m."""

EYE_OFFSET_M = np.array([-9.0, 7.0, 6.0])
"""Where the 3D view's camera starts, from the platform it follows (in {A}), m."""

_COLOURS = {
    "run": (70, 130, 200), "controlled": (70, 130, 200), "passive": (150, 150, 150),
    "model": (70, 130, 200), "plant": (230, 140, 40),
}

_TWIST = (("vx", "m_s"), ("vy", "m_s"), ("vz", "m_s"),
          ("wx", "rad_s"), ("wy", "rad_s"), ("wz", "rad_s"))

_LPM = 1.0 / 1.6666666666666667e-05  # (m^3/s) -> L/min


@dataclass(frozen=True, eq=False)
class Track:
    """One run to record, on its own entity tree.

    Attributes
    ----------
    root : str
        Entity path of its tree (``"run"``, ``"plant/pitch"``, ...).
    scenario : Scenario
        Machine, terrain, outriggers (and the control references).
    columns : mapping of str to ndarray, shape (n,)
        Trajectory columns by CSV name (docs/conventions.md section 6, then
        the engine's extra columns).
    metrics : dict
        The run's ``metrics.json`` (its events are logged).
    offset_a : tuple of float, m
        Where the track's world sits in the recording's {A} (side by side runs).
    colour : tuple of int
        RGB of its platform.
    """

    root: str
    scenario: Scenario
    columns: Mapping[str, np.ndarray]
    metrics: Mapping[str, Any] = field(default_factory=dict)
    offset_a: tuple[float, float, float] = (0.0, 0.0, 0.0)
    colour: tuple[int, int, int] | None = None

    @property
    def rows(self) -> int:
        return int(self.columns["t"].size)


@dataclass(frozen=True)
class RecordingSummary:
    """What :func:`write_recording` wrote.

    Attributes
    ----------
    path : str
    size_bytes : int
    entity_paths : tuple of str
    rows : dict of str to int
        Trajectory rows per track root.
    scene_step, scalar_step : dict of str to int
        Every how many rows the 3D scene and the plots were logged (plus the last row).
    scene_rate_hz, scalar_rate_hz : dict of str to float
        The rates that gives, Hz.
    wall_time_s : float
        Time to compute and write the recording, s.
    """

    path: str
    size_bytes: int
    entity_paths: tuple[str, ...]
    rows: dict[str, int]
    scene_step: dict[str, int]
    scalar_step: dict[str, int]
    scene_rate_hz: dict[str, float]
    scalar_rate_hz: dict[str, float]
    wall_time_s: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "path": self.path, "size_bytes": self.size_bytes, "rows": self.rows,
            "scene_step": self.scene_step, "scalar_step": self.scalar_step,
            "scene_rate_hz": self.scene_rate_hz, "scalar_rate_hz": self.scalar_rate_hz,
            "wall_time_s": self.wall_time_s, "entities": len(self.entity_paths),
        }

    def one_line(self) -> str:
        parts = [f"{root}: {self.rows[root]} rows, scene every {self.scene_step[root]} "
                 f"({self.scene_rate_hz[root]:.4g} Hz), plots every {self.scalar_step[root]} "
                 f"({self.scalar_rate_hz[root]:.4g} Hz)" for root in self.rows]
        return (f"recording {self.path} ({self.size_bytes / 1e6:.2f} MB; "
                + "; ".join(parts) + ")")


def require_rerun(key: str = "--rerun") -> str:
    """The installed rerun-sdk version, or an InputError saying how to install it."""
    try:
        import rerun
    except ImportError:
        raise InputError("needs rerun-sdk: pip install -e \".[viz]\"", file="<argument>",
                         key=key) from None
    return str(rerun.__version__)


def check_recording_path(path: str | Path, key: str = "--rerun", *,
                         in_output: bool = False) -> Path:
    """Refuse a recording path that cannot be written, before any work.

    With ``in_output`` the file goes into an output folder still to be written
    (its folder is checked with it), so only its name and kind are checked here.

    Raises
    ------
    InputError
        Not ending in ``.rrd``, a folder, or in a missing or read-only folder.
    """
    p = Path(path)
    if p.suffix != ".rrd":
        raise InputError("a Rerun recording must end in .rrd", file="<argument>", key=key,
                         value=str(p))
    if p.is_dir():
        raise InputError("is a folder; give the .rrd file to write", file=str(p), key=key)
    if in_output:
        return p
    parent = p.absolute().parent
    if not parent.is_dir():
        raise InputError("folder does not exist", file=str(p), key=key, value=str(parent))
    if not os.access(parent, os.W_OK):
        raise InputError("folder is not writable", file=str(p), key=key, value=str(parent))
    return p


def track_from_result(result: Any, root: str = "run", **kwargs: Any) -> Track:
    """A :class:`Track` from a :class:`~quadcrawler.engines.result.SimulationResult` (in memory).

    The columns are those ``trajectory.csv`` would hold, so a recording made
    here and one made from the written folder (``quadcrawler view``) agree.
    """
    tr = result.trajectory
    table = tr.table()
    cols = {name: table[:, k] for k, name in enumerate(tr.column_names())}
    return Track(root, result.scenario, cols, result.metrics(), **kwargs)


def comparison_tracks(cases: Sequence[tuple[str, Any, Any]]) -> list[Track]:
    """Model and plant runs of several cases: ``model/<case>`` and ``plant/<case>`` trees.

    Parameters
    ----------
    cases : sequence of (name, model result, plant result)
        :class:`~quadcrawler.engines.result.SimulationResult` pairs; each case gets a
        lane of its own along -y, model and plant at the same place (the
        recording shows them in two 3D views side by side).
    """
    tracks = []
    for name, model, plant in cases:
        tracks.append(track_from_result(model, f"model/{name}"))
        tracks.append(track_from_result(plant, f"plant/{name}"))
    return side_by_side(tracks, group=lambda root: root.split("/", 1)[1])


# ---------------------------------------------------------------------------
# Terrain


def _axis(lo: float, hi: float, cell: float, breaks: Sequence[float]) -> np.ndarray:
    n = max(2, int(math.ceil((hi - lo) / cell)) + 1)
    x = np.linspace(lo, hi, n)
    extra = [b for b in breaks if lo < b < hi]
    return np.unique(np.concatenate([x, extra])) if extra else x


def terrain_mesh(terrain: Terrain, bounds_xy: tuple[float, float, float, float],
                 cell: float = TERRAIN_CELL_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The terrain over ``bounds_xy`` as a triangle mesh (heights from ``Terrain.height``).

    Parameters
    ----------
    terrain : Terrain
    bounds_xy : (x_min, x_max, y_min, y_max), m, in {A}
    cell : float, m
        Grid spacing; a height map uses its own cell when coarser, and a step
        gets vertices on its edges.

    Returns
    -------
    vertices_a : ndarray, shape (v, 3), m, in {A}
    triangles : ndarray of uint32, shape (f, 3)
    normals_a : ndarray, shape (v, 3)
        Unit upward terrain normals at the vertices.
    """
    x0, x1, y0, y1 = bounds_xy
    if isinstance(terrain, HeightmapTerrain):
        cell = max(cell, terrain.cell)
    elif isinstance(terrain, FlatTerrain | SlopeTerrain):
        cell = max(cell, 0.5)  # a plane needs few vertices
    area = (x1 - x0) * (y1 - y0)
    cell = max(cell, math.sqrt(area / TERRAIN_MAX_VERTICES))
    breaks: list[float] = []
    if isinstance(terrain, StepTerrain):
        breaks = [terrain.x0 - 1e-3, terrain.x0, terrain.x0 + terrain.ramp,
                  terrain.x0 + terrain.ramp + 1e-3]
    xs = _axis(x0, x1, cell, breaks)
    ys = _axis(y0, y1, cell, [])
    gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    z = terrain.height(xy)
    normals = terrain.normal(xy)
    nx = xs.size
    j, i = np.meshgrid(np.arange(ys.size - 1), np.arange(nx - 1), indexing="ij")
    a = (j * nx + i).ravel()
    b, c, d = a + 1, a + nx, a + nx + 1
    tri = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    return np.column_stack([xy, z]), tri.astype(np.uint32), normals


def _terrain_colours(z: np.ndarray) -> np.ndarray:
    """Soil-like colours by height: dark brown low, sand high, RGB uint8."""
    lo, hi = float(np.min(z)), float(np.max(z))
    u = (z - lo) / (hi - lo) if hi - lo > 1e-6 else np.full_like(z, 0.5)
    low, high = np.array([95, 75, 55]), np.array([205, 185, 145])
    return (low + u[:, None] * (high - low)).astype(np.uint8)


def _bounds(tracks: Sequence[Track]) -> dict[str, tuple[float, float, float, float]]:
    out = {}
    for tr in tracks:
        reach = 0.5 * float(np.max(tr.scenario.machine.platform_size)) + TERRAIN_BORDER_M
        x, y = tr.columns["x"], tr.columns["y"]
        out[tr.root] = (float(np.min(x)) - reach, float(np.max(x)) + reach,
                        float(np.min(y)) - reach, float(np.max(y)) + reach)
    return out


def side_by_side(tracks: Sequence[Track], group: Any = None) -> list[Track]:
    """The tracks with their worlds set apart along -y of {A}, one lane per group.

    Parameters
    ----------
    tracks : sequence of Track
    group : callable, optional
        Track root -> lane name (default: each root its own lane); tracks of one
        lane share a place (``model/pitch`` and ``plant/pitch`` drawn in two views).
    """
    import dataclasses

    group = group or (lambda root: root)
    bounds = _bounds(tracks)
    lanes: dict[str, float] = {}
    width = max(b[3] - b[2] for b in bounds.values()) + 1.0
    out = []
    for tr in tracks:
        lane = lanes.setdefault(group(tr.root), -width * len(lanes))
        out.append(dataclasses.replace(tr, offset_a=(0.0, lane, 0.0)))
    return out


# ---------------------------------------------------------------------------
# Writing


def _margin_colours(margin: np.ndarray, threshold: float) -> np.ndarray:
    """Red at or below zero, amber at the machine's threshold, green from twice it."""
    u = np.clip(margin / max(2.0 * threshold, 1e-9), 0.0, 1.0)
    red, amber, green = np.array([220, 40, 30]), np.array([240, 170, 20]), np.array([40, 170, 60])
    lo = red + np.clip(2.0 * u, 0.0, 1.0)[:, None] * (amber - red)
    col = np.where((u < 0.5)[:, None], lo, amber + np.clip(2.0 * u - 1.0, 0.0, 1.0)[:, None]
                   * (green - amber))
    return col.astype(np.uint8)


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape((*R.shape[:-2], 4))


class _Writer:
    """Logs tracks into one recording stream, remembering the entity paths."""

    def __init__(self, rec: Any) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self.paths: list[str] = []
        self.style: tuple[str, tuple[int, int, int]] | None = None

    def _index(self, t: np.ndarray, rows: np.ndarray) -> list[Any]:
        rr = self.rr
        return [rr.TimeColumn("time", duration=np.asarray(t, dtype=float)),
                rr.TimeColumn("row", sequence=np.asarray(rows, dtype=np.int64))]

    def columns(self, path: str, t: np.ndarray, rows: np.ndarray, cols: Any) -> None:
        self.rec.send_columns(path, indexes=self._index(t, rows), columns=cols)
        self.paths.append(path)

    def scalar(self, path: str, t: np.ndarray, rows: np.ndarray, values: np.ndarray) -> None:
        # a value the run did not compute (an empty CSV cell, NaN: the controller's
        # height reference while its estimate initialises) is left out, not drawn
        values = np.asarray(values, float)
        ok = np.isfinite(values)
        if not ok.all():
            t, rows, values = np.asarray(t)[ok], np.asarray(rows)[ok], values[ok]
        self.columns(path, t, rows, self.rr.Scalars.columns(scalars=values))
        if self.style is not None:  # a short legend name; in the twist views (one channel
            # each, one series per track) the track's colour, as its platform
            root, colour = self.style
            leaf = path.split("/plots/", 1)[1].split("/", 1)[-1]
            if "/plots/twist/" in path:
                lines = self.rr.SeriesLines(colors=[colour], names=[root])
            else:
                lines = self.rr.SeriesLines(names=[f"{root} {leaf}"])
            self.rec.log(path, lines, static=True)

    def static(self, path: str, archetype: Any) -> None:
        self.rec.log(path, archetype, static=True)
        self.paths.append(path)

    # -- the scene ------------------------------------------------------------
    def scene(self, tr: Track, fr: SceneFrames, bounds: tuple[float, float, float, float],
              colour: tuple[int, int, int]) -> None:
        rr = self.rr
        R = f"{tr.root}/world"
        m = tr.scenario.machine
        nf = fr.t.size
        if any(tr.offset_a):
            self.static(R, rr.Transform3D(translation=tr.offset_a))
        verts, tri, normals = terrain_mesh(tr.scenario.terrain, bounds)
        self.static(f"{R}/terrain", rr.Mesh3D(vertex_positions=verts, triangle_indices=tri,
                                              vertex_normals=normals,
                                              vertex_colors=_terrain_colours(verts[:, 2])))
        self.columns(f"{R}/platform", fr.t, fr.rows, rr.Transform3D.columns(
            translation=fr.position_a, quaternion=_quat_xyzw(fr.R_ab)))
        self.static(f"{R}/platform/box", rr.Boxes3D(
            half_sizes=[0.5 * np.asarray(m.platform_size)], colors=[colour],
            fill_mode="solid"))
        legs = np.stack([fr.hips_a, fr.sprockets_a], axis=2).reshape(-1, 2, 3)
        self.columns(f"{R}/legs", fr.t, fr.rows, rr.LineStrips3D.columns(
            strips=legs, radii=np.full(legs.shape[0], 0.06, np.float32),
            colors=np.tile(np.array(colour, np.uint8), (legs.shape[0], 1))).partition([4] * nf))
        self.static(f"{R}/crawlers", rr.Boxes3D.from_fields(
            half_sizes=fr.crawler_half_sizes, colors=[(40, 40, 40)] * 4, fill_mode="solid",
            labels=["1 FL", "2 FR", "3 RL", "4 RR"]))
        self.columns(f"{R}/crawlers", fr.t, fr.rows, rr.Boxes3D.columns(
            centers=fr.sprockets_a.reshape(-1, 3),
            quaternions=_quat_xyzw(fr.crawler_R_ac).reshape(-1, 4)).partition([4] * nf))
        self.columns(f"{R}/contacts", fr.t, fr.rows, rr.Points3D.columns(
            positions=fr.contacts_a.reshape(-1, 3)).partition([4] * nf))
        self.static(f"{R}/contacts", rr.Points3D.from_fields(
            radii=[0.07] * 4, colors=[(250, 250, 250)] * 4))
        self.columns(f"{R}/normals", fr.t, fr.rows, rr.Arrows3D.columns(
            origins=fr.contacts_a.reshape(-1, 3),
            vectors=(NORMAL_LENGTH_M * fr.normals_a).reshape(-1, 3)).partition([4] * nf))
        self.static(f"{R}/normals", rr.Arrows3D.from_fields(colors=[(255, 255, 255)] * 4))
        strips = [np.vstack([p, p[:1]]) for p in fr.polygons_a]
        self.columns(f"{R}/support_polygon", fr.t, fr.rows,
                     rr.LineStrips3D.columns(strips=strips).partition([1] * nf))
        self.static(f"{R}/support_polygon", rr.LineStrips3D.from_fields(
            radii=[0.03], colors=[(255, 220, 0)]))
        self.columns(f"{R}/cog_ground", fr.t, fr.rows, rr.Points3D.columns(
            positions=fr.cog_ground_a,
            colors=_margin_colours(fr.static_margin_m, m.margin_threshold)))
        self.static(f"{R}/cog_ground", rr.Points3D.from_fields(radii=[0.12]))

    # -- the plots ------------------------------------------------------------
    def plots(self, tr: Track, fr: SceneFrames, rows: np.ndarray) -> None:
        c, P = tr.columns, f"{tr.root}/plots"
        t = c["t"][rows]
        for name, unit in _TWIST:
            self.scalar(f"{P}/twist/{name}_{unit}", t, rows, c[name][rows])
        for name in ("roll", "pitch"):
            self.scalar(f"{P}/attitude/{name}_deg", t, rows, np.degrees(c[name][rows]))
        self.scalar(f"{P}/height/z_m", t, rows, c["z"][rows])
        if "height" in c:
            self.scalar(f"{P}/height/above_terrain_m", t, rows, c["height"][rows])
        if "height_ref" in c:
            self.scalar(f"{P}/height/reference_m", t, rows, c["height_ref"][rows])
            ref = _attitude_refs(tr.scenario)
            for name, value in zip(("roll", "pitch"), ref, strict=True):
                self.scalar(f"{P}/attitude/{name}_ref_deg", t, rows,
                            np.full(t.size, math.degrees(value)))
        alpha = leg_columns(c, "alpha")[rows]
        sprocket = leg_columns(c, "sprocket_rate")[rows]
        for i in range(4):
            self.scalar(f"{P}/joints/alpha{i + 1}_deg", t, rows, np.degrees(alpha[:, i]))
            self.scalar(f"{P}/sprocket_rate/track{i + 1}_rad_s", t, rows, sprocket[:, i])
        if "stroke1" in c:
            stroke, flow = leg_columns(c, "stroke")[rows], leg_columns(c, "flow")[rows]
            for i in range(4):
                self.scalar(f"{P}/cylinders/stroke{i + 1}_m", t, rows, stroke[:, i])
                self.scalar(f"{P}/cylinders/flow{i + 1}_lpm", t, rows, flow[:, i] * _LPM)
        slip = track_slip(tr.scenario, c, rows)
        for i in range(4):
            self.scalar(f"{P}/slip/track{i + 1}/longitudinal_m_s", t, rows, slip[:, i, 0])
            self.scalar(f"{P}/slip/track{i + 1}/lateral_m_s", t, rows, slip[:, i, 1])
        self.scalar(f"{P}/slip/residual_m_s", t, rows, c["residual"][rows])
        for name in sorted(k for k in c if k.endswith("_est") and k[:-4] in c):
            self.scalar(f"{P}/estimator/{name[:-4]}_error", t, rows,
                        c[name][rows] - c[name[:-4]][rows])
        self.scalar(f"{P}/margins/static_m", fr.t, fr.rows, fr.static_margin_m)
        self.scalar(f"{P}/margins/fasm_n_m", fr.t, fr.rows, fr.fasm_n_m)
        self.scalar(f"{P}/margins/nesm_m", fr.t, fr.rows, fr.nesm_m)
        self.scalar(f"{P}/margins/threshold_m", fr.t[[0, -1]], fr.rows[[0, -1]],
                    np.full(2, tr.scenario.machine.margin_threshold))

    def events(self, tr: Track) -> None:
        rr = self.rr
        events = _events(tr.metrics)
        path = f"{tr.root}/events"
        self.rec.set_time("time", duration=0.0)
        self.rec.log(path, rr.TextLog(
            f"{tr.root}: {tr.scenario.name} on {tr.metrics.get('engine', '?')}, "
            f"{tr.rows} rows", level="INFO"))
        for t, level, text in events:
            self.rec.set_time("time", duration=t)
            self.rec.log(path, rr.TextLog(text, level=level))
        self.rec.reset_time()
        self.paths.append(path)


def _attitude_refs(scenario: Scenario) -> tuple[float, float]:
    from ..control import control_config

    cfg = control_config(scenario)
    return cfg.roll_ref, cfg.pitch_ref


def _events(metrics: Mapping[str, Any]) -> list[tuple[float, str, str]]:
    """(t in s, level, text) of the joint-limit, interlock and fault events in ``metrics``."""
    out = []
    for e in metrics.get("joint_limit_events") or []:
        out.append((float(e["t_start_s"]), "WARN",
                    f"leg {e['leg']} held at its {e['limit']} limit {e['angle_deg']:.1f} deg "
                    f"until {e['t_end_s']:.3f} s"))
    for e in metrics.get("interlock_events") or []:
        level = "WARN" if e.get("action") == "stop_and_level" else "INFO"
        out.append((float(e["t_s"]), level,
                    f"interlock {e.get('action')}: static margin {e.get('margin_m', 0):.3f} m"))
    for e in metrics.get("fault_events") or []:
        leg = f" leg {e['leg']}" if e.get("leg") is not None else ""
        evidence = json.dumps(e.get("evidence", {}), default=str)
        out.append((float(e.get("t", e.get("t_s", 0.0))), "ERROR",
                    f"fault {e.get('kind')}{leg}: {evidence}"))
    return sorted(out, key=lambda x: x[0])


def recording_blueprint(tracks: Sequence[Track], comparison: bool = False, *,
                        active_tab: int = 0, playback_speed: float | None = None) -> Any:
    """The viewer layout: 3D view(s) and events on the left, tabs of plots over the whole run.

    Parameters
    ----------
    tracks : sequence of Track
    comparison : bool
        One 3D view per top-level tree (``model`` beside ``plant``).
    active_tab : int
        Plot tab shown first: 0 twist (the first case's, in a comparison), 1 attitude
        and margins, 2 legs, 3 slip.
    playback_speed : float, optional
        Of the time panel (the README's still uses 40 to show a moment mid-run).

    Returns
    -------
    rerun.blueprint.Blueprint
        Saved into every recording as its default; ``.save(app_id, path)``
        writes it as an ``.rbl`` file the viewer opens beside a recording.
    """
    import rerun as rr
    import rerun.blueprint as rrb

    roots = [tr.root for tr in tracks]
    tops = sorted({r.split("/")[0] for r in roots})
    def eye(tr: Track) -> Any:  # behind and left of the machine's start, following it
        start = np.array([tr.columns[k][0] for k in ("x", "y", "z")]) + tr.offset_a
        return rrb.EyeControls3D(position=start + EYE_OFFSET_M, look_target=start,
                                 eye_up=(0.0, 0.0, 1.0),
                                 tracking_entity=f"/{tr.root}/world/platform")

    if comparison:
        first = {top: next(tr for tr in tracks if tr.root.split("/")[0] == top) for top in tops}
        scenes = [rrb.Spatial3DView(origin="/", contents=f"/{top}/**", name=f"{top} 3D",
                                    eye_controls=eye(first[top])) for top in tops]
    else:
        scenes = [rrb.Spatial3DView(origin="/", name="scene", eye_controls=eye(tracks[-1]))]
    t_end = max(float(tr.columns["t"][-1]) for tr in tracks)
    whole = rrb.archetypes.TimeAxis(view_range=rr.TimeRange(
        start=rr.TimeRangeBoundary.absolute(seconds=0.0),
        end=rr.TimeRangeBoundary.absolute(seconds=t_end)))

    def series(group: str, name: str) -> Any:
        return rrb.TimeSeriesView(name=name, contents=[f"/{r}/plots/{group}/**" for r in roots],
                                  axis_x=whole)

    def twist(group: Sequence[str], name: str) -> Any:
        return rrb.Vertical(*[rrb.TimeSeriesView(
            name=n, contents=[f"/{r}/plots/twist/{n}_{u}" for r in group], axis_x=whole)
            for n, u in _TWIST], name=name)

    if comparison:  # one twist tab per case: its model and its plant, side by side
        cases = list(dict.fromkeys(r.split("/", 1)[-1] for r in roots))
        twists = [twist([r for r in roots if r.split("/", 1)[-1] == c], f"twist {c}")
                  for c in cases]
    else:
        twists = [twist(roots, "twist")]
    plots = rrb.Tabs(
        *twists,
        rrb.Vertical(series("attitude", "roll, pitch (deg)"), series("height", "height (m)"),
                     rrb.TimeSeriesView(name="static margin, NESM (m)", axis_x=whole, contents=[
                         f"/{r}/plots/margins/{k}" for r in roots
                         for k in ("static_m", "nesm_m", "threshold_m")]),
                     rrb.TimeSeriesView(name="force-angle measure (N m)", axis_x=whole,
                                        contents=[f"/{r}/plots/margins/fasm_n_m" for r in roots]),
                     name="attitude, margins"),
        rrb.Vertical(series("cylinders", "cylinders"), series("joints", "joints (deg)"),
                     series("sprocket_rate", "sprocket rates (rad/s)"), name="legs"),
        rrb.Vertical(series("slip", "slip per track (m/s)"),
                     *([series("estimator", "estimator error")] if any(
                         k.endswith("_est") for tr in tracks for k in tr.columns) else []),
                     name="slip"),
        active_tab=active_tab + len(twists) - 1 if active_tab else 0,
    )
    logs = rrb.TextLogView(name="events", origin="/")
    left = rrb.Vertical(*scenes, logs, row_shares=[3] * len(scenes) + [1])
    return rrb.Blueprint(rrb.Horizontal(left, plots, column_shares=[3, 2]),
                         rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", timeline="time",
                                       playback_speed=playback_speed))


def write_recording(
    path: str | Path,
    tracks: Sequence[Track],
    *,
    scene_rate_hz: float = SCENE_RATE_HZ,
    scalar_rate_hz: float | None = SCALAR_RATE_HZ,
    comparison: bool = False,
    application_id: str = "quadcrawler",
) -> RecordingSummary:
    """Write ``tracks`` into one Rerun recording at ``path`` (atomically).

    Parameters
    ----------
    path : path
        The ``.rrd`` file (written beside, then renamed).
    tracks : sequence of Track
        The runs, each on its own entity tree (roots must differ).
    scene_rate_hz : float, Hz
        Rate of the 3D scene and the stability margins.
    scalar_rate_hz : float or None, Hz
        Highest rate of the plots (None: every row).
    comparison : bool
        Lay out one 3D view per top-level tree (``model`` beside ``plant``).
    application_id : str

    Returns
    -------
    RecordingSummary
    """
    import rerun as rr

    t0 = _time.perf_counter()
    out = Path(path)
    roots = [tr.root for tr in tracks]
    if len(set(roots)) != len(roots):
        raise ValueError(f"track roots must differ, got {roots}")
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    rec = rr.RecordingStream(application_id, recording_id=f"{application_id}-{out.stem}",
                             send_properties=False)
    summary: dict[str, dict[str, Any]] = {k: {} for k in ("rows", "ss", "ps", "sr", "pr")}
    try:
        rec.save(tmp, default_blueprint=recording_blueprint(tracks, comparison))
        w = _Writer(rec)
        rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # {A}: z up
        bounds = _bounds(tracks)
        for tr in tracks:
            t = tr.columns["t"]
            scene_rows, scene_step = decimate(t, scene_rate_hz)
            plot_rows, plot_step = decimate(t, scalar_rate_hz)
            frames = scene_frames(tr.scenario, tr.columns, scene_rows)
            colour = tr.colour or _COLOURS.get(tr.root.split("/")[0], (70, 130, 200))
            w.scene(tr, frames, bounds[tr.root], colour)
            w.style = (tr.root, colour)
            w.plots(tr, frames, plot_rows)
            w.style = None
            w.events(tr)
            dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
            summary["rows"][tr.root] = tr.rows
            summary["ss"][tr.root] = scene_step
            summary["ps"][tr.root] = plot_step
            summary["sr"][tr.root] = 1.0 / (scene_step * dt) if dt > 0 else 0.0
            summary["pr"][tr.root] = 1.0 / (plot_step * dt) if dt > 0 else 0.0
        meta = {"rerun_sdk": rr.__version__,
                "timelines": {"time": "s, the CSV's t", "row": "the CSV row index"},
                "decimation": {
                    root: {"rows": summary["rows"][root],
                           "scene_every_rows": summary["ss"][root],
                           "scene_rate_hz": summary["sr"][root],
                           "plots_every_rows": summary["ps"][root],
                           "plots_rate_hz": summary["pr"][root],
                           "last_row_always": True} for root in roots},
                "note": "the recording is for looking; trajectory.csv and metrics.json are "
                        "the canonical outputs"}
        w.static("meta/recording", rr.TextDocument(json.dumps(meta, indent=2),
                                                   media_type="text/markdown"))
        rec.flush()
        rec.disconnect()
        os.replace(tmp, out)
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    return RecordingSummary(
        path=str(out), size_bytes=out.stat().st_size, entity_paths=tuple(dict.fromkeys(w.paths)),
        rows=summary["rows"], scene_step=summary["ss"], scalar_step=summary["ps"],
        scene_rate_hz=summary["sr"], scalar_rate_hz=summary["pr"],
        wall_time_s=_time.perf_counter() - t0,
    )


def open_viewer(path: str | Path, *, web: bool = False) -> None:
    """Open a recording in the Rerun viewer (native, or served to the web viewer with ``web``).

    Never called by the tests. The viewer runs in its own process (the
    ``rerun`` command installed with rerun-sdk); the web viewer blocks until
    interrupted.
    """
    import shutil
    import subprocess
    import sys

    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if web:  # serves until interrupted; the viewer prints its address
        subprocess.run([exe, "--web-viewer", str(path)], check=False)
    else:
        subprocess.Popen([exe, str(path)])
