"""A run's figures drawn in a child process, beside the simulation: :class:`PlotWorker`.

Drawing the four run figures costs a warm ``simulate`` about as much as everything
else together (matplotlib's import, its tick and text objects, the PNG encoding),
and it needs only the finished trajectory. So a command that will plot starts the
worker first: a forked child imports matplotlib while the parent imports numba
and simulates, then draws the figures into the output folder while the parent
writes the CSV and the metrics. On two cores the figures then cost about the
drawing alone, after the run.

The child is forked only from a single-threaded process on a platform with
``fork`` (a fork of a threaded process may inherit a held lock); otherwise, and
when the child cannot be started, the figures are drawn in the calling process,
the same files either way. An error in the child (a full disk, say) is raised
again in the parent by :meth:`PlotWorker.result`, so the output folder is never
committed without its figures.
"""

from __future__ import annotations

import importlib
import multiprocessing
import signal
import threading
from pathlib import Path
from typing import Any

from ..trajectory import Trajectory

__all__ = ["PlotWorker"]

JOIN_TIMEOUT_S = 5.0
"""How long :meth:`PlotWorker.close` waits for a child that has replied to exit, s."""


def _serve(conn: Any) -> None:
    """The child: import matplotlib, take one job, draw it, send back the paths or the error."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; it ends us on Ctrl-C
    for name in ("matplotlib.figure", "matplotlib.backends.backend_agg"):
        importlib.import_module(name)  # now, while the parent simulates

    from .plots import write_run_plots

    try:
        traj, folder, name = conn.recv()
    except (EOFError, OSError):  # the parent gave up (bad input, an error, Ctrl-C)
        return
    try:
        reply: tuple[str, Any] = ("ok", write_run_plots(traj, folder, name))
    except BaseException as exc:  # every failure goes back to the parent
        reply = ("error", exc)
    try:
        conn.send(reply)
    except Exception as exc:  # an exception that does not pickle: its text then
        conn.send(("error", RuntimeError(f"{type(reply[1]).__name__}: {reply[1]} ({exc})")))


def _can_fork() -> bool:
    return ("fork" in multiprocessing.get_all_start_methods()
            and threading.active_count() == 1)


class PlotWorker:
    """Draws one run's figures (:func:`~quadcrawler.viz.plots.write_run_plots`) in a child.

    Start it early, :meth:`submit` the trajectory when the run is done, do other
    work, then :meth:`result`; :meth:`close` (or leaving the ``with`` block) ends the
    child in every case. Without a child (see the module's docstring),
    :meth:`submit` draws in this process.
    """

    def __init__(self) -> None:
        self._conn: Any = None
        self._proc: Any = None
        self._done: list[Path] | None = None
        self._replied = False
        if not _can_fork():
            return
        ctx = multiprocessing.get_context("fork")
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(child,), daemon=True, name="quadcrawler-plots")
        try:
            proc.start()
        except OSError:  # no process to spare: draw here
            parent.close()
            child.close()
            return
        child.close()
        self._conn, self._proc = parent, proc

    @property
    def forked(self) -> bool:
        """Whether the figures are drawn in a child process."""
        return self._proc is not None

    def submit(self, traj: Trajectory, folder: str | Path, name: str = "") -> None:
        """Hand over the run's trajectory; the figures go into ``folder``."""
        if self._proc is None:
            from .plots import write_run_plots

            self._done = write_run_plots(traj, folder, name)
            return
        self._conn.send((traj, Path(folder), name))

    def result(self) -> list[Path]:
        """The figures' paths once written; re-raises the child's error."""
        if self._proc is None:
            if self._done is None:
                raise RuntimeError("PlotWorker.result() before submit()")
            return self._done
        try:
            status, value = self._conn.recv()
            self._replied = True
        except EOFError:
            self._proc.join(JOIN_TIMEOUT_S)
            raise RuntimeError(f"the plot process ended without writing the figures "
                               f"(exit code {self._proc.exitcode})") from None
        except Exception as exc:  # its error did not unpickle here
            raise RuntimeError(f"the plot process failed; its error could not be read "
                               f"back ({type(exc).__name__}: {exc})") from exc
        if status == "error":
            raise value
        return value

    def close(self) -> None:
        """End the child: at once unless it has replied (then it is leaving by itself).

        So after an error in the parent no figure is being written into a folder
        that is about to be removed.
        """
        if self._proc is None:
            return
        self._conn.close()
        if self._replied:
            self._proc.join(JOIN_TIMEOUT_S)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join()
        self._proc = None

    def __enter__(self) -> PlotWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
