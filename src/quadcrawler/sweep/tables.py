"""The sweep's tables: ``results.parquet``/``.csv``, ``timing.csv``, summary JSON and plot.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from .._files import atomic_write, json_bytes
from .spec import FAULT_COLUMNS, METRIC_COLUMNS, PARAMETERS, Sweep

# --------------------------------------------------------------------------- tables


def _is_campaign(sweep: Sweep) -> bool:
    return "fault" in sweep.parameters


def _columns(sweep: Sweep) -> list[tuple[str, str]]:
    params = [(p, PARAMETERS[p].kind) for p in sweep.parameters]
    extra = FAULT_COLUMNS if _is_campaign(sweep) else ()
    return [("case_id", "str"), ("status", "str"), ("error", "str"), *params,
            *METRIC_COLUMNS, *extra]


def _rows(sweep: Sweep, records: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for case in sweep.cases:
        rec = records[case.case_id]
        row = {"case_id": case.case_id, "status": rec["status"], "error": rec["error"]}
        row.update({p: case.params.get(p) for p in sweep.parameters})
        row.update({n: rec["row"].get(n) for n, _ in METRIC_COLUMNS})
        if _is_campaign(sweep):
            row.update({n: rec["row"].get(n) for n, _ in FAULT_COLUMNS})
        rows.append(row)
    return rows


def _csv_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def _csv_bytes(columns: list[str], rows: list[dict[str, Any]]) -> bytes:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([_csv_cell(row.get(c)) for c in columns])
    return buf.getvalue().encode()


def _parquet_bytes(columns: list[tuple[str, str]], rows: list[dict[str, Any]]) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {"str": pa.string(), "float": pa.float64(), "int": pa.int64(), "bool": pa.bool_()}
    arrays = {}
    for name, kind in columns:
        values = [r.get(name) for r in rows]
        if kind == "float":
            values = [None if v is None or not math.isfinite(v) else float(v) for v in values]
        arrays[name] = pa.array(values, type=types[kind])
    table = pa.table(arrays)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    return sink.getvalue().to_pybytes()


def _summary(sweep: Sweep, rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r["status"] == "ok"]
    rolled = [r for r in ok if r["rolled_over"]]
    roll = [r["max_abs_roll_deg"] for r in ok]
    margin = [r["min_static_margin_m"] for r in ok]
    return {
        "sweep": sweep.name,
        "description": sweep.description,
        "sweep_sha256": sweep.sha256,
        "engine": sweep.base.engine,
        "parameters": list(sweep.parameters),
        "n_cases": len(rows),
        "n_ok": len(ok),
        "n_failed": len(rows) - len(ok),
        "failed_cases": [r["case_id"] for r in rows if r["status"] != "ok"],
        "n_rolled_over": len(rolled),
        "rollover_rate": len(rolled) / len(ok) if ok else None,
        "rolled_over_cases": [r["case_id"] for r in rolled],
        "max_abs_roll_deg": max(roll) if roll else None,
        "min_static_margin_m": min(margin) if margin else None,
        **_fault_summary(sweep, rows),
    }


def _fault_summary(sweep: Sweep, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """``faults_tried`` (fault cases run), ``faults_survived`` (upright: contact-aware
    margin > 0 and attitude bounded), ``faults_detected``; null without a campaign."""
    if not _is_campaign(sweep):
        return {"faults_tried": None, "faults_survived": None, "faults_detected": None,
                "faults_note": "not a fault campaign (vary 'fault'; docs/sweeps.md)"}
    ok = [r for r in rows if r["status"] == "ok"]
    faulty = [r for r in ok if r["fault"] != "none"]
    base = [r for r in ok if r["fault"] == "none"]
    return {
        "faults_tried": len(faulty),
        "faults_survived": sum(1 for r in faulty if r["upright"]),
        "faults_detected": sum(1 for r in faulty if r["detected"]),
        "baseline_cases": len(base),
        "baseline_upright": sum(1 for r in base if r["upright"]),
        "baseline_false_alarms": sum(int(r["false_alarms"] or 0) for r in base),
        "fault_cases": [
            {"case_id": r["case_id"], "fault": r["fault"], "kind": r["fault_kind"],
             "upright": r["upright"], "margin_above_zero": r["margin_above_zero"],
             "detected": r["detected"], "detection_delay_s": r["detection_delay_s"],
             "min_static_margin_m": r["min_static_margin_m"]}
            for r in ok
        ],
    }


def _plot_summary(sweep: Sweep, rows: list[dict[str, Any]], path: Path) -> None:
    """Max roll over the first two numeric parameters (mean over the others), rollover rate."""
    from .._pyplot import pyplot

    plt = pyplot()
    numeric = [p for p in sweep.parameters if PARAMETERS[p].kind != "str"]
    prefer = [p for p in ("link_length", "track_width", "outrigger") if p in numeric]
    axes_params = (prefer + [p for p in numeric if p not in prefer])[:2]
    ok = [r for r in rows if r["status"] == "ok"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    if axes_params and ok:
        px = axes_params[0]
        py = axes_params[1] if len(axes_params) > 1 else None
        groups: dict[tuple, list[dict[str, Any]]] = {}
        for r in ok:
            groups.setdefault((r[px], r[py] if py else 0.0), []).append(r)
        keys = sorted(groups)
        xs = np.array([k[0] for k in keys], dtype=float)
        ys = np.array([k[1] for k in keys], dtype=float)
        roll = np.array([np.mean([r["max_abs_roll_deg"] for r in groups[k]]) for k in keys])
        rate = np.array([np.mean([bool(r["rolled_over"]) for r in groups[k]]) for k in keys])
        sc = ax1.scatter(xs, ys, c=roll, s=160, cmap="viridis", marker="s")
        fig.colorbar(sc, ax=ax1, label="max |roll|, deg (mean over other parameters)")
        for x, y, r in zip(xs, ys, rate, strict=True):
            if r > 0:
                ax1.annotate(f"{100 * r:.0f}%", (x, y), ha="center", va="center", fontsize=7,
                             color="red")
        ax1.set_xlabel(px)
        ax1.set_ylabel(py or "")
        ax1.set_title("max |roll| (red: rollover rate)")
        by_x: dict[float, list[bool]] = {}
        for r in ok:
            by_x.setdefault(r[px], []).append(bool(r["rolled_over"]))
        bx = sorted(by_x)
        ax2.plot(bx, [100 * np.mean(by_x[x]) for x in bx], "o-")
        ax2.set_xlabel(px)
        ax2.set_ylabel("rollover rate, % (min static margin <= 0)")
        ax2.set_ylim(-5, 105)
        ax2.set_title(f"{len(ok)} cases ok, {len(rows) - len(ok)} failed")
    else:
        ax1.text(0.5, 0.5, "no numeric parameter or no finished case", ha="center")
    fig.suptitle(f"sweep {sweep.name}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_tables(out: Path, sweep: Sweep, records: dict[str, dict[str, Any]]) -> dict:
    columns = _columns(sweep)
    rows = _rows(sweep, records)
    names = [c for c, _ in columns]
    atomic_write(out / "results.parquet", _parquet_bytes(columns, rows))
    atomic_write(out / "results.csv", _csv_bytes(names, rows))
    timing_rows = []
    for case in sweep.cases:
        try:
            t = json.loads((out / "cases" / case.case_id / "timing.json").read_text())
        except (OSError, ValueError):
            t = {}
        timing_rows.append({"case_id": case.case_id, **{k: t.get(k) for k in (
            "wall_time_s", "realtime_factor", "case_time_s")}})
    atomic_write(out / "timing.csv", _csv_bytes(
        ["case_id", "wall_time_s", "realtime_factor", "case_time_s"], timing_rows))
    summary = _summary(sweep, rows)
    atomic_write(out / "summary.json", json_bytes(summary))
    tmp = out / ".summary.tmp.png"
    _plot_summary(sweep, rows, tmp)
    os.replace(tmp, out / "summary.png")
    return summary
