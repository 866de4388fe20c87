"""Compile the simulator's kernels ahead of time (numba's ``pycc``) into ``quadcrawler._aot``.

``setup.py`` builds it at install (:func:`extension`); ``python -m
quadcrawler._aot_build DIR`` builds one into ``DIR`` (:func:`build`). The
functions are the JIT kernels' own Python functions (:data:`_compiled.EXPORTS`),
compiled once for the one argument-type signature each caller passes
(:func:`signatures`), plus ``source_digest()``, which returns the digest of the
source they were compiled from. The module needs NumPy, not numba, at run time.

Code for the x86-64 (or the machine's) architecture family, not the build
CPU's model: an install can move to another machine of the family.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from ._compiled import EXPORTS, JIT_HOMES, SOURCES, source_digest

__all__ = ["MODULE", "build", "compiler", "extension", "signatures"]

MODULE = "_aot"
"""The extension's name inside the package."""


def signatures() -> dict[str, Any]:
    """numba signatures of :data:`quadcrawler._compiled.EXPORTS`, by name.

    They are the types the package's callers pass: C-contiguous float64 (and
    int64) arrays, writable, except the margins' read-only inputs
    (``_arrays.readonly_view``).
    """
    from numba import types as nt

    f8, i8 = nt.float64, nt.int64

    def arr(ndim: int, dtype: Any = f8, readonly: bool = False) -> Any:
        return nt.Array(dtype, ndim, "C", readonly=readonly)

    a1, a2, a3, ai = arr(1), arr(2), arr(3), arr(1, i8)
    r1, r2 = arr(1, readonly=True), arr(2, readonly=True)
    return {
        "run_steps": nt.void(i8, i8, f8, a1, a2, a1, a1, a2, a1, a2, a2, a1, ai, a1, a1, a1,
                             a2, a3, a2, a2, a2, a2, a2, a1, a2, a2),
        "height_normal": nt.UniTuple(f8, 4)(i8, a1, f8, f8),
        "patch_plane": nt.UniTuple(f8, 4)(i8, a1, f8, f8, f8, f8, f8, f8),
        "batch_height_normal": nt.void(i8, a1, a1, a1, a1, a2),
        "batch_patch_plane": nt.void(i8, a1, a1, a1, a1, a1, a1, a1, a1, a2),
        "margins_kernel": nt.Tuple((f8, f8, f8, i8, i8, i8, i8))(
            r1, r2, r2, r2, r2, r2, r1, r1, f8, f8, i8, a2, ai),
    }


def _digest_function(digest: tuple[int, int, int, int]) -> Any:
    namespace: dict[str, Any] = {}
    exec(f"def source_digest():\n    return {tuple(digest)!r}\n", namespace)
    return namespace["source_digest"]


def compiler(output_dir: str | Path | None = None) -> Any:
    """A ``numba.pycc.CC`` with every export declared (not yet compiled)."""
    from importlib import import_module

    from numba.pycc import CC

    from . import _notice

    _notice.disable()
    cc = CC(MODULE, source_module=__name__)
    if output_dir is not None:
        cc.output_dir = str(output_dir)
    sigs = signatures()
    for name in EXPORTS:
        dispatcher = getattr(import_module(JIT_HOMES[name]), name)
        cc.export(name, sigs[name])(dispatcher.py_func)
    package = Path(__file__).resolve().parent
    cc.export("source_digest", "UniTuple(i8, 4)()")(_digest_function(source_digest(package)))
    return cc


def extension() -> Any:
    """The setuptools ``Extension`` that builds ``quadcrawler._aot`` (for ``setup.py``)."""
    package = Path(__file__).resolve().parent
    return compiler().distutils_extension(depends=[str(package / s) for s in SOURCES])


def build(output_dir: str | Path) -> Path:
    """Compile ``quadcrawler._aot`` into ``output_dir``; returns the file's path."""
    cc = compiler(output_dir)
    cc.compile()
    return Path(output_dir) / cc.output_file


if __name__ == "__main__":  # pragma: no cover (a build tool)
    print(build(sys.argv[1] if len(sys.argv) > 1 else "."))
