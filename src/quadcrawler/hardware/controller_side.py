"""The controller node alone on a bus, as its own process: ``quadcrawler controller``.

:func:`run_controller_side` opens the node's bus object, waits for the
machine's first feedback cycle (a controller started before the machine
waits; its run, ``duration`` s, starts there), runs
:func:`~quadcrawler.hardware.node.run_controller` until its duration or a
``stop`` event (SIGINT/SIGTERM in the command), and logs the bus **as the node
saw it** (:class:`NodeLog` through :class:`TappedBus`): every frame the node
took off its bus, in that order, and every frame it sent, marked as sent. A
replay of that log (``view="node"``) consumes exactly what the node consumed,
however the wall-clock cycles of the two processes lined up. The node's
supervisor latches when the machine's feedback stops (10 stale cycles,
100 ms); the metrics say when, from the last feedback frame taken to the
first command frame sent latched (``safe_state_after_last_feedback_ms``).

Before the bus opens, a throwaway copy of the controller runs a few cycles
(:func:`warm_up`), so the first real cycle does not load compiled kernels.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from .can_bus import CanHardware, open_bus
from .codec import FrameCodec
from .node import ControllerNode, ControllerRun, NodeController, NodeSettings, run_controller

if TYPE_CHECKING:  # annotations only
    import can

__all__ = ["NodeLog", "TappedBus", "run_controller_side", "switch_interval", "warm_up"]


@contextmanager
def switch_interval(seconds: float) -> Iterator[None]:
    """Python's thread switch interval set to ``seconds`` inside the block."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    try:
        yield
    finally:
        sys.setswitchinterval(before)


class NodeLog:
    """The controller node's own bus log, written by a thread (the node's cycle only queues).

    Every frame the node takes off its bus is logged as received (``is_rx``),
    every frame it sends as sent, in that order: the log is the node's view
    (``view = "node"`` in its sidecar), which a replay consumes in file order.
    """

    def __init__(self, path: str | Path) -> None:
        import queue

        import can

        self._message = can.Message
        self.logger = can.Logger(str(path))
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.errors = 0
        self.first_error: str | None = None
        self._first_stamp: float | None = None
        self.thread = threading.Thread(target=self._write, name="node-log", daemon=True)
        self.thread.start()

    def put(self, frame: can.Message, sent: bool) -> None:
        """Queue one frame (a sent one is copied: its object may be reused by the sender)."""
        if sent:
            frame = self._message(timestamp=time.time(), arbitration_id=frame.arbitration_id,
                                  is_extended_id=frame.is_extended_id, data=bytes(frame.data),
                                  is_rx=False)
        elif self._first_stamp is not None and frame.timestamp < self._first_stamp:
            # a BLF log counts from its first frame; keep the order, not a negative offset
            frame = self._message(timestamp=self._first_stamp,
                                  arbitration_id=frame.arbitration_id,
                                  is_extended_id=frame.is_extended_id, data=bytes(frame.data))
        if self._first_stamp is None:
            self._first_stamp = frame.timestamp
        frame.channel = None
        self.queue.put(frame)

    def _write(self) -> None:
        while (frame := self.queue.get()) is not None:
            try:
                self.logger(frame)
            except Exception as exc:  # a struct or OS error of the writer
                self.errors += 1
                if self.first_error is None:
                    self.first_error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"

    def close(self) -> None:
        """Write what is queued, then close the file."""
        self.queue.put(None)
        self.thread.join()
        self.logger.stop()


class TappedBus:
    """A python-can bus as the controller node uses it, logged and watched.

    ``recv`` and ``send`` pass through to ``bus``, putting every frame in the
    :class:`NodeLog` (if any) and noting the wall time (``time.time``) of the
    last ``ECU_STATUS`` taken and of the first frame sent after the node
    latched. :meth:`wait_for_feedback` holds the frames that came before the
    machine's first feedback cycle (not yet the node's: they are handed to it,
    and logged, when it starts).
    """

    def __init__(self, bus: can.BusABC, log: NodeLog | None, node: ControllerNode,
                 feedback_id: int) -> None:
        from collections import deque

        self.bus = bus
        self.log = log
        self.node = node
        self.feedback_id = feedback_id
        self._held: deque = deque(maxlen=256)
        self.first_feedback_at: float | None = None
        self.last_feedback_at: float | None = None
        self.latched_sent_at: float | None = None
        self.feedback_before_latch: float | None = None

    def recv(self, timeout: float | None = None) -> can.Message | None:
        frame = self._held.popleft() if self._held else self.bus.recv(timeout=timeout)
        if frame is None:
            return None
        if self.log is not None:
            self.log.put(frame, sent=False)
        if frame.arbitration_id == self.feedback_id:
            self.last_feedback_at = time.time()
        return frame

    def send(self, frame: can.Message, timeout: float | None = None) -> None:
        self.bus.send(frame, timeout)
        if self.log is not None:
            self.log.put(frame, sent=True)
        if self.latched_sent_at is None and self.node.latched is not None:
            self.latched_sent_at = time.time()
            self.feedback_before_latch = self.last_feedback_at

    def wait_for_feedback(self, stop: threading.Event, timeout: float | None = None) -> bool:
        """Take frames (held) until an ``ECU_STATUS`` arrives; False on ``stop`` or timeout."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            frame = self.bus.recv(timeout=0.05)
            if frame is None:
                continue
            self._held.append(frame)
            if frame.arbitration_id == self.feedback_id:
                self.first_feedback_at = time.time()
                return True
        return False


def warm_up(controller: NodeController, cycles: int = 20) -> None:
    """Run a throwaway copy of ``controller`` a few cycles on an empty frame before the bus,
    so its first real cycle does not load compiled kernels (a stall the ECU's 200 ms
    watchdog would see). The copy is dropped; the controller itself is untouched."""
    import copy

    from .can_bus import OperatorInput
    from .interface import empty_frame

    try:
        twin = copy.deepcopy(controller)
        frame = empty_frame()
        for _ in range(cycles):
            if hasattr(twin, "observe"):
                twin.observe(frame)
            twin(frame, OperatorInput(0.0, 0.0, True, True))
    except Exception:  # a controller that cannot be copied or fails on zeros: no warm-up
        pass


def run_controller_side(controller: NodeController, duration: float, *, interface: str,
                        channel: str, log_path: str | Path | None = None,
                        settings: NodeSettings | None = None,
                        stop: threading.Event | None = None,
                        wait_timeout: float | None = None,
                        provenance=None) -> tuple[ControllerRun, dict]:
    """The controller node alone on a bus (a machine's ECU, or an emulator in another process).

    The node waits for the machine's first feedback cycle (an ``ECU_STATUS``
    frame; the frames before it are held for the node), then runs
    :func:`~quadcrawler.hardware.node.run_controller` for ``duration`` s from
    there, or until ``stop`` is set (a signal). The bus is logged as the node
    saw it (:class:`NodeLog`), with its sidecar when ``provenance`` is given.

    Parameters
    ----------
    controller : NodeController
    duration : float, s
        From the first feedback.
    interface, channel : str
    log_path : str or Path, optional
        ``.blf`` or ``.asc``.
    settings : NodeSettings, optional
    stop : threading.Event, optional
        Ends the wait or the run when set.
    wait_timeout : float, s, optional
        Give up waiting for the machine after this long (default: wait until ``stop``).
    provenance : LogProvenance, optional
        Written beside the log (:func:`~quadcrawler.hardware.provenance.write_sidecar`).

    Returns
    -------
    ControllerRun, dict
        The node's run and its metrics: the node's figures, ``log``,
        ``log_errors``, ``waited_for_machine_s``, ``first_feedback_at`` (epoch
        s), ``last_feedback_at``, ``safe_state_sent_at`` (the first command frame
        sent latched), ``last_feedback_before_safe_state_at`` and
        ``safe_state_after_last_feedback_ms`` (from that feedback to that
        frame), ``ended_by``.
    """
    from .provenance import write_sidecar

    stop = stop or threading.Event()
    warm_up(controller)
    node_bus = open_bus(interface, channel)
    log = None
    node = ControllerNode(controller, settings)
    t_open = time.time()
    try:
        if log_path is not None:
            log = NodeLog(log_path)
        tap = TappedBus(node_bus, log, node, FrameCodec().frame_ids["ECU_STATUS"])
        with switch_interval(2e-4):
            came = tap.wait_for_feedback(stop, wait_timeout)
            t_wait = time.time() - t_open
            hw = CanHardware(tap)
            run = run_controller(hw, node, duration if came else 0.0, stop)
    finally:
        try:
            if log is not None:
                log.close()
        finally:
            node_bus.shutdown()
    if log_path is not None and provenance is not None:
        write_sidecar(log_path, provenance)
    m = run.metrics()
    m["log"] = None if log_path is None else str(log_path)
    m["log_errors"] = 0 if log is None else log.errors
    m["log_error"] = None if log is None else log.first_error
    m["log_view"] = "node"
    m["network_events"] = ([] if hw.network is None else  # J1939: claims, contentions
                           [{"t": t, "event": what} for t, what in hw.network.events])
    m["machine_feedback_seen"] = came
    m["waited_for_machine_s"] = t_wait
    m["first_feedback_at"] = tap.first_feedback_at
    m["last_feedback_at"] = tap.last_feedback_at
    m["last_feedback_before_safe_state_at"] = tap.feedback_before_latch
    m["safe_state_sent_at"] = tap.latched_sent_at
    after = None
    if tap.latched_sent_at is not None and tap.feedback_before_latch is not None:
        after = 1e3 * (tap.latched_sent_at - tap.feedback_before_latch)
    m["safe_state_after_last_feedback_ms"] = after
    signum = getattr(stop, "signum", None)  # set by machine_node.stop_on_signals
    m["ended_by"] = ((f"signal {signal.Signals(signum).name}" if signum else "stop")
                     if stop.is_set() else "duration" if came else "no machine")
    return run, m
