"""One line on stderr when numba's compiling makes a command wait.

The compiled kernels are cached on disk (``cache=True``), so only the first
run after an install or an update compiles them. That run waits for tens of
seconds; :func:`install` makes it say why, once, when compiling has gone on for
:data:`NOTICE_AFTER_S` (numba's event API: ``numba:compile`` fires on cache
misses only, never on a cache load).
"""

from __future__ import annotations

import sys
import threading
from typing import Any, TextIO

__all__ = ["MESSAGE", "NOTICE_AFTER_S", "CompileNotice", "disable", "install"]

NOTICE_AFTER_S = 2.0
"""Seconds of compiling after which the notice is printed."""

MESSAGE = ("quadcrawler: compiling the numba kernels this command needs (only the first run "
           "after an install or an update; later runs load them from the cache) ...")

_installed = False


class CompileNotice:
    """Counts nested compilations; prints :data:`MESSAGE` once if one lasts ``after_s``.

    Its :meth:`on_start` and :meth:`on_end` take numba's compile events (any
    object); the message is printed by a timer started at the first event, and
    only if compiling is still going on when it fires.
    """

    def __init__(self, after_s: float = NOTICE_AFTER_S, stream: TextIO | None = None) -> None:
        self.after_s = after_s
        self.stream = stream
        self.depth = 0
        self.said = False
        self._timer: threading.Timer | None = None

    def on_start(self, event: Any) -> None:
        self.depth += 1
        if self._timer is None and not self.said:
            self._timer = threading.Timer(self.after_s, self._say)
            self._timer.daemon = True
            self._timer.start()

    def on_end(self, event: Any) -> None:
        self.depth -= 1

    def _say(self) -> None:
        if self.depth > 0 and not self.said:
            self.said = True
            print(MESSAGE, file=self.stream or sys.stderr, flush=True)
        self._timer = None


def install(after_s: float = NOTICE_AFTER_S) -> None:
    """Register a :class:`CompileNotice` with numba's event API (once per process)."""
    global _installed
    if _installed:
        return
    from numba.core import event

    notice = CompileNotice(after_s)

    class _Listener(event.Listener):
        def on_start(self, ev) -> None:
            notice.on_start(ev)

        def on_end(self, ev) -> None:
            notice.on_end(ev)

    event.register("numba:compile", _Listener())
    _installed = True


def disable() -> None:
    """No notice in this process (the install-time build, which says what it does itself)."""
    global _installed
    _installed = True
