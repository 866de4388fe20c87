"""What the controller makes of the ground it cannot see: no-slip rows, warp gaps, fade.

* :func:`~quadcrawler.no_slip.no_slip_rows` (re-exported from the model layer): the
  paper's no-slip rows of a pose on a terrain (the controller's is the estimated
  support plane);
* :func:`warp_gaps`: contact gaps for the warp feedback, from the crawler loads the
  chamber pressures give;
* :func:`warp_fade`: how the warp feedback fades while the tracks skid-steer.
"""

from __future__ import annotations

import numpy as np

from ..constants import GRAVITY
from ..machine import Machine
from ..no_slip import no_slip_rows
from ._kernels import warp_kernel

__all__ = ["LOW_LOAD_SHARE", "no_slip_rows", "track_gauge", "track_offsets", "warp_fade",
           "warp_gaps"]

LOW_LOAD_SHARE = 0.25
"""A crawler carrying less than this share of a quarter of the machine's weight is
treated as losing its contact by the warp feedback (:func:`warp_gaps`)."""


def warp_gaps(machine: Machine, loads: np.ndarray, gap_per_quarter: float,
              out: np.ndarray | None = None, low_share: float = LOW_LOAD_SHARE,
              lift_gap: float = 0.0) -> np.ndarray:
    """Contact gaps the warp feedback can use, from the crawler loads, m.

    The diagonal law: the warp share of the loads (legs 1 and 4 against 2 and 3),
    ``(N_1 - N_2 - N_3 + N_4) / 4``, read as gaps of ``gap_per_quarter`` per
    quarter of the machine's weight W (legs 1 and 4 ``-g``, 2 and 3 ``+g``),
    equalising the diagonals. Plus the one-sided law when ``low_share`` and
    ``lift_gap`` are positive: a crawler carrying less than ``low_share`` of
    W / 4 reads ``(low - N_i) / (W / 4) * lift_gap`` more (an unloaded crawler as a
    hanging one: the warp feedback presses it down faster than the diagonal law's
    gain, which the loaded machine's warp stiffness bounds, would). Non-finite
    loads read no gap.
    """
    out = np.empty(4) if out is None else out
    warp_kernel(np.ascontiguousarray(loads, dtype=float), low_share,
                0.25 * machine.total_mass * GRAVITY, float(gap_per_quarter), out,
                float(lift_gap))
    return out


def warp_fade(machine: Machine, fade_dv: float) -> float:
    """Per rad/s of yaw: how fast the warp feedback fades as the tracks skid-steer.

    The crawler loads come from the cylinders' pressures, and in a skid-steer turn
    the tracks' opposite thrusts load the hips in the warp pattern (a torque about
    each hip that reads as load): the feedback would chase it and wind the legs up
    until two crawlers lift (seen on the MuJoCo ``turn``). It is off once the tracks
    run ``fade_dv`` (m/s) off the forward speed (half the gauge times the yaw rate).
    """
    half_gauge = float(np.mean(np.abs(track_offsets(machine))))
    return half_gauge / max(fade_dv, 1e-9)


def track_offsets(machine: Machine) -> np.ndarray:
    """Lateral position of each track in {B} (y_B of its hip plus its outrigger), m, (4,)."""
    return machine.hips_b[:, 1] + machine.sides * machine.outriggers


def track_gauge(machine: Machine) -> float:
    """The left tracks' mean lateral position minus the right ones', m."""
    y = track_offsets(machine)
    left = machine.sides > 0
    return float(np.mean(y[left]) - np.mean(y[~left]))
