"""Shipped machine and scenario files, and TOML reading with clear errors."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from .errors import InputError

__all__ = ["read_toml", "resolve", "shipped_names"]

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
