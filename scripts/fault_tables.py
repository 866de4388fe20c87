"""Markdown tables of fault campaigns, from their output folders (the tables of docs/control.md).

``python scripts/fault_tables.py DIR [DIR ...]``, each DIR the ``--out`` of a
``quadcrawler sweep faults...`` run: per case (in ``results.csv`` order) whether
the machine stayed upright, whether the fault was detected and how late, every
fault event (kind/leg @ time, from the case's ``metrics.json``), false alarms,
secondary detections and the largest |roll| / |pitch| of the run. Nothing is typed
in: every cell is read from the run's files.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path


def _yes(v: str) -> str:
    return "yes" if v.strip().lower() == "true" else "no"


def table(out: Path) -> str:
    """One campaign's table (markdown)."""
    rows = list(csv.DictReader((out / "results.csv").open()))
    lines = [
        "| case | upright | detected (delay) | fault events (kind/leg @ s) | false alarms "
        "| secondary | max roll / pitch |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        metrics = json.loads((out / "cases" / r["case_id"] / "metrics.json").read_text())
        events = ", ".join(f"{e['kind']}/{e['leg']} @{e['t_s']:.2f}"
                           for e in metrics.get("fault_events", [])) or "-"
        if r["fault"] == "none":
            det = "-"
        elif _yes(r["detected"]) == "yes":
            det = f"yes ({float(r['detection_delay_s']):.2f} s)"
        else:
            det = "**no**"
        lines.append(
            f"| {r['fault']} | {_yes(r['upright'])} | {det} | {events} | {r['false_alarms']} "
            f"| {r['secondary_detections']} | {float(r['max_abs_roll_deg']):.2f} / "
            f"{float(r['max_abs_pitch_deg']):.2f} deg |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    for d in argv:
        out = Path(d)
        print(f"`{out.name}`:\n\n{table(out)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
