"""The posture controller behind the bus: estimator + controller + actuator mapping.

:class:`PostureController` is what the controller node runs on a machine
(instead of the stand-in :class:`~quadcrawler.hardware.node.HoldPostureController`):

- every new feedback cycle (:meth:`PostureController.observe`) folds the
  :class:`~quadcrawler.sensors.SensorFrame` decoded from the bus into
  the :class:`~quadcrawler.control.estimator.Estimator`, on the ECU's clock;
- each controller cycle (:meth:`PostureController.__call__`) steps the
  :class:`~quadcrawler.control.Controller` on the latest estimate and the
  operator's forward speed and yaw rate, and maps its joint-rate command to
  spool percent (:func:`~quadcrawler.hardware.actuators.spool_from_joint_rate`,
  at the estimated hip angles) and its sprocket rates to drive commands
  (:func:`~quadcrawler.hardware.actuators.drive_command`);
- the node's watchdog latches (:meth:`PostureController.latch`) latch the
  controller's safe state too; a safe state the controller latched itself
  comes back as ``ActuatorCommand.safe``, which latches the node.

The bus carries one feedback cycle per control period (10 ms), so the
estimator is told the sensors are sampled at the control rate: the ECU sends
the IMU's mean rate and specific force over the period (its decimation
filter), whose noise is that of the 200 Hz samples over sqrt(2)
(:class:`~quadcrawler.hardware.engines.EngineHardware`).

With ``monitor=True`` it also runs the project's fault detectors
(:class:`~quadcrawler.control.faults.detection.FaultMonitor`) on what the node
reads (each feedback cycle's frame, the estimate) and the joint and sprocket rate
commands it sent the cycle before (zero when the node did not ask it for one: a
stop, a latch); its detections (:attr:`PostureController.fault_events`) are the
node's DM1 codes ``monitor_*`` (:func:`~quadcrawler.hardware.j1939.monitor_fault_keys`,
:attr:`PostureController.monitor_keys`). The monitor reports only: the controller
does not react to it on the bus (no :class:`~quadcrawler.control.controller.Degradation`),
so the commands, and a replay of them, are those of a run without it. It predicts
with the engine's cylinder model (the pressure model's oil balance unless the
``[control]`` table says ``flow``) and is told the hip angles' resolution on the bus
(:func:`hip_resolution`: the DBC's ``HIP_ENC`` scale, 0.0008 rad, over the encoder's
2 pi / 2^16), whose quantisation it filters out of the oil balance
(:class:`~quadcrawler.control.faults.detection.FaultMonitor`, ``resolution``).

Everything it computes comes from the frames it is given and the cycle count,
so a replay of the logged frames (:func:`~quadcrawler.hardware.replay.replay_log`)
makes the same commands bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from .actuators import ValveParams, drive_command, joint_rate_from_spool, spool_from_joint_rate
from .can_bus import OperatorInput
from .interface import ActuatorCommand, SensorFrame

__all__ = ["PostureController", "ValveMap", "hip_resolution"]

DEFAULT_TRACE_CYCLES = 1 << 19
"""Estimates a :class:`PostureController` records by default (about 87 min at 100 Hz; the
buffer is allocated once, later estimates are counted, not kept)."""


def hip_resolution(machine: Any) -> float:
    """The hip angles' quantisation step as the node reads them, rad: the coarser of the
    machine's encoder and the DBC's ``HIP_ENC`` scale
    (:data:`~quadcrawler.hardware.dbc.MESSAGES`)."""
    from .dbc import MESSAGES

    hip = next(m for m in MESSAGES if m.name == "HIP_ENC")
    return max(float(machine.sensors.hip_encoder_resolution),
               max(float(s.scale) for s in hip.signals))


class ValveMap:
    """:func:`~quadcrawler.hardware.actuators.spool_from_joint_rate` and
    :func:`~quadcrawler.hardware.actuators.drive_command` leg by leg, on floats.

    The same formulas (``dL/dalpha = a c sin(theta) / L`` by the triangle law, the
    chamber area of the flow's sign, the deadband offset, the limits) with the
    machine's constants taken once: no array is made per call, which the NumPy form
    spends most of its ~25 us on. The tests hold it to the NumPy form.

    Parameters
    ----------
    valve : ValveParams
    hydraulics : HydraulicSystem
    """

    def __init__(self, valve: ValveParams, hydraulics: Any) -> None:
        h = hydraulics
        self._legs = tuple(
            (float(h.theta0[i]), float(h.a[i]) ** 2 + float(h.c[i]) ** 2,
             2.0 * float(h.a[i]) * float(h.c[i]), float(h.a[i]) * float(h.c[i]),
             float(h.cap_area[i]), float(h.rod_area[i])) for i in range(4))
        self._deadband = float(valve.deadband_percent)
        self._max_flow = float(valve.max_flow)
        self._zero_flow = float(valve.zero_flow)
        self._max_rate = float(valve.max_sprocket_rate)

    def spool(self, alpha: Any, alpha_rate: Any) -> list[float]:
        """Spool commands (%) for joint rates ``alpha_rate`` (rad/s) at angles ``alpha`` (rad)."""
        d, qmax, zf = self._deadband, self._max_flow, self._zero_flow
        out = [0.0, 0.0, 0.0, 0.0]
        for i in range(4):
            theta0, a2c2, two_ac, ac, cap, rod = self._legs[i]
            theta = theta0 + float(alpha[i])
            length = math.sqrt(a2c2 - two_ac * math.cos(theta))
            speed = ac * math.sin(theta) / length * float(alpha_rate[i])
            q = cap * speed if speed >= 0.0 else rod * speed
            if q != q:
                out[i] = math.nan
                continue
            if abs(q) < zf or q == 0.0:
                continue
            u = d + (100.0 - d) * abs(q) / qmax
            out[i] = min(u, 100.0) if q > 0.0 else max(-u, -100.0)
        return out

    def drive(self, sprocket_rate: Any) -> list[float]:
        """Drive commands (rad/s): the sprocket rates held to ``max_sprocket_rate``."""
        r = self._max_rate
        return [min(max(float(x), -r), r) for x in sprocket_rate]


class PostureController:
    """Estimator, posture controller and valve mapping of one machine, for the controller node.

    Parameters
    ----------
    scenario : Scenario
        Its machine and ``[control]`` table (:func:`quadcrawler.control.closed_loop.control_config`:
        gains, wanted roll and pitch, height; the height is the first ready
        estimate's when the table gives none).
    valve : ValveParams, optional
        The controller's valve model (default ``ValveParams.for_hydraulics`` of the machine).
    period : float, s
        The bus's control period (the estimator's sample period).
    trace_cycles : int
        Estimates kept in :attr:`estimates` (a buffer allocated once; later ones are
        counted in ``estimates_dropped``).
    monitor : bool
        Run the fault monitor (see the module docstring).
    hydraulics : str, optional
        The cylinder model the monitor predicts with (default: the ``[control]``
        table's, ``"pressure"`` unless set).

    Attributes
    ----------
    estimate : Estimate or None
        The latest estimate.
    status_counts : dict of str to int
        The controller's step status (``"ok"``, ``"initialising"``, ...) counted.
    """

    def __init__(self, scenario: Any, valve: ValveParams | None = None,
                 period: float = 0.01, trace_cycles: int = DEFAULT_TRACE_CYCLES,
                 monitor: bool = False, hydraulics: str | None = None) -> None:
        from ..control.closed_loop import closed_loop_estimator_settings, control_config
        from ..control.controller import Controller, Reference
        from ..control.estimator import Estimator, estimate_from
        from ..machine import machine_hydraulics

        m = scenario.machine
        cfg = control_config(scenario)
        settings = dataclasses.replace(cfg.settings, rate_hz=1.0 / period)
        self.machine = m
        self.config = cfg
        self.hydraulics = machine_hydraulics(m)
        self.valve = valve or ValveParams.for_hydraulics(self.hydraulics)
        self.controller = Controller(m, settings)
        spec = dataclasses.replace(m.sensors, imu_rate_hz=1.0 / period)
        self.estimator = Estimator(m, closed_loop_estimator_settings(settings.rate_hz), spec)
        self._reference = Reference
        # compile and warm the step before the bus runs (as the direct closed loop does)
        self.controller.step(estimate_from(0.0, 0.0, 0.0, 1.0, 0.5 * (m.alpha_lower
                                                                     + m.alpha_upper)),
                             Reference(height=1.0))
        self.controller.reset()
        self.estimate: Any = None
        self.height_ref: float | None = cfg.height_ref
        self.status_counts: dict[str, int] = {}
        self.t = 0.0
        self.valve_map = ValveMap(self.valve, self.hydraulics)
        self._trace = np.zeros((int(trace_cycles), 4))
        self._n_trace = 0
        self.estimates_dropped = 0
        self._ref = Reference(height=math.nan)  # replaced at the first command
        self.monitor: Any = None
        self.monitor_keys: list[str] = []
        """The monitor's active DM1 fault keys (the node broadcasts them)."""
        self._sent_ar = np.zeros(4)  # the rates commanded since the last feedback cycle
        self._sent_br = np.zeros(4)
        self._asked = False
        self._zero4 = np.zeros(4)
        self._n_events = 0
        if monitor:
            from ..control.faults.detection import FaultMonitor

            self.monitor = FaultMonitor(m, settings, hydraulics=hydraulics or cfg.hydraulics,
                                        resolution=hip_resolution(m))

    @property
    def estimates(self) -> list[tuple[float, float, float, bool]]:
        """``(t, roll, pitch, ready)`` of every estimate kept (s, rad; for scoring and plots)."""
        return [(t, r, p, ready > 0.5) for t, r, p, ready in self._trace[:self._n_trace].tolist()]

    @property
    def safe_events(self) -> list:
        """The controller's :class:`~quadcrawler.control.controller.SafeStateEvent` list."""
        return self.controller.safe_events

    @property
    def fault_events(self) -> list:
        """The monitor's :class:`~quadcrawler.control.faults.detection.FaultEvent` list
        (empty without the monitor)."""
        return [] if self.monitor is None else list(self.monitor.events)

    def observe(self, frame: SensorFrame) -> None:
        """Fold one feedback cycle's readings into the estimator (its clock: ``frame.t``)."""
        self.t = float(frame.t)
        est = self.estimate = self.estimator.step(frame, t_now=self.t)
        mon = self.monitor
        if mon is not None:
            if self._asked:
                ar, br = self._sent_ar, self._sent_br
            else:
                ar = br = self._zero4
            mon.update((frame,), est, ar, br)
            self._asked = False
            if len(mon.events) != self._n_events:
                from .j1939 import monitor_fault_keys

                self._n_events = len(mon.events)
                self.monitor_keys = monitor_fault_keys(mon.events)
        k = self._n_trace
        if k < self._trace.shape[0]:
            row = self._trace[k]
            row[0], row[1], row[2] = self.t, est.roll, est.pitch
            row[3] = 0.0 if est.status == "initialising" else 1.0
            self._n_trace = k + 1
        else:
            self.estimates_dropped += 1

    def latch(self, reason: str) -> None:
        """Latch the controller's safe state (the node's watchdog latched)."""
        self.controller.latch(self.t, f"node: {reason}")

    def __call__(self, frame: SensorFrame, op: OperatorInput) -> ActuatorCommand:
        """The actuator command of one cycle from the latest estimate and the operator."""
        est = self.estimate
        if est is None:  # no feedback folded in yet: hold
            return ActuatorCommand.stop(safe=False)
        cfg = self.config
        if self.height_ref is None and est.status != "initialising":
            self.height_ref = float(est.height / est.support_normal_h[2])
        height = 0.0 if self.height_ref is None else self.height_ref
        ref = self._ref
        vx, wz = float(op.forward_speed), float(op.yaw_rate)
        if (ref.height != height or ref.forward_speed != vx or ref.yaw_rate != wz
                or ref.roll != cfg.roll_ref or ref.pitch != cfg.pitch_ref):
            ref = self._ref = self._reference(cfg.roll_ref, cfg.pitch_ref, height, vx, wz)
        cmd = self.controller.step(est, ref)
        self.status_counts[cmd.status] = self.status_counts.get(cmd.status, 0) + 1
        if cmd.status == "safe_state":
            self._asked = False
            return ActuatorCommand.stop(safe=True)
        vm = self.valve_map
        out = ActuatorCommand(vm.spool(est.alpha, cmd.alpha_rate), vm.drive(cmd.sprocket_rate))
        if self.monitor is not None:  # the rates the sent spools ask for (zero-flow cut, limits)
            self._asked = True
            self._sent_ar[:] = joint_rate_from_spool(self.valve, self.hydraulics, est.alpha,
                                                     out.spool_percent)
            self._sent_br[:] = out.drive_rad_s
        return out

    def command_reference(self, est: Any, alpha_rate: Any, sprocket_rate: Any
                          ) -> ActuatorCommand:
        """The actuator command by the NumPy mapping (the reference of :class:`ValveMap`)."""
        spool = spool_from_joint_rate(self.valve, self.hydraulics, est.alpha, alpha_rate)
        return ActuatorCommand(spool, drive_command(self.valve, sprocket_rate))
