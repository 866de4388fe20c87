"""The one stepping interface of both engines (quadcrawler.engines.interface).

The closed loop and the ECU's plant step the kinematic engine and the MuJoCo
plant only through ``write(JointCommand)``, ``advance(dt)`` and ``read()``;
the truth is a separate accessor.
"""

from __future__ import annotations

import numpy as np
import pytest

from quadcrawler.engines.interface import (
    ENGINES,
    EngineInterface,
    JointCommand,
    SimulatedEngine,
)
from quadcrawler.hardware.engines import EngineHardware
from quadcrawler.scenario import load_scenario
from quadcrawler.sensors import SensorFrame, SensorModel

SLOPE = load_scenario("slope")


def _engine(name: str, hydraulics: str = "flow") -> SimulatedEngine:
    spec = SLOPE.machine.sensors
    return SimulatedEngine(SLOPE, name, SensorModel(spec, np.random.default_rng(0)),
                           hydraulics=hydraulics)


@pytest.mark.parametrize("name", ENGINES)
def test_both_engines_step_through_the_same_three_calls(name):
    if name == "mujoco":
        pytest.importorskip("mujoco")
    hw = _engine(name)
    assert isinstance(hw, EngineInterface)
    rest = hw.read()  # before any step: one reading of the machine at rest, at t = 0
    assert len(rest) == 1 and isinstance(rest[0], SensorFrame) and rest[0].t == 0.0
    assert hw.read() == ()  # nothing new until the engine advances
    t0 = hw.time
    wanted = np.array([0.02, -0.02, 0.01, 0.0])
    hw.write(JointCommand(wanted, np.full(4, 0.5)))
    for _ in range(3):
        hw.advance(0.01)
    frames = hw.read()
    # three 10 ms steps at the sensors' 200 Hz: six readings, 5 ms apart on the engine's
    # clock (the MuJoCo plant samples on its own steps: within one of them)
    dt = SLOPE.machine.sensors.dt
    assert len(frames) == 6
    np.testing.assert_allclose(np.diff([f.t for f in frames]), dt,
                               atol=1e-9 if name == "kinematic" else 1.5e-3)
    assert frames[-1].t == pytest.approx(hw.time) and hw.time == pytest.approx(t0 + 0.03)
    truth = hw.truth()
    assert truth.t == pytest.approx(hw.time)
    # the hips moved as commanded (the ideal flow source delivers the command within its lag)
    moved = truth.state.alpha - SLOPE.machine.alpha_lower  # finite, within the limits
    assert np.all(np.isfinite(moved)) and np.all(moved >= 0.0)
    assert np.sign(truth.alpha_rate[0]) == 1 and np.sign(truth.alpha_rate[1]) == -1
    # the hip encoders read the truth (to their noise and resolution)
    np.testing.assert_allclose(frames[-1].alpha, truth.state.alpha, atol=2e-3)


def test_joint_command_is_frozen_and_checked_for_shape():
    c = JointCommand([0.1, 0.2, 0.3, 0.4], np.zeros(4))
    with pytest.raises(ValueError):
        c.alpha_rate[0] = 1.0
    with pytest.raises(ValueError):
        JointCommand([0.1, 0.2], np.zeros(4))


def test_the_bus_plant_is_the_same_interface_behind_the_valve_mapping():
    hw = EngineHardware(SLOPE, "kinematic")
    assert isinstance(hw.sim, SimulatedEngine)
    np.testing.assert_array_equal(hw.state().alpha, hw.sim.truth().state.alpha)
