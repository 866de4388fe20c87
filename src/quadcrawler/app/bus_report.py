"""The bus commands' run folders: the replay's, a scenario's run on the bus, the DBC file.

``quadcrawler replay`` (:func:`write_replay`: ``metrics.json``,
``commands.png``), ``quadcrawler sil SCENARIO`` (:func:`write_engine_run`:
``metrics.json``, ``truth.csv``, ``attitude.png``), ``quadcrawler machine``
(:func:`write_machine_run`: ``metrics.json``, ``truth.csv``) and ``quadcrawler dbc``
(:func:`write_dbc`, atomically). The runs themselves are
:mod:`quadcrawler.hardware`'s (:func:`~quadcrawler.hardware.replay.replay_log`,
:func:`~quadcrawler.hardware.sil.run_engine_sil`,
:func:`~quadcrawler.hardware.dbc.build_database`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._pyplot import pyplot
from ..errors import InputError
from ..hardware.dbc import build_database
from ..hardware.machine_node import MachineRun
from ..hardware.replay import ReplayResult
from ..hardware.sil import EngineRun
from .output import atomic_output_file, check_output_file, write_json

__all__ = ["write_dbc", "write_engine_run", "write_machine_run", "write_replay"]


def write_replay(result: ReplayResult, out: Path, title: str = "") -> None:
    """``metrics.json`` and ``commands.png`` (the replayed commands) into folder ``out``."""
    write_json(out / "metrics.json", result.metrics())
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for i in range(4):
        axes[0].plot(result.time, result.spool_percent[:, i], label=f"leg {i + 1}")
        axes[1].plot(result.time, result.drive_rad_s[:, i], label=f"leg {i + 1}")
    axes[2].step(result.time, result.safe.astype(int), where="post")
    axes[0].set_ylabel("spool, %")
    axes[1].set_ylabel("drive, rad/s")
    axes[2].set_ylabel("SafeStop")
    axes[2].set_xlabel("log time, s")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title or f"replayed commands (identical: {result.commands_identical})")
    fig.tight_layout()
    fig.savefig(out / "commands.png", dpi=100)
    plt.close(fig)


def write_engine_run(run: EngineRun, out: Path) -> None:
    """``metrics.json``, ``truth.csv`` (the engine's true pose and the node's estimate per
    cycle) and ``attitude.png`` into folder ``out``."""
    write_json(out / "metrics.json", run.metrics)
    tr = run.plant.truth
    n = tr.t.size
    est = np.full((n, 2), np.nan)
    e = run.controller.estimates[:n]
    if e:
        arr = np.array(e, dtype=float).reshape(len(e), 4)
        est[:len(e)] = np.where(arr[:, 3:4] > 0.5, arr[:, 1:3], np.nan)
    table = np.column_stack([tr.t, np.degrees(tr.rpy), tr.position_a, np.degrees(est)])
    np.savetxt(out / "truth.csv", table, delimiter=",", comments="", fmt="%.8g",
               header="t,roll_deg,pitch_deg,yaw_deg,x,y,z,roll_est_deg,pitch_est_deg")
    plt = pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for ax, j, name in ((axes[0], 0, "roll"), (axes[1], 1, "pitch")):
        ax.plot(tr.t, np.degrees(tr.rpy[:, j]), label=f"{name} (truth)")
        ax.plot(tr.t, np.degrees(est[:, j]), label=f"{name} (node's estimate)", lw=0.8)
        ax.set_ylabel(f"{name}, deg")
        ax.legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("t, s")
    axes[0].set_title(f"{run.metrics['scenario']} on the bus ({run.metrics['engine']})")
    fig.tight_layout()
    fig.savefig(out / "attitude.png", dpi=100)
    plt.close(fig)


MACHINE_TRUTH_HEADER = ("t,roll_deg,pitch_deg,yaw_deg,x,y,z,alpha1_deg,alpha2_deg,alpha3_deg,"
                        "alpha4_deg,track_rate1,track_rate2,track_rate3,track_rate4,ecu_state,"
                        "bus_time")
"""Columns of the machine's ``truth.csv``: the course clock (s), the true pose (deg, m in
{A}), hip angles (deg), the sprocket rates the tracks ran at (rad/s), the ECU state code
(``ECU_STATUS.EcuState``) and the cycle's ``time.time`` (s, the bus log's clock)."""


def write_machine_run(run: MachineRun, out: Path, metrics: dict | None = None) -> None:
    """``metrics.json`` and ``truth.csv`` (one row per cycle of the course) into ``out``."""
    write_json(out / "metrics.json", run.metrics() if metrics is None else metrics)
    tr = run.plant.truth
    n = min(tr.t.size, run.row_bus_time.size)
    table = np.column_stack([tr.t[:n], np.degrees(tr.rpy[:n]), tr.position_a[:n],
                             np.degrees(tr.alpha[:n]), tr.sprocket_rate[:n],
                             run.row_state[:n].astype(float), run.row_bus_time[:n]])
    np.savetxt(out / "truth.csv", table, delimiter=",", comments="",
               fmt=["%.8g"] * 15 + ["%d", "%.6f"], header=MACHINE_TRUTH_HEADER)


def write_dbc(path: str | Path, addresses: dict[str, int] | None = None) -> Path:
    """Write the CAN database as a DBC file, atomically.

    A bad path or address raises :class:`~quadcrawler.errors.InputError`.

    Parameters
    ----------
    path : str or Path
        File to write (replaced when it exists).
    addresses : dict of str to int, optional
        The nodes' source addresses (``{"ECU": 0x20}``), others the defaults.

    Returns
    -------
    Path
        The path written.
    """
    out = check_output_file(path)
    try:
        text = build_database(addresses).as_dbc_string()
    except ValueError as exc:
        raise InputError(str(exc), file="<argument>", key="--*-address",
                         value=addresses) from None
    with atomic_output_file(out) as tmp:
        tmp.write_text(text)
    return out
