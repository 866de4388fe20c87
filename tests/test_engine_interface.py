"""The engine protocol (quadcrawler.engines.interface) and its one factory.

The closed loop and the ECU's plant step every engine only through ``write``,
``advance``, ``read`` and ``truth`` (and ``reset``); an engine the package does not
know, written here against the protocol alone, runs the closed loop.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

import quadcrawler
from quadcrawler.constants import GRAVITY
from quadcrawler.contact import initial_state
from quadcrawler.control.closed_loop import run_closed_loop
from quadcrawler.engines.factory import engine_factory, open_engine
from quadcrawler.engines.interface import (
    ENGINES,
    Engine,
    EngineOptions,
    EngineTruth,
    JointCommand,
    SampledEngine,
)
from quadcrawler.hardware.engines import EngineHardware
from quadcrawler.hydraulics.system import stroke_length
from quadcrawler.machine import machine_hydraulics
from quadcrawler.scenario import load_scenario
from quadcrawler.sensors import SensorFrame, SensorModel
from quadcrawler.state import State

SLOPE = load_scenario("slope")


def _engine(name: str, hydraulics: str = "flow") -> Engine:
    spec = SLOPE.machine.sensors
    return open_engine(name, SLOPE, SensorModel(spec, np.random.default_rng(0)),
                       EngineOptions(hydraulics=hydraulics))


@pytest.mark.parametrize("name", ENGINES)
def test_both_engines_step_through_the_same_calls(name):
    if name == "mujoco":
        pytest.importorskip("mujoco")
    hw = _engine(name)
    assert isinstance(hw, Engine) and isinstance(hw, SampledEngine)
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


def test_reset_puts_the_kinematic_engine_back_where_it_was_opened():
    hw = _engine("kinematic", hydraulics="pressure")
    start = hw.truth()
    hw.read()
    hw.write(JointCommand([0.05, -0.05, 0.05, -0.05], np.full(4, 1.0)))
    for _ in range(20):
        hw.advance(0.01)
    assert hw.time == pytest.approx(0.2)
    assert np.max(np.abs(hw.truth().state.alpha - start.state.alpha)) > 1e-3
    hw.reset()
    again = hw.truth()
    assert hw.time == 0.0 and again.t == 0.0
    np.testing.assert_array_equal(again.state.alpha, start.state.alpha)
    np.testing.assert_array_equal(again.state.position_a, start.state.position_a)
    np.testing.assert_array_equal(again.p_cap, start.p_cap)
    rest = hw.read()  # the reading at rest again, once
    assert len(rest) == 1 and rest[0].t == 0.0 and hw.read() == ()
    hw.advance(0.01)  # the written command was forgotten: the legs hold (closed valves)
    assert np.max(np.abs(hw.truth().state.alpha - start.state.alpha)) < 1e-4


def test_joint_command_is_frozen_and_checked_for_shape():
    c = JointCommand([0.1, 0.2, 0.3, 0.4], np.zeros(4))
    with pytest.raises(ValueError):
        c.alpha_rate[0] = 1.0
    with pytest.raises(ValueError):
        JointCommand([0.1, 0.2], np.zeros(4))


def test_the_factory_refuses_an_unknown_engine_and_bad_options():
    model = SensorModel(SLOPE.machine.sensors, np.random.default_rng(0))
    with pytest.raises(ValueError, match="engine must be one of"):
        open_engine("bullet", SLOPE, model)
    with pytest.raises(ValueError, match="engine must be one of"):
        engine_factory("bullet")
    with pytest.raises(ValueError, match="hydraulics"):
        EngineOptions(hydraulics="air")
    pytest.importorskip("mujoco")
    with pytest.raises(ValueError, match="initial_state"):
        open_engine("mujoco", SLOPE, model,
                    EngineOptions(initial_state=initial_state(SLOPE)))


def test_the_bus_plant_steps_the_same_protocol_behind_the_valve_mapping():
    hw = EngineHardware(SLOPE, "kinematic")
    assert isinstance(hw.sim, Engine)
    np.testing.assert_array_equal(hw.state().alpha, hw.sim.truth().state.alpha)


def test_only_the_factory_branches_on_the_engine_kind():
    """No module but engines/factory.py compares a value with an engine's name (the
    CLI's ``--engine`` options, and its simulate command's MuJoCo-only ``--video``,
    pass a name through)."""
    root = Path(quadcrawler.__file__).parent
    found = []
    for path in root.rglob("*.py"):
        rel = path.relative_to(root).as_posix()
        if rel in ("engines/factory.py", "app/cli.py"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare):
                for side in (node.left, *node.comparators):
                    if isinstance(side, ast.Constant) and side.value in ENGINES:
                        found.append(f"{rel}:{node.lineno}")
    assert found == []


# --------------------------------------------------------------------------- a third engine


class StandEngine:
    """A machine on a rigid stand: its platform never moves, its hips follow the command
    exactly (within their limits) and its tracks spin free. Written against the
    protocol alone (no base class of the package)."""

    name = "stand"

    def __init__(self, scenario, sensor_model, options=None, injector=None):
        self.options = EngineOptions() if options is None else options
        self.injector = injector
        self.machine = scenario.machine
        self.model = sensor_model
        self.sample_dt = self.options.sample_dt or sensor_model.spec.dt
        self.start = initial_state(scenario)
        self.written: list[JointCommand] = []
        self.reset()

    @property
    def time(self) -> float:
        return self.t

    def reset(self) -> None:
        self.t = 0.0
        self.alpha = self.start.alpha.copy()
        self.beta = np.zeros(4)
        self.rate = np.zeros(4)
        self.command = JointCommand(np.zeros(4), np.zeros(4))
        self.pending = [0.0]  # sample times not read yet: at rest first

    def write(self, command: JointCommand) -> None:
        self.command = command
        self.written.append(command)

    def advance(self, dt: float) -> None:
        m = self.machine
        n = int(round(dt / self.sample_dt))
        for _ in range(n):
            h = self.sample_dt
            new = np.clip(self.alpha + self.command.alpha_rate * h, m.alpha_lower,
                          m.alpha_upper)
            self.rate = (new - self.alpha) / h
            self.alpha = new
            self.beta = self.beta + self.command.sprocket_rate * h
            self.t += h
            self.pending.append(self.t)

    def read(self) -> tuple[SensorFrame, ...]:
        hyd = machine_hydraulics(self.machine)
        f_b = self.start.R_ab.T @ np.array([0.0, 0.0, GRAVITY])
        out = tuple(self.model.sample(t, np.zeros(3), f_b, self.alpha, self.beta,
                                      stroke_length(hyd, self.alpha) - hyd.length_min)
                    for t in self.pending)
        self.pending = []
        return out

    def truth(self) -> EngineTruth:
        s = self.start
        return EngineTruth(self.t, State(s.position_a, s.R_ab, self.alpha, self.beta,
                                         s.outrigger), np.zeros(4), np.zeros(6),
                           self.rate.copy(), np.zeros(4), 0.0)


def test_a_third_engine_written_against_the_protocol_runs_the_closed_loop():
    opened: list[StandEngine] = []

    def stand(scenario, sensor_model, options=None, injector=None):
        opened.append(StandEngine(scenario, sensor_model, options, injector))
        return opened[-1]

    stand.name = "stand"
    run = run_closed_loop(SLOPE, stand, duration=1.0)
    (eng,) = opened
    assert isinstance(eng, Engine) and not isinstance(eng, SampledEngine)
    n = 101  # 1 s at 100 Hz, both ends
    assert run.trajectory.t.size == n and run.trajectory.engine == "stand"
    assert eng.options.hydraulics == "pressure" and eng.options.sample_dt == pytest.approx(0.005)
    # every step's command was written to the engine and recorded as sent
    assert len(eng.written) == n
    np.testing.assert_array_equal(run.alpha_rate_cmd, [c.alpha_rate for c in eng.written])
    # the stand holds the slope's 6 deg nose-up: the controller asks the legs to level it,
    # and the hips the stand moved are the truth recorded
    assert np.max(np.abs(run.alpha_rate_cmd)) > 1e-3
    np.testing.assert_allclose(run.trajectory.alpha[-1], eng.alpha, atol=1e-12)
    np.testing.assert_allclose(run.trajectory.position_a, np.tile(eng.start.position_a, (n, 1)))
    assert run.p_cap is None  # this engine has no pressure model
    assert run.estimate is not None and run.estimate.ready[-1]
