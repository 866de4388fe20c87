"""The one progress bar of long runs: on stderr, shown only where a run takes a while."""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["progress_bar"]


def progress_bar(label: str, total: int, *, initial: int = 0, unit: str = "step",
                 transient: bool = True) -> Any:
    """A tqdm bar on stderr (tqdm imported on use).

    Parameters
    ----------
    label : str
        Shown before the bar.
    total : int
        Steps (or cases) in all.
    initial : int
        Already done (a resumed sweep).
    unit : str
    transient : bool
        Cleared when closed, and drawn only where stderr is a terminal (a simulation's
        bar: nothing in a log file); False leaves it and draws it anywhere (a sweep's).

    Returns
    -------
    tqdm.tqdm
        ``update(n)``, ``n`` (set it and ``refresh()`` to jump), ``write(text)``, ``close()``.
    """
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit=unit, desc=label, file=sys.stderr,
                dynamic_ncols=True, leave=not transient,
                disable=transient and not sys.stderr.isatty())
