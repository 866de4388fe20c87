"""The one place that picks an engine by its kind: :func:`open_engine`, :func:`simulate_engine`.

Everything else (the closed loop, the ECU emulator's plant, sweeps) holds an
:class:`~quadcrawler.engines.interface.Engine` and calls only its protocol, or
asks :func:`simulate_engine` for an engine's open-loop run of a scenario. A new
engine is a module tree beside ``kinematic/`` and ``mujoco/`` implementing that
protocol, its name added to :data:`~quadcrawler.engines.interface.ENGINES` and
opened (and run open-loop) here. (The factory is a module of its own, not part of ``interface.py``,
because the engines import the interface: a factory there would close an import
loop through its imports of the engines.)
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

from .interface import ENGINES, Engine, EngineFactory, EngineOptions, FaultSource

if TYPE_CHECKING:
    from ..scenario import Scenario
    from ..sensors import SensorModel
    from .result import SimulationResult

__all__ = ["RENDERING_ENGINES", "engine_factory", "engine_label", "open_engine", "simulate_engine"]


def open_engine(kind: str, scenario: Scenario, sensor_model: SensorModel,
                options: EngineOptions | None = None,
                injector: FaultSource | None = None) -> Engine:
    """Open the engine named ``kind`` on a scenario, at rest.

    Parameters
    ----------
    kind : str
        One of :data:`~quadcrawler.engines.interface.ENGINES`: ``"kinematic"``
        (:class:`~quadcrawler.engines.kinematic.stepped.KinematicEngine`) or
        ``"mujoco"`` (:class:`~quadcrawler.engines.mujoco.closed_loop.MujocoEngine`;
        imports ``mujoco``).
    scenario : Scenario
        Machine, terrain, initial pose.
    sensor_model : SensorModel
        Draws the readings (seeded by the caller).
    options : EngineOptions, optional
        Cylinders, steps, plant settings, start state (defaults where absent).
    injector : FaultSource, optional
        Faults in the plant and the sensors; a hole in the ground.

    Returns
    -------
    Engine

    Raises
    ------
    ValueError
        For a ``kind`` not in :data:`~quadcrawler.engines.interface.ENGINES`.
    """
    if kind == "kinematic":
        from .kinematic.stepped import KinematicEngine

        return KinematicEngine(scenario, sensor_model, options, injector)
    if kind == "mujoco":
        from .mujoco.closed_loop import MujocoEngine

        return MujocoEngine(scenario, sensor_model, options, injector)
    raise ValueError(f"engine must be one of {ENGINES}, got {kind!r}")


RENDERING_ENGINES = ("mujoco",)
"""Engines whose runs can be rendered to a video (:mod:`quadcrawler.engines.mujoco.render`)."""


def simulate_engine(kind: str, scenario: Scenario, *, progress: bool = False
                    ) -> SimulationResult:
    """The open-loop run of a scenario's inputs on the engine named ``kind``.

    ``"kinematic"``: :func:`~quadcrawler.engines.kinematic.simulator.simulate`;
    ``"mujoco"``: :func:`~quadcrawler.engines.mujoco.run.simulate_mujoco` (its default
    plant settings).

    Raises
    ------
    ValueError
        For a ``kind`` not in :data:`~quadcrawler.engines.interface.ENGINES`.
    """
    if kind == "kinematic":
        from .kinematic.simulator import simulate

        return simulate(scenario, progress=progress)
    if kind == "mujoco":
        from .mujoco.run import simulate_mujoco

        return simulate_mujoco(scenario, progress=progress)
    raise ValueError(f"engine must be one of {ENGINES}, got {kind!r}")


def engine_factory(engine: str | EngineFactory) -> EngineFactory:
    """An :class:`~quadcrawler.engines.interface.EngineFactory` for an engine name (one of
    :data:`~quadcrawler.engines.interface.ENGINES`, checked now) or the factory itself.

    Raises
    ------
    ValueError
        For a name not in :data:`~quadcrawler.engines.interface.ENGINES`.
    """
    if isinstance(engine, str):
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        return functools.partial(open_engine, engine)
    if not callable(engine):
        raise TypeError(f"engine must be a name or an engine factory, got {engine!r}")
    return engine


def engine_label(engine: str | EngineFactory) -> str:
    """The name a run records for ``engine``: the name itself, or the factory's
    ``name`` attribute, or its ``__name__`` (an engine class's name)."""
    if isinstance(engine, str):
        return engine
    name = getattr(engine, "name", None) or getattr(engine, "__name__", None)
    return str(name) if name else type(engine).__name__
