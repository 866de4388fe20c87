"""Nodes on the bus: the controller node (supervisor + controller) and a scripted operator.

:class:`ControllerNode` turns one controller cycle into an
:class:`~quadcrawler.hardware.interface.ActuatorCommand`, from nothing but
what a :class:`~quadcrawler.hardware.can_bus.ControllerEndpoint` holds, so a
replay of recorded frames takes the same decisions. Its supervisor latches
the safe state (valves closed, ``SafeStop`` set, drives ramped to zero at
``stop_deceleration``) when

- no feedback cycle completed, or a feedback message was not fresh, for
  ``stale_cycles`` (10) cycles = 100 ms at 100 Hz (after the first feedback);
- ``checksum_limit`` (3) frames of one message in a row failed their checksum;
- ``alive_limit`` (3) frames of one message in a row repeated their alive counter;
- the bus failed under it (``bus_error``, set by :func:`run_controller`);
- the controller itself answered with its safe state (``ActuatorCommand.safe``).

The latch holds until the node is made anew; a controller with a ``latch(reason)``
method (:class:`~quadcrawler.hardware.posture.PostureController`) is latched with
it. When the operator's deadman is released, its frames are stale, or the
feedback is not usable (no ``ECU_STATUS`` yet, or the IMU, hip or sprocket
channel not valid: a message never received or stale, a group flagged invalid by
the ECU), the node makes a controlled stop: valves closed and drives ramped to
zero at ``stop_deceleration``, without latching; the controller is asked for a
command only with usable feedback. A controller with an ``observe(frame)``
method is handed every new feedback cycle's frame whatever the node does
(the estimator keeps up through a stop).
Drive commands are always slew-limited to ``stop_deceleration``.

:func:`run_controller` runs a node on a :class:`CanHardware` at 100 Hz: each
cycle waits for the ECU's feedback cycle (its ``ECU_STATUS`` frame), phase-
locked to it, and sends the commands right after; a cycle with no feedback
by half a period past the expected time sends the commands anyway. A
deadline miss is a cycle whose commands went out later than half a period
after the expected feedback (one period, for a cycle that gave up waiting).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..hydraulics.system import HydraulicSystem
from .actuators import ValveParams, drive_command, spool_from_joint_rate
from .can_bus import CanHardware, ControllerEndpoint, OperatorInput
from .interface import ActuatorCommand, SensorFrame
from .j1939 import GUARD_REJECTS, node_fault_keys
from .loop import latency_summary, paused_gc

_NO_FAULTS: list[str] = []  # never appended to

__all__ = [
    "ControllerNode",
    "ControllerRun",
    "HoldPostureController",
    "NodeController",
    "NodeSettings",
    "ScriptedOperator",
    "command_latency",
    "run_controller",
]

_ZEROS4 = (0.0, 0.0, 0.0, 0.0)


class NodeController(Protocol):
    """What the controller node runs each cycle: ``controller(frame, operator) -> command``.

    Any callable of this shape (:class:`HoldPostureController`,
    :class:`~quadcrawler.hardware.posture.PostureController`); the node also
    calls ``latch(reason)`` and ``observe(frame)`` when the controller has
    them (see the module docstring). Not the posture law itself
    (:class:`quadcrawler.control.controller.Controller`), which a
    ``PostureController`` wraps.
    """

    def __call__(self, frame: SensorFrame, operator: OperatorInput, /) -> ActuatorCommand:
        ...


@dataclass(frozen=True)
class NodeSettings:
    """Controller-node timing and supervisor settings (s, cycles, rad/s^2).

    Not the posture controller's settings
    (:class:`quadcrawler.control.controller.ControllerSettings`).
    """

    period: float = 0.01
    stale_cycles: int = 10
    checksum_limit: int = 3
    alive_limit: int = 3
    stop_deceleration: float = 4.0
    phase_gain: float = 0.2


@dataclass
class HoldPostureController:
    """The stand-in controller until the posture controller is wired behind the bus.

    Holds the hip angles read in the first valid frame (a proportional law on
    ``alpha``, through :func:`~quadcrawler.hardware.actuators.spool_from_joint_rate`)
    and maps the operator's ``vx``, ``wz`` to skid-steer sprocket rates
    ``beta_dot_i = (vx - wz y_i) / r_i`` with ``y_i`` the lateral hip position in {B}.

    Parameters
    ----------
    hydraulics : HydraulicSystem
    hip_y : ndarray, shape (4,), m, in {B}
    sprocket_radius : ndarray, shape (4,), m
    valve : ValveParams
    gain : float, 1/s
    """

    hydraulics: HydraulicSystem
    hip_y: np.ndarray
    sprocket_radius: np.ndarray
    valve: ValveParams = field(default_factory=ValveParams)
    gain: float = 2.0
    target: np.ndarray | None = None

    @classmethod
    def for_machine(cls, machine, valve: ValveParams | None = None) -> HoldPostureController:
        from ..machine import machine_hydraulics

        hyd = machine_hydraulics(machine)
        return cls(hyd, np.array(machine.hips_b)[:, 1], np.array(machine.sprocket_radii),
                   valve or ValveParams.for_hydraulics(hyd))

    def __call__(self, frame: SensorFrame, op: OperatorInput) -> ActuatorCommand:
        alpha = frame.alpha
        if self.target is None:
            self.target = alpha.copy()
        rate = self.gain * (self.target - alpha)
        spool = spool_from_joint_rate(self.valve, self.hydraulics, alpha, rate)
        beta = (op.forward_speed - op.yaw_rate * self.hip_y) / self.sprocket_radius
        return ActuatorCommand(spool, drive_command(self.valve, beta))


class ControllerNode:
    """One controller cycle from the endpoint's state: supervisor, controller, ramps.

    Parameters
    ----------
    controller : callable
        ``controller(frame, operator) -> ActuatorCommand``; called only with
        usable feedback while not latched. Optional methods: ``observe(frame)``
        (every new feedback cycle) and ``latch(reason)`` (the node latched).
    settings : NodeSettings, optional
    """

    def __init__(self, controller: NodeController, settings: NodeSettings | None = None) -> None:
        self.controller = controller
        self.settings = settings or NodeSettings()
        self.latched: str | None = None
        self.events: list[tuple[int, str]] = []
        self.drive = np.zeros(4)
        self.had_feedback = False
        self.cycles_without_feedback = 0
        self.max_cycles_without_feedback = 0
        self.stopping = False
        self.cycles_held = 0
        """Cycles run while held (the J1939 hold-off; see :meth:`cycle`)."""
        self._slew = self.settings.stop_deceleration * self.settings.period
        self._observe = getattr(controller, "observe", None)

    def latch(self, cycle: int, reason: str) -> None:
        """Enter the safe state (once; the first reason is kept), and latch the controller's."""
        if self.latched is None:
            self.latched = reason
            self.events.append((cycle, f"latched: {reason}"))
            latch = getattr(self.controller, "latch", None)
            if latch is not None:
                latch(reason)

    def fault_keys(self) -> list[str]:
        """The node's active J1939 fault keys (its latch, the sensor guards' rejects, the
        controller's own ``monitor_keys`` where it has them)."""
        rejects = getattr(getattr(self.controller, "estimate", None), "consecutive_rejects", None)
        extra = getattr(self.controller, "monitor_keys", None)
        if self.latched is None and not extra and (not rejects or max(rejects) < GUARD_REJECTS):
            return _NO_FAULTS  # the usual case, allocation-free
        return node_fault_keys(self.latched, rejects) + list(extra or ())

    def _supervise(self, ep: ControllerEndpoint, burst: bool) -> None:
        s = self.settings
        if burst and self.cycles_without_feedback >= 2:
            self.events.append((ep.cycle, f"feedback late by {self.cycles_without_feedback} "
                                "cycles"))
        self.cycles_without_feedback = 0 if burst else self.cycles_without_feedback + 1
        self.max_cycles_without_feedback = max(self.max_cycles_without_feedback,
                                               self.cycles_without_feedback)
        self.had_feedback |= burst
        if self.had_feedback and (self.cycles_without_feedback > s.stale_cycles
                                  or ep.any_stale()):
            self.latch(ep.cycle, "feedback stale")
        for name, n in ep.checksum_in_row.items():
            if n >= s.checksum_limit:
                self.latch(ep.cycle, f"{name}: {n} checksum failures in a row")
        for name, n in ep.alive.repeats_in_row.items():
            if n >= s.alive_limit:
                self.latch(ep.cycle, f"{name}: alive counter stopped")

    def _ramp(self, target) -> np.ndarray:
        """The drive commands one slew step towards ``target`` (rad/s; a new array)."""
        step = self._slew
        drive = self.drive.tolist()
        for i in range(4):
            d = drive[i]
            drive[i] = d + min(max(float(target[i]) - d, -step), step)
        self.drive = np.array(drive)
        return self.drive

    def _stop(self, safe: bool) -> ActuatorCommand:
        return ActuatorCommand.stop(self._ramp(_ZEROS4), safe=safe)

    def cycle(self, ep: ControllerEndpoint, burst: bool,
              held: bool | None = None) -> ActuatorCommand:
        """The command of one cycle; ``burst``: a feedback cycle completed in it.

        ``held``: the cycle's commands are kept off the bus (the J1939 hold-off after
        the address claim; default: the endpoint's network part says so,
        :attr:`~quadcrawler.hardware.j1939.AddressClaim.holding`). A held cycle
        supervises and observes as any other, but asks the controller for nothing: its
        command is the stop (valves closed, drives zero), never sent.
        """
        self._supervise(ep, burst)
        fb = ep.feedback()
        observe = self._observe
        if burst and observe is not None and fb.ecu_state != "NO_FEEDBACK":
            observe(fb.frame)
        if held is None:
            net = ep.network
            held = net is not None and net.claim.holding
        if held:
            self.cycles_held += 1
            cmd = self._stop(self.latched is not None)
        elif self.latched is not None or not self.had_feedback:
            cmd = self._stop(self.latched is not None)
        else:
            op = ep.operator()
            stop = not (op.fresh and op.deadman and fb.usable)
            if stop != self.stopping:
                why = ("deadman released" if op.fresh and not op.deadman else
                       "operator stale" if not op.fresh else
                       "sensors not valid: " + ", ".join(fb.flags))
                self.events.append((ep.cycle, f"controlled stop ({why})" if stop
                                    else "drive enabled"))
                self.stopping = stop
            if stop:
                cmd = self._stop(False)
            else:
                wanted = self.controller(fb.frame, op)
                if not (np.isfinite(wanted.spool_percent).all()
                        and np.isfinite(wanted.drive_rad_s).all()):
                    # nothing non-finite reaches a valve: latch and stop instead
                    self.latch(ep.cycle, "non-finite command from the controller")
                    cmd = self._stop(True)
                elif getattr(wanted, "safe", False):
                    self.latch(ep.cycle, "controller safe state")
                    cmd = self._stop(True)
                else:
                    cmd = ActuatorCommand(wanted.spool_percent, self._ramp(wanted.drive_rad_s))
        ep.end_cycle()
        return cmd


@dataclass
class ScriptedOperator:
    """An operator station playing a series of (time, vx, wz, deadman), held between points.

    Parameters
    ----------
    time : ndarray, shape (n,), s
    forward_speed : ndarray, shape (n,), m/s
    yaw_rate : ndarray, shape (n,), rad/s
    deadman : ndarray, shape (n,), bool
    """

    time: np.ndarray
    forward_speed: np.ndarray
    yaw_rate: np.ndarray
    deadman: np.ndarray

    def values(self, t: float) -> dict[str, float]:
        """The ``OPERATOR_CMD`` signal values at time ``t`` (s), zero-order hold."""
        k = max(int(np.searchsorted(self.time, t, side="right")) - 1, 0)
        return {"ForwardSpeed": float(self.forward_speed[k]), "YawRate": float(self.yaw_rate[k]),
                "Deadman": float(bool(self.deadman[k]))}


@dataclass
class ControllerRun:
    """What a controller-node run did: counts, latencies, timing, the latch.

    ``latency_s``: from the bus timestamp of each feedback cycle's ``ECU_STATUS``
    frame to the last command frame sent; ``work_s``: from the node taking that
    frame off its bus to the same send (the node's own share).
    """

    cycles: int
    deadline_misses: int
    frames_sent: int
    frames_received: int
    checksum_errors: int
    lost_frames: int
    repeated_frames: int
    cycles_without_feedback: int
    max_feedback_gap_s: float
    elapsed_s: float
    latency_s: np.ndarray
    work_s: np.ndarray
    latched: str | None
    events: list[tuple[int, str]]
    error: str | None
    cycles_held: int = 0
    """Cycles whose commands the J1939 hold-off kept off the bus (the first 250 ms)."""

    def metrics(self) -> dict:
        """The run's figures as a JSON-ready dict (latencies in ms)."""
        out = {"cycles": self.cycles, "rate_hz": self.cycles / self.elapsed_s
               if self.elapsed_s > 0 else 0.0, "deadline_misses": self.deadline_misses,
               "frames_sent": self.frames_sent, "frames_received": self.frames_received,
               "checksum_errors": self.checksum_errors, "lost_frames": self.lost_frames,
               "repeated_frames": self.repeated_frames,
               "cycles_without_feedback": self.cycles_without_feedback,
               "cycles_held": self.cycles_held,
               "max_feedback_gap_ms": 1e3 * self.max_feedback_gap_s,
               "latched": self.latched, "error": self.error,
               "events": [f"cycle {c}: {t}" for c, t in self.events]}
        out.update(latency_summary(self.latency_s))
        out.update({f"pickup_to_send_{k[len('latency_'):]}": v
                    for k, v in latency_summary(self.work_s).items()})
        return out


def run_controller(hw: CanHardware, node: ControllerNode, duration: float,
                   stop: threading.Event | None = None,
                   silent_after: float | None = None) -> ControllerRun:
    """Run ``node`` on ``hw`` at the node's rate for ``duration`` s (monotonic clock).

    Parameters
    ----------
    hw : CanHardware
    node : ControllerNode
    duration : float, s
    stop : threading.Event, optional
        Ends the run when set.
    silent_after : float, s, optional
        Stop sending (keep the bus open) after this long: the fault of a
        controller whose application hangs.
    """
    import can

    n = int(round(duration / node.settings.period)) + 2
    latency = np.empty(n)  # preallocated: the loop allocates no arrays
    work = np.empty(n)
    with paused_gc():
        return _controller_loop(hw, node, n, stop, silent_after, latency, work, can.CanError)


def _controller_loop(hw, node, n, stop, silent_after, latency, work,
                     can_error) -> ControllerRun:
    s = node.settings
    period = s.period
    n_lat = 0
    misses = 0
    cycles = 0
    no_feedback = 0
    max_gap = 0.0
    error = None
    t0 = time.monotonic()
    expected: float | None = None
    last_arrival: float | None = None
    ep = hw.endpoint
    hw.serve_network(t0, [], start=True)  # the J1939 address claim
    while cycles < n - 2 and not (stop is not None and stop.is_set()):
        now = time.monotonic()
        if silent_after is not None and now - t0 >= silent_after:
            break
        if expected is not None and expected < now - 2.0 * period:
            expected = now  # far behind (a stall): lock again rather than spin
        deadline = now + period if expected is None else expected + 0.5 * period
        held_before = hw.cycles_held
        try:  # the bus may fail under the node while it waits or while it sends
            arrival = hw.wait_feedback(deadline)
            cmd = node.cycle(ep, arrival is not None)
            hw.write(cmd)
        except can_error as exc:
            error = f"CAN bus error on the controller side: {' '.join(str(exc).split())}"
            node.latch(ep.cycle, "bus_error")
            break
        sent = time.monotonic()
        sent_wall = time.time()
        cycles += 1
        if arrival is None:
            no_feedback += 1
            if expected is not None:
                expected += period
        else:
            if hw.cycles_held == held_before:  # a cycle held back sent nothing to time
                # from the frame's bus timestamp (it includes time queued while the node
                # was busy); the pickup time where that stamp is not on the wall clock's
                # scale
                from_stamp = sent_wall - hw.feedback_stamp
                latency[n_lat] = from_stamp if 0.0 <= from_stamp < 10.0 else sent - arrival
                work[n_lat] = sent - arrival
                n_lat += 1
            if last_arrival is not None:
                max_gap = max(max_gap, arrival - last_arrival)
            last_arrival = arrival
            if expected is None:
                expected = arrival + period
            else:
                err = float(np.clip(arrival - expected, -0.25 * period, 0.25 * period))
                expected += period + s.phase_gain * err
        # the commands are due half a period after the expected feedback; a cycle that gave up
        # waiting (counted in cycles_without_feedback) has half a period more to send them
        if sent > deadline + (0.0 if arrival is not None else 0.5 * period):
            misses += 1
        if not hw.serve_network(time.monotonic(), node.fault_keys()):  # after the timing
            node.latch(ep.cycle, "address claim lost")
            error = "J1939 address claim lost: " + hw.network.claim.events[-1][1]
            break
    return ControllerRun(cycles, misses, hw.frames_sent, ep.frames_received, ep.checksum_errors,
                         ep.alive.lost, ep.alive.repeats, no_feedback, max_gap,
                         time.monotonic() - t0, latency[:n_lat].copy(), work[:n_lat].copy(),
                         node.latched, list(node.events), error, hw.cycles_held)


def command_latencies(frames, status_id: int, command_ids: set[int] | frozenset[int]
                      ) -> tuple[list[float], int]:
    """Each answered feedback cycle's latency (s) by :func:`command_latency`'s rule, in bus
    time order, and the number of unanswered cycles (from the first command frame on: the
    feedback before it is the controller's J1939 hold-off, or before it started)."""
    lat: list[float] = []
    unanswered = 0
    t_status: float | None = None
    t_last: float | None = None
    commanding = False

    def close() -> None:
        nonlocal unanswered
        if t_status is not None:
            if t_last is None:
                unanswered += commanding
            else:
                lat.append(t_last - t_status)

    for f in sorted(frames, key=lambda f: f.timestamp):
        if not f.is_extended_id:
            continue
        if f.arbitration_id == status_id:
            close()
            t_status, t_last = f.timestamp, None
        elif f.arbitration_id in command_ids:
            commanding = True
            if t_status is not None:
                t_last = f.timestamp
    close()
    return lat, unanswered


def command_latency(frames, status_id: int, command_ids: set[int] | frozenset[int]) -> dict:
    """The node's latency from bus timestamps: each feedback cycle's ``ECU_STATUS`` to the
    last command frame sent before the next one.

    Measured on the bus (python-can's frame timestamps in a log: the send times on
    ``virtual``, the receiving socket's times on ``udp_multicast`` and ``socketcan``),
    not by the node's own clock, so it holds what the node's self-reported
    ``latency_*`` cannot see (its send queue, the bus, the other process).

    Parameters
    ----------
    frames : iterable of can.Message
        A bus log (any order; sorted by timestamp here).
    status_id : int
        Identifier of ``ECU_STATUS``.
    command_ids : set of int
        Identifiers of the node's command frames (``VALVE_CMD``, ``DRIVE_CMD``).

    Returns
    -------
    dict
        ``bus_latency_median_ms`` / ``_p99_ms`` / ``_max_ms`` (None without an answered
        cycle), ``bus_cycles_answered`` and ``bus_cycles_unanswered`` (an ``ECU_STATUS``
        no command frame followed before the next, once the commands began).
    """
    lat, unanswered = command_latencies(frames, status_id, command_ids)
    summary = latency_summary(np.array(lat))
    out = {f"bus_{k}": v for k, v in summary.items()}
    out["bus_cycles_answered"] = len(lat)
    out["bus_cycles_unanswered"] = unanswered
    return out
