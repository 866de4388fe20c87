"""Running a sweep on a Dask distributed client (local cluster or a scheduler address).
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._progress import progress_bar
from ..errors import InputError
from .case import error_text, run_case
from .spec import FAULT_COLUMNS, METRIC_COLUMNS, Case, Sweep
from .store import check_sweep_dir, read_case, write_case_record, write_manifest
from .tables import write_tables

__all__ = ["SweepRun", "check_workers", "run_sweep"]


# --------------------------------------------------------------------------- running


@dataclass(frozen=True)
class SweepRun:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    complete : bool
        Every case is done and the tables are written.
    n_cases, n_skipped, n_run, n_failed : int
        Cases in the sweep; already finished before (skipped); run now;
        failed (over the whole sweep).
    summary : dict or None
        ``summary.json`` when complete.
    elapsed_s : float
        Wall time of the run phase (cluster start excluded), s.
    """

    complete: bool
    n_cases: int
    n_skipped: int
    n_run: int
    n_failed: int
    summary: dict[str, Any] | None
    elapsed_s: float


def local_client(n_workers: int | None = None):
    """A Dask client on a new local cluster: single-threaded worker processes, on loopback.

    Parameters
    ----------
    n_workers : int, optional
        Default one per core.
    """
    import logging

    from distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=n_workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
        host="127.0.0.1", dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR,
    )
    return Client(cluster)


def connect(address: str, timeout_s: float = 10.0):
    """A Dask client on an existing cluster, by its scheduler address.

    Raises
    ------
    InputError
        If the address is malformed or the scheduler does not answer.
    """
    from distributed import Client

    if not address or any(c.isspace() for c in address):
        raise InputError("malformed scheduler address", file="<argument>", key="--scheduler",
                         value=address)
    try:
        return Client(address, timeout=timeout_s)
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"cannot connect to the scheduler: {' '.join(str(exc).split())[:120]}",
                         file="<argument>", key="--scheduler", value=address) from None


def run_sweep(
    sweep: Sweep,
    out: str | Path,
    *,
    client: Any = None,
    n_workers: int | None = None,
    retry_failed: bool = False,
    progress: bool = False,
    stop_after: int | None = None,
) -> SweepRun:
    """Run a validated sweep into ``out``, resuming what an earlier run left.

    Parameters
    ----------
    sweep : Sweep
        From :func:`~quadcrawler.sweep.spec.load_sweep`.
    out : str or Path
        Output folder (created; an existing one must hold this sweep's
        manifest, or be empty).
    client : distributed.Client, optional
        Where to run. Default: a new local cluster (:func:`local_client`),
        closed at the end.
    n_workers : int, optional
        Workers of the local cluster (default one per core).
    retry_failed : bool
        Run again the cases recorded as failed.
    progress : bool
        Show a progress bar on stderr.
    stop_after : int, optional
        Stop after writing this many cases, without the tables, as a killed
        run would (for tests).

    Returns
    -------
    SweepRun
    """
    out, previous = check_sweep_dir(out, sweep)
    done: dict[str, dict[str, Any]] = {}
    if (out / "cases").is_dir():
        for stale in (out / "cases").glob(".tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)
        for stale in (out / "cases").glob(".old-*"):
            shutil.rmtree(stale, ignore_errors=True)
        for case in sweep.cases:
            rec = read_case(out, case.case_id)
            if rec is not None and (rec["status"] == "ok" or not retry_failed):
                done[case.case_id] = rec
    todo = [c for c in sweep.cases if c.case_id not in done]
    own = client is None and bool(todo)
    if own:
        client = local_client(n_workers)
    write_manifest(out, sweep, previous)
    n_run = 0
    start = time.perf_counter()
    try:
        if todo:
            n_run = _run_cases(client, sweep, todo, out, done, progress, stop_after)
    finally:
        if own:
            cluster = client.cluster
            client.close()
            cluster.close()
    elapsed = time.perf_counter() - start
    complete = len(done) == len(sweep.cases)
    summary = write_tables(out, sweep, done) if complete else None
    n_failed = sum(1 for r in done.values() if r["status"] != "ok")
    return SweepRun(complete, len(sweep.cases), len(sweep.cases) - len(todo), n_run, n_failed,
                    summary, elapsed)


def _run_cases(client, sweep: Sweep, todo: list[Case], out: Path,
               done: dict[str, dict[str, Any]], progress: bool, stop_after: int | None) -> int:
    from distributed import as_completed

    base = client.scatter(sweep.base, broadcast=True, hash=False)
    futures = {
        client.submit(run_case, base, case, key=f"quadcrawler-case-{case.case_id}-"
                      f"{sweep.sha256[:8]}", pure=False, retries=0): case
        for case in todo
    }
    bar = None
    if progress:
        bar = progress_bar(f"sweep {sweep.name}", len(sweep.cases),
                           initial=len(sweep.cases) - len(todo), unit="case", transient=False)
    n = 0
    try:
        for future in as_completed(futures):
            case = futures[future]
            if future.status == "finished":
                record = future.result()
            else:  # the worker died or the task was lost: record it like a failing case
                exc = future.exception()
                record = {"case_id": case.case_id, "params": case.params, "status": "failed",
                          "error": error_text(exc), "metrics": None, "timing": {},
                          "row": dict.fromkeys(c for c, _ in METRIC_COLUMNS + FAULT_COLUMNS)}
            future.release()
            write_case_record(out, record)
            done[case.case_id] = {k: record[k] for k in ("case_id", "params", "status",
                                                         "error", "row")}
            n += 1
            if bar is not None:
                bar.update(1)
                if record["status"] != "ok":
                    bar.write(f"case {case.case_id} failed: {record['error']}")
            if stop_after is not None and n >= stop_after:
                for f in futures:
                    f.cancel()
                break
    finally:
        if bar is not None:
            bar.close()
    return n


# --------------------------------------------------------------------------- command


def check_workers(workers: int | None, scheduler: str | None) -> None:
    """Check the ``--workers`` and ``--scheduler`` choice before any cluster starts.

    Raises
    ------
    InputError
        ``workers`` outside 1..4096, or given with a scheduler address.
    """
    if workers is not None and not 1 <= workers <= 4096:
        raise InputError("must be from 1 to 4096", file="<argument>", key="--workers",
                         value=workers)
    if scheduler is not None and workers is not None:
        raise InputError("--workers is for the local cluster; not with --scheduler",
                         file="<argument>", key="--workers", value=workers)
