"""Fault injection into the closed loop, both engines.

:class:`FaultInjector` changes what the plant does and what the controller
measures; :func:`terrain_with_hole` digs a pit the controller's map lacks.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from ..._validate import Table
from .spec import (
    HYDRAULIC_FAULTS,
    Fault,
    Hole,
    HydraulicLeak,
    ImuBias,
    PressureLoss,
    ReliefStuckOpen,
    SensorDropout,
    SpoolStuck,
    StuckCylinder,
    TrackStopped,
    fault_active,
)

__all__ = ["FaultInjector", "check_fault_for_scenario", "terrain_with_hole"]


# --------------------------------------------------------------------------- the hole


def _pit_depth(d: np.ndarray, radius: float, depth: float) -> np.ndarray:
    """Depth of the pit at distance ``d`` (m) from its centre: flat bottom out to 70 % of
    the radius, then a smooth (cubic) rim up to the ground at the radius."""
    inner = 0.7 * radius
    u = np.clip((d - inner) / max(radius - inner, 1e-9), 0.0, 1.0)
    return depth * (1.0 - u * u * (3.0 - 2.0 * u))


def terrain_with_hole(terrain: Any, hole: Hole) -> Any:
    """The terrain with the pit dug in: a :class:`~quadcrawler.terrain.HeightmapTerrain`.

    Heightmap (and rough) terrains get the pit carved into their grid; flat
    ground becomes a 0.1 m grid around the pit (exact, since a height map is
    held at its edges). Other kinds are refused.

    Raises
    ------
    ValueError
        Another terrain kind, or a pit not inside the grid.
    """
    from ...terrain import FlatTerrain, HeightmapTerrain

    r = 0.5 * hole.diameter
    cx, cy = hole.position
    if isinstance(terrain, FlatTerrain):
        cell = 0.1
        n = int(math.ceil((r + 1.0) / cell))
        heights = np.full((2 * n + 1, 2 * n + 1), terrain.height_m)
        base = HeightmapTerrain(heights, cell, (cx - n * cell, cy - n * cell))
    elif isinstance(terrain, HeightmapTerrain):
        base = terrain
    else:
        raise ValueError(f"a hole needs flat, heightmap or rough terrain, not "
                         f"'{getattr(terrain, 'kind', type(terrain).__name__)}'")
    x0, x1, y0, y1 = base.extent
    if not (x0 + r <= cx <= x1 - r and y0 + r <= cy <= y1 - r):
        raise ValueError(f"the hole (radius {r:g} m) must lie inside the terrain grid "
                         f"x [{x0:g}, {x1:g}], y [{y0:g}, {y1:g}] m")
    ny, nx = base.heights.shape
    X = base.origin[0] + np.arange(nx) * base.cell
    Y = base.origin[1] + np.arange(ny) * base.cell
    D = np.hypot(X[None, :] - cx, Y[:, None] - cy)
    z = np.array(base.heights, dtype=float) - _pit_depth(D, r, hole.depth)
    return HeightmapTerrain(z, base.cell, base.origin, kind=base.kind)


def check_fault_for_scenario(fault: Fault, scenario: Any, where: Table) -> None:
    """Refuse a fault the scenario cannot carry (a hole off its terrain map).

    Raises
    ------
    InputError
        At ``where``'s ``position`` key: the hole cannot be dug into the scenario's
        terrain (:func:`terrain_with_hole`).
    """
    if isinstance(fault, Hole):
        try:
            terrain_with_hole(scenario.terrain, fault)
        except ValueError as exc:
            raise where.error("position", str(exc), list(fault.position)) from None


# --------------------------------------------------------------------------- injection


class FaultInjector:
    """Applies faults to a closed-loop run (mutable: held readings, the noise rng).

    Parameters
    ----------
    faults : sequence of Fault
    """

    def __init__(self, faults: tuple[Fault, ...] | list[Fault]) -> None:
        self.faults = tuple(faults)
        self._held: dict[str, Any] = {}
        self._rngs = {f.name: np.random.default_rng(f.seed) for f in self.faults
                      if isinstance(f, ImuBias)}
        self._leaks: dict[str, float] = {}  # a pressure loss's orifice, sized at its onset
        self.oil = False
        """Whether the run's cylinders are the pressure model (set by the closed loop):
        then a stuck cylinder and a pressure loss act in the oil (:meth:`hydraulics`),
        otherwise on the ideal flow source (:meth:`joint_rates`)."""

    def plant_terrain(self, terrain: Any) -> Any:
        """The ground the plant drives on (the controller keeps its map)."""
        for f in self.faults:
            if isinstance(f, Hole):
                terrain = terrain_with_hole(terrain, f)
        return terrain

    def joint_rates(self, t: float, alpha_rate: np.ndarray, flow: np.ndarray | None = None
                    ) -> np.ndarray:
        """Joint rates (rad/s, (4,)) the cylinders really give at ``t``; ``flow`` is
        zeroed in place for a stuck cylinder. The ideal flow source only: on the
        pressure model (:attr:`oil`) these faults act in :meth:`hydraulics`."""
        out = alpha_rate
        if self.oil:
            return out
        for f in self.faults:
            if isinstance(f, StuckCylinder | PressureLoss) and fault_active(f, t):
                out = np.array(out, dtype=float)
                i = f.leg - 1
                if isinstance(f, StuckCylinder):
                    out[i] = 0.0
                    if flow is not None:
                        flow[i] = 0.0
                else:
                    out[i] -= f.sag_rate
        return out

    @property
    def one_sided_contact(self) -> bool:
        """Whether a crawler may lose the ground (a :class:`Hole`): the engine's contact
        is then one-sided."""
        return any(isinstance(f, Hole) for f in self.faults)

    @property
    def hydraulic(self) -> bool:
        """Whether any fault exists only on the pressure model (the run must use it)."""
        return any(isinstance(f, HYDRAULIC_FAULTS) for f in self.faults)

    def hydraulics(self, t: float, legs: Any) -> None:
        """Set the physical faults active at ``t`` into ``legs``' parameters (in place).

        ``legs`` is a :class:`quadcrawler.hydraulics.pressure.HydraulicLegs`; its
        nominal parameters are restored first, so a fault with a duration ends.
        The two older cylinder faults act physically here too:

        - a **stuck cylinder** is a jammed piston
          (:meth:`~quadcrawler.hydraulics.pressure.HydraulicLegs.set_jammed`): the leg
          stands, the valve's flow builds pressure against the jam;
        - a **pressure loss** is a leak from the cap chamber to tank, an orifice
          sized at the fault's onset so that the leg, carrying the load it carries
          then (the cap pressure measured then), sags at ``sag_rate``: the leak
          flow ``sag_rate dL/dalpha A_A`` at that pressure, growing with the square
          root of the pressure afterwards (a heavier leg sags faster, an unloaded
          one barely).
        """
        legs.restore_parameters()
        for f in self.faults:
            if isinstance(f, StuckCylinder | PressureLoss) and fault_active(f, t):
                if isinstance(f, StuckCylinder):
                    legs.set_jammed(f.leg - 1)
                else:
                    legs.set_leak(f.leg - 1, self._leak_flow(f, legs))
            if isinstance(f, HYDRAULIC_FAULTS) and fault_active(f, t):
                if isinstance(f, HydraulicLeak):
                    legs.set_leak(f.leg - 1, f.leak_flow)
                elif isinstance(f, SpoolStuck):
                    legs.set_stuck_spool(f.leg - 1, f.position)
                elif isinstance(f, ReliefStuckOpen):
                    legs.set_relief_open(f.leg - 1)
                else:
                    legs.set_pump_pressure(f.pressure)

    def _leak_flow(self, f: PressureLoss, legs: Any) -> float:
        """The leak's flow at 100 bar (m^3/s): ``sag_rate`` at the onset's cap pressure."""
        q100 = self._leaks.get(f.name)
        if q100 is None:
            from ...hydraulics.system import BAR, alpha_of_length, stroke_jacobian

            hyd = legs.hyd
            c = hyd.circuit
            i = f.leg - 1
            length = np.asarray(legs.x + hyd.length_min, dtype=float)
            g = float(stroke_jacobian(hyd, alpha_of_length(hyd, length))[i])
            q = f.sag_rate * g * float(hyd.cap_area[i])  # m^3/s at the onset's pressure
            dp = max(float(legs.p_cap[i]) - c.tank_pressure, 1.0 * BAR)

            def orifice(x: float) -> float:
                return x / math.sqrt(x + c.laminar_pressure)

            q100 = q * orifice(100.0 * BAR - c.tank_pressure) / orifice(dp)
            self._leaks[f.name] = q100
        return q100

    def sprocket_rates(self, t: float, sprocket_rate: np.ndarray) -> np.ndarray:
        """Sprocket rates (rad/s, (4,)) the tracks really turn at, at ``t``."""
        out = sprocket_rate
        for f in self.faults:
            if isinstance(f, TrackStopped) and fault_active(f, t):
                out = np.array(out, dtype=float)
                out[f.leg - 1] = 0.0
        return out

    def frame(self, frame: Any) -> Any:
        """The :class:`~quadcrawler.sensors.SensorFrame` the faulty sensors give.

        An IMU bias tilts the IMU's axes by the bias (roll about x, then pitch
        about y), so the attitude the estimator levels to is off by it (its
        noise, if any, as a random tilt per sample); a ``missing`` sensor reads
        NaN, a ``stale`` one repeats its last good reading. The ``height``
        sensor of the older faults has no counterpart (the height is estimated
        from the legs): it is not injected here.
        """
        from ...rotations import rpy_to_matrix

        t = frame.t
        gyro, accel, alpha = frame.gyro_b, frame.accel_b, frame.alpha
        for f in self.faults:
            if isinstance(f, ImuBias) and fault_active(f, t):
                e = self._rngs[f.name].standard_normal(2) if f.noise else np.zeros(2)
                Rb = rpy_to_matrix(np.array([f.bias[0] + f.noise * float(e[0]),
                                             f.bias[1] + f.noise * float(e[1]), 0.0]))
                gyro, accel = Rb.T @ gyro, Rb.T @ accel
        for f in self.faults:
            if not isinstance(f, SensorDropout) or f.sensor == "height":
                continue
            key = "frame:" + f.name
            if fault_active(f, t):
                if f.mode == "missing":
                    if f.sensor == "imu":
                        gyro, accel = np.full(3, math.nan), np.full(3, math.nan)
                    else:
                        alpha = np.array(alpha, dtype=float)
                        alpha[f.leg - 1] = math.nan
                    continue
                held = self._held.get(key)
                if f.sensor == "imu":
                    if held is None:
                        held = self._held[key] = (gyro.copy(), accel.copy())
                    gyro, accel = held
                else:
                    i = f.leg - 1
                    if held is None:
                        held = self._held[key] = float(alpha[i])
                    alpha = np.array(alpha, dtype=float)
                    alpha[i] = held
            else:
                self._held.pop(key, None)
        if gyro is frame.gyro_b and accel is frame.accel_b and alpha is frame.alpha:
            return frame
        return replace(frame, gyro_b=gyro, accel_b=accel, alpha=alpha)
