"""A function run in a forked child beside the caller: :class:`ForkedCall`.

``reproduce`` has independent pieces (the soils' bisections and the tip-over
measurement on the plant, the comparison figures) that need nothing from each
other until the report is written; on a machine with two cores they run in a
child while the parent goes on. The child is forked (it inherits the imports,
the loaded numba kernels and the caller's objects: nothing is pickled on the
way in) only from a single-threaded process on a platform with ``fork`` (a fork
of a threaded process may inherit a held lock: the test workers of
pytest-xdist, say); otherwise the function runs in the calling process when its
result is asked for, the same answer either way. The child's result, or its
exception, comes back pickled through a pipe.
"""

from __future__ import annotations

import multiprocessing
import signal
import threading
from collections.abc import Callable
from typing import Any

__all__ = ["JOIN_TIMEOUT_S", "ForkedCall", "can_fork"]

JOIN_TIMEOUT_S = 5.0
"""How long :meth:`ForkedCall.close` waits for a child that has answered to exit, s."""


def can_fork() -> bool:
    """True where a child can be forked safely (``fork`` exists, one thread runs)."""
    return ("fork" in multiprocessing.get_all_start_methods()
            and threading.active_count() == 1)


def _serve(conn: Any, fn: Callable[..., Any], args: tuple[Any, ...]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; it ends us on Ctrl-C
    try:
        reply: tuple[str, Any] = ("ok", fn(*args))
    except BaseException as exc:  # every failure goes back to the parent
        reply = ("error", exc)
    try:
        conn.send(reply)
    except OSError:  # the parent is gone
        return
    except Exception as exc:  # a result or exception that does not pickle: its text
        try:
            conn.send(("error", RuntimeError(f"{type(reply[1]).__name__}: {reply[1]} ({exc})")))
        except OSError:
            return


class ForkedCall:
    """``fn(*args)``, started in a forked child now, or run here by :meth:`result`.

    Parameters
    ----------
    fn : callable
        Its result and exceptions must pickle (they cross a pipe).
    *args
        Passed as they are (the child inherits them).
    """

    def __init__(self, fn: Callable[..., Any], *args: Any) -> None:
        self._fn, self._args = fn, args
        self._proc: Any = None
        self._conn: Any = None
        if can_fork():
            ctx = multiprocessing.get_context("fork")
            recv, send = ctx.Pipe(duplex=False)
            try:
                self._proc = ctx.Process(target=_serve, args=(send, fn, args), daemon=True)
                self._proc.start()
            except OSError:  # no process to spare: run here later
                self._proc = None
                recv.close()
            else:
                self._conn = recv
            send.close()

    @property
    def forked(self) -> bool:
        """Whether a child runs the call."""
        return self._proc is not None

    def result(self) -> Any:
        """The call's return value (raises its exception)."""
        if self._proc is None:
            return self._fn(*self._args)
        try:
            kind, value = self._conn.recv()
        except EOFError:
            raise RuntimeError(f"the child running {getattr(self._fn, '__name__', self._fn)} "
                               f"ended without an answer (exit code "
                               f"{self._proc.exitcode})") from None
        finally:
            self.close()
        if kind == "error":
            raise value
        return value

    def close(self, *, kill: bool = False) -> None:
        """Free the child and the pipe: wait for a child that has answered, or end it
        at once (``kill``: the caller gave up, on an error)."""
        if self._proc is None:
            return
        if not kill:
            self._proc.join(timeout=JOIN_TIMEOUT_S)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join()
        self._conn.close()
        self._proc = None
        self._fn = _gone


def _gone(*_: Any) -> Any:
    raise RuntimeError("ForkedCall: the result was already taken or the call was closed")
