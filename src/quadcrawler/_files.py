"""Shipped machine and scenario files, TOML reading with clear errors, file primitives.

The primitives any layer may write its files with: :func:`check_creatable`
(whether an output path can be created, probed), :func:`to_jsonable` and
:func:`json_bytes` (strict, indented JSON of arrays and numpy scalars) and
:func:`atomic_write` (bytes written beside the target and renamed onto it).
The application's run-folder output (:mod:`quadcrawler.app.output`) builds on
them.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError

__all__ = ["atomic_write", "check_creatable", "json_bytes", "read_toml", "resolve",
           "shipped_names", "to_jsonable"]

_KINDS = {"machine": "machines", "scenario": "scenarios", "sweep": "sweeps"}


def shipped_names(kind: str) -> tuple[str, ...]:
    """Names of the shipped files of one kind (``"machine"`` or ``"scenario"``)."""
    folder = resources.files("quadcrawler") / "data" / _KINDS[kind]
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml")))


def resolve(name_or_path: str | Path, kind: str, *, relative_to: Path | None = None) -> Path:
    """Turn a shipped name or a path into the path of a TOML file.

    A path (absolute, or relative to ``relative_to`` or to the working
    directory) wins over a shipped name of the same spelling.

    Raises
    ------
    InputError
        If neither a file nor a shipped name matches.
    """
    text = str(name_or_path)
    candidates = [Path(text)]
    if relative_to is not None and not Path(text).is_absolute():
        candidates.insert(0, relative_to / text)
    for path in candidates:
        if path.is_file():
            return path
    if text in shipped_names(kind):
        ref = resources.files("quadcrawler") / "data" / _KINDS[kind] / f"{text}.toml"
        return Path(str(ref))
    known = ", ".join(shipped_names(kind))
    raise InputError(
        f"no such {kind} file, and not a shipped {kind} name (shipped: {known})",
        file=text,
    )


def read_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file, turning every failure into an :class:`InputError`."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror or exc}", file=path) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError("not a UTF-8 text file", file=path) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"malformed TOML: {exc}", file=path) from None
    except RecursionError:
        raise InputError("malformed TOML: nested too deeply", file=path) from None


def check_creatable(path: str | Path) -> Path:
    """Refuse an output path whose nearest existing ancestor cannot take new entries.

    The check creates (and removes) a probe folder there, so it holds for
    every cause (permissions, a read-only or pseudo file system such as
    ``/proc``, running as root, where :func:`os.access` says yes to
    everything). Missing parents are fine: they are created with the output.

    Raises
    ------
    InputError
        Naming ``path``.
    """
    out = Path(path)
    ancestor = out.absolute().parent
    while not ancestor.exists():  # missing parents are created when the output is written
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"cannot create the output: {ancestor} is not a folder", file=str(out))
    try:
        probe = tempfile.mkdtemp(prefix=".quadcrawler-probe-", dir=ancestor)
    except OSError as exc:
        raise InputError(f"cannot create the output: {ancestor} is not writable "
                         f"({exc.strerror or exc})", file=str(out)) from None
    os.rmdir(probe)
    return out


def to_jsonable(value: Any) -> Any:
    """Arrays to lists, numpy scalars to floats, inf/NaN to None (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def json_bytes(data: Any) -> bytes:
    """``data`` as indented, strict JSON (:func:`to_jsonable`), newline-terminated, ASCII."""
    return (json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n").encode()


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file beside it, renamed onto it.

    A reader sees the old file or the new one, never half of one; on any
    error the temporary file is removed and ``path`` is left as it was. The
    folder must exist.
    """
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
