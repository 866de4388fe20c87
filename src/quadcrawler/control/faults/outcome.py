"""The outcome of a faulted run: survived, detected (right leg, how soon), margin kept.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .detection import LOST_CONTACT_GAP_M, UPRIGHT_ATTITUDE_DEG
from .spec import DETECTED_AS, Fault, Hole

__all__ = ["contact_static_margin", "fault_outcome"]


# --------------------------------------------------------------------------- outcome


def contact_static_margin(machine: Any, state: Any, terrain: Any,
                          gap_tol: float = LOST_CONTACT_GAP_M) -> float:
    """Static margin (m) over the crawlers actually on the ground (gap <= ``gap_tol``).

    :func:`quadcrawler.stability.stability_margins` takes all four crawlers as
    supporting; over a hole that overstates the margin. Here the support
    polygon is the convex hull (horizontal projection) of the patch corners of
    the crawlers in contact; the margin is the signed distance of the CoG's
    projection to it (positive inside). Fewer than two crawlers down: -inf.
    """
    from scipy.spatial import ConvexHull

    from ...stability.support import mass_model, support_polygon

    poly = support_polygon(machine, state, terrain)
    down = poly.contact_gaps_m <= gap_tol
    if int(np.count_nonzero(down)) < 2:
        return -math.inf
    pts = poly.patch_corners_a[down].reshape(-1, 3)[:, :2]
    hull = ConvexHull(pts)
    c = mass_model(machine, state).cog_a[:2]
    # hull.equations: n . x + d <= 0 inside, n unit
    dist = -(hull.equations[:, :2] @ c + hull.equations[:, 2])
    if np.all(dist >= 0.0):
        return float(np.min(dist))
    v = pts[hull.vertices]
    w = np.roll(v, -1, axis=0)
    best = math.inf
    for a, b in zip(v, w, strict=True):
        ab = b - a
        u = np.clip(float((c - a) @ ab) / max(float(ab @ ab), 1e-300), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(c - (a + u * ab))))
    return -best


def _onset(fault: Fault | None, run: Any, machine: Any) -> float | None:
    """When the fault first acts on the machine (s): t_start, or for a hole the first
    row at which the crawler's patch reaches the pit (its centre within the pit's
    radius plus half the crawler's length)."""
    if fault is None:
        return None
    if not isinstance(fault, Hole):
        return fault.t_start
    from ...kinematics import sprocket_positions_world
    from ...state import State

    tr = run.trajectory
    r = 0.5 * fault.diameter + 0.5 * float(machine.crawler_lengths[fault.leg - 1])
    for k in range(tr.t.size):
        st = State(tr.position_a[k], tr.R_ab[k], tr.alpha[k])
        s = sprocket_positions_world(machine, st)[fault.leg - 1]
        if math.hypot(s[0] - fault.position[0], s[1] - fault.position[1]) < r:
            return float(tr.t[k])
    return None


def fault_outcome(fault: Fault | None, run: Any, scenario: Any, plant_terrain: Any,
                  stride: int = 10) -> dict[str, Any]:
    """What the run says about the fault: upright, margin, detected, delay, false alarms.

    Parameters
    ----------
    fault : Fault or None
        The injected fault (None: the fault-free baseline).
    run : ControlRun
        With ``fault_events``.
    scenario : Scenario
    plant_terrain : Terrain
        The ground the machine drove on (with any hole).
    stride : int
        Rows between margin samples (the last row is always sampled).

    Returns
    -------
    dict
        ``fault``, ``fault_kind``, ``upright`` (minimum contact-aware static
        margin > 0 and |roll|, |pitch| < :data:`UPRIGHT_ATTITUDE_DEG`),
        ``margin_above_zero``, ``min_contact_margin_m``, ``max_abs_attitude_deg``,
        ``onset_s``, ``detected`` (an event of the kind that diagnoses the fault,
        on its leg where it has one, at or after its onset), ``detection_t_s``,
        ``detection_delay_s``, ``false_alarms`` (detections before the onset, or
        any in the fault-free run), ``secondary_detections`` (after the onset,
        of another kind or leg: consequences of the fault), ``fault_events``.
    """
    from ...state import State

    tr = run.trajectory
    n = tr.t.size
    rows = sorted(set(range(0, n, max(1, stride))) | {n - 1})
    margins = []
    for k in rows:
        st = State(tr.position_a[k], tr.R_ab[k], tr.alpha[k],
                   outrigger=scenario.initial_outrigger)
        margins.append(contact_static_margin(scenario.machine, st, plant_terrain))
    kmin = int(np.argmin(margins))
    min_margin = float(margins[kmin])
    att = float(np.max(np.abs(np.degrees(tr.rpy[:, :2]))))
    margin_ok = bool(min_margin > 0.0)
    onset = _onset(fault, run, scenario.machine)
    want = DETECTED_AS[fault.kind] if fault is not None else None
    leg = getattr(fault, "leg", None) if fault is not None else None
    hit = None
    false_alarms = 0
    secondary = 0
    for e in run.fault_events:
        if e.kind in ("sensor_recovered", "pump_unloaded"):  # not detections
            continue
        after = onset is not None and e.t >= onset - 1e-9
        good = (want is not None and e.kind == want and (leg is None or e.leg in (None, leg))
                and after)
        if good and hit is None:
            hit = e
        elif not after:
            false_alarms += 1
        elif not good:
            secondary += 1
    return {
        "fault": getattr(fault, "name", "none") if fault is not None else "none",
        "fault_kind": fault.kind if fault is not None else "none",
        "upright": bool(margin_ok and att < UPRIGHT_ATTITUDE_DEG),
        "margin_above_zero": margin_ok,
        "min_contact_margin_m": min_margin,
        "min_contact_margin_t_s": float(tr.t[rows[kmin]]),
        "max_abs_attitude_deg": att,
        "onset_s": onset,
        "detected": hit is not None,
        "detection_t_s": None if hit is None else hit.t,
        "detection_delay_s": None if hit is None or onset is None else hit.t - onset,
        "false_alarms": false_alarms,
        "secondary_detections": secondary,
        "fault_events": [e.as_dict() for e in run.fault_events],
    }
