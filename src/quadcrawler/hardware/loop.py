"""The fixed-rate real-time loop: monotonic clock, absolute deadlines, gc paused, misses counted.

:func:`run_fixed_rate` calls ``step(now, k)`` at ``t0 + k * period`` on
``time.monotonic`` (absolute deadlines, so the rate does not drift with
the work), counts a deadline miss whenever a cycle's work ends after the
next cycle's start (the loop then skips to the next future slot, counting
the slots it skipped), and pauses Python's garbage collector for the run
(:func:`paused_gc`). Latency figures are summarised by :func:`latency_summary`.
"""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

__all__ = ["LoopStats", "latency_summary", "paused_gc", "realtime_setup", "run_fixed_rate"]


@contextmanager
def paused_gc() -> Iterator[None]:
    """Collect once, freeze what survives, and keep the garbage collector off inside the block.

    ``gc.freeze()`` moves every object alive after start-up (modules, compiled kernels,
    the node's buffers) into the permanent generation, so a collection (if one is ever
    run inside the block) does not walk them, and their reference counts stay the only
    writes to their pages. The cycle itself allocates nothing that outlives it (the
    tests check it with ``tracemalloc``), so nothing accumulates while the collector is
    off. It is turned back on (and the frozen objects handed back) after the block only
    if it was on before, so nested pauses (one per node of a run) restore what the
    outermost found.
    """
    was_enabled = gc.isenabled()
    if was_enabled:
        gc.collect()
        gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.unfreeze()
            gc.enable()


@dataclass(frozen=True)
class LoopStats:
    """Timing of one fixed-rate run.

    Attributes
    ----------
    cycles : int
        Steps called.
    deadline_misses : int
        Cycles whose work ended after the next cycle's start, plus the slots skipped.
    period : float, s
    elapsed : float, s
        Monotonic time from the first slot to the end.
    max_work : float, s
        Longest single step.
    """

    cycles: int
    deadline_misses: int
    period: float
    elapsed: float
    max_work: float

    @property
    def rate_hz(self) -> float:
        """Cycles per second of elapsed time."""
        return self.cycles / self.elapsed if self.elapsed > 0 else 0.0


def run_fixed_rate(step: Callable[[float, int], bool], period: float, duration: float,
                   stop: threading.Event | None = None) -> LoopStats:
    """Call ``step(now, k)`` every ``period`` seconds for ``duration`` seconds.

    Parameters
    ----------
    step : callable
        ``step(now, k) -> bool`` with ``now`` the monotonic time (s) and ``k``
        the cycle index; returning False ends the loop.
    period, duration : float, s
    stop : threading.Event, optional
        Set from elsewhere to end the loop.
    """
    with paused_gc():
        return _fixed_rate(step, period, int(round(duration / period)), stop)


def _fixed_rate(step: Callable[[float, int], bool], period: float, n_slots: int,
                stop: threading.Event | None) -> LoopStats:
    t0 = time.monotonic()
    k = 0
    cycles = 0
    misses = 0
    max_work = 0.0
    while k < n_slots and not (stop is not None and stop.is_set()):
        slot = t0 + k * period
        now = time.monotonic()
        if slot > now:
            time.sleep(slot - now)
            now = time.monotonic()
        go_on = step(now, k)
        cycles += 1
        end = time.monotonic()
        max_work = max(max_work, end - now)
        k += 1
        next_slot = t0 + k * period
        if end > next_slot:
            misses += 1
            skipped = int((end - next_slot) // period)
            misses += skipped
            k += skipped
        if not go_on:
            break
    return LoopStats(cycles, misses, period, time.monotonic() - t0, max_work)


def latency_summary(latency_s: np.ndarray) -> dict[str, float | None]:
    """Median, p99 and max of latencies (s) in ms; None for an empty array."""
    x = np.asarray(latency_s, dtype=float)
    if x.size == 0:
        return {"latency_median_ms": None, "latency_p99_ms": None, "latency_max_ms": None}
    return {"latency_median_ms": 1e3 * float(np.median(x)),
            "latency_p99_ms": 1e3 * float(np.percentile(x, 99)),
            "latency_max_ms": 1e3 * float(np.max(x))}


def realtime_setup(cpu: int | None = None, priority: int | None = None) -> list[str]:
    """Pin this process to core ``cpu`` and ask for ``SCHED_FIFO`` at ``priority``.

    Where the OS refuses (no such core, no permission, not Linux), the request is
    skipped and one line saying so is returned for the caller to print as a warning;
    the process goes on at its normal scheduling.

    Parameters
    ----------
    cpu : int, optional
        Core index for ``os.sched_setaffinity``.
    priority : int, optional
        ``SCHED_FIFO`` priority (1-99 on Linux) for ``os.sched_setscheduler``.

    Returns
    -------
    list of str
        The warnings (empty when everything asked for was granted).
    """
    import os

    warnings: list[str] = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {int(cpu)})
        except (AttributeError, OSError, ValueError) as exc:
            warnings.append(f"cannot pin the process to CPU {cpu} "
                            f"({getattr(exc, 'strerror', None) or exc}); running unpinned")
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        except (AttributeError, OSError, ValueError) as exc:
            warnings.append(f"cannot set real-time priority SCHED_FIFO {priority} "
                            f"({getattr(exc, 'strerror', None) or exc}); running at normal "
                            "priority")
    return warnings
