"""A call run in a forked child (_forked.py) answers as in-process, and errors come back."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from quadcrawler._forked import ForkedCall

# in a fresh interpreter: the test process may run threads (pytest-xdist), and a call
# forks only from a single-threaded one
_SCRIPT = textwrap.dedent("""
    import json, os
    from quadcrawler._forked import ForkedCall

    def pid_and_sum(a, b):
        return os.getpid(), a + b

    def fails():
        raise ValueError("bad soil")

    def unpicklable():
        return lambda: None

    report = {}
    call = ForkedCall(pid_and_sum, 2, 3)
    report["forked"] = call.forked
    pid, total = call.result()
    report["other_pid"] = pid != os.getpid()
    report["sum"] = total
    for fn in (fails, unpicklable):
        try:
            ForkedCall(fn).result()
        except Exception as exc:
            report[fn.__name__] = [type(exc).__name__, str(exc)[:40]]
    call = ForkedCall(pid_and_sum, 1, 1)
    call.close(kill=True)  # given up: the child is ended, the result refused
    try:
        call.result()
    except RuntimeError:
        report["closed"] = True
    print(json.dumps(report))
""")


def test_a_forked_call_answers_in_another_process_and_its_errors_come_back():
    run = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert report["forked"] and report["other_pid"] and report["sum"] == 5
    assert report["fails"] == ["ValueError", "bad soil"]
    assert report["unpicklable"][0] == "RuntimeError"  # its text instead of the object
    assert report["closed"]


def test_without_a_fork_the_call_runs_here_when_asked(monkeypatch):
    import os

    import quadcrawler._forked as forked

    monkeypatch.setattr(forked, "can_fork", lambda: False)
    call = ForkedCall(lambda a: (os.getpid(), 2 * a), 21)
    assert not call.forked
    assert call.result() == (os.getpid(), 42)
    with pytest.raises(ZeroDivisionError):
        ForkedCall(lambda: 1 / 0).result()
