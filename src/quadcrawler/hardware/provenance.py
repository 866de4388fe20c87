"""Where a bus log came from: the sidecar beside it, and the controller a replay makes of it.

Every bus log written by ``sil``, ``machine`` and ``controller`` gets a JSON
sidecar beside it (``bus.blf`` -> ``bus.blf.json``, written to a temporary
file and renamed, :func:`write_sidecar`) that says what produced it:

- ``written_by``: ``"sil"``, ``"machine"`` or ``"controller"``;
- ``view``: ``"bus"`` (a listener's log of every frame, replayed in
  bus-timestamp order) or ``"node"`` (the controller node's own log: the
  frames in the order the node took them off its bus, its own command frames
  marked as sent, so a replay consumes what the node consumed);
- ``scenario`` (name or file, its content hash), ``machine`` (name, content
  hash of the machine file), ``engine``;
- ``controller``: ``{"kind": "posture", "scenario": ...}`` (the posture
  controller of a scenario, with a hash of its ``control_config``) or
  ``{"kind": "stand-in", "machine": ...}``, or None (a machine's log: the
  controller was elsewhere);
- ``package_version``, ``command_line``, ``start_time`` (ISO 8601, UTC).

:func:`replay_controller` reads it back and makes the controller the run had;
a missing sidecar, or one that disagrees with what the user names
(``--scenario``, ``--machine``) or with the files as they are now, is an
:class:`~quadcrawler.errors.InputError` (one line, exit 2).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import InputError

__all__ = ["LogProvenance", "controller_info", "file_digest", "log_provenance", "package_version",
           "read_sidecar", "replay_controller", "sidecar_path", "write_sidecar"]

FORMAT = "quadcrawler-bus-log-provenance"
VERSION = 1


def package_version() -> str:
    """quadcrawler's version (the root package is loaded whenever this module is)."""
    return str(sys.modules[__name__.split(".")[0]].__version__)


def sidecar_path(log_path: str | Path) -> Path:
    """The sidecar of a log: ``bus.blf`` -> ``bus.blf.json``."""
    p = Path(log_path)
    return p.with_name(p.name + ".json")


def file_digest(path: str | Path | None) -> str | None:
    """SHA-256 of a file's bytes (hex), None for an in-memory source (``"<dict>"``)."""
    if path is None or str(path).startswith("<"):
        return None
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def _config_digest(scenario) -> str:
    from .._files import json_bytes
    from ..control.closed_loop import control_config

    cfg = control_config(scenario)
    data = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else cfg
    return hashlib.sha256(json_bytes(data)).hexdigest()


def _scenario_info(scenario, given: str | None) -> dict:
    return {"name": scenario.name, "given": given if given is not None else scenario.source,
            "source": scenario.source, "sha256": file_digest(scenario.source)}


def _machine_info(machine) -> dict:
    return {"name": machine.name, "source": machine.source, "sha256": file_digest(machine.source)}


def controller_info(scenario=None, machine=None, scenario_given: str | None = None) -> dict:
    """The ``controller`` entry: the posture controller of ``scenario``, or the stand-in of
    ``machine`` (:class:`~quadcrawler.hardware.node.HoldPostureController`)."""
    if scenario is not None:
        return {"kind": "posture", "scenario": _scenario_info(scenario, scenario_given),
                "control_config_sha256": _config_digest(scenario)}
    return {"kind": "stand-in", "machine": _machine_info(machine)}


@dataclass(frozen=True)
class LogProvenance:
    """What a log's sidecar holds (see the module docstring); ``as_dict`` is the JSON."""

    written_by: str
    view: str
    scenario: dict | None
    machine: dict | None
    engine: str | None
    controller: dict | None
    package_version: str
    command_line: list[str]
    start_time: str

    def as_dict(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "written_by": self.written_by,
                "view": self.view, "scenario": self.scenario, "machine": self.machine,
                "engine": self.engine, "controller": self.controller,
                "package_version": self.package_version, "command_line": self.command_line,
                "start_time": self.start_time}


def log_provenance(written_by: str, *, view: str = "bus", scenario=None, machine=None,
                   engine: str | None = None, controller: dict | None = None,
                   scenario_given: str | None = None) -> LogProvenance:
    """The provenance of a log being written now (the command line is this process's)."""
    if machine is None and scenario is not None:
        machine = scenario.machine
    return LogProvenance(
        written_by, view, None if scenario is None else _scenario_info(scenario, scenario_given),
        None if machine is None else _machine_info(machine), engine, controller, package_version(),
        list(sys.argv), _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"))


def write_sidecar(log_path: str | Path, provenance: LogProvenance) -> Path:
    """Write the sidecar of ``log_path`` atomically (a temporary file beside it, renamed)."""
    from .._files import atomic_write, json_bytes

    out = sidecar_path(log_path)
    atomic_write(out, json_bytes(provenance.as_dict()))
    os.chmod(out, 0o644)
    return out


def read_sidecar(log_path: str | Path) -> dict | None:
    """The sidecar's content, None when there is none; unreadable -> :class:`InputError`."""
    p = sidecar_path(log_path)
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"not a readable provenance sidecar: {' '.join(str(exc).split())}",
                         file=p) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError("not a quadcrawler provenance sidecar", file=p, key="format",
                         value=data.get("format") if isinstance(data, dict) else None)
    return data


def _check_file(side: Path, what: str, info: dict) -> None:
    """The file named in the sidecar still has the content it had."""
    want = info.get("sha256")
    if want is None:
        return
    now = file_digest(info.get("source"))
    if now != want:
        raise InputError(f"the {what} file changed since the log was written (or is gone); "
                         "its controller would not be the run's", file=side,
                         key=f"{what}.sha256", value=info.get("source"))


def replay_controller(log_path: str | Path, scenario: str | None = None,
                      machine: str | None = None) -> tuple[Any, str, dict | None]:
    """The controller a replay of ``log_path`` runs, and the log's view.

    Parameters
    ----------
    log_path : str or Path
    scenario, machine : str, optional
        What the user named (``--scenario``, ``--machine``); each must agree
        with the sidecar. Without a sidecar one of them is required (the
        controller is then made from it, the view taken as ``"bus"``).

    Returns
    -------
    controller, str, dict or None
        A fresh controller, ``"bus"`` or ``"node"``, the sidecar (None without one).

    Raises
    ------
    InputError
        No sidecar and nothing named; a sidecar without a controller (a
        machine's log); a disagreement with the arguments or the files.
    """
    from ..machine import load_machine
    from ..scenario import load_scenario
    from .node import HoldPostureController
    from .posture import PostureController

    side = sidecar_path(log_path)
    info = read_sidecar(log_path)
    if info is None:
        if scenario is None and machine is None:
            raise InputError("the log has no provenance sidecar; name its controller with "
                             "--scenario (posture controller) or --machine (stand-in)",
                             file=side)
        if scenario is not None:
            return PostureController(load_scenario(scenario)), "bus", None
        return HoldPostureController.for_machine(load_machine(machine)), "bus", None
    ctl = info.get("controller")
    if not isinstance(ctl, dict):
        raise InputError("the log was written by the machine side and does not say which "
                         "controller drove it; replay the controller's log", file=side,
                         key="controller", value=None)
    view = info.get("view", "bus")
    if ctl.get("kind") == "posture":
        sc = ctl.get("scenario") or {}
        if scenario is not None:
            given = load_scenario(scenario)
            if given.name != sc.get("name") or (sc.get("sha256") is not None and file_digest(
                    given.source) != sc.get("sha256")):
                raise InputError(f"the log was made with the posture controller of scenario "
                                 f"{sc.get('name')!r}, not {scenario!r}", file=side,
                                 key="controller.scenario", value=scenario)
        _check_file(side, "scenario", sc)
        loaded = load_scenario(sc.get("source") if sc.get("sha256") else sc.get("given"))
        m = info.get("machine") or {}
        if machine is not None and load_machine(machine).name != m.get("name"):
            raise InputError(f"the log's machine is {m.get('name')!r}, not {machine!r}",
                             file=side, key="machine", value=machine)
        _check_file(side, "machine", {"source": loaded.machine.source,
                                      "sha256": m.get("sha256")})
        if ctl.get("control_config_sha256") not in (None, _config_digest(loaded)):
            raise InputError("the scenario's [control] settings differ from the run's",
                             file=side, key="controller.control_config_sha256",
                             value=ctl.get("control_config_sha256"))
        return PostureController(loaded), view, info
    if ctl.get("kind") == "stand-in":
        m = ctl.get("machine") or {}
        if scenario is not None:
            raise InputError(f"the log was made with the stand-in controller of machine "
                             f"{m.get('name')!r}, not a scenario's posture controller",
                             file=side, key="controller.kind", value="stand-in")
        if machine is not None and load_machine(machine).name != m.get("name"):
            raise InputError(f"the log's stand-in controller was made for machine "
                             f"{m.get('name')!r}, not {machine!r}", file=side,
                             key="controller.machine", value=machine)
        _check_file(side, "machine", m)
        src = m.get("source") if m.get("sha256") else m.get("name")
        return HoldPostureController.for_machine(load_machine(src)), view, info
    raise InputError("unknown controller kind", file=side, key="controller.kind",
                     value=ctl.get("kind"))
