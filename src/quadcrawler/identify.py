"""Fit the slip model's parameters to a measured (multibody or logged) trajectory.

``quadcrawler identify TRAJECTORY.csv --scenario S --out DIR``: the
trajectory CSV (docs/conventions.md section 6 columns) gives, row by row, the state
(pose, joint angles), the inputs (joint and sprocket rates) and the measured
platform twist. The ``"slip"`` forward model (:mod:`quadcrawler.slip`) is
evaluated at each measured state and input, and its two parameters, the
longitudinal slip ratio and the lateral creep ratio, are fitted by
nonlinear least squares (scipy's ``least_squares``) to the measured twist
(an equation-error fit: no simulation drifts in between). Each twist
channel is scaled by its RMS value (at least 5 mm/s or 5 mrad/s), so that no
channel dominates by its units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from .errors import InputError
from .machine import Machine
from .model import TWIST_NAMES
from .rotations import rpy_to_matrix
from .scenario import ForwardModel
from .slip import forward_twist_model
from .state import State, pack_rates
from .terrain import Terrain
from .trajectory import CSV_COLUMNS, read_trajectory_csv

__all__ = ["IdentificationResult", "identify_slip", "load_measurements", "model_twists"]

MIN_ROWS = 10
"""Data rows a trajectory CSV needs at least for a fit."""

MAX_ROWS = 400
"""Rows used in the fit at most (evenly spaced over the run)."""

CHANNEL_FLOOR = np.array([5e-3, 5e-3, 5e-3, 5e-3, 5e-3, 5e-3])
"""Smallest channel scale, m/s and rad/s (the verification's gate)."""


@dataclass(frozen=True, eq=False)
class Measurements:
    """Rows of a measured trajectory: states, inputs and twists.

    Attributes
    ----------
    t : ndarray, shape (n,), s
    position_a : ndarray, shape (n, 3), m
    rpy : ndarray, shape (n, 3), rad
    alpha : ndarray, shape (n, 4), rad
    q_dot : ndarray, shape (n, 8), rad/s
    twist_b : ndarray, shape (n, 6)
    """

    t: np.ndarray
    position_a: np.ndarray
    rpy: np.ndarray
    alpha: np.ndarray
    q_dot: np.ndarray
    twist_b: np.ndarray

    def subsample(self, n_max: int) -> Measurements:
        """At most ``n_max`` evenly spaced rows."""
        idx = np.unique(np.linspace(0, self.t.size - 1, min(n_max, self.t.size)).astype(int))
        return Measurements(self.t[idx], self.position_a[idx], self.rpy[idx], self.alpha[idx],
                            self.q_dot[idx], self.twist_b[idx])


def load_measurements(path: str | Path) -> Measurements:
    """Read a trajectory CSV (:func:`~quadcrawler.trajectory.read_trajectory_csv`) for a fit."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such trajectory file", file=str(path))
    cols = read_trajectory_csv(path, CSV_COLUMNS)  # names file, row and column on a problem
    if cols["t"].size < MIN_ROWS:
        raise InputError(f"needs at least {MIN_ROWS} data rows", file=str(path), key="t",
                         value=int(cols["t"].size))

    def stack(*names: str) -> np.ndarray:
        return np.column_stack([cols[n] for n in names])

    q_dot = pack_rates(stack(*[f"alpha_rate{i}" for i in range(1, 5)]),
                       stack(*[f"sprocket_rate{i}" for i in range(1, 5)]))
    return Measurements(cols["t"], stack("x", "y", "z"), stack("roll", "pitch", "yaw"),
                        stack(*[f"alpha{i}" for i in range(1, 5)]), q_dot,
                        stack(*TWIST_NAMES))


def model_twists(machine: Machine, data: Measurements, model: ForwardModel,
                 terrain: Terrain | None = None, outrigger: np.ndarray | None = None) -> np.ndarray:
    """The forward model's twist at every measured state and input, shape (n, 6)."""
    e = machine.outriggers if outrigger is None else outrigger
    R = rpy_to_matrix(data.rpy)
    out = np.empty((data.t.size, 6))
    for k in range(data.t.size):
        state = State(data.position_a[k], R[k], data.alpha[k], outrigger=e)
        out[k] = forward_twist_model(machine, state, data.q_dot[k], model, terrain).twist
    return out


class _RowSystems:
    """The theta-independent part of :func:`forward_twist_model` at every measured row:
    the constraint Jacobians and the crawlers' static loads, computed once per fit
    (they depend on the state only), so that a residual evaluation of the fit does the
    weighting and the least squares only. :meth:`twists` gives the same numbers as
    :func:`model_twists` (the same operations, tests/test_slip.py)."""

    def __init__(self, machine: Machine, data: Measurements, terrain: Terrain | None,
                 outrigger: np.ndarray | None) -> None:
        from .kinematics import constraint_jacobians
        from .slip import contact_loads

        e = machine.outriggers if outrigger is None else outrigger
        R = rpy_to_matrix(data.rpy)
        self.L, self.J_star, self.loads = [], [], []
        for k in range(data.t.size):
            state = State(data.position_a[k], R[k], data.alpha[k], outrigger=e)
            jac = constraint_jacobians(machine, state, terrain)
            self.L.append(jac.L)
            self.J_star.append(jac.J_star)
            self.loads.append(contact_loads(machine, state, terrain))
        self.q_dot = np.asarray(data.q_dot, dtype=float)

    def twists(self, model: ForwardModel) -> np.ndarray:
        """The ``"slip"`` or ``"load-weighted"`` model's twist at every row, shape (n, 6)."""
        from .model import lstsq_min_norm
        from .slip import row_weights

        out = np.empty((len(self.L), 6))
        for k, (L, J_star, loads) in enumerate(zip(self.L, self.J_star, self.loads,
                                                   strict=True)):
            sq = np.sqrt(row_weights(model, loads))
            J = J_star.copy()
            if model.kind == "slip":
                J[:, 1::2] *= 1.0 - model.slip_ratio
            out[k] = lstsq_min_norm(sq[:, None] * L, -sq * (J @ self.q_dot[k]))[0]
        return out


@dataclass(frozen=True)
class IdentificationResult:
    """A fitted slip model and how well it explains the measurements.

    Attributes
    ----------
    model : ForwardModel
        The fitted ``"slip"`` model.
    rmse_plain, rmse_fitted : dict of str to float
        Per-channel RMSE of the paper's least squares and of the fitted
        model against the measured twist (m/s, rad/s).
    rows : int
        Rows used.
    cost : float
        Final value of the (scaled) least-squares cost.
    converged : bool
        Whether the optimiser reported convergence.
    message : str
    """

    model: ForwardModel
    rmse_plain: dict[str, float]
    rmse_fitted: dict[str, float]
    rows: int
    cost: float
    converged: bool
    message: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "forward": self.model.kind,
            "slip_ratio": self.model.slip_ratio,
            "lateral_ratio": self.model.lateral_ratio,
            "rmse_plain": self.rmse_plain,
            "rmse_fitted": self.rmse_fitted,
            "rows": self.rows,
            "cost": self.cost,
            "converged": self.converged,
            "message": self.message,
        }


def identify_slip(machine: Machine, data: Measurements, terrain: Terrain | None = None,
                  outrigger: np.ndarray | None = None) -> IdentificationResult:
    """Fit ``slip_ratio`` and ``lateral_ratio`` of the ``"slip"`` model to measured twists.

    Parameters
    ----------
    machine : Machine
    data : Measurements
        From :func:`load_measurements` (or built in memory).
    terrain : Terrain, optional
        The ground the trajectory was driven on (default flat).
    outrigger : ndarray, shape (4,), m, optional

    Returns
    -------
    IdentificationResult
    """
    rows = data.subsample(MAX_ROWS)
    scale = np.maximum(np.sqrt(np.mean(rows.twist_b**2, axis=0)), CHANNEL_FLOOR)

    def model_for(theta: np.ndarray) -> ForwardModel:
        return ForwardModel("slip", float(theta[0]), float(math.exp(theta[1])))

    systems = _RowSystems(machine, rows, terrain, outrigger)

    def residual(theta: np.ndarray) -> np.ndarray:
        pred = systems.twists(model_for(theta))
        return ((pred - rows.twist_b) / scale).ravel()

    fit = least_squares(residual, x0=[0.0, 0.0], bounds=([-0.5, -9.0], [0.9, 9.0]),
                        diff_step=1e-3, xtol=1e-8, ftol=1e-10, max_nfev=200)
    fitted = model_for(fit.x)
    plain = model_twists(machine, rows, ForwardModel(), terrain, outrigger)
    final = model_twists(machine, rows, fitted, terrain, outrigger)

    def rmse(pred: np.ndarray) -> dict[str, float]:
        err = np.sqrt(np.mean((pred - rows.twist_b) ** 2, axis=0))
        return {n: float(v) for n, v in zip(TWIST_NAMES, err, strict=True)}

    return IdentificationResult(fitted, rmse(plain), rmse(final), int(rows.t.size),
                                float(fit.cost), bool(fit.success), str(fit.message))
