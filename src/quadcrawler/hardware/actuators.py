"""Actuator mapping: leg joint rates to valve spool commands and back, sprocket rates to drives.

Controller side (forward, per leg i)::

    cylinder speed   v_i = (dL/dalpha)_i alpha_dot_i                       (m/s, + extends)
    flow             q_i = A_cap v_i if v_i >= 0 else A_rod v_i            (m^3/s)
    spool            u_i = sign(q_i) (d + (100 - d) |q_i| / (K Q_r))       (%, |u| <= 100)

with ``d`` the deadband (percent), ``Q_r`` the rated flow at full spool and
``K`` the flow gain; adding ``d`` is the deadband compensation. Plant side
(the inverse)::

    q_i = sign(u_i) K Q_r (|u_i| - d) / (100 - d)   for |u_i| > d, else 0
    v_i = q_i / A_cap if q_i >= 0 else q_i / A_rod;  alpha_dot_i = v_i / (dL/dalpha)_i

so ``inverse(forward(alpha_dot)) = alpha_dot`` for every rate whose flow is
within ``K Q_r`` (the spool then lies outside the deadband), and
``forward(inverse(u)) = u`` for every ``d < |u| <= 100``. Flows smaller than
``zero_flow`` are commanded as a closed valve (no jump to the deadband edge
for noise). The cylinder geometry (areas, ``dL/dalpha``) comes from a
:class:`~quadcrawler.hydraulics.system.HydraulicSystem` given as an argument, so the
hydraulics' own valve model can take this one's place.

Drives: the sprocket rate command (rad/s) is sent as it is, held to
``+-max_sprocket_rate``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._validate import Table
from ..hydraulics.system import LPM, HydraulicSystem, flow_demand, stroke_jacobian

__all__ = [
    "ValveParams",
    "cylinder_speed",
    "drive_command",
    "flow_from_spool",
    "joint_rate_from_spool",
    "load_valve_params",
    "spool_from_flow",
    "spool_from_joint_rate",
    "valve_params_from_dict",
    "valve_params_from_table",
]

VALVE_KEYS = frozenset({"deadband_percent", "rated_flow_lpm", "flow_gain", "zero_flow_lpm",
                        "max_sprocket_rate"})


@dataclass(frozen=True)
class ValveParams:
    """Valve and drive parameters of the actuator mapping (immutable, SI).

    Attributes
    ----------
    deadband_percent : float, %
        Spool travel that passes no flow, in [0, 50).
    rated_flow : float, m^3/s
        Flow at full spool (100 %) and unit gain.
    flow_gain : float
        Dimensionless calibration of the flow (plant: actual over rated).
    zero_flow : float, m^3/s
        Flows below this are commanded as a closed valve.
    max_sprocket_rate : float, rad/s
        Drive command limit.
    """

    deadband_percent: float = 5.0
    rated_flow: float = 300.0 * LPM
    flow_gain: float = 1.0
    zero_flow: float = 0.1 * LPM
    max_sprocket_rate: float = 15.0

    @property
    def max_flow(self) -> float:
        """Largest flow, m^3/s (``flow_gain * rated_flow``)."""
        return self.flow_gain * self.rated_flow

    @classmethod
    def for_hydraulics(cls, hyd: HydraulicSystem, **overrides: float) -> ValveParams:
        """Defaults taken from a machine's hydraulics: the smallest valve ``max_flow`` as
        the rated flow, the circuit's spool deadband (fraction of stroke) in percent.

        The mapping stays linear past the deadband (the hydraulics' own valve has a
        flow-gain curve and a pressure model; it takes this one's place when wired).
        """
        values: dict[str, float] = {"rated_flow": float(np.min(hyd.max_flow))}
        circuit = getattr(hyd, "circuit", None)
        if circuit is not None and hasattr(circuit, "spool_deadband"):
            values["deadband_percent"] = 100.0 * float(circuit.spool_deadband)
        values["zero_flow"] = min(cls.zero_flow, 1e-3 * values["rated_flow"])
        values.update(overrides)
        return cls(**values)


def valve_params_from_table(table: Table) -> ValveParams:
    """Read a ``[valve]`` table (flows in L/min), checked with its key names.

    Parameters
    ----------
    table : Table
        Keys ``deadband_percent`` (0 to < 50), ``rated_flow_lpm`` (> 0),
        ``flow_gain`` (0 < K <= 10), ``zero_flow_lpm`` (>= 0, below the rated
        flow), ``max_sprocket_rate`` (rad/s, 0 < r <= 100); all optional.
    """
    table.check_known(VALVE_KEYS)
    d = ValveParams()
    deadband = table.number("deadband_percent", d.deadband_percent, nonnegative=True)
    if deadband >= 50.0:
        raise table.error("deadband_percent", "must be below 50", deadband)
    rated = table.number("rated_flow_lpm", d.rated_flow / LPM, positive=True, high=1e6)
    gain = table.number("flow_gain", d.flow_gain, positive=True, high=10.0)
    zero = table.number("zero_flow_lpm", d.zero_flow / LPM, nonnegative=True)
    if zero >= rated:
        raise table.error("zero_flow_lpm", "must be below rated_flow_lpm", zero)
    rate = table.number("max_sprocket_rate", d.max_sprocket_rate, positive=True, high=100.0)
    return ValveParams(deadband, rated * LPM, gain, zero * LPM, rate)


def valve_params_from_dict(data: dict[str, Any], file: str | Path = "<dict>") -> ValveParams:
    """:func:`valve_params_from_table` on a plain dict (``file`` names it in messages)."""
    return valve_params_from_table(Table(data, file, "valve"))


def load_valve_params(path: str | Path) -> ValveParams:
    """The ``[valve]`` table of a TOML file (absent: the defaults); bad input -> InputError."""
    import tomllib

    from ..errors import InputError

    file = Path(path)
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("no such file", file=file) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read: {exc}", file=file) from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"malformed TOML: {exc}", file=file) from None
    return valve_params_from_table(Table(data, file).table("valve"))


def cylinder_speed(hyd: HydraulicSystem, alpha: np.ndarray, alpha_rate: np.ndarray) -> np.ndarray:
    """Cylinder speeds ``v = dL/dalpha * alpha_dot``, m/s (+ extends), shape (4,).

    Parameters
    ----------
    hyd : HydraulicSystem
    alpha, alpha_rate : ndarray, shape (4,), rad and rad/s
    """
    return stroke_jacobian(hyd, alpha) * np.asarray(alpha_rate, dtype=float)


def spool_from_flow(params: ValveParams, flow: np.ndarray) -> np.ndarray:
    """Spool commands (%, shape (4,)) for signed flows (m^3/s), deadband compensated."""
    q = np.asarray(flow, dtype=float)
    d = params.deadband_percent
    u = np.sign(q) * (d + (100.0 - d) * np.abs(q) / params.max_flow)
    u = np.where(np.abs(q) < params.zero_flow, 0.0, u)
    return np.clip(u, -100.0, 100.0)


def flow_from_spool(params: ValveParams, spool: np.ndarray) -> np.ndarray:
    """Signed flows (m^3/s, shape (4,)) a valve passes at spool commands (%)."""
    u = np.clip(np.asarray(spool, dtype=float), -100.0, 100.0)
    d = params.deadband_percent
    open_part = np.maximum(np.abs(u) - d, 0.0) / (100.0 - d)
    return np.sign(u) * params.max_flow * open_part


def spool_from_joint_rate(params: ValveParams, hyd: HydraulicSystem, alpha: np.ndarray,
                          alpha_rate: np.ndarray) -> np.ndarray:
    """Spool commands (%, shape (4,)) for wanted joint rates (rad/s) at angles ``alpha`` (rad)."""
    return spool_from_flow(params, flow_demand(hyd, cylinder_speed(hyd, alpha, alpha_rate)))


def joint_rate_from_spool(params: ValveParams, hyd: HydraulicSystem, alpha: np.ndarray,
                          spool: np.ndarray) -> np.ndarray:
    """Joint rates (rad/s, shape (4,)) the valves give at spool commands (%) and angles (rad)."""
    q = flow_from_spool(params, spool)
    speed = np.where(q >= 0.0, q / hyd.cap_area, q / hyd.rod_area)
    return speed / stroke_jacobian(hyd, alpha)


def drive_command(params: ValveParams, sprocket_rate: np.ndarray) -> np.ndarray:
    """Drive commands (rad/s, shape (4,)): the wanted sprocket rates held to the limit."""
    r = params.max_sprocket_rate
    return np.clip(np.asarray(sprocket_rate, dtype=float), -r, r)
