"""``quadcrawler simulate``: a scenario run by one engine, written as a run folder.

:func:`run_simulate` checks the output folder (and a ``--rerun`` file) before
any work, runs the scenario on the kinematic simulator or the MuJoCo plant,
and writes ``trajectory.csv``, ``metrics.json``, the run figures (drawn by a
:class:`~quadcrawler.viz.plot_worker.PlotWorker` while the CSV is written),
an optional video and Rerun recording, all atomically. The command line
(:mod:`quadcrawler.app.cli`) and the benchmarks (:mod:`quadcrawler.app.bench`)
both call it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..engines.factory import RENDERING_ENGINES, simulate_engine
from ..errors import InputError
from .output import atomic_output_dir, check_output_dir, check_rerun, inside, write_json

if TYPE_CHECKING:  # annotations only
    from ..engines.result import SimulationResult
    from ..scenario import Scenario
    from ..viz.rerun import RecordingSummary

__all__ = ["SimulateRun", "run_simulate"]


@dataclass(frozen=True)
class SimulateRun:
    """What :func:`run_simulate` ran and wrote.

    Attributes
    ----------
    scenario : Scenario
    result : SimulationResult
        The engine's result (``trajectory``, ``metrics()``).
    recording : RecordingSummary, optional
        The Rerun recording written (None without ``rerun``).
    """

    scenario: Scenario
    result: SimulationResult
    recording: RecordingSummary | None = None


def run_simulate(scenario_name: str, out: Path, *, engine: str = "kinematic",
                 video: bool = False, plots: bool = True, progress: bool = True,
                 rerun: Path | None = None) -> SimulateRun:
    """Run a scenario on ``engine`` and write its run folder ``out`` (replaced, atomically).

    Parameters
    ----------
    scenario_name : str
        Scenario file, or a shipped name.
    out : Path
        Output folder.
    engine : str
        ``"kinematic"`` or ``"mujoco"``.
    video : bool
        Also render ``run.mp4`` and ``run.png`` (MuJoCo only).
    plots : bool
        Draw the run figures.
    progress : bool
        Show a progress bar.
    rerun : Path, optional
        Also write a Rerun recording there (:func:`~quadcrawler.app.output.check_rerun`).

    Raises
    ------
    InputError
        A bad output path, scenario, or ``video`` without the MuJoCo engine.
    """
    from ..viz.plot_worker import PlotWorker

    check_output_dir(out)
    rerun = check_rerun(rerun, out)
    # started first: the child imports matplotlib while this process loads the scenario,
    # numba and simulates, and draws the figures while this one writes the CSV
    worker = PlotWorker() if plots else None
    rec = None
    try:
        from ..scenario import load_scenario

        scenario = load_scenario(scenario_name)
        if video and engine not in RENDERING_ENGINES:
            raise InputError("--video needs --engine mujoco", file="<argument>", key="--video")
        result = simulate_engine(engine, scenario, progress=progress)
        with atomic_output_dir(out) as tmp:
            try:
                if worker is not None:
                    worker.submit(result.trajectory, tmp, scenario.name)
                result.trajectory.write_csv(tmp / "trajectory.csv")
                write_json(tmp / "metrics.json", result.metrics())
                if worker is not None:
                    worker.result()
            finally:
                if worker is not None:  # before the folder is committed or removed
                    worker.close()
            if video:
                from ..engines.mujoco.render import render_video

                render_video(result, tmp / "run.mp4", tmp / "run.png")
            if rerun is not None:
                from ..viz.rerun import track_from_result, write_recording

                target = tmp / rerun.name if inside(rerun, out) else rerun
                rec = write_recording(target, [track_from_result(result)])
    finally:
        if worker is not None:
            worker.close()
    return SimulateRun(scenario, result, rec)
