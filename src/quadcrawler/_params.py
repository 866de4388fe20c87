"""The machine and the state packed as the compiled kernels' flat arrays (no numba here).

``P`` (machine), shape (4, :data:`NP`): per leg hip (3, m, {B}), link length,
direction d, side sigma, outrigger e, sprocket radius, crawler length,
crawler width, alpha lower, alpha upper, link mass, crawler mass (see
:func:`machine_params`). ``mp`` (masses), :data:`NM` floats: platform mass,
payload mass, payload position in {B} (3), total mass, gravity (see
:func:`mass_params`). A terrain is a kind code (:data:`FLAT`, ...) and a float
parameter array (``_terrain_kernels.py``). ``x`` (packed state), :data:`X_SIZE` floats: p (3),
R_ab row-major (9), alpha (4).

These are the one packing of the machine for all compiled code: the simulator's
kernels (``_kernels.py``, also compiled ahead of time at install, ``_aot_build.py``),
the controller's step (``control/_kernels.py``) and the stability margins
(``_stability_kernels.py``). They live apart from the kernels so that a command
that runs only the install-time compiled kernels never imports numba. The kernels
read the index constants as compile-time globals: numba's on-disk cache keys on the
kernel's own file, so an edit of a layout here clears the cached kernels
(:func:`quadcrawler._jit_cache.ensure_fresh`; this file is one of its sources).
"""

from __future__ import annotations

import numpy as np

from .constants import GRAVITY

__all__ = [
    "FLAT", "GRID", "NM", "NP", "SLOPE", "STEP", "X_SIZE", "machine_params", "mass_params",
    "pack_state",
]

FLAT, SLOPE, STEP, GRID = 0, 1, 2, 3
"""Terrain kind codes of the compiled terrain queries (``_terrain_kernels.py``)."""

NP = 14  # columns of the machine parameter array P
P_HIP, P_LEN, P_DIR, P_SIDE, P_OUT, P_RAD = 0, 3, 4, 5, 6, 7
P_CLEN, P_CWID, P_LO, P_HI, P_MLINK, P_MCRAWLER = 8, 9, 10, 11, 12, 13
NM = 7  # entries of the mass parameter array ``mp``
M_PLAT, M_PAY, M_PAYB, M_TOTAL, M_G = 0, 1, 2, 5, 6
X_SIZE = 16  # packed state p (3), R (9), alpha (4)


def machine_params(machine, outrigger=None) -> np.ndarray:
    """The machine as the kernels' parameter array ``P``, shape (4, NP).

    Parameters
    ----------
    machine : Machine
    outrigger : ndarray, shape (4,), m, optional
        Outrigger extensions (default: the machine's).
    """
    P = np.zeros((4, NP))
    P[:, 0:3] = machine.hips_b
    P[:, P_LEN] = machine.link_lengths
    P[:, P_DIR] = machine.directions
    P[:, P_SIDE] = machine.sides
    P[:, P_OUT] = machine.outriggers if outrigger is None else np.asarray(outrigger, float)
    P[:, P_RAD] = machine.sprocket_radii
    P[:, P_CLEN] = machine.crawler_lengths
    P[:, P_CWID] = machine.crawler_widths
    P[:, P_LO] = machine.alpha_lower
    P[:, P_HI] = machine.alpha_upper
    P[:, P_MLINK] = [leg.link_mass for leg in machine.legs]
    P[:, P_MCRAWLER] = [leg.crawler_mass for leg in machine.legs]
    return P


def mass_params(machine) -> np.ndarray:
    """The machine's masses as the kernels' array ``mp``, shape (NM,).

    Platform mass (kg), payload mass (kg), payload position (3, m, in {B}),
    total mass (kg) and gravity (m/s^2, :data:`quadcrawler.constants.GRAVITY`).
    The per-leg link and crawler masses are columns of ``P``.
    """
    mp = np.empty(NM)
    mp[M_PLAT] = machine.platform_mass
    mp[M_PAY] = machine.payload_mass
    mp[M_PAYB:M_PAYB + 3] = machine.payload_position_b
    mp[M_TOTAL] = machine.total_mass
    mp[M_G] = GRAVITY
    return mp


def pack_state(position_a, R_ab, alpha) -> np.ndarray:
    """The packed state ``x`` (16,) of the single-state kernels."""
    x = np.empty(X_SIZE)
    x[0:3] = position_a
    x[3:12] = np.asarray(R_ab, dtype=float).reshape(9)
    x[12:16] = alpha
    return x
