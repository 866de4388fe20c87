"""How much the slip-aware forward models narrow the gap to the multibody plant.

Part of ``quadcrawler reproduce``. The slip model's parameters are
identified (:func:`quadcrawler.identify.identify_slip`) on one plant run, a
left skid-steer turn (``turn_fit``), and then judged, with the paper's least
squares and the load-weighted model, on three other runs that need slip: the
shipped ``turn`` (to the right, faster), the same turn on a 15 deg cross slope
(unequal crawler loads: where load weighting matters), and the ``pitch`` and
``roll`` leg motions with constant sprocket speed. Skidding tracks stick and slip in
the plant, which shakes its platform at 5-50 Hz; no kinematic model predicts
that, so both signals are low-pass filtered at :data:`FILTER_HZ` (zero phase)
before they are compared. The error of a model on a run is the RMSE of each
filtered twist channel against the plant, and in total the root of the sum
of squares of the channel RMSEs over the channels the plant moves on (its
filtered RMS above 5 mm/s or 5 mrad/s), each divided by that RMS.
"""

from __future__ import annotations

import dataclasses
import html
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..engines.kinematic.simulator import simulate
from ..engines.result import SimulationResult
from ..identify import CHANNEL_FLOOR, IdentificationResult, Measurements, identify_slip
from ..model import TWIST_NAMES
from ..scenario import FORWARD_MODELS, ForwardModel, Scenario, load_scenario, scenario_from_dict

__all__ = [
    "FILTER_HZ",
    "SlipStudy",
    "lowpass",
    "model_error",
    "slip_study",
    "turn_fit_scenario",
]

FILTER_HZ = 2.0
"""Cut-off of the zero-phase low-pass filter applied before comparing, Hz."""


def lowpass(signal: np.ndarray, dt: float, cutoff_hz: float = FILTER_HZ) -> np.ndarray:
    """Zero-phase second-order Butterworth low-pass along axis 0."""
    from scipy.signal import butter, filtfilt

    b, a = butter(2, cutoff_hz, fs=1.0 / dt)
    return filtfilt(b, a, signal, axis=0)


def model_error(model_twist: np.ndarray, plant_twist: np.ndarray, dt: float
                ) -> tuple[np.ndarray, float, np.ndarray]:
    """How far a model's twist is from the plant's, after the study's low-pass filter.

    Parameters
    ----------
    model_twist, plant_twist : ndarray, shape (n, 6), m/s and rad/s, in {B}
        Rows at the same times (the shorter length is used).
    dt : float, s

    Returns
    -------
    rmse : ndarray, shape (6,)
        Per channel, of the filtered signals.
    error : float
        Root sum of squares of ``rmse / rms`` over the judged channels, ``rms``
        the plant's filtered RMS per channel.
    judged : ndarray of bool, shape (6,)
        Channels the plant moves on (filtered RMS above
        :data:`quadcrawler.identify.CHANNEL_FLOOR`).
    """
    n = min(model_twist.shape[0], plant_twist.shape[0])
    ref = lowpass(plant_twist[:n], dt)
    rms = np.sqrt(np.mean(ref**2, axis=0))
    judged = rms > CHANNEL_FLOOR
    pred = lowpass(model_twist[:n], dt)
    err = np.sqrt(np.mean((pred - ref) ** 2, axis=0))
    return err, float(np.sqrt(np.sum((err[judged] / rms[judged]) ** 2))), judged


def turn_fit_scenario() -> Scenario:
    """The identification run: a left skid-steer turn (left 1, right 2 rad/s), 8 s."""
    return scenario_from_dict({
        "name": "turn_fit",
        "description": "identification run: skid-steer turn to the left",
        "machine": "default",
        "duration": 8.0,
        "dt": 0.001,
        "initial": {"alpha_deg": [60, 60, 60, 60]},
        "inputs": {
            "time": [0.0, 1.0, 7.0, 8.0],
            "alpha_rate_deg_s": [[0, 0, 0, 0]] * 4,
            "sprocket_rate": [[0, 0, 0, 0], [1.0, 2.0, 1.0, 2.0], [1.0, 2.0, 1.0, 2.0],
                              [0, 0, 0, 0]],
        },
    })


CROSS_SLOPE_DEG = 15.0
"""Grade of the cross slope of the uneven-load judged run, deg."""


def cross_slope_turn_scenario() -> Scenario:
    """The shipped ``turn`` on a cross slope (uphill to the left): unequal crawler loads."""
    from ..terrain import SlopeTerrain

    base = load_scenario("turn")
    return dataclasses.replace(
        base, name="turn_cross_slope",
        terrain=SlopeTerrain(np.radians(CROSS_SLOPE_DEG), np.radians(90.0)),
    )


def _measurements(run: SimulationResult) -> Measurements:
    tr = run.trajectory
    from ..state import pack_rates

    return Measurements(tr.t, tr.position_a, tr.rpy, tr.alpha,
                        pack_rates(tr.alpha_rate, tr.sprocket_rate), tr.twist_b)


def _plant(scenario: Scenario, progress: bool) -> SimulationResult:
    from ..engines.mujoco.run import simulate_mujoco

    kin = simulate(scenario).trajectory
    return simulate_mujoco(scenario, progress=progress, alpha_profile=kin.alpha_rate,
                           sprocket_profile=kin.sprocket_rate)


@dataclass(frozen=True, eq=False)
class SlipCase:
    """One judged run: the plant and each forward model's kinematic run."""

    name: str
    plant: SimulationResult
    runs: dict[str, SimulationResult]
    rmse: dict[str, dict[str, float]]
    error: dict[str, float]
    channels: tuple[str, ...]

    @property
    def reduction(self) -> dict[str, float]:
        """Fraction of the plain model's total error each model removes."""
        base = self.error["least-squares"]
        return {k: (1.0 - v / base) if base > 0 else 0.0 for k, v in self.error.items()}


@dataclass(frozen=True, eq=False)
class SlipStudy:
    """The identification and the judged cases."""

    identification: IdentificationResult
    cases: tuple[SlipCase, ...]

    def as_dict(self) -> dict[str, Any]:
        return {
            "identified_on": "turn_fit",
            "identification": self.identification.as_dict(),
            "cases": {
                c.name: {
                    "rmse": c.rmse,
                    "error": c.error,
                    "judged_channels": list(c.channels),
                    "reduction_vs_least_squares": c.reduction,
                }
                for c in self.cases
            },
        }

    def figures(self, folder: Path) -> list[Path]:
        """A bar chart of the total error per case and model, and the turn's channels."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        paths = [folder / "slip_models_error.png", folder / "slip_models_turn.png"]
        fig, ax = plt.subplots(figsize=(9, 4.5))
        width = 0.25
        x = np.arange(len(self.cases))
        for k, name in enumerate(FORWARD_MODELS):
            ax.bar(x + (k - 1) * width, [c.error[name] for c in self.cases], width, label=name)
        ax.set_xticks(x, [c.name for c in self.cases])
        ax.set_ylabel("total twist error against MuJoCo\n(scaled RMSE, lower is better)")
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend()
        ax.set_title("Forward models against the multibody plant, on runs that need slip")
        fig.tight_layout()
        fig.savefig(paths[0], dpi=110)
        plt.close(fig)

        turn = next(c for c in self.cases if c.name == "turn")
        fig, axes = plt.subplots(1, 3, figsize=(13, 4))
        for ax, ch in zip(axes, (0, 1, 5), strict=True):
            plant = turn.plant.trajectory
            ax.plot(plant.t, plant.twist_b[:, ch], color="0.8", lw=0.8,
                    label="multibody (MuJoCo), raw")
            ax.plot(plant.t, lowpass(plant.twist_b[:, ch], plant.t[1] - plant.t[0]), color="k",
                    lw=1.4, label=f"multibody, {FILTER_HZ:g} Hz low-pass")
            for name, style in zip(FORWARD_MODELS, ("-", "--", "-."), strict=True):
                tr = turn.runs[name].trajectory
                ax.plot(tr.t, tr.twist_b[:, ch], style, lw=1.6, label=name)
            ax.set_title(TWIST_NAMES[ch])
            ax.set_xlabel("t (s)")
            ax.grid(True, alpha=0.3)
        axes[0].set_ylabel("m/s or rad/s, in {B}")
        axes[0].legend(fontsize=8)
        fig.suptitle("Skid-steer turn: forward models against the plant")
        fig.tight_layout()
        fig.savefig(paths[1], dpi=110)
        plt.close(fig)
        return paths

    def html(self, images: list[str]) -> str:
        """The report section (``images``: the two figures as <img> tags)."""
        ident = self.identification
        rows = []
        for c in self.cases:
            cells = "".join(
                f"<td>{c.error[m]:.3f} ({-100 * c.reduction[m]:+.0f} %)</td>"
                if m != "least-squares" else f"<td>{c.error[m]:.3f}</td>"
                for m in FORWARD_MODELS
            )
            rows.append(f"<tr><td>{html.escape(c.name)}</td><td>{', '.join(c.channels)}</td>"
                        f"{cells}</tr>")
        chan_rows = []
        for c in self.cases:
            for m in FORWARD_MODELS:
                chan_rows.append(
                    f"<tr><td>{html.escape(c.name)}</td><td>{m}</td>"
                    + "".join(f"<td>{1e3 * c.rmse[m][n]:.2f}</td>" for n in TWIST_NAMES)
                    + "</tr>"
                )
        return (
            "<h2>Forward models that account for slip</h2>"
            "<p>Where the inputs need slip, the paper's least squares spreads it evenly. "
            "Two options (docs/model.md, <code>quadcrawler.slip</code>): "
            "<b>load-weighted</b> weights each crawler's no-slip equations by its static "
            "normal load (equal-stiffness foundation), and <b>slip</b> adds a longitudinal "
            "slip ratio and a lateral-to-longitudinal creep-stiffness ratio, identified "
            f"on a separate plant run (a left skid-steer turn, <code>turn_fit</code>, "
            f"{ident.rows} rows): slip ratio <b>{ident.model.slip_ratio:.4f}</b>, lateral "
            f"ratio <b>{ident.model.lateral_ratio:.3f}</b> "
            f"(converged: {'yes' if ident.converged else 'no'}). The three runs below were "
            "not used in the fit. Both signals are low-pass filtered at "
            f"{FILTER_HZ:g} Hz (zero phase) first: the plant's skidding tracks stick and slip "
            "and shake the platform, which no kinematic model predicts. Total error: the root "
            "sum of squares of the filtered channel RMSEs over the channels the plant moves "
            "on (filtered RMS above 5 mm/s or 5 mrad/s), each scaled by that RMS; in brackets "
            "the change of the error against least squares (negative: smaller).</p>"
            "<table><tr><th>run</th><th>channels</th>"
            + "".join(f"<th>{m}</th>" for m in FORWARD_MODELS)
            + "</tr>" + "".join(rows) + "</table>"
            + "".join(images)
            + "<p>Per-channel RMSE against the plant, filtered (mm/s, mrad/s):</p>"
            "<table><tr><th>run</th><th>model</th>"
            + "".join(f"<th>{n}</th>" for n in TWIST_NAMES) + "</tr>"
            + "".join(chan_rows) + "</table>"
            + self._conclusion()
        )

    def _conclusion(self) -> str:
        """'What the numbers say', generated from the cases."""
        from ..trajectory import HF_CUTOFF_HZ, twist_hf_rms

        worst = max(self.cases, key=lambda c: c.error["least-squares"])
        best = min(FORWARD_MODELS, key=lambda m: worst.error[m])
        lw = ", ".join(f"{html.escape(c.name)} {-100 * c.reduction['load-weighted']:+.0f} %"
                       for c in self.cases)
        hf = {c.name: twist_hf_rms(c.plant.trajectory) for c in self.cases}
        vib = ", ".join(f"{html.escape(n)} {1e3 * h['vz']:.2f} / {1e3 * h['wx']:.2f} / "
                        f"{1e3 * h['wy']:.2f}" for n, h in hf.items())
        peak = max(max(h["vz"], h["wx"], h["wy"]) for h in hf.values())
        floor = ("small next to the signals, so the errors left are the models' own"
                 if peak < 1e-3 else
                 "a vibration no kinematic model predicts: it sets a floor under every "
                 "model's error")
        return (
            f"<p>What the numbers say: the paper's least squares is furthest from the plant "
            f"on <b>{html.escape(worst.name)}</b> (total error "
            f"{worst.error['least-squares']:.3f}); there the <b>{best}</b> model does best "
            f"({worst.error[best]:.3f}). The load weights change the error by: {lw}. The "
            f"plant's vibration above {HF_CUTOFF_HZ:g} Hz (RMS vz / wx / wy, mm/s and "
            f"mrad/s): {vib}; largest {1e3 * peak:.2f}, {floor}.</p>"
        )


def slip_study(plant_runs: dict[str, SimulationResult] | None = None, *,
               progress: bool = False) -> SlipStudy:
    """Identify the slip model on ``turn_fit``, then judge all models on three runs.

    Parameters
    ----------
    plant_runs : dict, optional
        Plant results already computed, by scenario name
        (``pitch_constant_speed``, ``roll_constant_speed``, ``turn``); the
        others are run here.
    """
    from .scenarios import constant_sprocket_scenario

    plant_runs = dict(plant_runs or {})
    fit_scenario = turn_fit_scenario()
    fit_plant = _plant(fit_scenario, progress)
    ident = identify_slip(fit_scenario.machine, _measurements(fit_plant), fit_scenario.terrain)
    models = {
        "least-squares": ForwardModel(),
        "load-weighted": ForwardModel("load-weighted"),
        "slip": ident.model,
    }
    judged = [
        load_scenario("turn"),
        cross_slope_turn_scenario(),
        constant_sprocket_scenario(load_scenario("pitch")),
        constant_sprocket_scenario(load_scenario("roll")),
    ]
    cases = []
    for scenario in judged:
        plant = plant_runs.get(scenario.name) or _plant(scenario, progress)
        runs, rmse, error = {}, {}, {}
        for name, fm in models.items():
            run = simulate(dataclasses.replace(scenario, forward_model=fm))
            err, error[name], judged_channels = model_error(
                run.trajectory.twist_b, plant.trajectory.twist_b, scenario.dt)
            runs[name] = run
            rmse[name] = {c: float(v) for c, v in zip(TWIST_NAMES, err, strict=True)}
        cases.append(SlipCase(scenario.name, plant, runs, rmse, error,
                              tuple(n for n, j in zip(TWIST_NAMES, judged_channels,
                                                      strict=True) if j)))
    return SlipStudy(ident, tuple(cases))
