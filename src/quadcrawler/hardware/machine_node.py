"""The simulated machine alone on a bus, at wall-clock time: ``quadcrawler machine``.

:func:`run_machine` puts a scenario's engine
(:class:`~quadcrawler.hardware.engines.EngineHardware`) behind the ECU emulator
(:class:`~quadcrawler.hardware.ecu.EcuEmulator`: command frames decoded, its
command watchdog, the nine feedback frames each 10 ms, the DBC's cycle time)
and runs them with the scenario's scripted operator station (its
``OPERATOR_CMD`` first in each cycle; ``operator=False`` leaves the operator to
another node) in one fixed-rate 100 Hz loop on the monotonic clock
(:func:`~quadcrawler.hardware.loop.run_fixed_rate`). Any controller on the
bus drives it: ``quadcrawler controller`` in another process, a PLC, a C++ node.

Before the first command frame the machine **stands**: the ECU is in
``INIT`` (valves closed, drives zero), it sends its feedback each cycle so a
controller can lock on, and the engine is held at its settled initial pose
(not stepped; a throwaway copy of the engine was stepped before the bus opened,
so its compiled kernels are loaded), so the course, the operator's script and
the truth trace all start at the first command frame (``first_command_at``). From there the
engine steps in real time; the run ends ``duration`` s later (default the
scenario's), or when ``stop`` is set (SIGINT/SIGTERM in the command:
:func:`stop_on_signals`), or after ``wait_timeout`` s without a controller.

The result (:class:`MachineRun`) holds the truth trace (scored roll and pitch
RMS and max), the ECU's counts and watchdog trips (state, time on the course
clock and the bus clock, the age of the last command), the loop's deadline
misses and cycle times. The bus is logged by its own bus object, as
:func:`~quadcrawler.hardware.sil.run_bus` logs it.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .ecu import EcuEmulator, EcuSettings
from .interface import ActuatorCommand, SensorFrame, SimulatedHardware
from .loop import LoopStats, run_fixed_rate

__all__ = ["MachineRun", "WatchdogTrip", "check_no_other_machine", "run_machine",
           "stop_on_signals"]


@contextmanager
def stop_on_signals(signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)
                    ) -> Iterator[threading.Event]:
    """An event set by SIGINT or SIGTERM inside the block (the handlers restored after).

    Outside the main thread (where Python cannot take signals) the event is
    only set by its holder.
    """
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame) -> None:
        stop.signum = signum  # type: ignore[attr-defined]
        stop.set()

    before = {s: signal.signal(s, handler) for s in signals}
    try:
        yield stop
    finally:
        for s, h in before.items():
            signal.signal(s, h)


def check_no_other_machine(interface: str, channel: str, listen: float = 0.3) -> None:
    """Listen ``listen`` s on the channel; another machine's ``ECU_STATUS`` there ->
    :class:`~quadcrawler.errors.InputError` (two ECUs answering one controller)."""
    from ..errors import InputError
    from .can_bus import open_bus
    from .codec import FrameCodec

    status_id = FrameCodec().frame_ids["ECU_STATUS"]
    bus = open_bus(interface, channel)
    try:
        t_end = time.monotonic() + listen
        while (left := t_end - time.monotonic()) > 0:
            frame = bus.recv(timeout=left)
            if frame is not None and frame.arbitration_id == status_id:
                raise InputError("another machine (ECU_STATUS frames) is already on this "
                                 "channel", file="<argument>", key="--channel", value=channel)
    finally:
        bus.shutdown()


class _StandsUntilCommanded(SimulatedHardware):
    """The engine held at rest (not stepped) until ``running`` is set: the machine waits."""

    def __init__(self, plant: SimulatedHardware) -> None:
        self.plant = plant
        self.running = False

    @property
    def beta_rate(self) -> np.ndarray:
        return getattr(self.plant, "beta_rate", np.zeros(4))

    def read(self) -> SensorFrame:
        return self.plant.read()

    def write(self, command: ActuatorCommand) -> None:
        self.plant.write(command)

    def advance(self, dt: float) -> None:
        if self.running:
            self.plant.advance(dt)


@dataclass(frozen=True)
class WatchdogTrip:
    """One entry of the ECU into a safe state.

    Attributes
    ----------
    state : str
        ``SAFE_CMD_TIMEOUT``, ``SAFE_ALIVE``, ``SAFE_CHECKSUM``, ``SAFE_STOP_REQUEST``.
    t_s : float, s
        On the course clock (from the first command frame).
    bus_time : float, s
        ``time.time`` of the cycle (the bus log's clock).
    since_last_command_s : float, s
        Age of the newest fresh command frame at the trip.
    """

    state: str
    t_s: float
    bus_time: float
    since_last_command_s: float | None


@dataclass
class MachineRun:
    """What :func:`run_machine` did: the plant and its truth, the ECU, the loop, the figures."""

    scenario: Any
    engine: str
    plant: Any
    ecu: EcuEmulator
    loop: LoopStats
    duration: float
    first_command_at: float | None
    waited_s: float
    ended_by: str
    trips: list[WatchdogTrip]
    row_bus_time: np.ndarray
    row_state: np.ndarray
    cycle_start_s: np.ndarray
    cycle_work_s: np.ndarray
    log_path: Path | None
    log_errors: int = 0
    log_error: str | None = None
    setup_s: float = 0.0
    extra: dict = field(default_factory=dict)

    def metrics(self) -> dict:
        """The run's figures, JSON-ready (see docs/hardware.md, ``machine``)."""
        from .dbc import ECU_STATES

        truth = self.plant.truth_metrics()
        rms = [truth[k] for k in ("roll_rms_deg", "pitch_rms_deg")]
        mx = [truth[k] for k in ("roll_max_deg", "pitch_max_deg")]
        met = None if None in rms else bool(max(rms) <= 0.5 and max(mx) <= 2.0)
        gaps = np.diff(self.cycle_start_s)
        work = self.cycle_work_s

        def ms(x: np.ndarray, q: float | None) -> float | None:
            if x.size == 0:
                return None
            return 1e3 * float(np.max(x) if q is None else np.percentile(x, q))

        e = self.ecu
        return {
            "scenario": self.scenario.name, "machine": self.scenario.machine.name,
            "engine": self.engine, "duration_s": self.duration, **truth,
            "attitude_targets_met": met,
            "targets": {"roll_pitch_rms_deg": 0.5, "roll_pitch_max_deg": 2.0},
            "truth_rows": int(self.row_bus_time.size),
            "first_command_at": self.first_command_at,
            "waited_for_controller_s": self.waited_s, "ended_by": self.ended_by,
            "ecu": {"state": e.state, "cycles": e.k, "frames_sent": e.frames_sent,
                    "frames_received": e.frames_received,
                    "checksum_errors": e.checksum_errors, "error": e.error,
                    "last_command_at_monotonic": e.last_command_at},
            "watchdog_trips": [{"state": t.state, "t_s": t.t_s, "bus_time": t.bus_time,
                                "since_last_command_s": t.since_last_command_s}
                               for t in self.trips],
            "ecu_states_seen": sorted({ECU_STATES[int(s)] for s in self.row_state}),
            "network_events": ([] if e.network is None else
                               [{"t": t, "event": what} for t, what in e.network.events]),
            "loop": {"cycles": self.loop.cycles, "rate_hz": self.loop.rate_hz,
                     "deadline_misses": self.loop.deadline_misses,
                     "max_work_ms": 1e3 * self.loop.max_work,
                     "cycle_interval_median_ms": None if gaps.size == 0
                     else 1e3 * float(np.median(gaps)),
                     "cycle_interval_p99_ms": ms(gaps, 99), "cycle_interval_max_ms": ms(gaps, None),
                     "work_median_ms": None if work.size == 0 else 1e3 * float(np.median(work)),
                     "work_p99_ms": ms(work, 99), "work_max_ms": ms(work, None)},
            "log": None if self.log_path is None else str(self.log_path),
            "log_errors": self.log_errors, "log_error": self.log_error,
            "setup_time_s": self.setup_s, **self.extra,
        }


def run_machine(scenario, engine: str = "kinematic", *, interface: str, channel: str,
                duration: float | None = None, log_path: str | Path | None = None,
                stop: threading.Event | None = None, operator: bool = True,
                wait_timeout: float | None = None, ecu_settings: EcuSettings | None = None,
                provenance=None, max_wait_rows: int = 60_000) -> MachineRun:
    """The simulated machine alone on a bus in real time (see the module docstring).

    Parameters
    ----------
    scenario : Scenario
    engine : str
        ``"kinematic"`` or ``"mujoco"``.
    interface, channel : str
        python-can interface and channel (``udp_multicast`` and a group between processes).
    duration : float, s, optional
        The course, from the first command frame (default the scenario's).
    log_path : str or Path, optional
        ``.blf`` or ``.asc`` bus log (with its sidecar when ``provenance`` is given).
    stop : threading.Event, optional
        Ends the run when set (a signal).
    operator : bool
        Send the scenario's operator frames (False: an operator elsewhere).
    wait_timeout : float, s, optional
        End after this long without a command frame (default: wait until ``stop``).
    ecu_settings : EcuSettings, optional
    provenance : LogProvenance, optional
    max_wait_rows : int
        Cycles of waiting whose timing is kept (the counts go on).

    Returns
    -------
    MachineRun
    """
    from ..control.closed_loop import control_config, operator_command
    from .can_bus import open_bus
    from .codec import FrameCodec
    from .dbc import ECU_STATES
    from .engines import EngineHardware
    from .provenance import write_sidecar
    from .sil import logged_bus

    wall0 = time.perf_counter()
    stop = stop or threading.Event()
    T = float(scenario.duration if duration is None else duration)
    settings = ecu_settings or EcuSettings()
    period = settings.period
    n_course = int(round(T / period)) + 10
    cfg = control_config(scenario)
    # a throwaway engine stepped a few periods first: its kernels compile (or load from the
    # cache) now, not in the first cycle of the course (a stall of seconds on the bus)
    twin = EngineHardware(scenario, engine, seed=cfg.seed, trace_cycles=4)
    for _ in range(3):
        twin.write(ActuatorCommand.stop(safe=True))
        twin.advance(period)
    del twin
    plant = EngineHardware(scenario, engine, seed=cfg.seed, trace_cycles=n_course)
    held = _StandsUntilCommanded(plant)
    t_op = np.arange(int(round(T / period)) + 1) * period
    vw = np.array([operator_command(scenario, float(x)) for x in t_op]).reshape(-1, 2)
    log = None if log_path is None else Path(log_path)
    code = {v: k for k, v in ECU_STATES.items()}
    n_timing = n_course + max_wait_rows
    starts = np.empty(n_timing)
    works = np.empty(n_timing)
    row_bus = np.empty(n_course)
    row_state = np.empty(n_course, dtype=np.int8)
    trips: list[WatchdogTrip] = []
    state = {"t_first": None, "wall_first": None, "n_t": 0, "n_row": 0, "t0": None,
             "prev": "INIT", "ended_by": "duration"}
    # the scripted operator's frames go out on the ECU's bus object: a bus object of its
    # own would never be read, and on udp_multicast its socket would fill and drop
    buses = [open_bus(interface, channel) for _ in range(2)]
    ecu_bus, log_bus = buses
    op_bus = ecu_bus
    setup_s = time.perf_counter() - wall0
    try:
        with logged_bus(log_bus, log) as forward:
            ecu = EcuEmulator(held, ecu_bus, settings, trace_cycles=n_course)
            op_codec = FrameCodec()

            def step(now: float, k: int) -> bool:
                st = state
                if st["t0"] is None:
                    st["t0"] = now
                t_first = st["t_first"]
                if operator:
                    tc = 0.0 if t_first is None else now - t_first
                    j = min(int(tc / period + 1e-9), t_op.size - 1)
                    op_bus.send(op_codec.encode("OPERATOR_CMD", {
                        "ForwardSpeed": float(vw[j, 0]), "YawRate": float(vw[j, 1]),
                        "Deadman": 1.0}))
                ok = ecu.cycle(now)
                wall = time.time()
                if t_first is None and ecu.last_command_at is not None:
                    # the first command frame: the course (engine, operator, truth) starts
                    st["t_first"] = t_first = ecu.last_command_at
                    st["wall_first"] = wall
                    held.running = True
                elif held.running and st["n_row"] < row_bus.size:
                    row_bus[st["n_row"]] = wall  # the truth row this cycle's advance wrote
                    row_state[st["n_row"]] = code[ecu.state]
                    st["n_row"] += 1
                if ecu.state != st["prev"]:
                    if ecu.state.startswith("SAFE"):
                        age = None if ecu.last_command_at is None else now - ecu.last_command_at
                        trips.append(WatchdogTrip(ecu.state, 0.0 if t_first is None
                                                  else now - t_first, wall, age))
                    st["prev"] = ecu.state
                if st["n_t"] < n_timing:
                    starts[st["n_t"]] = now
                    works[st["n_t"]] = time.monotonic() - now
                    st["n_t"] += 1
                if not ok:
                    st["ended_by"] = "bus error"
                    return False
                if t_first is not None and now - t_first >= T - 0.5 * period:
                    return False
                if t_first is None and wait_timeout is not None and now - st["t0"] > wait_timeout:
                    st["ended_by"] = "no controller"
                    return False
                return True

            stats = run_fixed_rate(step, period, 1e6, stop)
            if stop.is_set():
                signum = getattr(stop, "signum", None)
                state["ended_by"] = ("stop" if signum is None
                                     else f"signal {signal.Signals(signum).name}")
    finally:
        for b in buses:
            b.shutdown()
    if log is not None and provenance is not None:
        write_sidecar(log, provenance)
    n_row, n_t = state["n_row"], state["n_t"]
    # the truth trace: the rows of the course (the first command's cycle advanced nothing)
    wall_first = state["wall_first"]
    waited = 0.0 if state["t0"] is None else (
        (state["t_first"] if state["t_first"] is not None else time.monotonic()) - state["t0"])
    return MachineRun(scenario, engine if isinstance(engine, str) else "custom", plant, ecu,
                      stats, T, wall_first, float(waited), state["ended_by"], trips,
                      row_bus[:n_row].copy(), row_state[:n_row].copy(), starts[:n_t].copy(),
                      works[:n_t].copy(), log, 0 if forward is None else forward.errors,
                      None if forward is None else forward.first_error, setup_s)
