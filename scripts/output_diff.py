"""Record the outputs of the shipped commands, and diff two recordings.

Used to hold a refactoring to "outputs unchanged" (issue 24): record once on the
commit before, once after, on the same machine, then compare::

    python scripts/output_diff.py record runs/before      # on the old commit
    python scripts/output_diff.py record runs/after       # on the new one
    python scripts/output_diff.py compare runs/before runs/after

``record`` runs ``simulate`` on every shipped scenario (kinematic engine, and the
MuJoCo plant on two), ``control course`` on both engines, ``sil`` on the kinematic
engine and ``reproduce``, each into its own folder. ``compare`` diffs every
``trajectory.csv`` (every cell) and every ``metrics.json`` (every number, except
those that measure the wall clock: keys naming time per wall second, a wall
time, a step time or a real-time factor). It prints the largest difference per
file and exits 1 if any differs by more than ``--rtol`` (relative, default
1e-9: the same code on the same machine agrees to the last bit, a reordered sum
to round-off).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

SCENARIOS = ("pitch", "roll", "heave", "drive", "slope", "step", "rough", "turn", "course")
RUNS: tuple[tuple[str, list[str]], ...] = (
    *((f"simulate-{s}", ["simulate", s, "--no-plots"]) for s in SCENARIOS),
    ("simulate-pitch-mujoco", ["simulate", "pitch", "--engine", "mujoco", "--no-plots"]),
    ("simulate-turn-mujoco", ["simulate", "turn", "--engine", "mujoco", "--no-plots"]),
    ("control-course-kinematic", ["control", "course", "--engine", "kinematic"]),
    ("control-course-mujoco", ["control", "course", "--engine", "mujoco", "--duration", "10"]),
    ("sil-course-kinematic", ["sil", "course", "--engine", "kinematic", "--bus", "virtual",
                              "--duration", "5"]),
    ("sil-course-mujoco", ["sil", "course", "--engine", "mujoco", "--bus", "virtual",
                           "--duration", "5"]),
    ("reproduce", ["reproduce"]),
)
CLOCK_WORDS = ("wall", "realtime", "real_time", "_us", "time_s", "latency", "per_s",
               "deadline", "elapsed", "sha", "version", "jitter", "seconds", "_ms",
               "cycle_us", "overrun")


def record(out: Path, only: list[str]) -> int:
    out.mkdir(parents=True, exist_ok=True)
    exe = [sys.executable, "-m", "quadcrawler"]
    status = 0
    for name, args in RUNS:
        if only and name not in only:
            continue
        t0 = time.perf_counter()
        r = subprocess.run([*exe, *args, "--out", str(out / name)], capture_output=True,
                           text=True, env=os.environ)
        print(f"{name}: exit {r.returncode} in {time.perf_counter() - t0:.1f} s", flush=True)
        if r.returncode not in (0, 1):
            print(r.stderr[-2000:])
            status = 1
        (out / f"{name}.exit").write_text(str(r.returncode))
    return status


def _numbers(obj, path=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _numbers(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _numbers(v, f"{path}[{i}]")
    else:
        yield path, obj


def _clock(path: str) -> bool:
    p = path.lower()
    return any(w in p for w in CLOCK_WORDS)


def _rel(a: float, b: float) -> float:
    if a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a)
                  and math.isnan(b)):
        return 0.0
    return abs(a - b) / max(abs(a), abs(b), 1e-300)


def _compare_json(a: Path, b: Path, roots: tuple[Path, Path]) -> tuple[float, str]:
    # the recordings' own folders are named in some values: compare the rest
    da = dict(_numbers(json.loads(a.read_text().replace(str(roots[0]), "<root>"))))
    db = dict(_numbers(json.loads(b.read_text().replace(str(roots[1]), "<root>"))))
    worst, where = 0.0, ""
    for k in sorted(set(da) | set(db)):
        if _clock(k):
            continue
        if k not in da or k not in db:
            return math.inf, f"{k} only in one"
        x, y = da[k], db[k]
        if isinstance(x, bool) or isinstance(y, bool) or not isinstance(x, int | float) \
                or not isinstance(y, int | float):
            if x != y:
                return math.inf, f"{k}: {x!r} != {y!r}"
            continue
        r = _rel(float(x), float(y))
        if r > worst:
            worst, where = r, k
    return worst, where


def _compare_csv(a: Path, b: Path) -> tuple[float, str]:
    import numpy as np

    la, lb = a.read_text().splitlines(), b.read_text().splitlines()
    if la[:1] != lb[:1]:
        return math.inf, "header differs"
    if len(la) != len(lb):
        return math.inf, f"{len(la)} against {len(lb)} rows"
    if la == lb:
        return 0.0, ""
    A = np.genfromtxt(a, delimiter=",", skip_header=1)
    B = np.genfromtxt(b, delimiter=",", skip_header=1)
    both_nan = np.isnan(A) & np.isnan(B)
    d = np.where(both_nan, 0.0, np.abs(A - B) / np.maximum(np.maximum(np.abs(A), np.abs(B)),
                                                            1e-9))
    d = np.where(np.isnan(d), np.inf, d)
    i = np.unravel_index(int(np.argmax(d)), d.shape)
    return float(d[i]), f"row {i[0]} column {la[0].split(',')[i[1]]}"


def compare(a: Path, b: Path, rtol: float) -> int:
    bad = 0
    files = sorted(p.relative_to(a) for p in a.rglob("*")
                   if p.suffix in (".csv", ".json", ".exit") and p.is_file())
    for rel in files:
        pa, pb = a / rel, b / rel
        if not pb.exists():
            print(f"{rel}: missing after")
            bad += 1
            continue
        if rel.suffix == ".exit":
            same = pa.read_text() == pb.read_text()
            worst, where = (0.0, "") if same else (math.inf, "exit status")
        elif rel.suffix == ".json":
            worst, where = _compare_json(pa, pb, (a, b))
        else:
            worst, where = _compare_csv(pa, pb)
        flag = "ok" if worst <= rtol else "DIFFERS"
        bad += worst > rtol
        if worst > 0 or flag != "ok":
            print(f"{rel}: {flag}, largest relative difference {worst:.3g} {where}")
    print(f"{len(files)} files compared, {bad} differ by more than {rtol:g}")
    return 1 if bad else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("--only", nargs="*", default=[])
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    c.add_argument("--rtol", type=float, default=1e-9)
    args = ap.parse_args()
    if args.cmd == "record":
        return record(args.out, args.only)
    return compare(args.before, args.after, args.rtol)


if __name__ == "__main__":
    sys.exit(main())
