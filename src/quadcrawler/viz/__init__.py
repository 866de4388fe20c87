"""Figures, 3D scenes and recordings of runs (drawing only; the run folders are ``app/``).

* ``plots.py``: the run plots (twist, pose, inputs, joints); :func:`pyplot`,
  matplotlib's pyplot on the headless Agg backend imported on first use, is
  the core's (:mod:`quadcrawler._pyplot`), re-exported;
* ``plot_worker.py``: those plots drawn in a forked child while the command
  simulates and writes its CSV (``simulate``), in-process where it cannot fork;
* ``scene.py``: the 3D scene of a run from its trajectory columns (legs,
  crawlers on the support plane, contacts, support polygon, margins) and the
  per-track slip, in plain NumPy;
* ``rerun.py``: a run as a Rerun recording (``--rerun``, ``quadcrawler view``;
  rerun-sdk imported on use), ``rerun_read.py``: reading one back;
* ``run_folder.py``: a run's output folder read back and checked.

The Rerun modules are imported from their own names
(``from quadcrawler.viz.rerun import write_recording``), not here.
"""

from .plots import pyplot, write_run_plots

__all__ = ["pyplot", "write_run_plots"]
