"""matplotlib's pyplot on the headless Agg backend, imported on first use.

Any layer that draws a figure (the sweep's summary plot, the application's
report writers, :mod:`quadcrawler.viz`) takes pyplot from here, so that the
backend is chosen in one place and importing a module never loads matplotlib.
"""

from __future__ import annotations

from typing import Any

__all__ = ["pyplot"]


def pyplot() -> Any:
    """matplotlib's pyplot on the headless Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
