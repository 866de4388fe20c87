"""Which compiled kernels a command runs: the install-time build, or numba's JIT.

``pip install`` compiles the simulator's kernels ahead of time (numba's ``pycc``,
:mod:`quadcrawler._aot_build`) into the extension module ``quadcrawler._aot``.
A command that needs only those (``simulate`` on the kinematic engine, its
metrics, the terrain queries) then never imports numba and compiles nothing,
not even on its first run (docs/performance.md, "Compile paths").

The extension carries the digest of the source files it was built from
(:data:`SOURCES`, :func:`source_digest`). Where it is missing (no compiler at
install, a source tree on ``PYTHONPATH``), out of date (a kernel edited since
the install: ``pip install -e .`` again rebuilds it) or switched off
(``QUADCRAWLER_JIT=1``), the same functions come from numba's JIT and its
on-disk cache, as before; :func:`kernels` says which in ``source`` and
``reason``. The two are held to each other by ``tests/test_compiled.py``.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from importlib import import_module
from pathlib import Path
from typing import Any

__all__ = [
    "ENV_JIT", "EXPORTS", "JIT_HOMES", "SOURCES", "KernelSet", "install_build", "jit_kernels",
    "kernels", "source_digest",
]

ENV_JIT = "QUADCRAWLER_JIT"
"""Environment variable: ``1`` makes every command use numba's JIT, not the install-time build."""

SOURCES = (
    "constants.py",
    "_params.py",
    "_terrain_kernels.py",
    "_kernels.py",
    "_stability_kernels.py",
)
"""Package files the install-time build compiles from (paths inside the package)."""

EXPORTS = (
    "run_steps",
    "height_normal",
    "patch_plane",
    "batch_height_normal",
    "batch_patch_plane",
    "margins_kernel",
)
"""The functions the install-time build exports; each is also a JIT dispatcher (below)."""

JIT_HOMES = {
    "run_steps": "quadcrawler._kernels",
    "height_normal": "quadcrawler._terrain_kernels",
    "patch_plane": "quadcrawler._terrain_kernels",
    "batch_height_normal": "quadcrawler._terrain_kernels",
    "batch_patch_plane": "quadcrawler._terrain_kernels",
    "margins_kernel": "quadcrawler._stability_kernels",
}

_PACKAGE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class KernelSet:
    """The kernels of :data:`EXPORTS`, from one source.

    Attributes
    ----------
    source : str
        ``"aot"`` (the install-time extension) or ``"jit"`` (numba's JIT).
    reason : str
        Why the JIT serves (empty for ``"aot"``).
    """

    source: str
    reason: str
    run_steps: Callable[..., Any]
    height_normal: Callable[..., Any]
    patch_plane: Callable[..., Any]
    batch_height_normal: Callable[..., Any]
    batch_patch_plane: Callable[..., Any]
    margins_kernel: Callable[..., Any]


def source_digest(root: Path | None = None) -> tuple[int, int, int, int]:
    """SHA-256 of :data:`SOURCES` (names and bytes), as four signed 64-bit integers.

    ``root`` is the package folder (default: this one).
    """
    root = _PACKAGE if root is None else Path(root)
    h = hashlib.sha256()
    for rel in SOURCES:
        h.update(rel.encode())
        h.update(b"\0")
        h.update((root / rel).read_bytes())
        h.update(b"\0")
    d = h.digest()
    return tuple(int.from_bytes(d[8 * i:8 * i + 8], "little", signed=True)  # type: ignore[return-value]
                 for i in range(4))


_loaded: KernelSet | None = None


def kernels() -> KernelSet:
    """The kernels every caller of :data:`EXPORTS` uses (chosen once per process)."""
    global _loaded
    if _loaded is None:
        _loaded = _load()
    return _loaded


def _load() -> KernelSet:
    module, reason = _aot_module()
    if module is not None:
        return KernelSet("aot", "", **{name: getattr(module, name) for name in EXPORTS})
    return jit_kernels(reason)


def jit_kernels(reason: str = "asked for") -> KernelSet:
    """The same functions as numba's JIT dispatchers (imports numba)."""
    return KernelSet("jit", reason, **{
        name: getattr(import_module(home), name) for name, home in JIT_HOMES.items()
    })


def install_build() -> tuple[bool, str]:
    """Whether the install-time build is present and current (whatever ``QUADCRAWLER_JIT``
    says), and if not, why."""
    module, reason = _aot_module(respect_env=False)
    return module is not None, reason


def _aot_module(respect_env: bool = True) -> tuple[Any, str]:
    if respect_env and os.environ.get(ENV_JIT, "").strip() not in ("", "0"):
        return None, f"{ENV_JIT} is set"
    try:
        module = import_module("quadcrawler._aot")
    except ImportError as exc:
        return None, f"no install-time build ({exc})"
    try:
        built = tuple(module.source_digest())
    except Exception as exc:  # an extension from another build of the package
        return None, f"the install-time build carries no digest ({exc})"
    if built != source_digest():
        return None, "the install-time build is older than the kernels' source"
    return module, ""
