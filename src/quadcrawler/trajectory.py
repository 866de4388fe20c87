"""Time series of one run, in the columns of docs/conventions.md section 6."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .constants import MAX_FORWARD_SPEED, MAX_JOINT_RATE_DEG_S, MAX_POSITION, MAX_SPROCKET_RATE
from .errors import InputError
from .rotations import matrix_to_rpy

__all__ = [
    "COMMAND_COLUMNS",
    "CRAWLER_COLUMNS",
    "CSV_BOUNDS",
    "CSV_COLUMNS",
    "EXTRA_COLUMNS",
    "HF_CUTOFF_HZ",
    "Trajectory",
    "hf_rms",
    "read_trajectory_csv",
    "twist_hf_rms",
]

CSV_COLUMNS = (
    "t", "x", "y", "z", "roll", "pitch", "yaw",
    "vx", "vy", "vz", "wx", "wy", "wz",
    "alpha1", "alpha2", "alpha3", "alpha4",
    "alpha_rate1", "alpha_rate2", "alpha_rate3", "alpha_rate4",
    "sprocket_rate1", "sprocket_rate2", "sprocket_rate3", "sprocket_rate4",
    "residual",
)
"""The columns docs/conventions.md section 6 fixes, in order."""

EXTRA_COLUMNS = (
    "beta1", "beta2", "beta3", "beta4",
    "gap1", "gap2", "gap3", "gap4",
)
"""Columns that follow: sprocket angles (rad) and contact gaps (m): the
height of each sprocket centre above the terrain along the normal, minus r
(zero when the crawler rests on the ground)."""

COMMAND_COLUMNS = (
    "alpha_rate_cmd1", "alpha_rate_cmd2", "alpha_rate_cmd3", "alpha_rate_cmd4",
    "sprocket_rate_cmd1", "sprocket_rate_cmd2", "sprocket_rate_cmd3", "sprocket_rate_cmd4",
)
"""Columns after those, where a run's measured rates differ from its commands
(the MuJoCo plant): the commanded joint rates (rad/s) and sprocket rates (rad/s)."""

CRAWLER_COLUMNS = tuple(f"crawler_{a}{i}" for a in ("roll", "pitch", "yaw") for i in range(1, 5))
"""Columns last, where an engine measures each crawler's attitude (the MuJoCo
plant, whose crawlers pivot on passive pitch and roll hinges): roll, pitch and
yaw (rad) of the crawler frame in {A} (x along the track, z its normal), as
``R_a_crawler = Rz(yaw) Ry(pitch) Rx(roll)``."""


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One run's time series (n rows).

    Attributes
    ----------
    t : ndarray, shape (n,), s
    position_a : ndarray, shape (n, 3), m, in {A}
        Position of the {B} origin.
    R_ab : ndarray, shape (n, 3, 3)
        Attitude of {B}.
    twist_b : ndarray, shape (n, 6)
        [v (m/s); w (rad/s)] in {B} at that row's state and inputs.
    alpha : ndarray, shape (n, 4), rad
    alpha_rate : ndarray, shape (n, 4), rad/s
        Joint rates applied (zero at a joint held at its limit).
    sprocket_rate : ndarray, shape (n, 4), rad/s
    residual : ndarray, shape (n,), m/s
        Norm of the no-slip residual (kinematic engine), or of the measured
        slip velocities of the four patches (multibody engine).
    beta : ndarray, shape (n, 4), rad
    gap : ndarray, shape (n, 4), m
        Sprocket-centre height above the terrain minus r.
    engine : str
        ``"kinematic"`` or ``"mujoco"``.
    commands : ndarray, shape (n, 8), optional
        Commanded joint and sprocket rates (:data:`COMMAND_COLUMNS`) where
        ``alpha_rate`` and ``sprocket_rate`` are measured (the plant).
    crawler_rpy_a : ndarray, shape (n, 4, 3), rad, optional
        Measured attitude of each crawler in {A} (:data:`CRAWLER_COLUMNS`).
    """

    t: np.ndarray
    position_a: np.ndarray
    R_ab: np.ndarray
    twist_b: np.ndarray
    alpha: np.ndarray
    alpha_rate: np.ndarray
    sprocket_rate: np.ndarray
    residual: np.ndarray
    beta: np.ndarray
    gap: np.ndarray
    engine: str = "kinematic"
    commands: np.ndarray | None = None
    crawler_rpy_a: np.ndarray | None = None

    @property
    def rpy(self) -> np.ndarray:
        """Roll, pitch, yaw, rad, shape (n, 3)."""
        return matrix_to_rpy(self.R_ab)

    def column_names(self) -> tuple[str, ...]:
        """The names of :meth:`table`'s columns, in order."""
        names = CSV_COLUMNS + EXTRA_COLUMNS
        if self.commands is not None:
            names = names + COMMAND_COLUMNS
        if self.crawler_rpy_a is not None:
            names = names + CRAWLER_COLUMNS
        return names

    def table(self) -> np.ndarray:
        """All columns (:data:`CSV_COLUMNS`, :data:`EXTRA_COLUMNS`, then
        :data:`COMMAND_COLUMNS` and :data:`CRAWLER_COLUMNS` where present), shape
        (n, len(:meth:`column_names`))."""
        cols = [
            self.t, self.position_a, self.rpy, self.twist_b, self.alpha, self.alpha_rate,
            self.sprocket_rate, self.residual, self.beta, self.gap,
        ]
        if self.commands is not None:
            cols.append(self.commands)
        if self.crawler_rpy_a is not None:
            cols.append(np.transpose(self.crawler_rpy_a, (0, 2, 1)).reshape(-1, 12))
        return np.column_stack(cols)

    def write_csv(self, path: str | Path) -> None:
        """Write ``trajectory.csv`` (docs/conventions.md section 6: header row, SI units)."""
        header = ",".join(self.column_names())
        np.savetxt(path, self.table(), delimiter=",", header=header, comments="", fmt="%.10g")


CSV_BOUNDS = {
    **{c: MAX_POSITION for c in ("x", "y", "z")},
    **{c: 4.0 * math.pi for c in ("roll", "pitch", "yaw")},
    **{c: 2.0 * MAX_FORWARD_SPEED for c in ("vx", "vy", "vz")},
    **{c: math.radians(2.0 * MAX_JOINT_RATE_DEG_S) for c in ("wx", "wy", "wz")},
    **{f"alpha{i}": 2.0 * math.pi for i in range(1, 5)},
    **{f"alpha_rate{i}": math.radians(2.0 * MAX_JOINT_RATE_DEG_S) for i in range(1, 5)},
    **{f"sprocket_rate{i}": 2.0 * MAX_SPROCKET_RATE for i in range(1, 5)},
    "residual": 1e6,
    "t": 1e9,
}
"""Largest magnitude accepted in each :data:`CSV_COLUMNS` column of a trajectory
read back (SI units): twice the scenario's input bounds, room for what a
measured (multibody or logged) run may show beyond its commands
(docs/conventions.md, "Accepted ranges")."""


def read_trajectory_csv(
    path: str | Path, required: tuple[str, ...] = CSV_COLUMNS
) -> dict[str, np.ndarray]:
    """Read a trajectory CSV into a dict of columns (by header name).

    The header row names the columns (docs/conventions.md section 6); every row below it
    must hold one value per header column. The ``required`` columns must be
    present and hold finite numbers within :data:`CSV_BOUNDS`; ``t`` must
    increase strictly. Other columns are read when they hold numbers (NaN
    where they don't). Blank lines are skipped.

    Returns
    -------
    dict of str to ndarray, shape (n,)

    Raises
    ------
    InputError
        Naming the file, the row and the column (key ``row[K].COLUMN``, rows
        counted from 1 below the header, so row K is line K + 1) and the value.
    """
    name = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror or exc}", file=name) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError("not a UTF-8 text file", file=name) from None
    lines = [(k + 1, ln) for k, ln in enumerate(text.splitlines()) if ln.strip()]
    if not lines:
        raise InputError("empty file: expected a header row of column names "
                         "(docs/conventions.md section 6)", file=name)
    header = [h.strip() for h in lines[0][1].split(",")]
    for k, h in enumerate(header):
        if not h:
            raise InputError(f"header: column {k + 1} has no name", file=name, key="header")
        if h in header[:k]:
            raise InputError("header: column named twice", file=name, key=h)
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"missing column (docs/conventions.md section 6; {len(missing)} "
                         "missing in all)", file=name, key=missing[0])
    rows = lines[1:]
    if not rows:
        raise InputError("header only: no data rows", file=name, key="row[1]")
    index = {h: k for k, h in enumerate(header)}
    strict = [(c, index[c]) for c in required]
    data = np.full((len(rows), len(header)), np.nan)
    for r, (_, line) in enumerate(rows, start=1):
        fields = line.split(",")
        if len(fields) != len(header):
            raise InputError(f"has {len(fields)} values, the header {len(header)} columns",
                             file=name, key=f"row[{r}]", value=line)
        for c, k in strict:
            text_value = fields[k].strip()
            try:
                x = float(text_value)
            except ValueError:
                raise InputError("expected a number", file=name, key=f"row[{r}].{c}",
                                 value=text_value) from None
            if not math.isfinite(x):
                raise InputError("must be a finite number", file=name, key=f"row[{r}].{c}",
                                 value=text_value)
            bound = CSV_BOUNDS.get(c)
            if bound is not None and abs(x) > bound:
                raise InputError(f"must lie within +-{bound:g} (SI units)", file=name,
                                 key=f"row[{r}].{c}", value=x)
            data[r - 1, k] = x
        for k, f in enumerate(fields):
            if math.isnan(data[r - 1, k]):
                try:
                    data[r - 1, k] = float(f)
                except ValueError:
                    pass
    if "t" in required:
        t = data[:, index["t"]]
        bad = np.flatnonzero(np.diff(t) <= 0.0)
        if bad.size:
            r = int(bad[0]) + 2
            raise InputError(f"time must increase strictly (row {r - 1} has t = {t[r - 2]:g})",
                             file=name, key=f"row[{r}].t", value=float(t[r - 1]))
    return {h: data[:, k].copy() for k, h in enumerate(header)}


HF_CUTOFF_HZ = 3.0
"""Hz: the high-frequency band of :func:`hf_rms` (chatter) starts here."""


def hf_rms(signal: np.ndarray, dt: float, cutoff_hz: float = HF_CUTOFF_HZ) -> float:
    """RMS of ``signal`` above ``cutoff_hz``: 4th-order Butterworth high-pass,
    zero phase (``scipy.signal.sosfiltfilt``); same unit as the signal.

    Parameters
    ----------
    signal : ndarray, shape (n,)
    dt : float, s
        Sample spacing.
    cutoff_hz : float, Hz
    """
    from scipy import signal as sig

    x = np.asarray(signal, dtype=float)
    if x.size < 30 or cutoff_hz >= 0.5 / dt:
        return 0.0
    sos = sig.butter(4, cutoff_hz, "highpass", fs=1.0 / dt, output="sos")
    return float(np.sqrt(np.mean(sig.sosfiltfilt(sos, x) ** 2)))


def twist_hf_rms(traj: Trajectory, cutoff_hz: float = HF_CUTOFF_HZ) -> dict[str, float]:
    """:func:`hf_rms` of each twist channel of a trajectory (m/s, rad/s)."""
    from scipy import signal as sig

    names = ("vx", "vy", "vz", "wx", "wy", "wz")
    dt = float(traj.t[1] - traj.t[0])
    x = np.asarray(traj.twist_b, dtype=float)
    if x.shape[0] < 30 or cutoff_hz >= 0.5 / dt:
        return dict.fromkeys(names, 0.0)
    # the six channels in one call (as hf_rms on each column, a few times faster)
    sos = sig.butter(4, cutoff_hz, "highpass", fs=1.0 / dt, output="sos")
    rms = np.sqrt(np.mean(sig.sosfiltfilt(sos, x, axis=0) ** 2, axis=0))
    return {ch: float(rms[c]) for c, ch in enumerate(names)}
