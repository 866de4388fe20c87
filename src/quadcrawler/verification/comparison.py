"""Model against plant, channel by channel: NRMSE, peak error, the gate and the verdict.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..engines.result import SimulationResult
from ..model import TWIST_NAMES
from ..trajectory import HF_CUTOFF_HZ, twist_hf_rms

__all__ = [
    "ANGULAR_GATE",
    "LINEAR_GATE",
    "NRMSE_TARGET",
    "CaseComparison",
    "ChannelMetrics",
    "channel_metrics",
    "compare_runs",
]

NRMSE_TARGET = 0.03
"""Largest normalised RMSE (RMSE over the multibody peak) of a verified channel."""

LINEAR_GATE = 5e-3
"""m/s: linear channels whose multibody and model peaks are both below this are not judged."""

ANGULAR_GATE = 5e-3
"""rad/s: angular channels whose multibody and model peaks are both below this are not judged."""

UNITS = {"vx": "m/s", "vy": "m/s", "vz": "m/s", "wx": "rad/s", "wy": "rad/s", "wz": "rad/s"}


@dataclass(frozen=True)
class ChannelMetrics:
    """Model against multibody on one twist channel.

    Attributes
    ----------
    rmse : float
        Root-mean-square difference, m/s or rad/s.
    nrmse : float or None
        ``rmse / peak_mbd`` (None where the multibody signal is zero).
    peak_model, peak_mbd : float
        Peak magnitudes of the model's and the plant's signal.
    correlation : float or None
        Pearson correlation (None where either signal is constant).
    gated : bool
        Whether the channel is judged: the plant's *or* the model's peak above
        the gate (so motion the model predicts and the plant lacks is caught).
    passed : bool or None
        ``nrmse <= NRMSE_TARGET`` for a judged channel (False where the plant
        does not move at all), else None.
    """

    rmse: float
    nrmse: float | None
    peak_model: float
    peak_mbd: float
    correlation: float | None
    gated: bool
    passed: bool | None

    def as_dict(self) -> dict[str, Any]:
        return {
            "rmse": self.rmse,
            "nrmse": self.nrmse,
            "peak_model": self.peak_model,
            "peak_mbd": self.peak_mbd,
            "correlation": self.correlation,
            "gated": self.gated,
            "passed": self.passed,
        }


def channel_metrics(
    model: np.ndarray, mbd: np.ndarray, gate: float, target: float = NRMSE_TARGET
) -> ChannelMetrics:
    """Compare one channel.

    Parameters
    ----------
    model, mbd : ndarray, shape (n,)
        The kinematic model's and the plant's signal at the same times.
    gate : float
        Peak of ``mbd`` or of ``model`` above which the channel is judged.
    target : float
        Largest nrmse of a passing channel.
    """
    model = np.asarray(model, dtype=float)
    mbd = np.asarray(mbd, dtype=float)
    rmse = float(np.sqrt(np.mean((model - mbd) ** 2)))
    peak_mbd = float(np.max(np.abs(mbd)))
    peak_model = float(np.max(np.abs(model)))
    nrmse = rmse / peak_mbd if peak_mbd > 0.0 else None
    sm, sb = float(np.std(model)), float(np.std(mbd))
    corr = None
    if sm > 1e-15 and sb > 1e-15:
        corr = float(np.mean((model - model.mean()) * (mbd - mbd.mean())) / (sm * sb))
    gated = max(peak_mbd, peak_model) > gate
    passed = (nrmse is not None and nrmse <= target) if gated else None
    return ChannelMetrics(rmse, nrmse, peak_model, peak_mbd, corr, gated, passed)


@dataclass(frozen=True, eq=False)
class CaseComparison:
    """One scenario through both engines.

    Attributes
    ----------
    name : str
        Case name (``"pitch"``, ``"roll_constant_speed"``, ...).
    kind : str
        ``"coordinated"`` (judged against the target) or ``"constant_speed"``.
    kinematic, mujoco : SimulationResult
    channels : dict of str to ChannelMetrics
        Per twist channel (``"vx"`` ... ``"wz"``).
    """

    name: str
    kind: str
    kinematic: SimulationResult
    mujoco: SimulationResult
    channels: dict[str, ChannelMetrics]

    @property
    def verified(self) -> bool:
        """Every judged channel passes (no judged channel: False)."""
        judged = [c for c in self.channels.values() if c.gated]
        return bool(judged) and all(c.passed for c in judged)

    def as_dict(self) -> dict[str, Any]:
        kin, mbd = self.kinematic.trajectory, self.mujoco.trajectory
        return {
            "scenario": self.kinematic.scenario.name,
            "kind": self.kind,
            "target_applies": self.kind == "coordinated",
            "verified": self.verified,
            "channels": {k: v.as_dict() for k, v in self.channels.items()},
            "hf_rms": {"cutoff_hz": HF_CUTOFF_HZ, "mujoco": twist_hf_rms(mbd),
                       "model": twist_hf_rms(kin)},
            "max_model_residual_m_s": float(np.max(kin.residual)),
            "max_mbd_slip_m_s": float(np.max(mbd.residual)),
            "max_abs_mbd_gap_m": float(np.max(np.abs(mbd.gap))),
            "final_position_model_m": kin.position_a[-1].tolist(),
            "final_position_mbd_m": mbd.position_a[-1].tolist(),
            "final_rpy_model_deg": np.degrees(kin.rpy[-1]).tolist(),
            "final_rpy_mbd_deg": np.degrees(mbd.rpy[-1]).tolist(),
            "mujoco": self.mujoco.extra_metrics.get("mujoco", {}),
        }


def compare_runs(
    name: str, kind: str, kinematic: SimulationResult, mujoco: SimulationResult
) -> CaseComparison:
    """Channel metrics of two runs of the same scenario (rows at the same times)."""
    kt, mt = kinematic.trajectory, mujoco.trajectory
    if kt.t.shape != mt.t.shape or not np.allclose(kt.t, mt.t):
        raise ValueError("the two runs must have rows at the same times")
    channels = {}
    for c, ch in enumerate(TWIST_NAMES):
        gate = LINEAR_GATE if c < 3 else ANGULAR_GATE
        channels[ch] = channel_metrics(kt.twist_b[:, c], mt.twist_b[:, c], gate)
    return CaseComparison(name, kind, kinematic, mujoco, channels)
