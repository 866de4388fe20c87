"""The sweep's output folder: manifest, per-case records written atomically, resume.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

from .._files import atomic_write, check_creatable, json_bytes
from ..errors import InputError
from .spec import Sweep

__all__ = ["SweepCodeWarning"]

MANIFEST = "sweep.json"
"""Manifest file in a sweep's output folder."""


# --------------------------------------------------------------------------- output folder


def check_sweep_dir(out: str | Path, sweep: Sweep) -> tuple[Path, dict[str, Any] | None]:
    """Refuse an output folder that cannot hold this sweep, before any work.

    Returns the folder and its manifest (None when it is new or empty).

    Raises
    ------
    InputError
        If the path is a file, a non-empty folder without a manifest, or a
        folder holding a different sweep (another hash).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", file=str(out))
    manifest = None
    if out.is_dir():
        here = Path.cwd().resolve()
        if out.resolve() == here or out.resolve() in here.parents:
            raise InputError("is (or holds) the working folder; choose a new output folder",
                             file=str(out))
        mpath = out / MANIFEST
        if mpath.is_file():
            try:
                manifest = json.loads(mpath.read_text())
                old = manifest["sweep_sha256"]
            except (OSError, ValueError, KeyError, TypeError):
                raise InputError("holds a broken sweep manifest; remove the folder or choose "
                                 "another", file=str(mpath)) from None
            if old != sweep.sha256:
                raise InputError(
                    f"holds the results of a different sweep ({manifest.get('sweep_file')!s}, "
                    "or its scenario or machine file changed since); choose another folder",
                    file=str(out), key="sweep_sha256", value=old[:12] if isinstance(old, str)
                    else old,
                )
        elif any(out.iterdir()):
            raise InputError("exists, is not empty and holds no sweep manifest; remove it or "
                             "choose another output folder", file=str(out))
    check_creatable(out / MANIFEST if out.is_dir() else out)  # probed, not os.access
    return out, manifest


def code_sha256() -> str:
    """Hash of the installed quadcrawler sources (``*.py``), recorded in the manifest."""
    digest = hashlib.sha256()
    package = Path(__file__).parent
    for path in sorted(package.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


class SweepCodeWarning(UserWarning):
    """A sweep resumed with other quadcrawler sources than the ones that began it."""


def write_manifest(out: Path, sweep: Sweep, previous: dict[str, Any] | None) -> None:
    code = code_sha256()
    if previous is not None and previous.get("code_sha256") not in (None, code):
        warnings.warn(
            f"{out}: resuming a sweep begun with other quadcrawler sources (code hash "
            f"{str(previous.get('code_sha256'))[:12]}, now {code[:12]}): cases run now may "
            "differ from the finished ones; use a new folder for a clean table",
            SweepCodeWarning, stacklevel=3,
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "cases").mkdir(exist_ok=True)
    manifest = {
        "sweep": sweep.name,
        "sweep_file": sweep.file,
        "sweep_sha256": sweep.sha256,
        "scenario_file": sweep.base.scenario_file,
        "machine_file": sweep.base.machine_file,
        "engine": sweep.base.engine,
        "parameters": list(sweep.parameters),
        "code_sha256": code if previous is None or not previous.get("code_sha256")
        else previous["code_sha256"],
        "n_cases": len(sweep.cases),
        "case_ids": [c.case_id for c in sweep.cases],
    }
    atomic_write(out / MANIFEST, json_bytes(manifest))


def write_case_record(out: Path, record: dict[str, Any]) -> None:
    """Write one finished case atomically: a temporary folder renamed to cases/<id>."""
    cases = out / "cases"
    final = cases / record["case_id"]
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{record['case_id']}-", dir=cases))
    try:
        case = {k: record[k] for k in ("case_id", "params", "status", "error", "row")}
        if record.get("traceback"):
            (tmp / "error.txt").write_text(record["traceback"])
        if record["metrics"] is not None:
            (tmp / "metrics.json").write_bytes(json_bytes(record["metrics"]))
        (tmp / "timing.json").write_bytes(json_bytes(record["timing"]))
        if record.get("trajectory_csv"):
            (tmp / "trajectory.csv").write_text(record["trajectory_csv"])
        (tmp / "case.json").write_bytes(json_bytes(case))
        if final.exists():  # a failed case being retried
            old = Path(tempfile.mkdtemp(prefix=f".old-{record['case_id']}-", dir=cases))
            os.rename(final, old / "previous")
            os.rename(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def read_case(out: Path, cid: str) -> dict[str, Any] | None:
    """A finished case's record, or None when it is missing or unreadable (to be rerun)."""
    path = out / "cases" / cid / "case.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("case_id") != cid or "row" not in data:
        return None
    return data
