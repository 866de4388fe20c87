"""Read-only float arrays: the one helper for frozen records and compiled kernels' inputs."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["frozen", "readonly_view"]


def frozen(a: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A read-only float copy of ``a`` (reshaped to ``shape`` when given).

    For the fields of frozen records (machine, state, commands): a copy, so that
    nothing the caller still holds can change the record.
    """
    out = np.array(a, dtype=float)
    if shape is not None:
        out = out.reshape(shape)
    out.setflags(write=False)
    return out


def readonly_view(a: Any) -> np.ndarray:
    """``a`` as a read-only C-contiguous float array (a view when it is one already).

    For a compiled kernel's inputs: numba compiles one specialization per argument
    type, and a read-only array is another type than a writable one, so passing
    every input read-only keeps a kernel at one specialization (one compile on a
    cold cache, one cached object to load), whoever calls.
    """
    a = np.ascontiguousarray(a, dtype=float)
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a
