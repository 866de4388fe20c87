"""``quadcrawler control``: the controlled and the passive run, their files and plots.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..control.closed_loop import ControlConfig, ControlRun, control_config, run_closed_loop
from ..control.metrics import control_metrics
from ..errors import InputError
from ..scenario import Scenario
from .output import atomic_output_dir, check_output_dir

__all__ = ["run_control", "write_control_outputs"]


# ---------------------------------------------------------------------------
# Plots


def plot_control(controlled: ControlRun, passive: ControlRun, folder: Path,
                 title: str = "", threshold: float | None = None) -> list[Path]:
    """attitude.png, height.png, cylinders.png, margin.png (and estimator.png) into ``folder``."""
    from .._pyplot import pyplot

    plt = pyplot()
    legs = ("1 front-left", "2 front-right", "3 rear-left", "4 rear-right")
    paths = []
    c, p = controlled.trajectory, passive.trajectory
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for ax, k, name in ((axes[0], 0, "roll"), (axes[1], 1, "pitch")):
        ax.plot(p.t, np.degrees(p.rpy[:, k]), "--", color="0.5", lw=1.2, label="passive")
        ax.plot(c.t, np.degrees(c.rpy[:, k]), lw=1.4, label="controlled")
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[1].set_xlabel("t [s]")
    fig.suptitle(f"Attitude: {title}")
    fig.tight_layout()
    paths.append(folder / "attitude.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(1, 1, figsize=(10, 3.5))
    ax.plot(p.t, 1e3 * (passive.height - passive.height_ref), "--", color="0.5", lw=1.2,
            label="passive")
    ax.plot(c.t, 1e3 * (controlled.height - controlled.height_ref), lw=1.4, label="controlled")
    ax.set_ylabel("height error [mm]")  # no line where no reference was set (NaN)
    ax.set_xlabel("t [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.suptitle(f"Height of {{B}} above the terrain under it, minus reference: {title}")
    fig.tight_layout()
    paths.append(folder / "height.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for i in range(4):
        axes[0].plot(c.t, 1e3 * controlled.stroke[:, i], lw=1.3, label=legs[i])
        axes[1].plot(c.t, controlled.flow[:, i] / 1.6666666666666667e-05, lw=1.3,
                     label=legs[i])
        axes[2].plot(c.t, np.degrees(controlled.alpha_rate_cmd[:, i]), lw=1.1, label=legs[i])
    axes[1].plot(c.t, np.sum(np.abs(controlled.flow), axis=1) / 1.6666666666666667e-05, "k:",
                 lw=1.0, label="sum |q|")
    axes[0].set_ylabel("stroke [mm]")
    axes[1].set_ylabel("flow [L/min]")
    axes[2].set_ylabel("alpha_dot cmd [deg/s]")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[1].legend(loc="best", fontsize=8)
    fig.suptitle(f"Cylinders (controlled): {title}")
    fig.tight_layout()
    paths.append(folder / "cylinders.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(1, 1, figsize=(10, 3.5))
    ax.plot(p.t, passive.static_margin, "--", color="0.5", lw=1.2, label="passive")
    ax.plot(c.t, controlled.static_margin, lw=1.4, label="controlled")
    if threshold is not None:
        ax.axhline(threshold, color="r", lw=1.0, ls=":", label="interlock threshold")
    ax.set_ylabel("static margin [m]")
    ax.set_xlabel("t [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.suptitle(f"Static stability margin ({controlled.support} support): {title}")
    fig.tight_layout()
    paths.append(folder / "margin.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    if controlled.estimate is not None:
        paths.append(plot_estimator(controlled, folder, title))
    return paths


def plot_estimator(run: ControlRun, folder: Path, title: str = "") -> Path:
    """estimator.png: the estimated roll and pitch against the truth, their errors with
    the estimator's own 2-sigma band, and the operator's yaw rate against the true one."""
    from .._pyplot import pyplot
    from ..control.metrics import true_yaw_rate

    plt = pyplot()
    tr, e = run.trajectory, run.estimate
    ok = e.ready
    t = tr.t
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for ax, k, est, name in ((axes[0], 0, e.roll, "roll"), (axes[1], 1, e.pitch, "pitch")):
        err = np.degrees(np.where(ok, est - tr.rpy[:, k], np.nan))
        sd = np.degrees(np.sqrt(e.covariance[:, k, k]))
        ax.fill_between(t, -2 * sd, 2 * sd, where=ok, color="C0", alpha=0.2,
                        label="estimator's 2 sigma")
        ax.plot(t, err, lw=1.0, color="C0", label=f"{name} error (estimate - truth)")
        ax.set_ylabel(f"{name} error [deg]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    ax.plot(t, np.degrees(run.yaw_rate_ref), "--", color="0.3", lw=1.2, label="operator")
    ax.plot(t, np.degrees(true_yaw_rate(run)), lw=1.0, label="truth")
    ax.plot(t, np.degrees(np.where(ok, e.yaw_rate, np.nan)), lw=0.8, alpha=0.7,
            label="gyro (bias-corrected)")
    ax.set_ylabel("yaw rate [deg/s]")
    ax.set_xlabel("t [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.suptitle(f"Estimator on sensors, scored against the truth: {title}")
    fig.tight_layout()
    path = folder / "estimator.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_control_outputs(folder: Path, controlled: ControlRun, passive: ControlRun,
                          scenario: Scenario, config: ControlConfig) -> dict[str, Any]:
    """Write every output of a control run into ``folder`` (an existing folder)."""
    from .output import write_json

    metrics = control_metrics(controlled, passive, scenario, config)
    controlled.write_csv(folder / "trajectory.csv")
    passive.write_csv(folder / "passive_trajectory.csv")
    write_json(folder / "metrics.json", metrics)
    plot_control(controlled, passive, folder,
                 f"{scenario.name} ({controlled.trajectory.engine})",
                 scenario.machine.margin_threshold)
    return metrics


# ---------------------------------------------------------------------------
# The command (wired by app/cli.py as ``quadcrawler control``)


def run_control(
    scenario: Scenario,
    out_dir: str | Path,
    engine: str = "mujoco",
    *,
    duration: float | None = None,
) -> dict[str, Any]:
    """``quadcrawler control``: the controlled and the passive run, written to ``out_dir``.

    Parameters
    ----------
    scenario : Scenario
    out_dir : path
        Output folder (checked first, written atomically).
    engine : {"mujoco", "kinematic"}
    duration : float, s, optional
        Run only this long (default the scenario's duration).

    Returns
    -------
    dict
        The metrics written to ``metrics.json``.

    Raises
    ------
    InputError
        A bad output folder or ``duration`` (named as the ``--duration`` argument).
    """
    out_dir = Path(out_dir)
    check_output_dir(out_dir)
    if duration is not None and not (math.isfinite(duration)
                                     and 0.0 < duration <= scenario.duration):
        raise InputError(f"must lie in (0, {scenario.duration:g}] s", file="<argument>",
                         key="--duration", value=duration)
    cfg = control_config(scenario)
    controlled = run_closed_loop(scenario, engine, cfg, duration=duration)
    passive = run_closed_loop(scenario, engine, cfg, passive=True, duration=duration)
    with atomic_output_dir(out_dir) as tmp:
        return write_control_outputs(tmp, controlled, passive, scenario, cfg)
