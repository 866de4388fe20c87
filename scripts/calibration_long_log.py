"""A ten-minute calibration log for timing ``quadcrawler calibrate fit`` (docs/performance.md).

Usage::

    python scripts/calibration_long_log.py OUT_DIR

The full calibration plan of the default machine played six times in a row over the
virtual bus (lockstep, kinematic engine) against the round trip's true machine (the
default with mass 8800 kg, a 1500 kg payload at (0.4, -0.25) m, valve dead time 0.04 s,
time constant 0.07 s, deadband 0.13, max flow 46 L/min); writes ``OUT_DIR/run.blf``,
``OUT_DIR/truth.csv``, ``OUT_DIR/truth.toml`` and ``OUT_DIR/start.toml`` (the default
machine under the true one's name), then ``quadcrawler calibrate fit OUT_DIR/run.blf
--machine OUT_DIR/start.toml --truth OUT_DIR/truth.csv --out FIT`` is the timed command.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from quadcrawler.calibration.plan import CalibrationPlan, build_plan, record_plan
from quadcrawler.machine import load_machine

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "src" / "quadcrawler" / "data" / "machines" / "default.toml"


def machine_files(out: Path) -> tuple[Path, Path]:
    """The true and the start machine files (text edits of the shipped default)."""
    t = DEFAULT.read_text().replace('name = "default"', 'name = "calib_truth"')
    start = t
    for a, b in (("mass = 8000.0 ", "mass = 8800.0 "),
                 ("mass = 0.0                    # kg\nposition = [0.0, 0.0, 0.5]",
                  "mass = 1500.0\nposition = [0.4, -0.25, 0.5]"),
                 ("valve_time_constant = 0.05 ", "valve_time_constant = 0.07 "),
                 ("valve_dead_time = 0.02 ", "valve_dead_time = 0.04 "),
                 ("spool_deadband = 0.10 ", "spool_deadband = 0.13 "),
                 ("max_flow_lpm = 40.0 ", "max_flow_lpm = 46.0 ")):
        assert a in t, a
        t = t.replace(a, b)
    start = start.replace("mass = 0.0                    # kg", "mass = 1500.0")
    (out / "truth.toml").write_text(t)
    (out / "start.toml").write_text(start)
    return out / "truth.toml", out / "start.toml"


def main() -> int:
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    truth, _ = machine_files(out)
    p = build_plan(load_machine(truth))
    k = 6
    segs = [dataclasses.replace(s, start=s.start + i * p.duration, end=s.end + i * p.duration)
            for i in range(k) for s in p.segments]
    long = CalibrationPlan(p.machine, p.alpha0_deg, np.tile(p.spool, (k, 1)),
                           np.tile(p.drive, (k, 1)), tuple(segs), p.period,
                           None if p.follow is None else np.tile(p.follow, k))
    t0, w0 = time.process_time(), time.time()
    record_plan(long, truth, out / "run.blf", truth_path=out / "truth.csv")
    print(f"plan {long.duration:.1f} s recorded: {time.process_time() - t0:.1f} s CPU, "
          f"{time.time() - w0:.1f} s wall -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
