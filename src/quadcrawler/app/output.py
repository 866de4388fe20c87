"""Writing a run's outputs so that nothing partial is ever left behind.

Every output path is checked before any work (:func:`check_output_dir`,
:func:`check_output_file`, both probing the place with
:func:`check_creatable`). Everything then goes into a fresh temporary folder
(or file) beside the target; only when all is written is it renamed onto the
target (an existing target is replaced as a whole). On any error the
temporary is removed, and what a killed run left behind is removed by the
next write to the same target (:func:`clean_stale`).

The file primitives beneath (:func:`check_creatable`, :func:`to_jsonable`,
the JSON encoding) are the core's (:mod:`quadcrawler._files`), re-exported here.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .._files import check_creatable, json_bytes, to_jsonable
from ..errors import InputError

__all__ = [
    "atomic_output_dir",
    "atomic_output_file",
    "check_creatable",
    "check_output_dir",
    "check_output_file",
    "check_rerun",
    "clean_stale",
    "inside",
    "to_jsonable",
    "write_json",
]


MARKER = ".quadcrawler-output"
"""File left in every output folder: only such folders (or empty ones) are replaced."""

_WRITE_ERRNOS = frozenset(
    {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
)
"""OSErrors that, raised while writing an output, mean the output path cannot be
written (reported as bad input, exit 2) rather than a bug."""


def check_output_dir(path: str | Path) -> Path:
    """Refuse an output path that cannot become a folder, before any work.

    An existing folder is only replaced when it is empty or was written by
    quadcrawler (it holds the marker file); a folder that holds the working
    directory is never replaced.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", file=str(out))
    if out.is_dir():
        here = Path.cwd().resolve()
        if out.resolve() == here or out.resolve() in here.parents:
            raise InputError("is (or holds) the working folder; choose a new output folder",
                             file=str(out))
        if any(out.iterdir()) and not (out / MARKER).is_file():
            raise InputError(
                "exists, is not empty and was not written by quadcrawler; "
                "remove it or choose another output folder",
                file=str(out),
            )
    return check_creatable(out)


def check_output_file(path: str | Path) -> Path:
    """Refuse an output path that cannot become a regular file, before any work.

    An existing regular file is replaced; a folder, a device or another
    special file is refused, as is a place that cannot be written
    (:func:`check_creatable`).
    """
    out = Path(path)
    if out.is_dir():
        raise InputError("is a folder; give the file to write", file=str(out))
    if out.exists() and not out.is_file():
        raise InputError("exists and is not a regular file", file=str(out))
    if out.name in ("", ".", ".."):
        raise InputError("is not a file name", file=str(out))
    return check_creatable(out)


def _make_parents(folder: Path) -> list[Path]:
    """Create the missing ancestors of ``folder``; return those created, deepest last."""
    missing = []
    parent = folder.parent
    while not parent.exists():
        missing.append(parent)
        parent = parent.parent
    for p in reversed(missing):
        p.mkdir()
    return list(reversed(missing))


def _remove_created(created: list[Path]) -> None:
    for folder in reversed(created):  # deepest first; only if still empty
        try:
            folder.rmdir()
        except OSError:
            break


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this host (unknown counts as alive)."""
    if os.name != "posix" or pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def _stale_prefixes(out: Path) -> tuple[str, str]:
    return f".{out.name}.tmp-", f".{out.name}.old-"


def clean_stale(path: str | Path) -> list[Path]:
    """Remove what a killed or crashed write to ``path`` left beside it.

    A write in progress works in ``.NAME.tmp-PID-*`` (and swaps through
    ``.NAME.old-PID-*``) beside the output. A process cannot clean up when
    it is killed (SIGKILL, a segfault, a power cut), so the next write to
    the same output removes these when their process ``PID`` no longer runs
    on this host. Folders without the process id (older versions) are
    removed when they hold quadcrawler's marker, or nothing.

    Returns
    -------
    list of Path
        What was removed.
    """
    out = Path(path).absolute()
    removed: list[Path] = []
    if not out.parent.is_dir():
        return removed
    prefixes = _stale_prefixes(out)
    for entry in out.parent.iterdir():
        prefix = next((p for p in prefixes if entry.name.startswith(p)), None)
        if prefix is None:
            continue
        tail = entry.name[len(prefix):]
        pid_text = tail.split("-", 1)[0]
        if pid_text.isdigit() and "-" in tail:
            if _alive(int(pid_text)):
                continue
        elif entry.is_dir() and not entry.is_symlink():
            names = {p.name for p in entry.iterdir()}
            if names and MARKER not in names and names != {"previous"}:
                continue  # not one of ours
        else:
            continue  # a file without a process id: not one of ours
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


def _write_error(out: Path, exc: OSError) -> InputError:
    return InputError(f"cannot write the output: {exc.strerror or exc}", file=str(out))


@contextmanager
def atomic_output_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder that becomes ``path`` when the block succeeds.

    Leftovers of an earlier killed run to the same ``path`` are removed first
    (:func:`clean_stale`). An OSError that means the place cannot be written
    (permissions, read-only, disk full) becomes an :class:`InputError` naming
    ``path``; on any error the temporary folder is removed.

    Examples
    --------
    >>> with atomic_output_dir("run1") as tmp:       # doctest: +SKIP
    ...     (tmp / "metrics.json").write_text("{}")
    """
    out = check_output_dir(path).absolute()
    created: list[Path] = []
    try:
        created = _make_parents(out)
        clean_stale(out)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.parent))
    except OSError as exc:
        _remove_created(created)
        raise _write_error(Path(path), exc) from None
    old = None
    try:
        (tmp / MARKER).write_text("written by quadcrawler; this folder is replaced whole\n")
        yield tmp
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-{os.getpid()}-",
                                        dir=out.parent))
            os.rename(out, old / "previous")
        os.rename(tmp, out)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:  # put the previous output back
            if not out.exists() and (old / "previous").exists():
                os.rename(old / "previous", out)
            shutil.rmtree(old, ignore_errors=True)
        _remove_created(created)
        if isinstance(exc, OSError) and exc.errno in _WRITE_ERRNOS:
            raise _write_error(Path(path), exc) from None
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextmanager
def atomic_output_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary file path that becomes ``path`` when the block succeeds.

    The file counterpart of :func:`atomic_output_dir`: checked first
    (:func:`check_output_file`), missing parents created (and removed again
    on failure), written beside the target as ``.NAME.tmp-PID-*`` and renamed
    onto it, so a reader never sees half a file and a failure leaves none.
    """
    out = check_output_file(path).absolute()
    created: list[Path] = []
    try:
        created = _make_parents(out)
        clean_stale(out)
        fd, name = tempfile.mkstemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.parent)
        os.close(fd)
    except OSError as exc:
        _remove_created(created)
        raise _write_error(Path(path), exc) from None
    tmp = Path(name)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; an output is not
        os.replace(tmp, out)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        _remove_created(created)
        if isinstance(exc, OSError) and exc.errno in _WRITE_ERRNOS:
            raise _write_error(Path(path), exc) from None
        raise


def inside(path: str | Path, folder: str | Path) -> bool:
    """Whether ``path`` lies inside ``folder`` (a file written beside a run, or into it)."""
    p, f = Path(path).absolute(), Path(folder).absolute()
    return f == p.parent or f in p.parents


def check_rerun(path: Path | None, out: Path) -> Path | None:
    """Check a ``--rerun`` recording file before any work; rerun-sdk must be installed.

    The file may lie directly in the output folder ``out`` (it is then written
    with the folder's other files, and replaced with them).

    Returns
    -------
    Path or None
        The checked path (None when ``path`` is None).

    Raises
    ------
    InputError
        Naming ``--rerun``: rerun-sdk missing, a file deeper inside ``out``,
        or a path that cannot be written.
    """
    if path is None:
        return None
    from ..viz.rerun import check_recording_path, require_rerun

    require_rerun("--rerun")
    if inside(path, out):
        if path.absolute().parent != out.absolute():
            raise InputError("inside the output folder, the recording must lie directly in it",
                             file="<argument>", key="--rerun", value=str(path))
        return check_recording_path(path, in_output=True)
    return check_recording_path(path)


def write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as indented, strict JSON (:func:`~quadcrawler._files.json_bytes`)."""
    Path(path).write_bytes(json_bytes(data))
