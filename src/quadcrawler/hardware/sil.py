"""Both sides of the bus in one run: ECU emulator + operator, controller node, bus logger.

:func:`run_bus` opens one bus object per node on the same python-can channel
(on ``virtual`` they share nothing but frames), logs every frame with
python-can's ``Logger`` (BLF or ASC, by the file suffix) through a
``Notifier``, and runs the machine side (the ECU and the scripted operator,
one fixed-rate 100 Hz loop: operator frame first, then the eight feedback
frames) and the controller node in two threads, with the garbage collector
paused and a short thread switch interval; the plant behind the ECU is any
:class:`~quadcrawler.hardware.interface.SimulatedHardware` (``quadcrawler sil``
without a scenario: the fake plant, :func:`run_fake_sil`).

:func:`run_engine_sil` (``quadcrawler sil SCENARIO --engine kinematic|mujoco``)
puts a scenario's engine (:class:`~quadcrawler.hardware.engines.EngineHardware`)
behind the ECU and the posture controller
(:class:`~quadcrawler.hardware.posture.PostureController`) on the node. By
default it runs the two sides in **lockstep** on the simulated clock: each
10 ms the operator station sends its frame, the ECU takes the commands waiting
on its bus, steps the plant and sends its feedback, then the controller node
takes the feedback from its own bus object and sends its commands; they share
nothing but CAN frames, but neither waits on the wall clock, so an engine
slower than real time (the MuJoCo plant) still runs the course. The node's
latency (ECU_STATUS sent -> last command frame sent, wall clock) and its
deadline misses (latency over half a period, the real-time node's budget)
are measured as in real time; the plant's own wall time per cycle is
reported beside them (``ecu_cycle_p99_ms``: above 10 ms the engine could not
run in real time). A node behind (the ECU's feedback of a stall released at
once) runs one cycle for each queued feedback cycle, as the real-time node
does; a bus that fails under one side (``bus_off_at``) leaves the other running
(the ECU's watchdog, or the node until it latched). ``clock="realtime"`` runs
:func:`run_bus` instead (two threads on the monotonic clock).
"""

from __future__ import annotations

import dataclasses
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .can_bus import CanHardware, ControllerEndpoint, open_bus
from .codec import load_database
from .controller_side import run_controller_side, switch_interval
from .ecu import EcuEmulator, EcuSettings, FeedbackFault, OperatorStation
from .interface import SimulatedHardware
from .loop import LoopStats, paused_gc, run_fixed_rate
from .node import (
    ControllerNode,
    ControllerRun,
    NodeController,
    NodeSettings,
    ScriptedOperator,
    run_controller,
)

if TYPE_CHECKING:  # annotations only
    import can

__all__ = ["BusEvents", "BusRun", "BusSetup", "EngineRun", "logged_bus", "run_bus",
           "run_controller_side", "run_engine_sil", "run_fake_sil", "scenario_operator"]


@dataclass(frozen=True)
class BusSetup:
    """Where a run's nodes meet, what is logged, how the threads share the interpreter.

    Attributes
    ----------
    interface : str
        python-can interface (default ``virtual``).
    channel : str, optional
        python-can channel (default: a fresh virtual channel name).
    log_path : str or Path, optional
        ``.blf`` or ``.asc`` file the bus is logged to.
    switch_interval : float, s
        Python's thread switch interval during a run of two threads (default
        0.2 ms, not 5 ms): the nodes share one interpreter, and a node woken by
        a frame otherwise waits up to the interval for the thread holding the GIL.
    dbc : str or Path, optional
        The CAN database every node of the run loads (default: the shipped one;
        ``quadcrawler dbc --ecu-address ...`` writes one with other source addresses).
    """

    interface: str = "virtual"
    channel: str | None = None
    log_path: str | Path | None = None
    switch_interval: float = 2e-4
    dbc: str | Path | None = None


@dataclass(frozen=True)
class BusEvents:
    """What happens to a run on the bus, and when (s from the start); all off by default.

    Attributes
    ----------
    deadman_release : float, s, optional
        The operator releases the deadman (a scenario's operator,
        :func:`run_engine_sil`; :func:`run_bus` takes its operator whole).
    controller_silent_after : float, s, optional
        The controller node stops sending (its application hangs).
    feedback_fault : FeedbackFault, optional
        A fault the ECU puts on its feedback frames.
    bus_off_at : (str, float), optional
        ``("controller", t)`` or ``("ecu", t)``: that side's bus object is shut
        down under it at ``t`` s (an interface failure; :func:`run_bus`: the
        controller's only).

    Raises
    ------
    ValueError
        ``bus_off_at`` naming another side.
    """

    deadman_release: float | None = None
    controller_silent_after: float | None = None
    feedback_fault: FeedbackFault | None = None
    bus_off_at: tuple[str, float] | None = None

    def __post_init__(self) -> None:
        if self.bus_off_at is not None and self.bus_off_at[0] not in ("controller", "ecu"):
            raise ValueError(f"bus_off_at names 'controller' or 'ecu', got "
                             f"{self.bus_off_at[0]!r}")


@dataclass
class BusRun:
    """The result of :func:`run_bus`: both nodes, the machine side's loop, the log."""

    controller: ControllerRun
    node: ControllerNode
    ecu: EcuEmulator
    ecu_loop: LoopStats
    log_path: Path | None
    log_errors: int = 0
    log_error: str | None = None

    def metrics(self) -> dict:
        """Figures of the run (controller side, ECU side), JSON-ready."""
        m = self.controller.metrics()
        m["ecu"] = {"state": self.ecu.state, "cycles": self.ecu_loop.cycles,
                    "rate_hz": self.ecu_loop.rate_hz,
                    "deadline_misses": self.ecu_loop.deadline_misses,
                    "frames_sent": self.ecu.frames_sent,
                    "frames_received": self.ecu.frames_received,
                    "checksum_errors": self.ecu.checksum_errors, "error": self.ecu.error}
        m["log"] = None if self.log_path is None else str(self.log_path)
        m["log_errors"] = self.log_errors
        m["log_error"] = self.log_error
        return m


class _Forward:
    """A listener passing frames to the logger (the notifier's stop leaves the logger open).

    The frames are logged as channel 1 (python-can would read a channel number
    from the end of a virtual channel's name); a frame the logger cannot
    write is counted, not raised in the notifier's thread.
    """

    def __init__(self, logger: can.Listener) -> None:
        self.logger = logger
        self.errors = 0
        self.first_error: str | None = None

    def on_message_received(self, msg: can.Message) -> None:
        msg.channel = None
        try:
            self.logger(msg)
        except Exception as exc:  # a struct or OS error of the writer
            self.on_error(exc)

    __call__ = on_message_received

    def on_error(self, exc: Exception) -> None:
        self.errors += 1
        if self.first_error is None:
            self.first_error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"

    def stop(self) -> None:
        pass


def run_bus(plant: SimulatedHardware, controller: NodeController, duration: float, *,
            operator: ScriptedOperator | None = None, bus: BusSetup | None = None,
            events: BusEvents | None = None, ecu_settings: EcuSettings | None = None,
            settings: NodeSettings | None = None) -> BusRun:
    """Run the machine side and the controller side on one bus for ``duration`` s.

    Parameters
    ----------
    plant : SimulatedHardware
        The machine behind the ECU.
    controller : NodeController
        ``controller(frame, operator) -> ActuatorCommand``.
    duration : float, s
    operator : ScriptedOperator, optional
        Default: deadman held, standing still.
    bus : BusSetup, optional
        Interface, channel, log file, thread switch interval (default
        ``virtual`` on a fresh channel name, no log).
    events : BusEvents, optional
        A feedback fault of the ECU, the controller falling silent, its bus
        object shut down under it (``bus_off_at=("controller", t)``).
    ecu_settings : EcuSettings, optional
    settings : NodeSettings, optional
        The controller node's.

    Raises
    ------
    ValueError
        ``events`` with a deadman release (give it in ``operator``) or the
        ECU's bus failing (:func:`run_engine_sil`).
    """
    import can

    bus = bus or BusSetup()
    events = events or BusEvents()
    if events.deadman_release is not None:
        raise ValueError("run_bus takes the deadman in its operator, not in events")
    if events.bus_off_at is not None and events.bus_off_at[0] != "controller":
        raise ValueError("run_bus shuts down the controller's bus only (bus_off_at)")
    shutdown_controller_bus_at = None if events.bus_off_at is None else events.bus_off_at[1]
    controller_silent_after = events.controller_silent_after
    interface, log_path = bus.interface, bus.log_path
    channel = bus.channel or f"quadcrawler-{uuid.uuid4().hex[:8]}"
    operator = operator or ScriptedOperator(np.array([0.0]), np.array([0.0]), np.array([0.0]),
                                            np.array([True]))
    buses = [open_bus(interface, channel) for _ in range(4)]
    ecu_bus, op_bus, ctl_bus, log_bus = buses
    notifier = logger = forward = None
    log = None if log_path is None else Path(log_path)
    try:
        if log is not None:
            logger = can.Logger(str(log))
            forward = _Forward(logger)
            notifier = can.Notifier(log_bus, [forward], timeout=0.05)
        db = None if bus.dbc is None else load_database(bus.dbc)
        ecu = EcuEmulator(plant, ecu_bus, ecu_settings, events.feedback_fault,
                          trace_cycles=int(duration / 0.01) + 10, db=db)
        station = OperatorStation(operator, op_bus, db)
        node = ControllerNode(controller, settings)
        hw = CanHardware(ctl_bus, ControllerEndpoint(db))
        stop = threading.Event()
        result: dict[str, ControllerRun] = {}
        failure: list[BaseException] = []
        t_start = [0.0]

        def machine_step(now: float, k: int) -> bool:
            if k == 0:
                t_start[0] = now
            station.cycle(now - t_start[0], now)
            return ecu.cycle(now)

        def controller_thread() -> None:
            try:
                result["run"] = run_controller(hw, node, duration, stop,
                                               silent_after=controller_silent_after)
            except BaseException as exc:  # handed to the caller's thread below
                failure.append(exc)
                stop.set()

        def killer() -> None:
            if not stop.wait(shutdown_controller_bus_at):
                ctl_bus.shutdown()

        with paused_gc(), switch_interval(bus.switch_interval):
            threads = [threading.Thread(target=controller_thread, name="controller")]
            if shutdown_controller_bus_at is not None:
                threads.append(threading.Thread(target=killer, name="bus-failure", daemon=True))
            for t in threads:
                t.start()
            try:
                ecu_stats = run_fixed_rate(machine_step, ecu.settings.period, duration, stop)
            finally:
                stop.set()
                threads[0].join()
        if failure:
            raise failure[0]
    finally:
        try:
            if notifier is not None:
                notifier.stop()
                while (frame := log_bus.recv(timeout=0.05)) is not None:
                    forward(frame)  # what the notifier's thread had not taken yet
            if logger is not None:
                logger.stop()
        finally:
            for b in buses:
                b.shutdown()
    return BusRun(result["run"], node, ecu, ecu_stats, log,
                  0 if forward is None else forward.errors,
                  None if forward is None else forward.first_error)


def run_fake_sil(duration: float, log_path: str | Path | None, *, interface: str = "virtual",
                 channel: str | None = None, machine=None) -> BusRun:
    """The shipped demo run: the fake plant of ``machine`` (default: the shipped one) behind
    the ECU, :class:`~quadcrawler.hardware.node.HoldPostureController` on the controller side,
    an operator driving at 0.3 m/s with a 0.05 rad/s turn from 1 s, releasing the deadman
    at 80 % of the run.
    """
    from ..machine import load_machine
    from .interface import FakeHydraulicPlant
    from .node import HoldPostureController
    from .provenance import controller_info, log_provenance, write_sidecar

    machine = machine or load_machine("default")
    t_release = 0.8 * duration
    operator = ScriptedOperator(np.array([0.0, 1.0, t_release]), np.array([0.0, 0.3, 0.3]),
                                np.array([0.0, 0.05, 0.05]), np.array([True, True, False]))
    started = log_provenance("sil", machine=machine, engine="fake",
                             controller=controller_info(machine=machine))
    run = run_bus(FakeHydraulicPlant.for_machine(machine),
                  HoldPostureController.for_machine(machine), duration, operator=operator,
                  bus=BusSetup(interface, channel, log_path))
    if log_path is not None:
        write_sidecar(log_path, started)
    return run


def scenario_operator(scenario, duration: float, period: float = 0.01,
                      deadman_release: float | None = None) -> ScriptedOperator:
    """The scenario's operator series (:func:`~quadcrawler.control.closed_loop.operator_command`)
    sampled every ``period`` s, deadman held (released from ``deadman_release`` s)."""
    from ..control.closed_loop import operator_command

    t = np.arange(int(round(duration / period)) + 1) * period
    vw = np.array([operator_command(scenario, float(x)) for x in t]).reshape(-1, 2)
    held = np.ones(t.size, dtype=bool) if deadman_release is None else t < deadman_release
    return ScriptedOperator(t, vw[:, 0], vw[:, 1], held)


@dataclass
class EngineRun:
    """The result of :func:`run_engine_sil`: both sides, the plant and its truth, the figures."""

    metrics: dict
    ecu: EcuEmulator
    node: ControllerNode
    plant: SimulatedHardware
    controller: object
    log_path: Path | None


@contextmanager
def logged_bus(log_bus, log_path: Path | None) -> Iterator[_Forward | None]:
    """Log every frame seen by ``log_bus`` to ``log_path`` (BLF/ASC) inside the block.

    At the end, what the notifier had not taken yet is logged up to the block's
    end (by bus timestamp: another process on the bus may go on sending).
    """
    import can

    if log_path is None:
        yield None
        return
    logger = can.Logger(str(log_path))
    forward = _Forward(logger)
    notifier = can.Notifier(log_bus, [forward], timeout=0.05)
    try:
        yield forward
    finally:
        t_end = time.time()  # the bus's clock (python-can stamps frames on time.time's scale)
        try:
            notifier.stop()
            while ((frame := log_bus.recv(timeout=0.05)) is not None
                   and frame.timestamp <= t_end):
                forward(frame)
        finally:
            logger.stop()


def run_engine_sil(scenario, engine: str = "kinematic", *, duration: float | None = None,
                   bus: BusSetup | None = None, clock: str = "lockstep",
                   events: BusEvents | None = None, plant_settings=None,
                   hydraulics: str | None = None, faults: tuple = (),
                   monitor: bool | None = None) -> EngineRun:
    """A scenario's engine behind the ECU, the posture controller on the node, over one bus.

    Parameters
    ----------
    scenario : Scenario
    engine : str
        ``"kinematic"`` or ``"mujoco"``.
    duration : float, s, optional
        Default the scenario's.
    bus : BusSetup, optional
        python-can interface and channel (default ``virtual``, a fresh
        channel), the ``.blf`` or ``.asc`` bus log (default none).
    clock : str
        ``"lockstep"`` (simulated clock, see the module docstring) or ``"realtime"``.
    events : BusEvents, optional
        The operator releasing the deadman, the controller node falling silent
        (its application hangs), a fault the ECU puts on its feedback frames
        (lockstep only), one side's bus object shut down under it (lockstep
        only). The other side runs on: after the controller's bus failed the
        ECU's watchdog acts; after the ECU's, the node runs until it latched.
    plant_settings : PlantSettings, optional
    hydraulics : str, optional
        The engine's cylinders, ``"pressure"`` or ``"flow"``.
    faults : sequence of Fault, optional
        Faults injected into the engine and its sensors
        (:class:`~quadcrawler.hardware.engines.EngineHardware`).
    monitor : bool, optional
        Run the fault monitor on the node
        (:class:`~quadcrawler.hardware.posture.PostureController`; its detections
        are broadcast as DM1). Default: on when ``faults`` are given.

    Returns
    -------
    EngineRun
        ``metrics``: the truth-scored roll and pitch (whole run), the node's
        counts and latencies, the ECU's, the safe-state events.
    """
    import time

    from ..control.closed_loop import control_config
    from .engines import EngineHardware
    from .posture import PostureController
    from .provenance import controller_info, log_provenance, write_sidecar

    bus = bus or BusSetup()
    events = events or BusEvents()
    if clock not in ("lockstep", "realtime"):
        raise ValueError(f"clock must be 'lockstep' or 'realtime', got {clock!r}")
    if clock == "realtime" and (events.feedback_fault is not None
                                or events.bus_off_at is not None):
        raise ValueError("fault and bus_off_at are for the lockstep clock")
    period = 0.01
    T = float(scenario.duration if duration is None else duration)
    n = int(round(T / period))
    cfg = control_config(scenario)
    wall0 = time.perf_counter()
    plant = EngineHardware(scenario, engine, seed=cfg.seed, hydraulics=hydraulics,
                           plant_settings=plant_settings, trace_cycles=n + 10, faults=faults)
    ctrl = PostureController(scenario, valve=plant.valve, period=period,
                             monitor=bool(faults) if monitor is None else monitor,
                             hydraulics=plant.model)  # the engine's cylinders
    operator = scenario_operator(scenario, T, period, events.deadman_release)
    log = None if bus.log_path is None else Path(bus.log_path)
    bus = dataclasses.replace(bus, log_path=log)
    started = log_provenance("sil", scenario=scenario, engine=engine,
                             controller=controller_info(scenario=scenario))
    setup_s = time.perf_counter() - wall0
    if clock == "realtime":
        run = run_bus(plant, ctrl, T, operator=operator, bus=bus, events=BusEvents(
            controller_silent_after=events.controller_silent_after))
        m = run.metrics()
        m["clock"] = "realtime"
        node, ecu = run.node, run.ecu
    else:
        node, ecu, m = _lockstep(plant, ctrl, operator, n, period, bus, events)
    wall = time.perf_counter() - wall0
    if log is not None:
        write_sidecar(log, started)
    m = _engine_metrics(m, scenario, engine, plant, ctrl, node, T)
    m["fault_events"] = [e.as_dict() for e in ctrl.fault_events]
    m["ecu_valve_events"] = [] if ecu.valve_check is None else list(ecu.valve_check.events)
    m["wall_time_s"] = wall
    m["setup_time_s"] = setup_s
    m["realtime_factor"] = T / max(wall - setup_s, 1e-9)
    return EngineRun(m, ecu, node, plant, ctrl, log)


def _lockstep(plant: SimulatedHardware, ctrl: NodeController, operator: ScriptedOperator,
              n: int, period: float, bus: BusSetup, events: BusEvents
              ) -> tuple[ControllerNode, EcuEmulator, dict]:
    """Both sides stepped in turn on the simulated clock, ``n`` cycles of ``period`` s."""
    import time

    log = None if bus.log_path is None else Path(bus.log_path)
    silent_after, fault, bus_off_at = (events.controller_silent_after, events.feedback_fault,
                                       events.bus_off_at)
    channel = bus.channel or f"quadcrawler-{uuid.uuid4().hex[:8]}"
    buses = [open_bus(bus.interface, channel) for _ in range(4)]
    ecu_bus, op_bus, ctl_bus, log_bus = buses
    latency = np.empty(n)
    work = np.empty(n)
    ecu_wall = np.empty(n)
    cycle_wall = np.empty(n)  # the node's cycle: decode, estimator, controller, encode
    send_wall = np.empty(n)  # and its sends
    n_lat = misses = cycles = no_feedback = n_cyc = 0
    error = None
    try:
        with logged_bus(log_bus, log) as forward:
            db = None if bus.dbc is None else load_database(bus.dbc)
            ecu = EcuEmulator(plant, ecu_bus, fault=fault, trace_cycles=n + 10, db=db)
            station = OperatorStation(operator, op_bus, db)
            node = ControllerNode(ctrl)
            hw = CanHardware(ctl_bus, ControllerEndpoint(db))
            hw.serve_network(0.0, [], start=True)  # the J1939 address claim
            ep = hw.endpoint
            ecu_failed = False
            with paused_gc():
                for k in range(n):
                    t = k * period
                    if bus_off_at is not None and t >= bus_off_at[1]:
                        (ctl_bus if bus_off_at[0] == "controller" else ecu_bus).shutdown()
                        bus_off_at = None
                    c0 = time.perf_counter()
                    if not ecu_failed:
                        station.cycle(t)
                        ecu_failed = not ecu.cycle(t)
                    ecu_wall[k] = time.perf_counter() - c0
                    if ecu_failed and node.latched is not None:
                        break  # the machine side is gone and the node is safe
                    if error is not None or (silent_after is not None and t >= silent_after):
                        continue  # the controller side is silent or its bus failed
                    # one node cycle per feedback cycle taken: the first waited for, then any
                    # queued behind it (a stall released at once), as the real-time node does
                    wait_until = time.monotonic() + (0.0 if ecu_failed else period)
                    catching_up = False
                    while True:
                        try:
                            arrival = hw.wait_feedback(wait_until)
                            if arrival is None and catching_up:
                                break  # nothing more queued
                            n0 = time.perf_counter()
                            h0 = hw.cycles_held
                            cmd = node.cycle(ep, arrival is not None)
                            n1 = time.perf_counter()
                            hw.write(cmd)
                            if n_cyc < n:  # decode + estimator and controller + encode
                                decode = hw.decode_s if arrival is not None else 0.0
                                cycle_wall[n_cyc] = decode + (n1 - n0) + hw.encode_s
                                send_wall[n_cyc] = hw.send_s
                                n_cyc += 1
                        except can_error() as exc:
                            why = " ".join(str(exc).split())
                            error = f"CAN bus error on the controller side: {why}"
                            node.latch(ep.cycle, "bus_error")
                            break
                        sent = time.monotonic()
                        cycles += 1
                        if arrival is None:
                            no_feedback += 1
                            break
                        if hw.cycles_held != h0:  # the J1939 hold-off: nothing sent
                            catching_up, wait_until = True, time.monotonic()
                            continue
                        lat = time.time() - hw.feedback_stamp
                        latency[n_lat] = lat if 0.0 <= lat < 10.0 else sent - arrival
                        work[n_lat] = sent - arrival
                        misses += latency[n_lat] > 0.5 * period
                        n_lat += 1
                        if n_lat == latency.size:
                            break
                        catching_up, wait_until = True, time.monotonic()
                    if error is None and not hw.serve_network(t, node.fault_keys()):
                        node.latch(ep.cycle, "address claim lost")
                        error = "J1939 address claim lost: " + hw.network.claim.events[-1][1]
        m = ControllerRun(cycles, int(misses), hw.frames_sent, ep.frames_received,
                          ep.checksum_errors, ep.alive.lost, ep.alive.repeats, no_feedback, 0.0,
                          0.0, latency[:n_lat].copy(), work[:n_lat].copy(), node.latched,
                          list(node.events), error, hw.cycles_held).metrics()
        m.pop("rate_hz")
        m.pop("max_feedback_gap_ms")
        m["clock"] = "lockstep"
        m["ecu"] = {"state": ecu.state, "cycles": ecu.k, "frames_sent": ecu.frames_sent,
                    "frames_received": ecu.frames_received,
                    "checksum_errors": ecu.checksum_errors, "error": ecu.error}
        k_done = max(ecu.k, 1)
        m["ecu_cycle_median_ms"] = 1e3 * float(np.median(ecu_wall[:k_done]))
        m["ecu_cycle_p99_ms"] = 1e3 * float(np.percentile(ecu_wall[:k_done], 99))
        m.update(node_cycle_summary(cycle_wall[:n_cyc]))
        sends = 1e6 * send_wall[:n_cyc]
        m["node_send_median_us"] = round(float(np.median(sends)), 1) if n_cyc else None
        m["node_send_p99_us"] = round(float(np.percentile(sends, 99)), 1) if n_cyc else None
        m["log"] = None if log is None else str(log)
        m["log_errors"] = 0 if forward is None else forward.errors
        m["log_error"] = None if forward is None else forward.first_error
    finally:
        for b in buses:
            b.shutdown()
    return node, ecu, m


NODE_CYCLE_WARMUP = 10
"""Node cycles left out of ``node_cycle_max_after_start_us`` (the first ones compile and
fill caches)."""


def node_cycle_summary(cycle_s: np.ndarray) -> dict:
    """Median, p99 and maximum (us) of the controller node's cycles as the issue defines
    them: the feedback cycle's frames taken (checks and decoding, not the waits for them),
    ``node.cycle`` (the estimator on the cycle's frame, the controller, the supervisor) and
    the command frames' encoding, from the wall clock around each; the sends (python-can's
    own cost, on ``virtual`` a copy to every other bus object) are apart, in
    ``node_send_*``; the maximum after :data:`NODE_CYCLE_WARMUP` cycles."""
    us = 1e6 * np.asarray(cycle_s, dtype=float)
    if us.size == 0:
        return {"node_cycle_median_us": None, "node_cycle_p99_us": None,
                "node_cycle_max_after_start_us": None}
    later = us[NODE_CYCLE_WARMUP:] if us.size > NODE_CYCLE_WARMUP else us
    return {"node_cycle_median_us": round(float(np.median(us)), 1),
            "node_cycle_p99_us": round(float(np.percentile(us, 99)), 1),
            "node_cycle_max_after_start_us": round(float(np.max(later)), 1)}


def _estimator_error(truth, estimates: list) -> dict:
    """The node's roll and pitch estimates against the engine's truth (deg).

    The estimate folded in after ECU cycle ``k`` is of the plant after that
    cycle's advance, the truth row ``k``; rows before the estimate was ready
    are left out.
    """
    n = min(len(estimates), truth.t.size)
    if n == 0:
        return {}
    e = np.array(estimates[:n], dtype=float).reshape(n, 4)
    ok = e[:, 3] > 0.5
    if not ok.any():
        return {}
    d = np.degrees(e[ok, 1:3] - truth.rpy[:n][ok, :2])
    return {"estimator_roll_error_rms_deg": float(np.sqrt(np.mean(d[:, 0] ** 2))),
            "estimator_pitch_error_rms_deg": float(np.sqrt(np.mean(d[:, 1] ** 2))),
            "estimator_roll_error_max_deg": float(np.max(np.abs(d[:, 0]))),
            "estimator_pitch_error_max_deg": float(np.max(np.abs(d[:, 1])))}


def can_error() -> type[Exception]:
    """python-can's ``CanError`` (loaded when a bus is used)."""
    import can

    return can.CanError


def _engine_metrics(m: dict, scenario, engine: str, plant, ctrl, node, T: float) -> dict:
    """The course targets (truth-scored roll and pitch) and the bus figures, JSON-ready
    (the caller adds the wall times)."""
    truth = plant.truth_metrics()
    targets = {"roll_pitch_rms_deg": 0.5, "roll_pitch_max_deg": 2.0, "latency_p99_ms": 5.0,
               "deadline_misses": 0, "checksum_errors": 0}
    ok = all(v is not None for v in truth.values()) and (
        max(truth["roll_rms_deg"], truth["pitch_rms_deg"]) <= targets["roll_pitch_rms_deg"]
        and max(truth["roll_max_deg"], truth["pitch_max_deg"]) <= targets["roll_pitch_max_deg"])
    safe = [{"t_s": e.t, "reason": e.reason} for e in ctrl.safe_events]
    node_events = [f"cycle {c}: {t}" for c, t in node.events]
    out = {"scenario": scenario.name, "machine": scenario.machine.name, "engine": engine,
           "bus": "virtual" if m.get("log") is None else m.get("bus", "virtual"),
           "duration_s": T, **truth, "attitude_targets_met": bool(ok)}
    out.update(m)
    out["checksum_errors_total"] = m["checksum_errors"] + m["ecu"]["checksum_errors"]
    out["safe_state_events"] = len(safe) + (node.latched is not None and not safe)
    out["safe_state_log"] = safe
    out["node_events"] = node_events
    out["controller_status_counts"] = dict(ctrl.status_counts)
    out.update(_estimator_error(plant.truth, ctrl.estimates))
    out["targets"] = targets
    return out
