"""The calibration test plan: what to drive, in which order, and what each segment identifies.

:func:`build_plan` lays out, for a machine standing on level ground with the posture
controller off (the plan drives the spools and the sprockets open loop):

1. ``settle`` and ``stand_still`` (all valves closed, drives at rest): the IMU's gyro
   and accelerometer biases (the machine level, standing still);
2. ``steps_leg{i}`` per leg, one leg at a time: spool steps of both signs at several
   openings (the extensions fitted; a retraction lowers through the counterbalance valve):
   the valve's deadband, flow gain (``max_flow_lpm``), dead time and time constant;
3. ``sweep``: all four legs raised and lowered together in small steps, held still at
   each: the static chamber pressures against the leg angles, so the platform mass
   and the payload's centre of gravity;
4. ``drive``: a straight drive at two sprocket speeds: the track speed gain (effective
   sprocket radius), where a ground-speed reference is logged beside the bus;
5. ``held_out``: all four legs stepped together at openings the fit never sees:
   the validation of the fitted machine;
6. ``stand_still_end``.

:class:`CalibrationPlan` holds the script (one spool and drive command per 10 ms
cycle), its segments and an operator's table; :func:`write_plan` writes it as
``plan.toml`` (a scenario-like file: the machine, the initial pose, the segments and
the command breakpoints) and ``plan.md``/``plan.csv`` (the table an operator follows);
:func:`load_plan` reads it back. :class:`PlanPlayer` plays it on the controller node
(a :class:`~quadcrawler.hardware.node.NodeController`), and :func:`record_plan` runs
it over a bus in lockstep against a simulated machine and logs the bus (the round
trip of the tests).
"""

from __future__ import annotations

import csv
import math
import tomllib
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = [
    "DRIVE_SLEW",
    "FOLLOW_GAIN",
    "FOLLOW_MAX_RATE",
    "PERIOD",
    "RELEASE_ACCEL",
    "RELEASE_RATE",
    "SHORT_STEP_OPENINGS",
    "CalibrationPlan",
    "PlanPlayer",
    "Segment",
    "build_plan",
    "load_plan",
    "plan_scenario",
    "record_plan",
    "write_plan",
]

PERIOD = 0.01
"""The plan's command period, s (the bus cycle)."""

STEP_OPENINGS = (14.0, 22.0, 40.0, 70.0)
"""Spool openings of the step segments, % (the default deadband is 10 %)."""

SHORT_STEP_OPENINGS = (22.0, 70.0)
"""Spool openings of the short plan's step segments, %."""

RELEASE_RATE = 1.5
"""Top sprocket rate of the tracks' forward-and-back roll before a rest window, rad/s."""

RELEASE_ACCEL = 1.0
"""The tracks' acceleration in that roll and at the drive's ends, rad/s^2 (gentle: a
harder stop locks the platform's momentum into the legs as a squeeze)."""

HELD_OUT_OPENINGS = (28.0, -34.0, 45.0, -18.0, 33.0, -26.0)
"""Spool openings of the held-out segment, % (leg i starts i places further on)."""


@dataclass(frozen=True)
class Segment:
    """One segment of the plan: ``[start, end)`` s, its kind, legs and what it identifies."""

    name: str
    kind: str
    start: float
    end: float
    identifies: str
    legs: tuple[int, ...] = ()


@dataclass(frozen=True, eq=False)
class CalibrationPlan:
    """The script: per 10 ms cycle the spool (%) and drive (rad/s) commands; its segments."""

    machine: str
    alpha0_deg: tuple[float, float, float, float]
    spool: np.ndarray
    drive: np.ndarray
    segments: tuple[Segment, ...]
    period: float = PERIOD
    follow: np.ndarray | None = None
    """Per cycle, shape (n,) bool: the tracks follow the legs (:class:`PlanPlayer`'s
    follow law replaces the drive commands; None: never)."""

    @property
    def duration(self) -> float:
        return self.spool.shape[0] * self.period

    @property
    def n(self) -> int:
        return int(self.spool.shape[0])

    def segment(self, name: str) -> Segment:
        for s in self.segments:
            if s.name == name:
                return s
        raise KeyError(name)


class _Script:
    def __init__(self, period: float) -> None:
        self.period = period
        self.spool: list[np.ndarray] = []
        self.drive: list[np.ndarray] = []
        self.follow: list[bool] = []
        self.segments: list[Segment] = []

    @property
    def t(self) -> float:
        return len(self.spool) * self.period

    def hold(self, seconds: float, spool=(0.0,) * 4, drive=(0.0,) * 4,
             follow: bool = False) -> None:
        n = max(1, int(round(seconds / self.period)))
        self.spool += [np.array(spool, dtype=float)] * n
        self.drive += [np.array(drive, dtype=float)] * n
        self.follow += [bool(follow)] * n

    def ramp(self, r0: float, r1: float, accel: float) -> None:
        """The four drives ramped from ``r0`` to ``r1`` rad/s at ``accel`` rad/s^2."""
        n = max(1, int(math.ceil(abs(r1 - r0) / accel / self.period)))
        for j in range(1, n + 1):
            self.hold(self.period, drive=(r0 + (r1 - r0) * j / n,) * 4)

    def release(self, rate: float, accel: float) -> None:
        """Roll the tracks forward and back (each a ramp up to ``rate`` and down again at
        ``accel``), the valves closed: the ground's shear state under the belts is carried
        out from under them and the legs' squeeze with it; gently, so that the stop locks
        no new one in."""
        if rate > 0.0:
            for r in (rate, -rate):
                self.ramp(0.0, r, accel)
                self.ramp(r, 0.0, accel)

    def segment(self, name: str, kind: str, t0: float, identifies: str,
                legs: tuple[int, ...] = ()) -> None:
        self.segments.append(Segment(name, kind, round(t0, 6), round(self.t, 6), identifies,
                                     legs))


def build_plan(machine, machine_ref: str = "default", *, alpha0_deg: float = 60.0,
               drive_rates: tuple[float, float] = (1.0, 2.0), short: bool = False,
               follow: bool = True, release_rate: float = RELEASE_RATE, pairs: bool = True
               ) -> CalibrationPlan:
    """The test plan of ``machine`` (see the module docstring).

    Parameters
    ----------
    machine : Machine
    machine_ref : str
        How the plan file names the machine (a shipped name or a path).
    alpha0_deg : float
        The legs' starting angle, deg (within every leg's limits).
    drive_rates : (float, float), rad/s
        The two sprocket speeds of the drive segment.
    short : bool
        The short plan (tests): :data:`SHORT_STEP_OPENINGS`, the sweep one step up and
        down, each drive speed 1.5 s.
    follow : bool
        The tracks follow the legs while a valve is open (:class:`PlanPlayer`'s follow
        law): no squeeze builds between the crawlers and the ground.
    release_rate : float, rad/s
        Before each rest window after leg motion the tracks roll forward and back, up to
        this rate and down again at :data:`RELEASE_ACCEL` (0: not).
    pairs : bool
        Step the two legs of each end together (the platform pitches, all four crawlers
        stay down), not one leg at a time (which rocks the machine onto a diagonal).
    """
    from ..machine import machine_hydraulics

    hyd = machine_hydraulics(machine)
    for leg in machine.legs:
        lo, hi = (math.degrees(a) for a in leg.alpha_limits)
        if not lo + 8.0 <= alpha0_deg <= hi - 8.0:
            raise InputError(f"the plan's start angle must lie 8 deg inside leg "
                             f"{leg.name}'s limits [{lo:g}, {hi:g}]", key="alpha0_deg",
                             value=alpha0_deg)
    ratio = np.asarray(hyd.rod_area / hyd.cap_area, dtype=float)
    s = _Script(PERIOD)
    s.hold(1.0)
    s.segment("settle", "rest", 0.0, "nothing (the machine settles)")
    t0 = s.t
    s.hold(3.0)
    s.segment("stand_still", "stand_still", t0, "IMU gyro and accelerometer biases")
    d = np.asarray(machine.directions)
    if pairs:  # the legs of one end (front, rear) together: the platform pitches
        groups = [tuple(int(i) for i in np.flatnonzero(d == v)) for v in (1.0, -1.0)]
    else:
        groups = [(i,) for i in range(4)]
    for legs in groups:
        t0 = s.t
        name = "".join(str(i + 1) for i in legs)
        for u in SHORT_STEP_OPENINGS if short else STEP_OPENINGS:
            cmd = np.zeros(4)
            cmd[list(legs)] = u
            s.hold(0.4, cmd, follow=follow)
            s.hold(0.5, follow=follow)
            cmd[list(legs)] = -u
            s.hold(0.4, cmd, follow=follow)
            s.hold(0.5, follow=follow)
        s.segment(f"steps_leg{name}", "steps", t0, "valve deadband, flow gain "
                  "(max_flow_lpm), dead time, time constant of "
                  + ("these legs" if len(legs) > 1 else "this leg"), legs)
        t0 = s.t
        s.release(release_rate, RELEASE_ACCEL)
        s.hold(1.0)
        s.segment(f"release_leg{name}", "release", t0, "statics (a rest window after the "
                  "tracks rolled forward and back)")
    t0 = s.t
    sweep = ((25.0, 1.2), (-25.0, 1.2), (-25.0, 1.2), (25.0, 1.2)) if short else (
        (25.0, 1.2), (25.0, 1.2), (-25.0, 1.2), (-25.0, 1.2), (-25.0, 1.2), (25.0, 1.2))
    for u, seconds in sweep:
        s.hold(seconds if u > 0 else seconds * float(np.mean(ratio)), (u,) * 4, follow=follow)
        s.hold(0.2, follow=follow)
        s.release(release_rate, RELEASE_ACCEL)
        s.hold(1.2)
    s.segment("sweep", "sweep", t0, "static chamber pressures against the leg angles: "
              "platform mass, payload centre of gravity", (0, 1, 2, 3))
    t0 = s.t
    last = 0.0
    for rate in drive_rates:
        s.ramp(last, rate, RELEASE_ACCEL)
        s.hold(1.5 if short else 3.0, drive=(rate,) * 4)
        last = rate
    s.ramp(last, 0.0, RELEASE_ACCEL)
    s.hold(1.5)
    s.segment("drive", "drive", t0, "track speed gain (effective sprocket radius) against a "
              "ground-speed reference")
    t0 = s.t
    k = len(HELD_OUT_OPENINGS)
    for j in range(k):
        # the two legs of one end at one opening (all four crawlers stay down), the ends
        # at unequal ones; one leg at a time: each at its own
        cmd = np.array([HELD_OUT_OPENINGS[(j + (2 if d[i] < 0 else 0)) % k] for i in range(4)]
                       if pairs else [HELD_OUT_OPENINGS[(j + i) % k] for i in range(4)])
        s.hold(0.5, cmd, follow=follow)
        s.hold(0.4, follow=follow)
    s.segment("held_out", "held_out", t0, "nothing: the validation of the fitted machine",
              (0, 1, 2, 3))
    t0 = s.t
    s.release(release_rate, RELEASE_ACCEL)
    s.hold(1.5)
    s.segment("stand_still_end", "rest", t0, "statics (rest at the end)")
    return CalibrationPlan(machine_ref, (alpha0_deg,) * 4, np.array(s.spool),
                           np.array(s.drive), tuple(s.segments), PERIOD,
                           np.array(s.follow, dtype=bool))


def _follow(plan: CalibrationPlan) -> np.ndarray:
    return np.zeros(plan.n, dtype=bool) if plan.follow is None else plan.follow


def _breakpoints(plan: CalibrationPlan) -> tuple[list[int], np.ndarray]:
    """The rows of the plan file: the cycles at which the commands change (and the
    first), and each row's drive ramp (rad/s per cycle; 0: held). A row's drive at cycle
    ``k`` is its value plus ``(k - row) * ramp``; a ramp starts a row where the spools
    and the follow flag stay and the drives change by one step per cycle."""
    follow = _follow(plan)
    ks, ramps = [0], []
    inc = np.zeros(4)
    for k in range(1, plan.n + 1):
        if k < plan.n:
            same = (np.array_equal(plan.spool[k], plan.spool[k - 1])
                    and follow[k] == follow[k - 1])
            want = plan.drive[ks[-1]] + inc * (k - ks[-1])
            if same and np.allclose(plan.drive[k], want, rtol=0.0, atol=1e-9):
                continue
        ramps.append(inc)
        if k == plan.n:
            break
        ks.append(k)
        nxt = k + 1 < plan.n and np.array_equal(plan.spool[k + 1], plan.spool[k]) and \
            follow[k + 1] == follow[k]
        inc = plan.drive[k + 1] - plan.drive[k] if nxt else np.zeros(4)
    return ks, np.array(ramps).reshape(-1, 4)


def write_plan(plan: CalibrationPlan, folder: Path) -> list[Path]:
    """Write ``plan.toml``, ``plan.md`` and ``plan.csv`` into ``folder``."""
    ks, ramps = _breakpoints(plan)
    follow = _follow(plan)
    lines = ["# quadcrawler calibration plan (quadcrawler calibrate plan): commands held",
             "# between the breakpoints; the posture controller off, level ground.",
             f'machine = "{plan.machine}"', f"duration = {plan.duration:.2f}",
             f"period = {plan.period}", "", "[initial]",
             f"alpha_deg = [{', '.join(f'{a:g}' for a in plan.alpha0_deg)}]", ""]
    for seg in plan.segments:
        lines += ["[[segment]]", f'name = "{seg.name}"', f'kind = "{seg.kind}"',
                  f"start = {seg.start:.2f}", f"end = {seg.end:.2f}",
                  f'identifies = "{seg.identifies}"',
                  f"legs = [{', '.join(str(i + 1) for i in seg.legs)}]", ""]
    lines += ["[commands]", f"time = [{', '.join(f'{k * plan.period:.2f}' for k in ks)}]",
              "spool_percent = [" + ", ".join(
                  "[" + ", ".join(f"{v:g}" for v in plan.spool[k]) + "]" for k in ks) + "]",
              "drive_rad_s = [" + ", ".join(
                  "[" + ", ".join(f"{v:.12g}" for v in plan.drive[k]) + "]" for k in ks) + "]",
              "# the drives ramp from the row's value at this rate (0: held), rad/s^2",
              "drive_ramp_rad_s2 = [" + ", ".join(
                  "[" + ", ".join(f"{v / plan.period:.12g}" for v in r) + "]" for r in ramps)
              + "]",
              "# 1: the tracks follow the legs (the node's follow law replaces drive_rad_s)",
              f"tracks_follow = [{', '.join(str(int(follow[k])) for k in ks)}]", ""]
    toml = folder / "plan.toml"
    toml.write_text("\n".join(lines), encoding="utf-8")
    rows = []
    for j, k in enumerate(ks):
        end = ks[j + 1] if j + 1 < len(ks) else plan.n
        t = k * plan.period
        seg = next(s.name for s in plan.segments if s.start - 1e-9 <= t < s.end - 1e-9)
        ramp = ramps[j][0] / plan.period
        drive = (("follow",) * 4 if follow[k] else tuple(f"{v:.3g}" for v in plan.drive[k])
                 if ramp == 0.0 else tuple(f"{v:.3g} -> {v + ramps[j][i] * (end - k - 1):.3g}"
                                           for i, v in enumerate(plan.drive[k])))
        rows.append((f"{t:.2f}", f"{(end - k) * plan.period:.2f}", seg,
                     *(f"{v:g}" for v in plan.spool[k]), *drive, f"{ramp:g}"))
    head = ("t_s", "hold_s", "segment", "spool1_pct", "spool2_pct", "spool3_pct",
            "spool4_pct", "drive1_rad_s", "drive2_rad_s", "drive3_rad_s", "drive4_rad_s",
            "drive_ramp_rad_s2")
    with open(folder / "plan.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(head)
        w.writerows(rows)
    md = ["# Calibration plan", "",
          f"Machine `{plan.machine}`, {plan.duration:.1f} s, commands every "
          f"{plan.period * 1e3:.0f} ms. Level ground, room around the machine, the posture "
          "controller off: the spools and sprockets are driven open loop (`plan.toml` played "
          "by the controller node, or by an operator from the table below). Start with every "
          f"leg at {plan.alpha0_deg[0]:g} deg. Record the bus for the whole plan. A drive "
          "marked `follow`: the tracks follow the legs (each sprocket turned so that its "
          "crawler's contact stays still as the hip swings: the node's follow law), so that "
          "the ground locks no squeeze into the legs; the short forward-and-back rolls "
          "before the rests release what squeeze there is.", "",
          "| segment | start s | end s | identifies |", "|---|---|---|---|"]
    md += [f"| {s.name} | {s.start:.2f} | {s.end:.2f} | {s.identifies} |"
           for s in plan.segments]
    md += ["", "## Commands (held until the next row; a drive ramp: from the first value to "
           "the second at drive_ramp_rad_s2)", "",
           "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    (folder / "plan.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    return [toml, folder / "plan.md", folder / "plan.csv"]


def load_plan(path: str | Path) -> CalibrationPlan:
    """Read a ``plan.toml`` written by :func:`write_plan`; bad input -> InputError."""
    from .._validate import Table

    file = Path(path)
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("no such file", file=file) from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"not a readable plan file: {exc}", file=file) from None
    top = Table(data, file)
    period = top.number("period", PERIOD, positive=True)
    duration = top.number("duration", positive=True)
    alpha = top.table("initial", required=True).vector("alpha_deg", 4)
    cmd = top.table("commands", required=True)
    t = cmd.vector("time", None)
    spool = cmd.matrix("spool_percent", 4, low=-100.0, high=100.0)
    drive = cmd.matrix("drive_rad_s", 4, low=-20.0, high=20.0)
    if spool.shape[0] != t.size or drive.shape[0] != t.size:
        raise cmd.error("time", "expected one spool and drive row per time", t.size)
    follow = cmd.vector("tracks_follow", t.size, np.zeros(t.size), low=0.0, high=1.0)
    ramp = cmd.matrix("drive_ramp_rad_s2", 4, low=-100.0, high=100.0) \
        if "drive_ramp_rad_s2" in cmd.data else np.zeros((t.size, 4))
    if ramp.shape[0] != t.size:
        raise cmd.error("drive_ramp_rad_s2", "expected one row per time", ramp.shape[0])
    n = int(round(duration / period))
    k = np.clip(np.round(t / period).astype(int), 0, n)
    idx = np.searchsorted(k, np.arange(n), side="right") - 1
    drive = drive[idx] + ramp[idx] * period * (np.arange(n) - k[idx])[:, None]
    segs = []
    for j, seg in enumerate(data.get("segment", [])):
        st = Table(seg, file, f"segment[{j}]")
        segs.append(Segment(st.string("name"), st.string("kind"), st.number("start"),
                            st.number("end"), st.string("identifies", ""),
                            tuple(int(x) - 1 for x in st.raw("legs", []))))
    return CalibrationPlan(top.string("machine", "default"), tuple(float(a) for a in alpha),
                           spool[idx], drive, tuple(segs), period, follow[idx] > 0.5)


FOLLOW_GAIN = 30.0
"""The follow law's position gain, 1/s (sprocket angle error to rate)."""
FOLLOW_MAX_RATE = 3.0
"""The follow law's largest sprocket rate, rad/s."""
DRIVE_SLEW = 25.0
"""The drive commands' slew limit of the node playing the plan, rad/s^2 (its
``stop_deceleration``; the node's default, 4, lets the tracks lag the legs by 0.1 s
and the ground lock a squeeze in)."""


class PlanPlayer:
    """A :class:`~quadcrawler.hardware.node.NodeController` playing a plan open loop.

    The node calls it once per cycle with usable feedback; call ``k`` returns the
    plan's command of cycle ``k`` (after the plan: valves closed, drives at rest).

    Where the plan's tracks follow the legs (``plan.follow``), the drive commands are
    the follow law's: each sprocket is turned so that its belt lays down, under the
    crawler, the ground distance its contact moves as the hip swings, so the contact
    does not slide and the ground locks no squeeze into the legs. From the first
    follow cycle of a run (the references ``alpha_0``, ``beta_0``, measured), the
    sprocket's wanted angle is ``beta_0 + (x(alpha) - x(alpha_0)) / r`` with ``x``
    the sprocket's x in the platform frame
    (:func:`~quadcrawler.kinematics.sprocket_positions`) at the measured hip angles
    and ``r`` the sprocket radius (the platform held in x by the crawlers that do not
    move: the coordinated sprocket rates of
    :func:`~quadcrawler.model.coordinated_sprocket_rates` at zero forward speed, to
    first order in the platform's tilt); the rate commanded is the wanted angle's rate
    (from the measured hip rate) plus :data:`FOLLOW_GAIN` times the angle error,
    within :data:`FOLLOW_MAX_RATE`.
    """

    def __init__(self, plan: CalibrationPlan, machine=None) -> None:
        self.plan = plan
        self.k = 0
        self.follow = _follow(plan)
        if self.follow.any() and machine is None:
            raise ValueError("a plan whose tracks follow the legs needs the machine")
        self.machine = machine
        self._ref: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._beta: np.ndarray | None = None
        self._alpha: np.ndarray | None = None

    def _sprocket_x(self, alpha: np.ndarray) -> np.ndarray:
        from ..kinematics import sprocket_positions

        return sprocket_positions(self.machine, alpha)[:, 0]

    def __call__(self, frame, operator):
        from ..hardware.interface import ActuatorCommand

        k = self.k
        self.k += 1
        alpha = np.asarray(frame.alpha, dtype=float)
        raw = np.asarray(frame.beta, dtype=float)
        beta = raw if self._beta is None else self._beta + (
            (raw - self._beta + math.pi) % (2.0 * math.pi) - math.pi)
        alpha_prev = alpha if self._alpha is None else self._alpha
        self._beta, self._alpha = beta, alpha
        if k >= self.plan.n:
            return ActuatorCommand(np.zeros(4), np.zeros(4))
        drive = self.plan.drive[k]
        if self.follow[k]:
            if self._ref is None:
                self._ref = (alpha.copy(), beta.copy(), self._sprocket_x(alpha))
            _a0, b0, x0 = self._ref
            r = np.asarray(self.machine.sprocket_radii, dtype=float)
            x = self._sprocket_x(alpha)
            ff = (x - self._sprocket_x(alpha_prev)) / r / self.plan.period
            want = b0 + (x - x0) / r
            drive = np.clip(ff + FOLLOW_GAIN * (want - beta), -FOLLOW_MAX_RATE,
                            FOLLOW_MAX_RATE)
            if not np.all(np.isfinite(drive)):
                drive = np.zeros(4)
        else:
            self._ref = None
        return ActuatorCommand(self.plan.spool[k], drive)


def plan_scenario(machine_path: str | Path, alpha0_deg, duration: float, name: str = "calibration"):
    """The scenario a plan runs in: the machine on flat ground, legs at ``alpha0_deg``,
    no scenario inputs (the plan's commands come over the bus)."""
    from ..scenario import scenario_from_dict

    data = {"name": name, "machine": str(Path(machine_path).absolute())
            if Path(str(machine_path)).suffix == ".toml" else str(machine_path),
            "duration": float(duration), "dt": 0.01,
            "initial": {"alpha_deg": [float(a) for a in alpha0_deg]},
            "terrain": {"kind": "flat"},
            "inputs": {"time": [0.0, float(duration)],
                       "alpha_rate_deg_s": [[0.0] * 4, [0.0] * 4],
                       "sprocket_rate": [[0.0] * 4, [0.0] * 4]}}
    return scenario_from_dict(data)


@dataclass
class PlanRecording:
    """What :func:`record_plan` did: the log, the truth CSV, the plant and the node."""

    log_path: Path
    truth_path: Path | None
    plant: object
    node: object
    cycles: int


def record_plan(plan: CalibrationPlan, machine_path: str | Path, log_path: str | Path, *,
                engine: str = "kinematic", truth_path: str | Path | None = None,
                seed: int = 0) -> PlanRecording:
    """Play ``plan`` over a virtual bus in lockstep against a simulated machine, logged.

    The machine of ``machine_path`` on ``engine`` behind the ECU emulator, the
    operator station holding the deadman at standstill, the controller node running
    :class:`PlanPlayer`: each 10 ms the operator's frame, the ECU's cycle (commands in,
    the plant stepped, feedback out), then the node's cycle on the feedback -- as
    :func:`~quadcrawler.hardware.sil.run_engine_sil` runs its lockstep clock. Every
    frame is logged to ``log_path`` (``.blf``/``.asc``); ``truth_path`` (optional)
    gets the engine's true pose per cycle as a CSV (``t,x,y,z,roll,pitch,yaw``: the
    ground-speed reference of the drive segment).
    """
    import time

    import can

    from ..hardware.can_bus import CanHardware, open_bus
    from ..hardware.codec import FrameCodec
    from ..hardware.ecu import EcuEmulator
    from ..hardware.engines import EngineHardware
    from ..hardware.loop import paused_gc
    from ..hardware.node import ControllerNode, NodeSettings

    scenario = plan_scenario(machine_path, plan.alpha0_deg, plan.duration + 1.0)
    n = plan.n + 2
    plant = EngineHardware(scenario, engine, seed=seed, trace_cycles=n + 10)
    player = PlanPlayer(plan, scenario.machine)
    channel = f"quadcrawler-calib-{uuid.uuid4().hex[:8]}"
    buses = [open_bus("virtual", channel) for _ in range(4)]
    ecu_bus, op_bus, ctl_bus, log_bus = buses
    log = Path(log_path)
    try:
        logger = can.Logger(str(log))

        def forward(msg) -> None:
            msg.channel = None
            logger(msg)

        notifier = can.Notifier(log_bus, [forward], timeout=0.05)
        try:
            ecu = EcuEmulator(plant, ecu_bus, trace_cycles=n + 10)
            op_codec = FrameCodec()
            node = ControllerNode(player, NodeSettings(stop_deceleration=DRIVE_SLEW))
            hw = CanHardware(ctl_bus)
            op = {"ForwardSpeed": 0.0, "YawRate": 0.0, "Deadman": 1.0}
            with paused_gc():
                for k in range(n):
                    op_bus.send(op_codec.encode("OPERATOR_CMD", op))
                    if not ecu.cycle(k * plan.period):
                        break
                    arrival = hw.wait_feedback(time.monotonic() + plan.period)
                    hw.write(node.cycle(hw.endpoint, arrival is not None))
        finally:
            notifier.stop()
            while (frame := log_bus.recv(timeout=0.05)) is not None:
                forward(frame)
            logger.stop()
    finally:
        for b in buses:
            b.shutdown()
    truth = None
    if truth_path is not None:
        truth = Path(truth_path)
        tr = plant.truth
        data = np.column_stack([tr.t, tr.position_a, tr.rpy])
        np.savetxt(truth, data, delimiter=",", header="t,x,y,z,roll,pitch,yaw", comments="",
                   fmt="%.9g")
    return PlanRecording(log, truth, plant, node, n)
