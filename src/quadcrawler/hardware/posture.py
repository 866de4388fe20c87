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

Everything it computes comes from the frames it is given and the cycle count,
so a replay of the logged frames (:func:`~quadcrawler.hardware.replay.replay_log`)
makes the same commands bit for bit.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from .actuators import ValveParams, drive_command, spool_from_joint_rate
from .can_bus import OperatorInput
from .interface import ActuatorCommand, SensorFrame

__all__ = ["PostureController"]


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

    Attributes
    ----------
    estimate : Estimate or None
        The latest estimate.
    status_counts : dict of str to int
        The controller's step status (``"ok"``, ``"initialising"``, ...) counted.
    """

    def __init__(self, scenario: Any, valve: ValveParams | None = None,
                 period: float = 0.01) -> None:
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
        self.estimates: list[tuple[float, float, float, bool]] = []
        """``(t, roll, pitch, ready)`` of every estimate (s, rad; for scoring and plots)."""

    @property
    def safe_events(self) -> list:
        """The controller's :class:`~quadcrawler.control.controller.SafeStateEvent` list."""
        return self.controller.safe_events

    def observe(self, frame: SensorFrame) -> None:
        """Fold one feedback cycle's readings into the estimator (its clock: ``frame.t``)."""
        self.t = float(frame.t)
        est = self.estimate = self.estimator.step(frame, t_now=self.t)
        self.estimates.append((self.t, est.roll, est.pitch, est.status != "initialising"))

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
        ref = self._reference(cfg.roll_ref, cfg.pitch_ref,
                              0.0 if self.height_ref is None else self.height_ref,
                              float(op.forward_speed), float(op.yaw_rate))
        cmd = self.controller.step(est, ref)
        self.status_counts[cmd.status] = self.status_counts.get(cmd.status, 0) + 1
        if cmd.status == "safe_state":
            return ActuatorCommand.stop(safe=True)
        spool = spool_from_joint_rate(self.valve, self.hydraulics, est.alpha, cmd.alpha_rate)
        return ActuatorCommand(spool, drive_command(self.valve, cmd.sprocket_rate))
