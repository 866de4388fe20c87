"""The stability report: plots, ``stability.json`` and the terminal table.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .._pyplot import pyplot
from ..machine import Machine
from ..stability.analysis import (
    OutriggerSweep,
    StabilityResult,
    TiltSweep,
    outrigger_sweep,
    stability_analysis,
    tilt_sweep,
)
from ..stability.measures import (
    CriticalEdge,
    ExternalForce,
    check_force_vector,
    critical_edge_of,
    tipover_angles,
)
from ..stability.support import DIRECTIONS
from ..state import State
from ..terrain import Terrain
from .output import atomic_output_dir, check_output_dir, write_json

__all__ = [
    "format_table",
    "plot_outrigger_sweep",
    "plot_support_polygon",
    "plot_tilt_sweep",
    "stability_report",
]


# ------------------------------------------------------------------- report and table


_LEG_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple")
_DIRECTION_STYLES = ("-", "--", "-.", ":")  # symmetric machines overlay pairs of curves


def plot_support_polygon(result: StabilityResult, path: str | Path, title: str = "") -> None:
    """Top view of the patches, the support polygon, the CoG and the critical edge."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 6))
    poly = result.polygon
    for i in range(4):
        c = poly.patch_corners_a[i]
        ax.fill(c[:, 0], c[:, 1], color=_LEG_COLOURS[i], alpha=0.35,
                label=f"patch {i + 1}")
        ax.annotate(str(i + 1), poly.patch_centres_a[i, :2], ha="center", va="center")
    v = np.vstack([poly.vertices_a, poly.vertices_a[:1]])
    ax.plot(v[:, 0], v[:, 1], "k-", lw=1.2, label="support polygon")
    ce = result.critical_edge
    ax.plot([ce.start_a[0], ce.end_a[0]], [ce.start_a[1], ce.end_a[1]], "r-", lw=3,
            label=f"critical edge (margin {result.static_margin_m:.3f} m)")
    cog = result.mass.cog_a
    ax.plot(cog[0], cog[1], "k*", ms=14, label="centre of gravity")
    H = result.heading_ah
    span = 0.25 * float(np.ptp(poly.vertices_a[:, 0]) + np.ptp(poly.vertices_a[:, 1]))
    ax.annotate("", xy=cog[:2] + span * H[:2, 0], xytext=cog[:2],
                arrowprops={"arrowstyle": "->", "color": "grey"})
    ax.set_aspect("equal")
    ax.set_xlabel("x_A [m]")
    ax.set_ylabel("y_A [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or f"Support polygon seen from above ({result.status})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_tilt_sweep(sweep: TiltSweep, path: str | Path, title: str = "") -> None:
    """Static margin against ground tilt in the four directions, tip-over angles marked."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    deg = np.degrees(sweep.tilts_rad)
    for j, name in enumerate(DIRECTIONS):
        colour = f"C{j}"
        angle = math.degrees(sweep.tipover.as_array()[j])
        ax.plot(deg, sweep.margins_m[j], _DIRECTION_STYLES[j], color=colour, lw=1.8,
                label=f"{name} (tips at {angle:.1f} deg)")
        if deg[0] <= angle <= deg[-1]:
            ax.axvline(angle, color=colour, ls=":", lw=0.9)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("ground tilt [deg]")
    ax.set_ylabel("static margin along gravity [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "Static margin against ground tilt")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_outrigger_sweep(sweep: OutriggerSweep, path: str | Path, title: str = "") -> None:
    """Margins and tip-over angles against track width (outrigger extension)."""
    plt = pyplot()
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    w = sweep.track_width_m
    ax0.plot(w, sweep.static_margin_m, "k-", lw=1.6, label="static margin")
    ax0.plot(w, sweep.lateral_margin_m, "C0--", lw=1.4, label="lateral margin (side edges)")
    ax0.set_ylabel("margin [m]")
    ax0.legend(loc="best", fontsize=8)
    for j, name in enumerate(DIRECTIONS):
        ax1.plot(w, np.degrees(sweep.tipover_rad[:, j]), _DIRECTION_STYLES[j], color=f"C{j}",
                 lw=1.8, label=name)
    ax1.set_ylabel("tip-over angle [deg]")
    ax1.set_xlabel("track width [m]")
    ax1.legend(loc="best", fontsize=8)
    for ax in (ax0, ax1):
        ax.grid(True, alpha=0.3)
    e = sweep.outriggers_m.mean(axis=1)
    if np.ptp(w) > 0 and np.ptp(e) > 0:
        slope, offset = np.polyfit(w, e, 1)  # track width is affine in the extensions
        top = ax0.secondary_xaxis("top", functions=(lambda x: slope * x + offset,
                                                    lambda x: (x - offset) / slope))
        top.set_xlabel("outrigger extension (mean) [m]")
    fig.suptitle(title or "Stability against track width")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _summary(result: StabilityResult, machine: Machine, state: State) -> dict[str, Any]:
    tip = result.tipover
    return {
        "machine": machine.name,
        "state": {
            "position_a": state.position_a.tolist(),
            "rpy_deg": np.degrees(state.rpy).tolist(),
            "alpha_deg": np.degrees(state.alpha).tolist(),
            "outrigger_m": state.outrigger.tolist(),
        },
        "mass_kg": result.mass.total_mass,
        "cog": result.mass.cog_a.tolist(),
        "cog_b": result.mass.cog_b.tolist(),
        "support_polygon": result.polygon.vertices_a.tolist(),
        "support_polygon_legs": (result.polygon.vertex_legs + 1).tolist(),
        "static_margin_m": result.static_margin_m,
        "edge_margins_m": result.static.edge_margins_m.tolist(),
        "fasm": result.fasm,
        "fasm_unit": "N m",
        "fasm_angle_deg": math.degrees(float(np.min(result.force_angle.angles_rad))),
        "fasm_critical_edge": result.force_angle.critical_edge.index,
        "net_force_n": result.force_angle.net_force_a.tolist(),
        "nesm_m": result.nesm_m,
        "nesm_critical_edge": result.energy.critical_edge.index,
        "critical_edge": result.critical_edge.as_dict(),
        "tipover_angles_deg": tip.as_dict_deg(),
        "tipover_critical_edges": dict(zip(DIRECTIONS, tip.critical_edges, strict=True)),
        "tipover_axes": {d: tip.axes_a[j].tolist() for j, d in enumerate(DIRECTIONS)},
        "contact_gaps_m": result.polygon.contact_gaps_m.tolist(),
        "margin_threshold_m": result.margin_threshold_m,
        "status": result.status,
        "flags": list(result.flags),
    }


def stability_report(
    machine: Machine,
    state: State,
    terrain: Terrain | None = None,
    *,
    out_dir: str | Path,
    acceleration_a: np.ndarray | None = None,
    external_force: ExternalForce | None = None,
) -> dict[str, Any]:
    """Compute the stability measures and write them with plots into ``out_dir``.

    Writes (atomically: all or nothing) ``stability.json``,
    ``support_polygon.png``, ``margin_tilt.png`` and ``margin_outrigger.png``.

    Parameters
    ----------
    machine : Machine
    state : State
        Used as given; see :func:`~quadcrawler.stability.rest_on_terrain` to set the crawlers on the
        ground first.
    terrain : Terrain, optional
        Default flat ground.
    out_dir : str or Path
        Output folder (replaced as a whole on success).
    acceleration_a : ndarray, shape (3,), m/s^2, in {A}, optional
    external_force : ExternalForce, optional

    Returns
    -------
    dict
        The content of ``stability.json`` (see ``docs/stability.md``).
    """
    check_output_dir(out_dir)
    result = stability_analysis(machine, state, terrain, acceleration_a=acceleration_a,
                                external_force=external_force)
    tilt = tilt_sweep(machine, state, terrain=terrain)
    outr = outrigger_sweep(machine, state, terrain=terrain)
    data = _summary(result, machine, state)
    axle = tipover_angles(machine, state, terrain, support="axle")
    data["tipover_angles_axle_deg"] = {d: float(np.degrees(getattr(axle, d))) for d in DIRECTIONS}
    data["tipover_angles_axle_note"] = (
        "crawlers pivoting freely about their axles (passive pitch and roll joints): "
        "tipping about the downhill sprocket centres, capped where a crawler rolls onto "
        "its own edge; this is what the MuJoCo plant shows (docs/stability.md)")
    data["acceleration_a"] = (None if acceleration_a is None
                              else check_force_vector(acceleration_a, "acceleration_a").tolist())
    data["external_force"] = (None if external_force is None else {
        "force_a": external_force.force_a.tolist(), "point_a": external_force.point_a.tolist()})
    data["tilt_sweep"] = {
        "tilt_deg": np.degrees(tilt.tilts_rad).tolist(),
        "margin_m": {d: tilt.margins_m[j].tolist() for j, d in enumerate(DIRECTIONS)},
    }
    data["outrigger_sweep"] = {
        "outrigger_m": outr.outriggers_m.tolist(),
        "track_width_m": outr.track_width_m.tolist(),
        "static_margin_m": outr.static_margin_m.tolist(),
        "lateral_margin_m": outr.lateral_margin_m.tolist(),
        "tipover_angles_deg": {d: np.degrees(outr.tipover_rad[:, j]).tolist()
                               for j, d in enumerate(DIRECTIONS)},
    }
    files = ["stability.json", "support_polygon.png", "margin_tilt.png", "margin_outrigger.png"]
    data["files"] = files
    with atomic_output_dir(out_dir) as tmp:
        write_json(tmp / files[0], data)
        plot_support_polygon(result, tmp / files[1], f"Support polygon: {machine.name}")
        plot_tilt_sweep(tilt, tmp / files[2], f"Static margin against ground tilt: {machine.name}")
        plot_outrigger_sweep(outr, tmp / files[3], f"Stability against track width: {machine.name}")
    return data


def format_table(result: StabilityResult) -> str:
    """The stability measures as a plain-text terminal table.

    Parameters
    ----------
    result : StabilityResult

    Returns
    -------
    str
    """
    from io import StringIO

    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"Rollover stability: {result.status}", show_lines=False)
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_column("unit")
    table.add_column("critical edge (legs)")

    def legs(edge: CriticalEdge) -> str:
        return f"{edge.index} ({edge.legs[0]}-{edge.legs[1]})"

    def edge_of(index: int) -> str:
        return legs(critical_edge_of(result.polygon, index)) if index >= 0 else "(other corners)"

    cog = np.round(result.mass.cog_a, 3) + 0.0  # no "-0.000"
    table.add_row("mass", f"{result.mass.total_mass:.1f}", "kg", "")
    table.add_row("centre of gravity {A}", f"{cog[0]:.3f}, {cog[1]:.3f}, {cog[2]:.3f}", "m", "")
    table.add_row("static margin", f"{result.static_margin_m:.3f}", "m",
                  legs(result.critical_edge))
    table.add_row("force-angle measure", f"{result.fasm:.4g}", "N m",
                  legs(result.force_angle.critical_edge))
    table.add_row("energy margin (NESM)", f"{result.nesm_m:.3f}", "m",
                  legs(result.energy.critical_edge))
    for j, name in enumerate(DIRECTIONS):
        table.add_row(f"tip-over angle {name}",
                      f"{math.degrees(result.tipover.as_array()[j]):.2f}", "deg",
                      edge_of(result.tipover.critical_edges[j]))
    if result.flags:
        table.add_row("flags", ", ".join(result.flags), "", "")
    buf = StringIO()
    Console(file=buf, width=100, color_system=None, force_terminal=False).print(table)
    return buf.getvalue()
