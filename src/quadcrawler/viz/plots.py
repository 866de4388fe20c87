"""Figures of a run: twist channels (like the paper's Figs. 11-16), pose, inputs, joints.

A run has up to hundreds of thousands of rows; a figure is about a thousand
pixels wide. Each line is drawn from its min/max envelope per pixel column
(:func:`envelope`): the picture is the same (spikes kept), the drawing is
cheap. Figures are built with matplotlib's object API on the Agg canvas (no
``pyplot`` import) and fixed margins (no layout engine).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .._pyplot import pyplot
from ..trajectory import Trajectory

__all__ = [
    "RUN_FIGURES",
    "envelope",
    "plot_inputs",
    "plot_joints",
    "plot_pose",
    "plot_twist",
    "pyplot",
    "write_run_plots",
]

_TWIST_LABELS = (
    ("vx", "m/s"), ("vy", "m/s"), ("vz", "m/s"),
    ("wx (roll rate)", "rad/s"), ("wy (pitch rate)", "rad/s"), ("wz (yaw rate)", "rad/s"),
)
_LEG_LABELS = ("1 front-left", "2 front-right", "3 rear-left", "4 rear-right")


FIGURE_DPI = 110
"""Resolution of the run figures, dots per inch."""

X_TICKS, Y_TICKS = 6, 4
"""Most tick intervals on a run figure's time and value axes. Building and drawing the
tick objects is the larger part of drawing a figure; these draw the four figures in
about 0.9x the time of matplotlib's default (about 9 on these axes)."""

_NICE_STEPS = (1, 2, 2.5, 5, 10)  # matplotlib's AutoLocator's: 0.5, not 0.8, per tick


def envelope(t: np.ndarray, y: np.ndarray, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """A line decimated to its min/max envelope per pixel column.

    Parameters
    ----------
    t : ndarray, shape (n,)
        Increasing abscissae (time, s).
    y : ndarray, shape (n,)
    columns : int
        Pixel columns the axis spans.

    Returns
    -------
    (t_out, y_out) : ndarrays, shape (m,)
        ``t, y`` themselves when ``n <= 4 * columns``; otherwise, per column
        (equal slices of the samples), its smallest and largest value in time
        order, so every extreme (a spike) is drawn. ``m <= 2 * columns + 2``.
        A NaN in a slice is kept (it is what argmin finds).
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    n = t.size
    if n <= 4 * columns:
        return t, y
    chunk = -(-n // columns)  # samples per column, the last column padded with its last value
    padded = np.concatenate([y, np.full(columns * chunk - n, y[-1])]).reshape(columns, chunk)
    base = np.arange(columns) * chunk
    i_lo = base + np.argmin(padded, axis=1)
    i_hi = base + np.argmax(padded, axis=1)
    keep = np.unique(np.concatenate([[0, n - 1], np.minimum(i_lo, n - 1),
                                     np.minimum(i_hi, n - 1)]))
    return t[keep], y[keep]


def _figure(rows: int, cols: int, size: tuple[float, float]):
    """A figure on the Agg canvas with a grid of axes sharing x, and fixed margins."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=size, dpi=FIGURE_DPI)
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False)
    for ax in axes.ravel():  # fewer tick objects to build and draw than the default ~9
        ax.xaxis.set_major_locator(MaxNLocator(nbins=X_TICKS, steps=_NICE_STEPS))
        ax.yaxis.set_major_locator(MaxNLocator(nbins=Y_TICKS, steps=_NICE_STEPS))
    fig.subplots_adjust(left=0.09 if cols == 2 else 0.08, right=0.98, bottom=0.07, top=0.92,
                        wspace=0.28, hspace=0.12)
    return fig, axes


PNG_COMPRESS_LEVEL = 1
"""zlib level of the run figures' PNGs: 1 encodes about 1.5x faster than PIL's default 6
for files about 15 % larger (line plots on white compress well either way)."""


def _save(fig, path: str | Path) -> None:
    fig.savefig(path, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})


def _columns(fig, cols: int) -> int:
    """Pixel columns of one axis of a figure with ``cols`` columns of axes."""
    return max(100, int(fig.get_figwidth() * FIGURE_DPI * 0.9 / cols))


def _floor_ylim(ax, floor: float) -> None:
    """Keep round-off (1e-16) from being blown up to a full-height axis."""
    lo, hi = ax.get_ylim()
    if hi - lo < 2.0 * floor:
        mid = 0.5 * (hi + lo)
        ax.set_ylim(mid - floor, mid + floor)


def _as_dict(traj: Trajectory | Mapping[str, Trajectory]) -> Mapping[str, Trajectory]:
    return {traj.engine: traj} if isinstance(traj, Trajectory) else traj


def plot_twist(
    trajectories: Trajectory | Mapping[str, Trajectory], path: str | Path, title: str = ""
) -> None:
    """The six twist channels in {B}, one axis each, all runs overlaid.

    Parameters
    ----------
    trajectories : Trajectory or mapping of label to Trajectory
    path : str or Path
        PNG file to write.
    """
    fig, axes = _figure(3, 2, (11, 8))
    px = _columns(fig, 2)
    runs = _as_dict(trajectories)
    for k, ax in enumerate(axes.T.ravel()):
        name, unit = _TWIST_LABELS[k]
        for (label, tr), style in zip(runs.items(), ("-", "--", ":", "-."), strict=False):
            ax.plot(*envelope(tr.t, tr.twist_b[:, k], px), style, label=label, lw=1.4)
        ax.set_ylabel(f"{name} [{unit}]")
        ax.grid(True, alpha=0.3)
        _floor_ylim(ax, 1e-3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(title or "Platform twist in {B}")
    _save(fig, path)


def plot_pose(traj: Trajectory, path: str | Path, title: str = "") -> None:
    """Position of {B} in {A} and roll, pitch, yaw over time."""
    fig, axes = _figure(3, 2, (11, 8))
    px = _columns(fig, 2)
    rpy = np.degrees(traj.rpy)
    names = ("x [m]", "y [m]", "z [m]", "roll [deg]", "pitch [deg]", "yaw [deg]")
    series = [traj.position_a[:, 0], traj.position_a[:, 1], traj.position_a[:, 2], *rpy.T]
    for ax, name, y in zip(axes.T.ravel(), names, series, strict=True):
        ax.plot(*envelope(traj.t, y, px), lw=1.4)
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
        _floor_ylim(ax, 1e-2)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title or "Platform pose")
    _save(fig, path)


def plot_inputs(traj: Trajectory, path: str | Path, title: str = "") -> None:
    """Leg joint rates and sprocket rates (like the paper's Figs. 9-10)."""
    fig, axes = _figure(2, 1, (10, 6))
    axes = axes[:, 0]
    px = _columns(fig, 1)
    for i in range(4):
        axes[0].plot(*envelope(traj.t, np.degrees(traj.alpha_rate[:, i]), px),
                     label=_LEG_LABELS[i], lw=1.4)
        axes[1].plot(*envelope(traj.t, traj.sprocket_rate[:, i], px), label=_LEG_LABELS[i],
                     lw=1.4)
    axes[0].set_ylabel("joint rate alpha_dot [deg/s]")
    axes[1].set_ylabel("sprocket rate beta_dot [rad/s]")
    axes[1].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(title or "Inputs")
    _save(fig, path)


def plot_joints(traj: Trajectory, path: str | Path, title: str = "") -> None:
    """Joint angles, the no-slip residual and the contact gaps."""
    fig, axes = _figure(3, 1, (10, 8))
    axes = axes[:, 0]
    px = _columns(fig, 1)
    for i in range(4):
        axes[0].plot(*envelope(traj.t, np.degrees(traj.alpha[:, i]), px), label=_LEG_LABELS[i],
                     lw=1.4)
        axes[2].plot(*envelope(traj.t, 1e3 * traj.gap[:, i], px), label=_LEG_LABELS[i], lw=1.4)
    axes[1].plot(*envelope(traj.t, 1e3 * traj.residual, px), color="k", lw=1.4)
    axes[0].set_ylabel("alpha [deg]")
    axes[1].set_ylabel("no-slip residual [mm/s]")
    axes[2].set_ylabel("contact gap [mm]")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        _floor_ylim(ax, 1e-2)
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(title or "Joints and contact")
    _save(fig, path)


RUN_FIGURES = ("twist", "pose", "inputs", "joints")
"""The figures of a run, in the order :func:`write_run_plots` writes them (``NAME.png``)."""


def write_run_plots(traj: Trajectory, folder: str | Path, name: str = "",
                    figures: Sequence[str] = RUN_FIGURES) -> list[Path]:
    """The figures of one run into ``folder`` (all four unless ``figures`` names fewer).

    Returns the paths written, in :data:`RUN_FIGURES` order.
    """
    unknown = set(figures) - set(RUN_FIGURES)
    if unknown:
        raise ValueError(f"unknown run figure(s) {sorted(unknown)}; the figures are {RUN_FIGURES}")
    folder = Path(folder)
    label = f"{name} ({traj.engine})" if name else traj.engine
    draw = {
        "twist": lambda path: plot_twist(traj, path, f"Platform twist in {{B}}: {label}"),
        "pose": lambda path: plot_pose(traj, path, f"Platform pose: {label}"),
        "inputs": lambda path: plot_inputs(traj, path, f"Inputs: {label}"),
        "joints": lambda path: plot_joints(traj, path, f"Joints and contact: {label}"),
    }
    paths = []
    for fig in RUN_FIGURES:
        if fig in figures:
            paths.append(folder / f"{fig}.png")
            draw[fig](paths[-1])
    return paths
