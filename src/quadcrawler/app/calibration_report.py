"""The calibration commands' work and output folders: ``convert`` and ``calibrate plan|record|fit``.

Each ``run_*`` function is what its command does, callable from Python; the CLI
(:mod:`quadcrawler.app.cli`) only parses and prints. Every output goes through
:func:`~quadcrawler.app.output.atomic_output_dir` (a temporary folder renamed when
complete: no partial folder on an error).

- :func:`run_plan`: ``plan.toml``, ``plan.md``, ``plan.csv``
  (:func:`~quadcrawler.calibration.plan.write_plan`);
- :func:`run_record`: the plan played over a virtual bus in lockstep against a
  *simulated* machine (:func:`~quadcrawler.calibration.plan.record_plan`): the
  stand-in for driving a real machine, ``run.blf`` and ``truth.csv`` (its
  ground-speed reference);
- :func:`run_fit`: ``machine.toml``, ``calibration.json``, ``validation.json`` and
  the plots (:func:`~quadcrawler.calibration.calibrate.calibrate_log`).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ..errors import InputError
from .output import atomic_output_dir, check_output_dir, write_json

__all__ = ["format_fit", "run_fit", "run_plan", "run_record", "write_fit_plots"]


def run_plan(machine: str, out: str | Path, *, short: bool = False):
    """Write the calibration plan of ``machine`` (a shipped name or a file) into ``out``."""
    from ..calibration.plan import build_plan, write_plan
    from ..machine import load_machine

    check_output_dir(out)
    m = load_machine(machine)
    ref = str(Path(machine).absolute()) if str(machine).endswith(".toml") else str(machine)
    plan = build_plan(m, ref, short=short)
    with atomic_output_dir(out) as tmp:
        write_plan(plan, tmp)
    return plan


def run_record(plan_dir: str | Path, machine: str, out: str | Path, *,
               engine: str = "kinematic", seed: int = 0):
    """Record ``plan_dir``'s plan against the simulated ``machine`` into ``out``.

    Writes ``run.blf`` (every frame of the bus), ``truth.csv`` (the engine's true pose
    per cycle) and a copy of ``plan.toml``.
    """
    from ..calibration.plan import load_plan, record_plan
    from ..engines.interface import ENGINES
    from ..machine import load_machine

    check_output_dir(out)
    if engine not in ENGINES:
        raise InputError(f"unknown engine; one of {', '.join(ENGINES)}", file="<argument>",
                         key="--engine", value=engine)
    src = Path(plan_dir)
    plan_file = src / "plan.toml" if src.is_dir() else src
    plan = load_plan(plan_file)
    load_machine(machine)  # a bad machine file exits 2 before any run
    with atomic_output_dir(out) as tmp:
        rec = record_plan(plan, machine, tmp / "run.blf", engine=engine,
                          truth_path=tmp / "truth.csv", seed=seed)
        shutil.copyfile(plan_file, tmp / "plan.toml")
    return rec


def run_fit(log: str | Path, machine: str, out: str | Path, *,
            truth: str | Path | None = None, plots: bool = True, engine: str = "kinematic"):
    """Fit ``machine`` to ``log``; write the fitted machine, its report and plots to ``out``."""
    from ..calibration.calibrate import calibrate_log
    from ..engines.interface import ENGINES

    check_output_dir(out)
    if engine not in ENGINES:
        raise InputError(f"unknown engine; one of {', '.join(ENGINES)}", file="<argument>",
                         key="--engine", value=engine)
    cal = calibrate_log(log, machine, truth, engine=engine)
    with atomic_output_dir(out) as tmp:
        (tmp / "machine.toml").write_text(cal.fitted_text, encoding="utf-8")
        write_json(tmp / "calibration.json", cal.as_dict())
        val = {k: v for k, v in (cal.validation or {}).items() if k != "_traces"}
        write_json(tmp / "validation.json", val)
        if plots:
            write_fit_plots(cal, tmp)
    return cal


def _trace_axes(plt, title: str, t: np.ndarray, meas: np.ndarray, start: np.ndarray,
                fitted: np.ndarray, legs, path: Path) -> None:
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    labels = ("stroke [mm]", "cap pressure [bar]", "rod pressure [bar]")
    scale = (1e3, 1e-5, 1e-5)
    for j, ax in enumerate(axes):
        for leg in legs:
            color = f"C{leg}"
            ax.plot(t, meas[:, j, leg] * scale[j], color=color, lw=1.4,
                    label=f"leg {leg + 1} measured" if j == 0 else None)
            ax.plot(t, start[:, j, leg] * scale[j], color=color, lw=0.9, ls=":",
                    label=f"leg {leg + 1} start machine" if j == 0 else None)
            ax.plot(t, fitted[:, j, leg] * scale[j], color=color, lw=0.9, ls="--",
                    label=f"leg {leg + 1} fitted machine" if j == 0 else None)
        ax.set_ylabel(labels[j])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=min(3, 3 * len(legs)))
    axes[0].set_title(title)
    axes[-1].set_xlabel("time in the log [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_fit_plots(cal, folder: Path) -> list[Path]:
    """``valve_fit_leg{i}.png`` (each leg's step segment, the pressure-model replay with
    the start and the fitted valve) and ``held_out.png`` (the engine replay of the
    held-out segment with the start and the fitted machine)."""
    from .._pyplot import pyplot

    plt = pyplot()
    c = cal.cycles
    paths = []
    for leg, r in cal.valve_fits.items():
        k0, k1 = r["k0"], r["k1"]
        meas = np.stack([c.stroke[k0:k1], c.p_cap[k0:k1], c.p_rod[k0:k1]], axis=1)
        p = folder / f"valve_fit_leg{leg + 1}.png"
        _trace_axes(plt, f"leg {leg + 1} step segment: measured, start, fitted (fit data)",
                    c.t[k0:k1], meas, r["start_model"], r["model"], (leg,), p)
        paths.append(p)
    tr = (cal.validation or {}).get("_traces")
    if tr is not None:
        p = folder / "held_out.png"
        _trace_axes(plt, "held-out segment (not fitted): the logged commands replayed through "
                    "the engine", c.t[tr["k0"]:tr["k1"]], tr["measured"], tr["start"],
                    tr["fitted"], range(4), p)
        paths.append(p)
    return paths


def format_fit(cal) -> str:
    """The fit's summary: each parameter, the skipped ones, the held-out NRMSE."""
    lines = []
    for p in cal.parameters:
        if p.value is None:
            lines.append(f"  {p.name}: not identifiable ({p.note})")
        else:
            se = "" if p.std_error is None else f" +- {p.std_error:.3g}"
            lines.append(f"  {p.name}: {p.start:.5g} -> {p.value:.5g}{se} {p.unit}".rstrip())
    for s in cal.skipped:
        lines.append(f"  skipped {s['parameter']}: {s['reason']}")
    v = (cal.validation or {}).get("nrmse")
    if v:
        a = v["all"]
        lines.append(f"  held-out NRMSE: {a['start']:.4f} (start) -> {a['fitted']:.4f} (fitted)")
    elif cal.validation:
        lines.append(f"  validation skipped: {cal.validation.get('skipped')}")
    return "\n".join(lines) + "\n"
