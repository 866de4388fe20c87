"""A measured hydraulic natural frequency: a leg's ring-down on the MuJoCo plant with oil.

:func:`ring_down` stands the machine on flat ground with its hips on the
pressure model (:class:`~quadcrawler.engines.mujoco.closed_loop.ClosedLoopPlant`,
``drive="oil"``), settles it at the given leg angle, opens the spools of the
chosen legs for a short pulse and centres them again; the legs then ring on their
oil columns. The frequency is read from the cap pressure's oscillation (a damped
sine fitted by least squares, :func:`scipy.optimize.curve_fit`, started at the
FFT peak) and set beside the closed form
(:func:`quadcrawler.hydraulics.pressure.natural_frequency` with the reflected mass
of :func:`quadcrawler.hydraulics.statics.static_loads`): unlike the sizing sheet's
step test, which integrates the same mass the closed form uses (a self-check), the
plant moves the platform, the links and the crawlers as the multibody model has
them, with the ground's contact under the tracks.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..hydraulics.pressure import natural_frequency
from ..hydraulics.statics import static_loads
from ..hydraulics.system import stroke_length
from ..machine import Machine

__all__ = ["RingDown", "damped_sine_fit", "ring_down"]

RINGDOWN_PULSE_SPOOL = 0.6
"""Spool opening of the pulse, fraction of stroke (+ extends)."""

RINGDOWN_PULSE_TIME = 0.06
"""Duration of the spool pulse, s."""

RINGDOWN_SETTLE = 0.15
"""Time after the pulse's end before the fit window opens, s (the valve's dead time
and lag close the spool within it)."""

RINGDOWN_WINDOW = 0.8
"""Length of the fitted window, s."""


@dataclass(frozen=True)
class RingDown:
    """Result of :func:`ring_down`.

    Attributes
    ----------
    alpha_deg : float
        Leg angle the plant settled at, deg (mean over the legs).
    legs : tuple of int
        Legs pulsed (0-based).
    measured_hz : float
        Frequency of the fitted damped sine of the first pulsed leg's cap pressure.
    damping_ratio : float
        Its damping ratio.
    closed_form_hz : float
        ``natural_frequency`` with ``static_loads``' reflected mass (four legs carrying).
    fit_rms_bar : float
        RMS residual of the fit against the pressure's swing, bar.
    amplitude_bar : float
        Fitted amplitude at the window's start, bar.
    t : ndarray, shape (n,), s
    p_cap : ndarray, shape (n, 4), Pa
    """

    alpha_deg: float
    legs: tuple[int, ...]
    measured_hz: float
    damping_ratio: float
    closed_form_hz: float
    fit_rms_bar: float
    amplitude_bar: float
    t: np.ndarray
    p_cap: np.ndarray

    @property
    def relative_error(self) -> float:
        """``measured / closed_form - 1``."""
        return self.measured_hz / self.closed_form_hz - 1.0


def damped_sine_fit(t: np.ndarray, y: np.ndarray) -> tuple[float, float, float, float]:
    """Fit ``y = c + A exp(-zeta w t) sin(w_d t + phi)``; (f_d Hz, zeta, A, rms residual).

    Started at the FFT peak of the mean-free signal (zero-padded 8x).
    """
    from scipy.optimize import curve_fit

    t = np.asarray(t, dtype=float) - float(t[0])
    y = np.asarray(y, dtype=float)
    y0 = y - np.mean(y)
    n = 8 * len(y0)
    spec = np.abs(np.fft.rfft(y0 * np.hanning(len(y0)), n))
    freqs = np.fft.rfftfreq(n, t[1] - t[0])
    f0 = float(freqs[1 + int(np.argmax(spec[1:]))])

    def model(tt, c, a, sigma, f, phi):
        return c + a * np.exp(-sigma * tt) * np.sin(2.0 * math.pi * f * tt + phi)

    amp = 0.5 * float(np.ptp(y0))
    best = None
    for phi in np.linspace(0.0, 2.0 * math.pi, 4, endpoint=False):
        try:
            p, _ = curve_fit(model, t, y, p0=[float(np.mean(y)), amp, 1.0, f0, phi],
                             maxfev=20000)
        except RuntimeError:
            continue
        r = float(np.sqrt(np.mean((model(t, *p) - y) ** 2)))
        if best is None or r < best[1]:
            best = (p, r)
    if best is None:
        return f0, math.nan, amp, math.nan
    p, r = best
    f_d, sigma = abs(float(p[3])), float(p[2])
    w_d = 2.0 * math.pi * f_d
    zeta = sigma / math.hypot(w_d, sigma)
    return f_d, zeta, abs(float(p[1])), r


def ring_down(machine: Machine, alpha_deg: float, legs: tuple[int, ...] = (0,), *,
              settings=None) -> RingDown:
    """Ring one leg (or several) down on the MuJoCo plant with the pressure model.

    Parameters
    ----------
    machine : Machine
        With hydraulics.
    alpha_deg : float
        Leg angle of all four legs, deg.
    legs : tuple of int
        Legs whose spools are pulsed (0-based).
    settings : PlantSettings, optional
        The plant's (default the closed-loop plant's).
    """
    import mujoco

    from ..engines.mujoco.closed_loop import ClosedLoopPlant
    from ..scenario import load_scenario

    base = load_scenario("heave")
    sc = dataclasses.replace(base, machine=machine,
                             initial_alpha=np.full(4, math.radians(alpha_deg)))
    plant = ClosedLoopPlant(sc, settings, drive="oil")
    oil, data, model = plant.oil, plant.data, plant.model
    hyd = plant.hydraulics
    alpha = data.qpos[plant.plant.hip_qpos].copy()
    st = static_loads(machine, alpha, None, hyd)
    closed = natural_frequency(hyd, stroke_length(hyd, alpha) - hyd.length_min,
                               st.effective_mass)
    h = plant.h
    pulse = np.zeros(4)
    pulse[list(legs)] = RINGDOWN_PULSE_SPOOL
    n_pulse = int(round(RINGDOWN_PULSE_TIME / h))
    n = n_pulse + int(round((RINGDOWN_SETTLE + RINGDOWN_WINDOW) / h))
    t, p = np.zeros(n), np.zeros((n, 4))
    centred = np.zeros(4)
    for k in range(n):
        oil.apply(data, pulse if k < n_pulse else centred)
        if plant.contact is not None:
            plant.contact.step()
        else:
            mujoco.mj_step(model, data)
        t[k] = data.time
        p[k] = oil.legs.p_cap
    i = legs[0]
    win = t >= t[n_pulse - 1] + RINGDOWN_SETTLE
    f_d, zeta, amp, rms = damped_sine_fit(t[win], p[win, i])
    return RingDown(float(np.degrees(np.mean(alpha))), tuple(legs), f_d, zeta,
                    float(closed[i]), rms / 1e5, amp / 1e5, t, p)
