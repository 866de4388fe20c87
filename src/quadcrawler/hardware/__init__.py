"""The machine on a bus: hardware interface, actuator mapping, CAN database, nodes, replay.

Offered here (python-can and cantools load only when a bus or the database is used,
so importing this package loads neither):

* the ros2_control-style interface: :class:`SensorFrame`, :class:`ActuatorCommand`,
  :class:`HardwareInterface`, :class:`SimulatedHardware` (``SensorFrame`` is
  :class:`quadcrawler.sensors.SensorFrame`), and the in-memory
  :class:`FakeHydraulicPlant` (``interface.py``);
* the actuator mapping, joint rate -> cylinder speed -> flow -> spool % and back,
  :class:`ValveParams` (``actuators.py``);
* the CAN database built in Python and shipped as ``data/can/quadcrawler.dbc``
  (``dbc.py``), frame encoding with counters and checksums (``codec.py``);
* the kinematic engine and the MuJoCo plant behind the interface,
  :class:`EngineHardware` (``engines.py``), and the posture controller for the
  node, :class:`PostureController` (estimator + controller + valve mapping,
  ``posture.py``);
* the controller side :class:`~quadcrawler.hardware.can_bus.CanHardware`
  (``can_bus.py``), the ECU emulator (``ecu.py``), the controller node and a
  scripted operator (``node.py``), the fixed-rate loop (``loop.py``), a run of
  both sides on one bus (``sil.py``) and the replay of a logged run (``replay.py``).

What a command writes of these runs (the replay's and a scenario run's folders, the
DBC file) is the application's (:mod:`quadcrawler.app.bus_report`).

docs/hardware.md describes the frames, the watchdogs and how to run on ``socketcan``.
"""

from __future__ import annotations

from .actuators import (
    ValveParams,
    flow_from_spool,
    joint_rate_from_spool,
    spool_from_flow,
    spool_from_joint_rate,
)
from .can_bus import CanHardware, ControllerEndpoint, OperatorInput, open_bus
from .codec import FrameCodec, load_database
from .dbc import build_database
from .ecu import EcuEmulator, EcuSettings, FeedbackFault
from .engines import EngineHardware, TruthTrace
from .interface import (
    ActuatorCommand,
    FakeHydraulicPlant,
    HardwareInterface,
    SensorFrame,
    SimulatedHardware,
    empty_frame,
)
from .loop import LoopStats, paused_gc, run_fixed_rate
from .node import (
    ControllerNode,
    ControllerRun,
    HoldPostureController,
    NodeController,
    NodeSettings,
    ScriptedOperator,
    run_controller,
)
from .posture import PostureController
from .replay import ReplayResult, read_log, replay_log
from .sil import (
    BusEvents,
    BusRun,
    BusSetup,
    EngineRun,
    run_bus,
    run_engine_sil,
    run_fake_sil,
    scenario_operator,
)

__all__ = [
    "ActuatorCommand",
    "BusEvents",
    "BusRun",
    "BusSetup",
    "CanHardware",
    "ControllerEndpoint",
    "ControllerNode",
    "ControllerRun",
    "EcuEmulator",
    "EcuSettings",
    "EngineHardware",
    "EngineRun",
    "FakeHydraulicPlant",
    "FeedbackFault",
    "FrameCodec",
    "HardwareInterface",
    "HoldPostureController",
    "LoopStats",
    "NodeController",
    "NodeSettings",
    "OperatorInput",
    "PostureController",
    "ReplayResult",
    "ScriptedOperator",
    "SensorFrame",
    "SimulatedHardware",
    "TruthTrace",
    "ValveParams",
    "build_database",
    "empty_frame",
    "flow_from_spool",
    "joint_rate_from_spool",
    "load_database",
    "open_bus",
    "paused_gc",
    "read_log",
    "replay_log",
    "run_bus",
    "run_controller",
    "run_engine_sil",
    "run_fake_sil",
    "run_fixed_rate",
    "scenario_operator",
    "spool_from_flow",
    "spool_from_joint_rate",
]
