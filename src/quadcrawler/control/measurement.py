"""The ``[control]`` table's legacy sensor-noise keys (:class:`SensorNoise`).

The controller and the fault monitor read the sensor model's frames and the
estimate (:mod:`quadcrawler.sensors`, :mod:`quadcrawler.control.estimator`);
the truth-based measurement that this module made once is gone.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SensorNoise"]


@dataclass(frozen=True)
class SensorNoise:
    """Legacy ``[control]`` noise and bias keys (validated, read by nothing since the
    controller and the fault monitor run on the sensor model: ``[sensors]``).

    Attributes
    ----------
    roll_std, pitch_std : float, rad
    height_std : float, m
    roll_bias, pitch_bias : float, rad
    height_bias : float, m
    """

    roll_std: float = 0.0
    pitch_std: float = 0.0
    height_std: float = 0.0
    roll_bias: float = 0.0
    pitch_bias: float = 0.0
    height_bias: float = 0.0
