"""Replay a logged bus run: the recorded frames into a fresh controller node, commands compared.

The log (BLF or ASC, written by python-can's ``Logger`` during the run) is
read with ``can.LogReader`` and put in bus-timestamp order (the order frames
were sent on ``virtual``; the logger's own queue may hold a frame after the
command sent in answer to it). Every recorded ``VALVE_CMD`` frame marks one
controller cycle: the frames logged before it that the live node had not yet
taken are fed to a new :class:`~quadcrawler.hardware.can_bus.ControllerEndpoint`
the way :meth:`~quadcrawler.hardware.can_bus.CanHardware.wait_feedback` takes
them (up to the end of a feedback cycle, else all of them: a cycle without
feedback), the node computes its command, and the two frames it encodes are
compared byte for byte with the recorded ``VALVE_CMD`` and ``DRIVE_CMD``.
Since the node's decisions depend only on the frames and the cycle count,
a run replays identically on the same machine and versions
(``commands_identical``). The node's first cycles send nothing (the J1939-81
hold-off: 250 ms after its Address Claimed, :class:`~quadcrawler.hardware.can_bus.
CanHardware`): before the first recorded command every logged feedback cycle but the
last is one held cycle, run and its command discarded (``held_cycles``). Held
cycles that got no feedback leave no trace in a log; they are not replayed, which
changes nothing the node decides (before the first feedback a cycle without it does
nothing; after it, a held cycle asks the controller for nothing, and only a gap of
``stale_cycles`` would latch). A cycle whose feedback arrived between the node's
deadline and its send could be assigned differently; that is the one race
a listener's log cannot resolve (docs/hardware.md). A controller node's own log
(``view="node"``, written by ``quadcrawler controller``: the frames in the order
the node took them off its bus, its own command frames marked as sent) has no
such race: it is replayed in file order, its sent command frames are the record,
and command frames it received (its own echo on ``udp_multicast``, another
sender's) are input like any other frame.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from .can_bus import ControllerEndpoint
from .codec import PGN_SA_MASK
from .node import ControllerNode, NodeController, NodeSettings

if TYPE_CHECKING:  # annotations only: python-can and cantools load when a bus is used
    import can
    from cantools.database.can import Database

__all__ = ["ReplayResult", "active_codes", "log_diagnostics", "read_log", "replay_log"]


def read_log(path: str | Path) -> list[can.Message]:
    """All frames of a BLF or ASC log, in order; missing or malformed -> :class:`InputError`."""
    import can

    file = Path(path)
    if not file.is_file():
        raise InputError("no such file" if not file.exists() else "is not a file", file=file)
    if file.suffix.lower() not in (".blf", ".asc"):
        raise InputError("expected a .blf or .asc bus log", file=file, value=file.suffix)
    try:
        frames = [m for m in can.LogReader(str(file)) if not m.is_error_frame]
    except Exception as exc:  # BLFParseError, ValueError, struct.error, UnicodeError, ...
        raise InputError(f"not a readable bus log: {' '.join(str(exc).split())[:120]}",
                         file=file) from None
    if not frames:
        raise InputError("holds no CAN frames", file=file)
    return frames


@dataclass
class ReplayResult:
    """The replayed cycles and how they compare with the record.

    Attributes
    ----------
    frames : int
        Frames in the log.
    cycles : int
        Controller cycles replayed (recorded ``VALVE_CMD`` frames).
    mismatches : int
        Command frames whose identifier or bytes differ from the record.
    first_mismatch : dict or None
    spool_percent : ndarray, shape (cycles, 4), %
    drive_rad_s : ndarray, shape (cycles, 4), rad/s
    safe : ndarray, shape (cycles,), bool
    time : ndarray, shape (cycles,), s
        Log time of each recorded ``VALVE_CMD`` from the first frame.
    latched : str or None
        The replayed node's latch reason.
    diagnostics : tuple of dict
        Every DTC of the log's DM1 messages (:func:`log_diagnostics`), in order.
    held_cycles : int
        Node cycles run before the first recorded command (the J1939 hold-off: their
        commands were not sent; see :func:`replay_log`).
    """

    frames: int
    cycles: int
    command_frames: int
    mismatches: int
    first_mismatch: dict | None
    spool_percent: np.ndarray
    drive_rad_s: np.ndarray
    safe: np.ndarray
    time: np.ndarray
    latched: str | None
    diagnostics: tuple = ()
    held_cycles: int = 0

    @property
    def commands_identical(self) -> bool:
        """Every recorded command frame reproduced bit for bit."""
        return self.mismatches == 0 and self.command_frames == 2 * self.cycles > 0

    def metrics(self) -> dict:
        return {"commands_identical": self.commands_identical, "frames": self.frames,
                "cycles": self.cycles, "held_cycles": self.held_cycles,
                "command_frames": self.command_frames,
                "mismatches": self.mismatches, "first_mismatch": self.first_mismatch,
                "latched": self.latched, "dm1": list(self.diagnostics),
                "dm1_codes": active_codes(self.diagnostics)}


def log_diagnostics(frames: list) -> tuple[dict, ...]:
    """The DTCs of every DM1 in ``frames`` (single-frame or over BAM,
    :func:`~quadcrawler.hardware.j1939.decode_dm1_frames`): ``t_s`` (from the first
    frame), ``source`` (its address), ``spn``, ``fmi``, ``oc`` and the project's ``key``
    for the code (:data:`~quadcrawler.hardware.j1939.FAULT_CODES`; ``"no active faults"``
    for a DM1 that lists none, None for a code the table does not hold)."""
    from .j1939 import FAULT_CODES, decode_dm1_frames

    if not frames:
        return ()
    t0 = min(f.timestamp for f in frames)
    keys = {(c.spn, c.fmi): c.key for c in FAULT_CODES}
    out = []
    for t, source, spn, fmi, oc in decode_dm1_frames(sorted(frames, key=lambda f: f.timestamp)):
        key = "no active faults" if spn == 0 and fmi == 0 else keys.get((spn, fmi))
        out.append({"t_s": round(t - t0, 4), "source": f"0x{source:02X}", "spn": spn,
                    "fmi": fmi, "oc": oc, "key": key})
    return tuple(out)


def active_codes(diagnostics: tuple[dict, ...]) -> list[dict]:
    """Each code the DM1s raised, once: ``source``, ``spn``, ``fmi``, ``key``, ``first_s``
    (its first DM1) and ``messages`` (how many DM1s listed it)."""
    seen: dict[tuple, dict] = {}
    for d in diagnostics:
        if d["spn"] == 0 and d["fmi"] == 0:
            continue
        k = (d["source"], d["spn"], d["fmi"])
        if k not in seen:
            seen[k] = {"source": d["source"], "spn": d["spn"], "fmi": d["fmi"],
                       "key": d["key"], "first_s": d["t_s"], "messages": 0}
        seen[k]["messages"] += 1
    return list(seen.values())


def replay_log(path: str | Path, controller: NodeController,
               settings: NodeSettings | None = None,
               db: Database | None = None, view: str = "bus") -> ReplayResult:
    """Replay the log at ``path`` through ``controller`` (a fresh one, as in the run).

    Parameters
    ----------
    path : str or Path
        ``.blf`` or ``.asc`` log of a run.
    controller : callable
        ``controller(frame, operator) -> ActuatorCommand``, made as for the run.
    settings : NodeSettings, optional
        The node's settings in the run.
    db : cantools database, optional
    view : str
        ``"bus"`` (a listener's log: bus-timestamp order, every command frame is
        the record) or ``"node"`` (the node's own log: file order, its sent
        command frames are the record).
    """
    # bus time order: a frame reaches the logger's queue after the other receivers', so a
    # command sent in answer to a frame can be logged before it; the bus timestamps (taken
    # when sending on virtual, the kernel's receive times on socketcan) keep the causal order
    if view not in ("bus", "node"):
        raise ValueError(f"view must be 'bus' or 'node', got {view!r}")
    frames = read_log(path)
    if view == "bus":
        frames.sort(key=lambda f: f.timestamp)
    settings = settings or NodeSettings()
    ep = ControllerEndpoint(db, stale_cycles=settings.stale_cycles)
    node = ControllerNode(controller, settings)
    valve_id = ep.codec.frame_ids["VALVE_CMD"]
    drive_id = ep.codec.frame_ids["DRIVE_CMD"]
    pending: deque = deque()
    expected_drive: list = []
    spool, drive, safe, times = [], [], [], []
    mismatches = 0
    command_frames = 0
    first = None
    t0 = frames[0].timestamp

    def compare(recorded, replayed) -> None:
        nonlocal mismatches, first
        if (recorded.arbitration_id != replayed.arbitration_id
                or bytes(recorded.data) != bytes(replayed.data)):
            mismatches += 1
            if first is None:
                first = {"cycle": len(times) - 1, "id": f"0x{recorded.arbitration_id:08X}",
                         "recorded": bytes(recorded.data).hex(),
                         "replayed": bytes(replayed.data).hex()}

    status_key = ep.codec.frame_ids["ECU_STATUS"] & PGN_SA_MASK
    held = 0
    for frame in frames:
        if view == "node" and frame.is_rx:
            pending.append(frame)  # what the node received, its own echo included
        elif frame.arbitration_id == valve_id and frame.is_extended_id:
            if not times:  # the first command: the cycles held back before it
                held = _held_cycles(ep, node, pending, status_key)
            burst = False
            while pending and not burst:
                burst = ep.accept(pending.popleft())
            cmd = node.cycle(ep, burst)
            valve, drv = ep.encode(cmd)
            times.append(frame.timestamp - t0)
            spool.append(cmd.spool_percent)
            drive.append(cmd.drive_rad_s)
            safe.append(cmd.safe)
            command_frames += 1
            compare(frame, valve)
            expected_drive.append(drv)
        elif frame.arbitration_id == drive_id and frame.is_extended_id:
            command_frames += 1
            if expected_drive:
                compare(frame, expected_drive.pop(0))
            else:
                mismatches += 1
        else:
            pending.append(frame)
    mismatches += len(expected_drive)  # recorded VALVE_CMD without its DRIVE_CMD
    n = len(times)
    return ReplayResult(len(frames), n, command_frames, mismatches, first,
                        np.array(spool).reshape(n, 4), np.array(drive).reshape(n, 4),
                        np.array(safe, dtype=bool), np.array(times), node.latched,
                        log_diagnostics(frames), held)


def _held_cycles(ep: ControllerEndpoint, node: ControllerNode, pending: deque,
                 status_key: int) -> int:
    """Run the node's cycles held back by the J1939 hold-off (its commands not sent) on
    the frames logged before its first command: one cycle per feedback cycle, every one
    but the last (that one the first command answers), each command discarded; the
    number of cycles run."""
    statuses = sum(1 for f in pending if f.is_extended_id
                   and f.arbitration_id & PGN_SA_MASK == status_key)
    held = 0
    while statuses > 1:
        burst = False
        while pending:
            f = pending.popleft()
            is_status = f.is_extended_id and f.arbitration_id & PGN_SA_MASK == status_key
            burst = ep.accept(f)
            if is_status:
                statuses -= 1
                if burst:
                    break
        node.cycle(ep, burst, held=True)
        held += 1
    return held
