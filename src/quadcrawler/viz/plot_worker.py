"""A run's figures drawn in child processes, beside the simulation: :class:`PlotWorker`.

Drawing the four run figures costs a warm ``simulate`` about as much as everything
else together (matplotlib's import, its tick and text objects, the PNG encoding),
and it needs only the finished trajectory. So a command that will plot starts the
worker first: a forked child imports matplotlib while the parent loads the run
and simulates, then draws the figures into the output folder while the parent
writes the CSV and the metrics. Where the process may use two cores or more, the
figures are split in two (:data:`FIGURE_GROUPS`): the child imports matplotlib once,
then forks a drawer for the second half, which shares the imported modules, and
draws the first half itself. The job goes to the children from a thread, so this
process writes its CSV while they still import (a pipe holds 64 kB, and a
trajectory is megabytes). Traced (a warm ``simulate pitch``, the machine idle): the
parent is done at 0.26 s, matplotlib imported at 0.41 s, the figures drawn at
0.74-0.76 s; with two children that each imported matplotlib and a job sent in line,
1.0 s, and with one child 1.1-1.3 s.

The children are forked only from a single-threaded process on a platform with
``fork`` (a fork of a threaded process may inherit a held lock); otherwise, and
when a child cannot be started, the figures are drawn in the calling process,
the same files either way. An error in a child (a full disk, say) is raised
again in the parent by :meth:`PlotWorker.result`, so the output folder is never
committed without its figures.
"""

from __future__ import annotations

import importlib
import multiprocessing
import os
import pickle
import signal
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..trajectory import Trajectory
from .plots import RUN_FIGURES

__all__ = ["FIGURE_GROUPS", "PlotWorker", "default_groups"]

FIGURE_GROUPS = (("twist", "joints"), ("pose", "inputs"))
"""A split of the figures in two with about equal drawing times (six and three axes
against six and two); ``PlotWorker(groups=FIGURE_GROUPS)``."""



def default_groups() -> tuple[tuple[str, ...], ...]:
    """:data:`FIGURE_GROUPS` (two drawers) where this process may run on two or more
    cores, else one drawing every figure."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return FIGURE_GROUPS if cores >= 2 else (tuple(RUN_FIGURES),)


JOIN_TIMEOUT_S = 5.0
"""How long :meth:`PlotWorker.close` waits for a child that has replied to exit, s."""


def _serve(conns: tuple[Any, ...], groups: tuple[tuple[str, ...], ...]) -> None:
    """The child: import matplotlib once, fork a drawer per further group, draw the first.

    The drawers share the imported modules (copy on write), so matplotlib is imported
    once whatever the split. Each drawer answers on its own connection. This child
    outlives its drawers: it reaps them before it ends, and ends them when the parent
    ends it (SIGTERM), so once the parent has joined it no figure is being written.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; it ends us on Ctrl-C
    for name in ("matplotlib.figure", "matplotlib.backends.backend_agg"):
        importlib.import_module(name)  # now, while the parent simulates

    from . import plots

    drawers: list[int] = []

    def end_drawers(signum: int, frame: Any) -> None:
        for pid in drawers:
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
        os._exit(128 + signum)

    signal.signal(signal.SIGTERM, end_drawers)
    mine = list(range(len(conns)))
    if threading.active_count() == 1:  # a fork of a threaded process may inherit a held lock
        for k in range(1, len(conns)):
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
            try:
                pid = os.fork()
                if pid == 0:  # a drawer
                    status = 1
                    try:
                        signal.signal(signal.SIGTERM, signal.SIG_DFL)
                        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
                        for j, other in enumerate(conns):
                            if j != k:
                                other.close()
                        _draw(conns[k], groups[k], plots)
                        status = 0
                    finally:
                        os._exit(status)
                drawers.append(pid)
            finally:
                signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
            conns[k].close()
            mine.remove(k)
    try:
        for k in mine:  # the first group, or every group where no drawer could be forked
            _draw(conns[k], groups[k], plots)
    finally:
        for pid in drawers:
            try:
                os.waitpid(pid, 0)
            except ChildProcessError:
                pass


def _draw(conn: Any, figures: tuple[str, ...], plots: Any) -> None:
    """Take one job from ``conn``, draw ``figures``, send back their paths or the error."""
    try:
        traj, folder, name = pickle.loads(conn.recv_bytes())
    except (EOFError, OSError):  # the parent gave up (bad input, an error, Ctrl-C)
        return
    try:
        reply: tuple[str, Any] = ("ok", plots.write_run_plots(traj, folder, name, figures))
    except BaseException as exc:  # every failure goes back to the parent
        reply = ("error", exc)
    try:
        conn.send(reply)
    except OSError:  # the parent is gone: nobody to tell
        return
    except Exception as exc:  # an exception that does not pickle: its text then
        try:
            conn.send(("error", RuntimeError(f"{type(reply[1]).__name__}: {reply[1]} ({exc})")))
        except OSError:
            return


def _can_fork() -> bool:
    return ("fork" in multiprocessing.get_all_start_methods()
            and threading.active_count() == 1)


class PlotWorker:
    """Draws one run's figures (:func:`~quadcrawler.viz.plots.write_run_plots`) in children.

    Start it early, :meth:`submit` the trajectory when the run is done, do other
    work, then :meth:`result`; :meth:`close` (or leaving the ``with`` block) ends the
    children in every case. Without children (see the module's docstring),
    :meth:`submit` draws in this process.

    Parameters
    ----------
    groups : sequence of sequences of str, optional
        The figures of each child; default :func:`default_groups` (two children on
        two or more cores).
    """

    def __init__(self, groups: Sequence[Sequence[str]] | None = None) -> None:
        if groups is None:
            groups = default_groups()
        self._conns: list[Any] = []  # one per group of figures, all served by _proc
        self._proc: Any = None
        self._done: list[Path] | None = None
        self._replied = False
        self._sender: threading.Thread | None = None
        if not _can_fork():
            return
        ctx = multiprocessing.get_context("fork")
        pipes = [ctx.Pipe() for _ in groups]
        proc = ctx.Process(target=_serve, daemon=True, name="quadcrawler-plots",
                           args=(tuple(c for _, c in pipes), tuple(tuple(g) for g in groups)))
        try:
            proc.start()
        except OSError:  # no process to spare: draw here
            for parent, child in pipes:
                parent.close()
                child.close()
            return
        for parent, child in pipes:
            child.close()
            self._conns.append(parent)
        self._proc = proc

    @property
    def forked(self) -> bool:
        """Whether the figures are drawn in child processes."""
        return bool(self._conns)

    def submit(self, traj: Trajectory, folder: str | Path, name: str = "") -> None:
        """Hand over the run's trajectory; the figures go into ``folder``."""
        if not self._conns:
            from . import plots

            self._done = plots.write_run_plots(traj, folder, name)
            return
        job = pickle.dumps((traj, Path(folder), name), protocol=pickle.HIGHEST_PROTOCOL)
        conns = list(self._conns)

        def send() -> None:  # a pipe holds 64 kB: each write waits for its child to read
            for conn in conns:
                try:
                    conn.send_bytes(job)
                except OSError:  # that child is gone or closed: result() says so
                    pass

        # so this process writes its CSV while the children still import matplotlib
        self._sender = threading.Thread(target=send, name="quadcrawler-plot-job", daemon=True)
        self._sender.start()

    def result(self) -> list[Path]:
        """The figures' paths once all are written (in ``RUN_FIGURES`` order).

        Raises the first child's error, if any.
        """
        if not self._conns:
            if self._done is None:
                raise RuntimeError("PlotWorker.result() before submit()")
            return self._done
        if self._sender is not None:
            self._sender.join()
        paths: list[Path] = []
        error: BaseException | None = None
        proc = self._proc
        for conn in self._conns:
            try:
                status, value = conn.recv()
            except EOFError:
                proc.join(JOIN_TIMEOUT_S)
                status, value = "error", RuntimeError(
                    f"a plot process ended without writing its figures "
                    f"(exit code {proc.exitcode})")
            except Exception as exc:  # its error did not unpickle here
                status, value = "error", RuntimeError(
                    f"a plot process failed; its error could not be read back "
                    f"({type(exc).__name__}: {exc})")
            if status == "error":
                error = error or value
            else:
                paths.extend(value)
        self._replied = True
        if error is not None:
            raise error
        return sorted(paths, key=lambda p: RUN_FIGURES.index(p.stem))

    def close(self) -> None:
        """End the children: at once unless they have replied (then they are leaving).

        So after an error in the parent no figure is being written into a folder
        that is about to be removed.
        """
        proc = self._proc
        if proc is not None:
            if self._replied:
                proc.join(JOIN_TIMEOUT_S)
            if proc.is_alive():
                proc.terminate()  # it ends its drawers first (_serve)
                proc.join()
        for conn in self._conns:  # their readers are gone: a pending write fails
            conn.close()
        if self._sender is not None:
            self._sender.join(JOIN_TIMEOUT_S)
            self._sender = None
        self._conns = []
        self._proc = None

    def __enter__(self) -> PlotWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
