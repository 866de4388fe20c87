"""Fault detection from measurements only: :class:`FaultMonitor` and its events.

Each threshold below comes with its reason.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ...rotations import rot_z, wrap_angle, yaw_of
from .spec import STOP_KINDS

__all__ = ["FaultEvent", "FaultMonitor"]

# --------------------------------------------------------------------------- thresholds

TRACKING_WINDOW_S = 1.0
"""Sliding window of the cylinder-tracking residual, s. Long enough to average the
valve model's small discretisation error, short enough to catch a leak of
0.5 deg/s within about a second."""

STUCK_MIN_MOTION_RAD = math.radians(0.3)
"""The valve model must predict at least this much joint travel over the window
(rad) before a still joint may be called stuck: below it the command is too small
to tell a stuck cylinder from one holding position."""

STUCK_STILL_FRACTION = 0.1
"""A joint that moved less than this fraction of the predicted travel is stuck."""

LEAK_DRIFT_RAD = math.radians(0.2)
"""Downward drift of a joint against the valve model over the window (rad) that
is called a pressure loss: detects sag rates above about 0.2 deg/s. The fault-free
course leaves a residual under 0.01 deg over the window (kinematic engine)."""

LEAK_PERSIST_S = 0.2
"""How long the leak condition must hold, s. On the MuJoCo plant the hip servo
(the oil column's stiffness) deflects with the load, so a joint moves against the
valve model by up to 0.16-0.19 deg over the window in the fault-free course
(kinematic engine: under 0.01 deg); a transient deflection crosses
:data:`LEAK_DRIFT_RAD` only briefly, a leak keeps growing."""

OIL_LEAK_RAD = math.radians(0.2)
"""Pressure model: oil missing from a cap chamber over the tracking window, expressed as
the joint travel it would give (``volume / (A_A dL/dalpha)``, rad), that is called a
pressure loss (a leak to tank, a relief open). The oil balance of each chamber,
``(V/beta) dp = Q_valve dt - A dx``, closes on the measured pressures and strokes with
the valve model's flow; on the fault-free shipped course it stays under 0.005 deg
(MuJoCo) over the window: the oil column's compression under a changing load is in
``dp``, so it does not read as a leak. A sag rate of 0.2 deg/s is found."""

OIL_ROD_FRACTION = 0.25
"""... and only if the rod chamber's balance is at most this fraction of the cap's: a
leak from the cap leaves the rod side's balance closed, a valve that does not pass
what it should upsets both."""

OIL_UNEXPLAINED_FRACTION = 0.5
"""... and only if more than this fraction of the cap's shortfall came in steps, or in
amounts, that a valve (or pump) delivering nothing cannot explain: a pump whose
pressure is lost leaves the cap short by just the inflow the model expected; a leak
drains it whatever the valve does (once the controller compensates the sag, part of
the leak's shortfall coincides with inflow: hence a fraction, not all)."""

OIL_VALVE_RAD = math.radians(0.2)
"""Pressure model: imbalance of a rod chamber over the window (as joint travel, rad,
``volume / (A_B dL/dalpha)``) that says the valve did not pass the flow its spool
command should: a spool stuck closed (the predicted flow missing), one stuck open (a
flow nobody commanded), a pump that cannot reach the load pressure. Called a stuck
cylinder (the valve does not follow its command)."""

RUNAWAY_RAD = math.radians(0.3)
"""A leg diagnosed stuck by its oil balance and then frozen (commanded still) that
moves further than this from where it was diagnosed (rad) is running away on a valve
stuck open: the monitor unloads the pump (:attr:`FaultMonitor.unload_pump`), after
which the leg's counterbalance valve, its pilot pressure gone, holds it. The same
0.3 deg as :data:`STUCK_MIN_MOTION_RAD`: well above the oil column's give under the
load changes of a stopped machine."""

OIL_PERSIST_S = 0.1
"""How long an oil-balance condition must hold, s."""

ATTITUDE_FILTER_HZ = 1.0
"""Corner of the first-order low-pass on the IMU-minus-geometry attitude, Hz
(averages IMU noise of 0.1 deg to about 0.02 deg)."""

BIAS_THRESHOLD_RAD = math.radians(0.5)
"""Filtered IMU-minus-geometry disagreement (roll or pitch, rad) called a bias.
The fault-free kinematic runs stay under 0.01 deg; contact compliance on the
MuJoCo plant is a few tenths of a degree."""

BIAS_PERSIST_S = 0.5
"""How long the disagreement must last, s."""

CONTACT_GAP_M = 0.03
"""The geometry estimate assumes four crawlers down: it is trusted only while
every contact gap is under this, m."""

STALE_SAMPLES = 10
"""Bit-identical consecutive readings (0.1 s at 100 Hz) before a sensor may be
called stale."""

STALE_MOTION_RAD = math.radians(0.02)
"""... and only if the geometry attitude moved more than this meanwhile (rad): a
machine standing still legitimately reads the same attitude."""

STALE_MOTION_M = 0.002
"""The same for the height reading, m."""

LOST_CONTACT_GAP_M = 0.03
"""Contact gap (m) above which a crawler has lost its support. The warp feedback
keeps the gaps of the fault-free course under 1 mm."""

WARP_GAP_M = 0.01
"""Spread of the four contact gaps (max - min, m) above which the crawlers no
longer rest on the mapped ground as a rigid machine can: the geometry estimate
and the forward model are then not trusted (fault-free course: under 1 mm).
A leg at its extension limit whose gap is still this far above the mean gap
cannot reach the ground (lost support; the kinematic engine's least-squares
contact spreads a hole over the four gaps, so a lone gap seldom reaches
:data:`LOST_CONTACT_GAP_M` there)."""

LOST_CONTACT_PERSIST_S = 0.1
"""How long the gap must stay above :data:`LOST_CONTACT_GAP_M`, s."""

TRACK_SPEED_RESIDUAL = 0.03
"""Horizontal speed residual (m/s) between odometry and the forward model that
calls for a track check: 10 % of the course speed."""

TRACK_YAW_RESIDUAL = math.radians(1.0)
"""Yaw-rate residual (rad/s) that calls for a track check."""

TRACK_PERSIST_S = 0.3
"""How long the residual must last, s."""

TRACK_FILTER_S = 0.25
"""The odometry-minus-model velocity residuals (of every hypothesis) are averaged
over this sliding window, s, before the thresholds. Odometry from pose
differences at 100 Hz carries the plant's contact vibration: on the MuJoCo
fault-free course a single step's residual reaches 1.3 to 2.9 times the
thresholds, the 0.25 s mean stays under 0.7 times them."""

TRACK_EXPLAINED_FRACTION = 0.25
"""The hypothesis "track j stands still" must leave at most this fraction of the
no-fault residual for leg j to be named."""

UPRIGHT_ATTITUDE_DEG = 20.0
"""A run counts as upright only if |roll| and |pitch| stayed under this, deg (the
default crawler itself rolls onto its edge at 33.7 deg; docs/stability.md)."""

MODEL_SUBSTEPS = 5
"""Substeps per control period of the monitor's valve model (2 ms at 100 Hz)."""


# --------------------------------------------------------------------------- detection


@dataclass(frozen=True)
class FaultEvent:
    """A fault the monitor detected (or a sensor that recovered).

    Attributes
    ----------
    t : float, s
    kind : str
        ``stuck_cylinder``, ``pressure_loss``, ``imu_bias``, ``sensor_dropout``,
        ``sensor_recovered``, ``lost_contact``, ``track_stopped`` or ``track_slip``
        (slip no single stopped track explains); ``pump_unloaded`` is a reaction
        (a frozen leg ran away on a valve stuck open), not a detection.
    leg : int or None
        1..4 where the fault belongs to a leg.
    evidence : dict
        The numbers that crossed their thresholds (SI units, or ``_deg`` keys).
    """

    t: float
    kind: str
    leg: int | None
    evidence: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"t_s": self.t, "kind": self.kind, "leg": self.leg, "evidence": self.evidence}


class _Persist:
    """Counts consecutive steps a condition holds."""

    def __init__(self, steps: int) -> None:
        self.need = max(1, steps)
        self.count = 0

    def update(self, cond: bool) -> bool:
        self.count = self.count + 1 if cond else 0
        return self.count >= self.need


class FaultMonitor:
    """Fault detectors on the controller's measurements and commands (see the module doc).

    Parameters
    ----------
    machine : Machine
    terrain : Terrain
        The controller's map (without any unmapped hole).
    controller : Controller
        For its no-slip rows (the forward model) and its rate.

    Attributes
    ----------
    events : list of FaultEvent
    """

    def __init__(self, machine: Any, terrain: Any, controller: Any,
                 hydraulics: str = "flow") -> None:
        from ...hydraulics import CylinderBank
        from ...machine import machine_hydraulics
        from ...pressure_model import PressureCylinderBank

        self.m = machine
        self.terrain = terrain
        self.ctrl = controller
        self.period = controller.settings.period
        self.hyd = machine_hydraulics(machine)
        limits = (machine.alpha_lower, machine.alpha_upper)
        self.pressure = hydraulics == "pressure"  # the plant's cylinder model, predicted
        if self.pressure:
            self.bank: Any = PressureCylinderBank(
                machine, self.hyd, limits, self.period / MODEL_SUBSTEPS,
                0.5 * (machine.alpha_lower + machine.alpha_upper))
        else:
            self.bank = CylinderBank(self.hyd, limits, self.period / MODEL_SUBSTEPS)
        n_win = max(1, int(round(TRACKING_WINDOW_S / self.period)))
        self._win: deque = deque(maxlen=n_win)
        self._bias_p = _Persist(int(round(BIAS_PERSIST_S / self.period)))
        self._gap_p = [_Persist(int(round(LOST_CONTACT_PERSIST_S / self.period)))
                       for _ in range(4)]
        self._track_p = _Persist(int(round(TRACK_PERSIST_S / self.period)))
        self._leak_p = [_Persist(int(round(LEAK_PERSIST_S / self.period))) for _ in range(4)]
        self._oil_p = [_Persist(int(round(OIL_PERSIST_S / self.period))) for _ in range(8)]
        self._oil_win: deque = deque(maxlen=n_win)
        # the oil balance: the valves and chambers of the pressure model, driven each
        # step by the measured strokes from the measured pressures
        self.oil = None
        self.unload_pump = False  # the reaction to a valve stuck open (RUNAWAY_RAD)
        self._held_at: dict[int, float] = {}  # legs frozen by the oil balance: their angle
        self._oil_blind = False  # a valve found passing the wrong flow: the pump's sharing
        # among the others is then unknown to the model, their valves no longer judged
        if self.pressure:
            from ...pressure_model import HydraulicLegs

            self.oil = HydraulicLegs(self.hyd, self.period)
        self._track_win: deque = deque(maxlen=max(1, int(round(TRACK_FILTER_S / self.period))))
        self._k_att = 1.0 - math.exp(-2.0 * math.pi * ATTITUDE_FILTER_HZ * self.period)
        self.events: list[FaultEvent] = []
        self._flagged: set[tuple[str, int | None]] = set()
        self._prev: Any = None
        self._geo: Any = None
        self._diff = np.zeros(2)
        self._diff_init = False
        self._stale: dict[str, dict[str, Any]] = {}
        self.stop = False
        self.frozen = np.zeros(4, dtype=bool)
        self._cylinder_flagged = np.zeros(4, dtype=bool)
        from ...hydraulics import alpha_of_length

        s = controller.settings  # the joint angle at the extension keep-out band
        self._alpha_full = alpha_of_length(self.hyd, self.hyd.length_max - s.stroke_margin)
        self.bad_imu = False
        self.bad_height = False

    # -- helpers ----------------------------------------------------------------

    def solution_status(self, t: float, kind: str, leg: int | None, **evidence: Any) -> None:
        key = (kind, leg)
        if key in self._flagged:
            return
        self._flagged.add(key)
        self.events.append(FaultEvent(float(t), kind, leg, {k: float(v) if isinstance(
            v, float | np.floating) else v for k, v in evidence.items()}))
        if kind in STOP_KINDS:
            self.stop = True
        if kind == "stuck_cylinder" and leg is not None:
            self.frozen[leg - 1] = True

    def _geometry(self, meas: Any) -> tuple[float, float, float, Any]:
        """Roll, pitch (rad) and height (m) the measured legs give resting on the map."""
        from ...contact import project_to_contact
        from ...rotations import roll_pitch
        from ...state import State

        st = meas.state
        yaw = math.atan2(st.R_ab[1, 0], st.R_ab[0, 0])
        if self._geo is None:
            R0 = rot_z(yaw)
            z0 = st.position_a[2]
        else:  # warm start: the last estimate, turned to the current heading
            r, p = roll_pitch(self._geo.R_ab)
            R0 = _rpy(r, p, yaw)
            z0 = self._geo.position_a[2]
        alpha = np.where(np.isfinite(st.alpha), st.alpha,
                         self._geo.alpha if self._geo is not None else st.alpha)
        guess = State(np.array([st.position_a[0], st.position_a[1], z0]), R0, alpha,
                      st.beta, st.outrigger)
        geo, _ = project_to_contact(self.m, guess, self.terrain, "pose", 3)
        self._geo = geo
        roll, pitch = roll_pitch(geo.R_ab)
        h = float(geo.position_a[2] - self.terrain.height(geo.position_a[:2]))
        return roll, pitch, h, geo

    # -- one step -----------------------------------------------------------------

    def update(self, meas: Any, alpha_rate_cmd: np.ndarray, sprocket_rate_cmd: np.ndarray
               ) -> Any:
        """Check one step; return the measurement the controller should use.

        Parameters
        ----------
        meas : Measurement
            This step's (possibly faulty) reading.
        alpha_rate_cmd, sprocket_rate_cmd : ndarray, shape (4,), rad/s
            The commands sent at the previous step (zero at the first).
        """
        t = meas.t
        st = meas.state
        alpha = np.asarray(st.alpha, dtype=float)
        gaps = np.asarray(meas.gaps, dtype=float)
        g_roll, g_pitch, g_h, geo = self._geometry(meas)
        all_down = bool(np.all(np.abs(gaps) < CONTACT_GAP_M)
                        and np.ptp(gaps) < WARP_GAP_M)

        # staleness and missing readings
        self._check_stale(t, "imu", None, (meas.roll, meas.pitch), (g_roll, g_pitch),
                          STALE_MOTION_RAD)
        self._check_stale(t, "height", None, (meas.height,), (g_h,), STALE_MOTION_M)
        imu_fresh = "imu" not in self._stale or not self._stale["imu"]["bad"]
        h_fresh = "height" not in self._stale or not self._stale["height"]["bad"]

        # attitude consistency (IMU bias)
        if imu_fresh and all_down and math.isfinite(meas.roll) and math.isfinite(meas.pitch):
            d = np.array([wrap_angle(meas.roll - g_roll), wrap_angle(meas.pitch - g_pitch)])
            if not self._diff_init:
                self._diff, self._diff_init = d, True
            else:
                self._diff = self._diff + self._k_att * (d - self._diff)
            if self._bias_p.update(bool(np.max(np.abs(self._diff)) > BIAS_THRESHOLD_RAD)):
                self.bad_imu = True
                self.solution_status(t, "imu_bias", None, roll_diff_deg=math.degrees(self._diff[0]),
                             pitch_diff_deg=math.degrees(self._diff[1]))
        else:
            self._bias_p.update(False)

        # cylinder tracking against the valve model
        if self._prev is not None:
            a0 = self._prev["alpha"]
            a_model = a0.copy()
            if self.pressure:
                self.bank.set_load(np.where(np.isfinite(a0), a0, self.bank.alpha0))
            for _ in range(MODEL_SUBSTEPS):
                ar = self.bank.step(a_model, alpha_rate_cmd)
                a_model = np.clip(a_model + ar * self.bank.dt, self.m.alpha_lower,
                                  self.m.alpha_upper)
            d_meas = alpha - a0
            d_model = a_model - a0
            ok = np.isfinite(d_meas)
            self._win.append((np.where(ok, d_meas, 0.0), np.where(ok, d_model, 0.0)))
            if len(self._win) == self._win.maxlen:
                dm = np.array([w[0] for w in self._win])
                dp = np.array([w[1] for w in self._win])
                moved = np.sum(np.abs(dm), axis=0)
                predicted = np.sum(np.abs(dp), axis=0)
                drift = np.sum(dm - dp, axis=0)
                net = np.sum(dm, axis=0)
                for i in range(4):
                    if self._cylinder_flagged[i]:
                        continue  # one diagnosis per cylinder
                    if predicted[i] > STUCK_MIN_MOTION_RAD and \
                            moved[i] < STUCK_STILL_FRACTION * predicted[i]:
                        self._cylinder_flagged[i] = True
                        self.solution_status(t, "stuck_cylinder", i + 1,
                                     predicted_travel_deg=math.degrees(predicted[i]),
                                     measured_travel_deg=math.degrees(moved[i]))
                    elif not self.pressure and self._leak_p[i].update(bool(
                            drift[i] < -LEAK_DRIFT_RAD and net[i] < -0.5 * LEAK_DRIFT_RAD)):
                        # the joint itself went down, further than the valves moved it
                        self._cylinder_flagged[i] = True
                        self.solution_status(t, "pressure_loss", i + 1,
                                     drift_deg=math.degrees(drift[i]),
                                     net_travel_deg=math.degrees(net[i]),
                                     window_s=TRACKING_WINDOW_S)
            if self.oil is not None:
                self._check_oil(t, meas, alpha, alpha_rate_cmd)
            # track slip: odometry against the forward model (on mapped ground only)
            if np.ptp(gaps) < WARP_GAP_M:
                self._check_tracks(t, st, self._prev, alpha, sprocket_rate_cmd)
            else:
                self._track_p.update(False)
                self._track_win.clear()
        else:
            if self.pressure and np.all(np.isfinite(alpha)):
                self.bank.alpha0 = alpha.copy()  # the legs hold their loads where they are
            self.bank.reset()

        # lost contact: a gap too large, or a leg fully extended that still hangs
        ext_limit = np.minimum(self.m.alpha_upper, self._alpha_full) - math.radians(0.5)
        for i in range(4):
            hanging = gaps[i] > LOST_CONTACT_GAP_M or (
                alpha[i] >= ext_limit[i] and gaps[i] - float(np.mean(gaps)) > WARP_GAP_M)
            if self._gap_p[i].update(bool(hanging)):
                self.solution_status(t, "lost_contact", i + 1, gap_m=float(gaps[i]),
                             gap_above_mean_m=float(gaps[i] - np.mean(gaps)),
                             alpha_deg=math.degrees(float(alpha[i])))

        self._prev = {"alpha": np.where(np.isfinite(alpha), alpha, geo.alpha),
                      "p": st.position_a.copy(), "R": st.R_ab.copy(), "state": st,
                      "ok": np.isfinite(alpha),
                      "pressures": None if meas.pressures is None
                      else np.array(meas.pressures, dtype=float)}
        # the reading the controller uses: a bad sensor replaced by the geometry estimate
        roll, pitch, height = meas.roll, meas.pitch, meas.height
        if self.bad_imu or not imu_fresh or not (math.isfinite(roll) and math.isfinite(pitch)):
            roll, pitch = g_roll, g_pitch
        if self.bad_height or not h_fresh or not math.isfinite(height):
            height = g_h
        if np.all(np.isfinite(alpha)):
            return replace(meas, roll=roll, pitch=pitch, height=height)
        from ...state import State

        st2 = State(st.position_a, st.R_ab, np.where(np.isfinite(alpha), alpha, geo.alpha),
                    st.beta, st.outrigger)
        return replace(meas, roll=roll, pitch=pitch, height=height, state=st2)

    def _check_oil(self, t: float, meas: Any, alpha: np.ndarray,
                   alpha_rate_cmd: np.ndarray) -> None:
        """The oil balance of each chamber over the last step, from measurements only.

        The valve model (:class:`~quadcrawler.pressure_model.HydraulicLegs`: spool
        dead time, lag, hysteresis, orifices, pump, counterbalance and relief
        valves, the monitor's own copy, its spools fed with the commands) starts
        from the chamber pressures measured at the last step and is driven by the
        pistons' measured motion (strokes from the hip angles through the linkage);
        where it ends up differs from the pressures measured now by the oil the
        valve did not deliver as modelled: ``dV = V / beta (p_model - p_meas)``
        (m^3, positive: oil missing from the chamber). A leak to tank drains the
        cap chamber only; a valve that passes the wrong flow upsets both chambers.
        """
        from ...hydraulics import stroke_jacobian, stroke_length
        from ...pressure_model import chamber_volumes, spool_for_rates

        prev = self._prev
        p0, p1 = prev["pressures"], meas.pressures
        if p0 is None or p1 is None:
            self._oil_win.clear()
            return
        hyd, oil = self.hyd, self.oil
        p1 = np.asarray(p1, dtype=float)
        ok = prev["ok"] & np.isfinite(alpha) & np.all(np.isfinite(p1), axis=0) \
            & np.all(np.isfinite(p0), axis=0)
        a0 = prev["alpha"]
        a1 = np.where(ok, alpha, a0)
        x0 = stroke_length(hyd, a0) - hyd.length_min
        x1 = stroke_length(hyd, a1) - hyd.length_min
        spool = spool_for_rates(hyd, a0, alpha_rate_cmd, p0[0], p0[1])  # what the valve got
        oil.set_pressures(np.where(ok, p0[0], 0.0), np.where(ok, p0[1], 0.0))
        oil.step_driven(0.5 * (x0 + x1), (x1 - x0) / self.period, spool)
        va, vb = chamber_volumes(hyd, x1)
        beta = hyd.circuit.bulk_modulus
        g = stroke_jacobian(hyd, a1)
        to_a = 1.0 / (hyd.cap_area * g)  # a volume as the joint travel it gives, rad/m^3
        cap = np.where(ok, va / beta * (oil.p_cap - p1[0]) * to_a, 0.0)
        rod = np.where(ok, vb / beta * (oil.p_rod - p1[1]) / (hyd.rod_area * g), 0.0)
        # what the model's valve delivered into the cap chamber (its own oil balance)
        inflow = np.where(ok, (hyd.cap_area * (x1 - x0)
                               + va / beta * (oil.p_cap - p0[0])) * to_a, 0.0)
        # the part of the cap's shortfall this step that a valve delivering nothing explains
        self._oil_win.append((cap, rod, np.minimum(np.maximum(cap, 0.0),
                                                   np.maximum(inflow, 0.0))))
        for i, a_held in self._held_at.items():  # a frozen leg that still moves
            if not self.unload_pump and ok[i] and abs(a1[i] - a_held) > RUNAWAY_RAD:
                self.unload_pump = True
                self._unload()
                self.events.append(FaultEvent(float(t), "pump_unloaded", i + 1, {
                    "travel_since_frozen_deg": math.degrees(a1[i] - a_held)}))
        if len(self._oil_win) < self._oil_win.maxlen:
            return
        cap_sum, rod_sum, in_sum = (np.sum([w[j] for w in self._oil_win], axis=0)
                                    for j in range(3))
        for i in range(4):
            # a leak drains the cap whatever the valve does: more oil missing than the
            # valve was to deliver in the same steps, the rod side closed
            leak = bool(cap_sum[i] > OIL_LEAK_RAD
                        and cap_sum[i] - in_sum[i] > OIL_UNEXPLAINED_FRACTION * cap_sum[i]
                        and abs(rod_sum[i]) < OIL_ROD_FRACTION * cap_sum[i])
            # the valve (or the pump behind it) passed what it should not, or not what it
            # should: the rod side upset, or the cap short by no more than its inflow
            valve = bool(abs(rod_sum[i]) > OIL_VALVE_RAD
                         or (cap_sum[i] > OIL_LEAK_RAD and not leak)) and not self._oil_blind
            leak_now = self._oil_p[i].update(leak)
            valve_now = self._oil_p[4 + i].update(valve)
            if self._cylinder_flagged[i]:
                continue  # one diagnosis per cylinder
            evidence = {"cap_oil_missing_deg": math.degrees(cap_sum[i]),
                        "cap_missing_inflow_deg": math.degrees(in_sum[i]),
                        "rod_oil_missing_deg": math.degrees(rod_sum[i]),
                        "window_s": TRACKING_WINDOW_S}
            if leak_now:
                self._cylinder_flagged[i] = True
                self.solution_status(t, "pressure_loss", i + 1, **evidence)
            elif valve_now:
                self._cylinder_flagged[i] = True
                self._oil_blind = True
                self._held_at[i] = float(a1[i])
                self.solution_status(t, "stuck_cylinder", i + 1, check="oil_balance",
                                     **evidence)

    def _unload(self) -> None:
        """The monitor's own valve models learn that the pump is unloaded."""
        self.oil.set_unloaded(True)
        legs = getattr(self.bank, "legs", None)
        if legs is not None:
            legs.set_unloaded(True)

    def _check_stale(self, t: float, sensor: str, leg: int | None, value: tuple,
                     reference: tuple, motion: float) -> None:
        s = self._stale.setdefault(sensor, {"last": None, "count": 0, "ref0": None,
                                            "bad": False})
        v = tuple(float(x) for x in value)
        if not all(math.isfinite(x) for x in v):
            if not s["bad"]:
                s["bad"] = True
                self._report_dropout(t, sensor, leg, "missing", 0.0)
            s["last"], s["count"] = None, 0
            return
        if s["last"] is not None and v == s["last"]:
            s["count"] += 1
            moved = max(abs(a - b) for a, b in zip(reference, s["ref0"], strict=True))
            if not s["bad"] and s["count"] >= STALE_SAMPLES and moved > motion:
                s["bad"] = True
                self._report_dropout(t, sensor, leg, "frozen", s["count"] * self.period,
                                     moved)
            return
        if s["bad"]:
            s["bad"] = False
            self.events.append(FaultEvent(float(t), "sensor_recovered", leg,
                                          {"sensor": sensor}))
            self._flagged.discard(("sensor_dropout", leg))
        s["last"], s["count"], s["ref0"] = v, 0, tuple(float(x) for x in reference)

    def _report_dropout(self, t: float, sensor: str, leg: int | None, how: str,
                        stale_s: float, moved: float = 0.0) -> None:
        key = ("sensor_dropout", leg)
        self._flagged.discard(key)
        self.solution_status(t, "sensor_dropout", leg, sensor=sensor, reading=how,
                     stale_s=float(stale_s), reference_moved=float(moved))

    def _check_tracks(self, t: float, st: Any, prev: Any, alpha: np.ndarray,
                      sprocket_rate_cmd: np.ndarray) -> None:
        h = self.period
        R0, p0 = prev["R"], prev["p"]
        v_meas = (st.position_a - p0)[:2] / h
        yaw_meas = wrap_angle(yaw_of(st.R_ab) - yaw_of(R0)) / h
        ar = np.where(np.isfinite(alpha), alpha - prev["alpha"], 0.0) / h
        A = self.ctrl.no_slip_rows(prev["state"], self.terrain)
        L = A[:, :, :6].reshape(12, 6)
        LtL = L.T @ L
        rhs0 = -np.einsum("ijk,k->ij", A[:, :, 6:], ar).reshape(12)
        radii = self.m.sprocket_radii

        def residual(br: np.ndarray) -> np.ndarray:
            rhs = rhs0.copy()
            rhs[0::3] += radii * br
            tw = np.linalg.solve(LtL, L.T @ rhs)
            v_pred = (R0 @ tw[:3])[:2]
            w_pred = float((R0 @ tw[3:])[2])
            return np.array([v_meas[0] - v_pred[0], v_meas[1] - v_pred[1], yaw_meas - w_pred])

        rows = [residual(np.asarray(sprocket_rate_cmd, dtype=float))]
        for j in range(4):
            br = np.array(sprocket_rate_cmd, dtype=float)
            br[j] = 0.0
            rows.append(residual(br))
        self._track_win.append(np.array(rows))
        mean = np.mean(np.array(self._track_win), axis=0)  # (5, 3): filtered residuals
        e = np.maximum(np.hypot(mean[:, 0], mean[:, 1]) / TRACK_SPEED_RESIDUAL,
                       np.abs(mean[:, 2]) / TRACK_YAW_RESIDUAL)
        e0 = float(e[0])
        if not self._track_p.update(e0 > 1.0):
            return
        hyp = [float(x) for x in e[1:]]
        j = int(np.argmin(hyp))
        if hyp[j] <= TRACK_EXPLAINED_FRACTION * e0:
            self.solution_status(t, "track_stopped", j + 1, residual=e0, explained_residual=hyp[j])
        else:
            self.solution_status(t, "track_slip", None, residual=e0, best_hypothesis_leg=j + 1,
                         best_residual=hyp[j])




def _rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    from ...rotations import rpy_to_matrix

    return rpy_to_matrix(np.array([roll, pitch, yaw]))




