"""Reading a run's output folder back (``quadcrawler view``): checked at the boundary.

A folder written by ``simulate`` or ``control`` holds ``trajectory.csv`` and
``metrics.json`` (whose ``scenario`` names the scenario it ran); a control
folder also holds ``passive_trajectory.csv``. :func:`load_run_folder` turns it
into the :class:`~quadcrawler.viz.rerun.Track` objects a recording is made of;
every problem is an :class:`~quadcrawler.errors.InputError` naming the file,
the key (column) and the value.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..scenario import Scenario, load_scenario
from ..trajectory import CSV_COLUMNS, read_trajectory_csv

__all__ = ["load_run_folder", "read_metrics", "read_trajectory_columns"]


MAY_BE_EMPTY = frozenset({"height_ref", "static_margin", "roll_over_margin"})
"""Columns of a control run's ``trajectory.csv`` that are empty where the controller
computed no value (its estimate initialising; docs/control.md, "No invented values")."""


def read_trajectory_columns(path: Path) -> dict[str, np.ndarray]:
    """A trajectory CSV as columns by header name, checked.

    The project's one CSV reader (:func:`quadcrawler.trajectory.read_trajectory_csv`):
    the columns of docs/conventions.md section 6 present, finite and in range,
    times increasing; then every other column must be finite too (a recording
    plots them), except those of :data:`MAY_BE_EMPTY`, whose empty cells (values a
    run did not compute) the recording leaves out.

    Raises
    ------
    InputError
        Naming the file, the row and the column, and the value.
    """
    if not path.is_file():
        raise InputError("file not found", file=str(path))
    cols = read_trajectory_csv(path, CSV_COLUMNS)
    if cols["t"].size < 2:
        raise InputError("needs at least two rows", file=str(path), key="t",
                         value=int(cols["t"].size))
    for name, values in cols.items():
        if name in MAY_BE_EMPTY:
            continue
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise InputError("expected a finite number", file=str(path),
                             key=f"row[{int(bad[0]) + 1}].{name}", value=float(values[bad[0]]))
    return cols


def read_metrics(path: Path) -> dict[str, Any]:
    """``metrics.json``, checked to be a JSON object with a ``scenario`` name."""
    if not path.is_file():
        raise InputError("file not found", file=str(path))
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"not valid JSON: {exc}", file=str(path)) from None
    if not isinstance(data, dict):
        raise InputError("expected a JSON object", file=str(path), value=type(data).__name__)
    name = data.get("scenario")
    if not isinstance(name, str) or not name:
        raise InputError("expected the scenario's name (a string)", file=str(path),
                         key="scenario", value=name)
    return data


def _events_ok(metrics: dict[str, Any], path: Path) -> None:
    """Event lists, when present, hold objects with finite times."""
    for key, tkey in (("joint_limit_events", "t_start_s"), ("interlock_events", "t_s"),
                      ("fault_events", "t")):
        events = metrics.get(key)
        if events is None:
            continue
        if not isinstance(events, list):
            raise InputError("expected a list", file=str(path), key=key,
                             value=type(events).__name__)
        for i, e in enumerate(events):
            t = e.get(tkey) if isinstance(e, dict) else None
            if not isinstance(t, int | float) or isinstance(t, bool) or not math.isfinite(t):
                raise InputError("expected an event with a finite time", file=str(path),
                                 key=f"{key}[{i}].{tkey}", value=t)


def load_run_folder(run_dir: str | Path, scenario: str | Path | Scenario | None = None,
                    ) -> list[Any]:
    """The tracks of a run folder: ``run`` (simulate), or ``controlled`` and ``passive``.

    Parameters
    ----------
    run_dir : path
        Output folder of ``quadcrawler simulate`` or ``quadcrawler control``.
    scenario : name, path or Scenario, optional
        The scenario it ran (default: the one ``metrics.json`` names, which
        must be a shipped name or a file path).

    Returns
    -------
    list of Track
    """
    from .rerun import Track, side_by_side

    folder = Path(run_dir)
    if not folder.is_dir():
        raise InputError("is not a folder (give a run's output folder)", file=str(folder))
    metrics_path = folder / "metrics.json"
    metrics = read_metrics(metrics_path)
    _events_ok(metrics, metrics_path)
    if isinstance(scenario, Scenario):
        sc = scenario
    elif scenario is not None:
        sc = load_scenario(scenario)
    else:
        try:
            sc = load_scenario(metrics["scenario"])
        except InputError:
            raise InputError("names no shipped scenario nor a scenario file; give it with "
                             "--scenario", file=str(metrics_path), key="scenario",
                             value=metrics["scenario"]) from None
    machine = metrics.get("machine")
    if machine is not None and machine != sc.machine.name:
        raise InputError(f"the run's machine differs from scenario {sc.name!r}'s "
                         f"({sc.machine.name!r})", file=str(metrics_path), key="machine",
                         value=machine)
    columns = read_trajectory_columns(folder / "trajectory.csv")
    passive = folder / "passive_trajectory.csv"
    if isinstance(metrics.get("passive"), dict) and passive.is_file():
        pm = dict(metrics["passive"], engine=metrics.get("engine"))
        return side_by_side([Track("controlled", sc, columns, metrics),
                             Track("passive", sc, read_trajectory_columns(passive), pm)])
    return [Track("run", sc, columns, metrics)]
