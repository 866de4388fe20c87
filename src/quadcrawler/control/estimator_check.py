"""The estimator's consistency on a seeded run: error RMS and NEES against ground truth.

:func:`estimator_consistency` runs a kinematic scenario, turns its trajectory
into sensor readings (:func:`~quadcrawler.sensors.frames_from_trajectory`,
seeded), runs the :class:`~quadcrawler.control.estimator.Estimator` over
them and scores it against the truth:

* roll and pitch error RMS (deg), over the samples after the estimator's
  warm-up (its status ``"initialising"``: the first 0.3 s, before the
  odometry can tell the accelerometer what the platform's own acceleration is);
* the normalised estimation error squared of (roll, pitch),
  ``NEES_k = e_k^T C_k^-1 e_k`` with ``C_k`` the estimator's 2x2 covariance,
  and the fraction of samples inside the two-sided 95 % chi-square band of
  2 degrees of freedom, ``[chi2.ppf(0.025, 2), chi2.ppf(0.975, 2)] = [0.0506, 7.38]``
  (and, for reference, below the one-sided 95 % bound 5.99).

``python scripts/estimator_consistency.py`` prints the table the docs quote.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..rotations import matrix_to_rpy
from ..sensors import frames_from_trajectory
from .estimator import Estimator, EstimatorSettings

__all__ = ["NEES_BAND_2DOF", "NEES_UPPER_95_2DOF", "ConsistencyResult", "estimator_consistency"]

NEES_BAND_2DOF = (0.0506356, 7.3776)
"""Two-sided 95 % band of a chi-square with 2 dof (scipy.stats.chi2.ppf(0.025 / 0.975, 2))."""

NEES_UPPER_95_2DOF = 5.9915
"""One-sided 95 % bound of a chi-square with 2 dof."""


@dataclass(frozen=True)
class ConsistencyResult:
    """Scores of one seeded estimator run (truth used here only).

    Attributes
    ----------
    scenario : str
    seed : int
    noise_factor : float
        Multiplier on every noise, bias and resolution figure of the sensors.
    samples : int
        Samples scored: those after the estimator's warm-up (status no longer
        ``"initialising"``, 0.3 s by default).
    roll_error_rms_deg, pitch_error_rms_deg : float, deg
    roll_error_max_deg, pitch_error_max_deg : float, deg
    nees_in_band : float
        Fraction of samples with NEES inside :data:`NEES_BAND_2DOF`.
    nees_below_upper : float
        Fraction below :data:`NEES_UPPER_95_2DOF`.
    nees_mean : float
        Mean NEES (2 for a consistent filter).
    speed_error_rms : float, m/s
        Of the no-slip forward speed v_x against the trajectory's.
    yaw_rate_error_rms_deg_s : float, deg/s
    accel_gated : int
        Spells of accelerometer updates refused by the NIS gate (each run of
        refusals counts once).
    bias_draw_nees : float
        ``(c_x^2 + c_y^2) / sigma^2`` of the run's constant accelerometer bias
        ``c`` (sigma: its 1-sigma with the bias instability): a chi-square draw
        of 2 dof that the run's mean NEES follows, since that bias is
        indistinguishable from tilt.
    """

    scenario: str
    seed: int
    noise_factor: float
    samples: int
    roll_error_rms_deg: float
    pitch_error_rms_deg: float
    roll_error_max_deg: float
    pitch_error_max_deg: float
    nees_in_band: float
    nees_below_upper: float
    nees_mean: float
    speed_error_rms: float
    yaw_rate_error_rms_deg_s: float
    accel_gated: int
    bias_draw_nees: float


def estimator_consistency(
    scenario: str = "pitch",
    *,
    seed: int = 0,
    noise_factor: float = 1.0,
    settings: EstimatorSettings | None = None,
    trajectory=None,
) -> ConsistencyResult:
    """Run the estimator on a seeded kinematic run and score it.

    Parameters
    ----------
    scenario : str
        A shipped scenario name or a path.
    seed : int
        Seed of the sensors' ``numpy.random.default_rng``.
    noise_factor : float
        Sensor noise multiplier (``SensorSpec.scaled``); the estimator is told
        the same sensors.
    settings : EstimatorSettings, optional
    trajectory : Trajectory, optional
        A precomputed run of ``scenario`` (saves simulating it again).

    Returns
    -------
    ConsistencyResult
    """
    from ..engines.kinematic import simulate
    from ..scenario import load_scenario

    sc = load_scenario(scenario)
    machine = sc.machine
    spec = machine.sensors.scaled(noise_factor)
    machine = replace(machine, sensors=spec)
    traj = simulate(sc).trajectory if trajectory is None else trajectory
    frames, truth = frames_from_trajectory(machine, traj, np.random.default_rng(seed))
    est = Estimator(machine, settings)
    n = len(frames)
    out = np.zeros((n, 2))
    cov = np.zeros((n, 2, 2))
    vx = np.zeros(n)
    yr = np.zeros(n)
    gated = 0
    ready = np.zeros(n, dtype=bool)
    for k, f in enumerate(frames):
        e = est.step(f)
        ready[k] = e.status != "initialising"
        out[k] = e.roll, e.pitch
        cov[k] = e.covariance[:2, :2]
        vx[k] = e.twist_b[0]
        yr[k] = e.yaw_rate
        gated += int(e.accel_gated == 1)
    rpy = matrix_to_rpy(truth.R_ab)[ready]
    out, cov, vx, yr = out[ready], cov[ready], vx[ready], yr[ready]
    twist_true = truth.twist_b[ready]
    n = int(ready.sum())
    err = rpy[:, :2] - out
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)
    lo, hi = NEES_BAND_2DOF
    cr, sr, cp = np.cos(rpy[:, 0]), np.sin(rpy[:, 0]), np.cos(rpy[:, 1])
    w = twist_true[:, 3:]
    yaw_rate_true = (sr * w[:, 1] + cr * w[:, 2]) / cp
    deg = np.degrees
    return ConsistencyResult(
        scenario=sc.name, seed=seed, noise_factor=noise_factor, samples=n,
        roll_error_rms_deg=float(deg(np.sqrt(np.mean(err[:, 0] ** 2)))),
        pitch_error_rms_deg=float(deg(np.sqrt(np.mean(err[:, 1] ** 2)))),
        roll_error_max_deg=float(deg(np.abs(err[:, 0]).max())),
        pitch_error_max_deg=float(deg(np.abs(err[:, 1]).max())),
        nees_in_band=float(np.mean((nees >= lo) & (nees <= hi))),
        nees_below_upper=float(np.mean(nees <= NEES_UPPER_95_2DOF)),
        nees_mean=float(np.mean(nees)),
        speed_error_rms=float(np.sqrt(np.mean((vx - twist_true[:, 0]) ** 2))),
        yaw_rate_error_rms_deg_s=float(deg(np.sqrt(np.mean((yr - yaw_rate_true) ** 2)))),
        accel_gated=gated,
        bias_draw_nees=float(np.sum(truth.accel_bias_constant_b[:2] ** 2)
                             / (spec.accel_bias**2 + spec.accel_bias_instability**2)),
    )
