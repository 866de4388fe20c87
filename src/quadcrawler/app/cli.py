"""The ``quadcrawler`` command: a thin shell over the Python API.

The parser and its small subcommand functions; the bus commands (``dbc``, ``replay``,
``sil``, ``controller``, ``machine``) are :mod:`quadcrawler.app.cli_bus`'s.

Bad input (a missing file, malformed TOML, a wrong key, type or value, a bad
argument) ends with exit status 2 and one line on stderr naming the file,
the key and the value; outputs are written to a temporary folder and renamed
when complete, so nothing partial is left behind.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from ..errors import InputError
from .cli_bus import add_bus_commands

__all__ = ["main"]

EXIT_INPUT = 2


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_INPUT, f"{self.prog}: error: <argument>: {message}\n")


def _build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="quadcrawler",
        description="Differential-kinematic model and simulation of four-legged crawler "
        "machines (posture control).",
    )
    sub = p.add_subparsers(dest="verb", required=True, parser_class=_Parser)
    _add_simulate(sub)
    _add_reproduce(sub)
    _add_export(sub)
    _add_bench(sub)
    _add_stability(sub)
    _add_hydraulics(sub)
    _add_traction(sub)
    _add_identify(sub)
    _add_control(sub)
    _add_view(sub)
    _add_sweep(sub)
    add_bus_commands(sub)  # dbc, replay, sil, controller, machine (cli_bus.py)
    _add_convert(sub)
    _add_calibrate(sub)
    _add_list(sub)
    return p


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    """The ``simulate`` subcommand's arguments."""
    p = sub.add_parser("simulate", help="run a scenario; write trajectory.csv, metrics.json, plots")
    p.add_argument("scenario", help="scenario file, or a shipped name (pitch, roll, heave, drive)")
    p.add_argument("--engine", choices=("kinematic", "mujoco"), default="kinematic")
    p.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    p.add_argument("--video", action="store_true", help="also render an MP4 and a still (mujoco)")
    p.add_argument("--no-plots", action="store_true",
                   help="write trajectory.csv and metrics.json only (scripted use)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.add_argument("--rerun", type=Path, metavar="FILE.rrd",
                   help="also write a Rerun recording of the run (3D scene and plots)")
    p.set_defaults(func=_simulate)


def _add_reproduce(sub: argparse._SubParsersAction) -> None:
    """The ``reproduce`` subcommand's arguments."""
    p = sub.add_parser("reproduce", help="the paper's verification: model against MuJoCo")
    p.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--rerun", type=Path, metavar="FILE.rrd",
                   help="also write a Rerun recording: model and plant of every case, on "
                   "two entity trees")
    p.set_defaults(func=_reproduce)


def _add_export(sub: argparse._SubParsersAction) -> None:
    """The ``export-mjcf`` subcommand's arguments."""
    p = sub.add_parser("export-mjcf", help="write the MuJoCo model (MJCF) of a machine")
    p.add_argument("machine", help="machine file, or a shipped name (default)")
    p.add_argument("-o", "--output", required=True, type=Path, help="MJCF file to write")
    p.add_argument("--scenario", help="also write this scenario's terrain and initial pose")
    p.set_defaults(func=_export)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    """The ``bench`` subcommand's arguments."""
    p = sub.add_parser("bench", help="benchmark the model and the simulator")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--markdown", action="store_true",
                   help="print the figures as a Markdown table, ratios first (for the docs)")
    p.add_argument("--from-json", type=Path, metavar="FILE",
                   help="format the figures of an earlier 'bench --json' run instead of running")
    p.add_argument("--repeat", type=int, default=7, help="timing repeats (median is reported)")
    p.add_argument("--only", choices=("closed-loop", "two-process"),
                   help="only these figures: closed-loop (the estimator's step, the course "
                   "on both engines, the bus node's cycle; a few minutes), two-process (the "
                   "machine and the controller processes over udp_multicast on the MuJoCo "
                   "course, the controller plain and on a real-time core, idle and beside a "
                   "CPU-bound job; about 7 minutes)")
    p.set_defaults(func=_bench)


def _add_stability(sub: argparse._SubParsersAction) -> None:
    """The ``stability`` subcommand's arguments."""
    p = sub.add_parser("stability", help="rollover stability: margins, tip-over angles, plots")
    p.add_argument("machine", help="machine file, or a shipped name (default)")
    p.add_argument("--scenario", help="take terrain and initial pose from this scenario")
    p.add_argument("--alpha-deg", type=float, nargs=4, metavar="A",
                   help="leg joint angles, deg (default: the scenario's, else 60)")
    p.add_argument("--rpy-deg", type=float, nargs=3, metavar=("R", "P", "Y"),
                   help="roll, pitch, yaw of the platform, deg (default 0)")
    p.add_argument("--outrigger", type=float, nargs=4, metavar="E",
                   help="outrigger extensions, m (default: the machine's)")
    p.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    p.set_defaults(func=_stability)


def _add_hydraulics(sub: argparse._SubParsersAction) -> None:
    """The ``hydraulics`` subcommand's arguments."""
    p = sub.add_parser("hydraulics", help="hydraulic sizing sheet: static pressures, speeds, "
                       "natural frequencies, stall")
    p.add_argument("machine", help="machine file, or a shipped name (default)")
    p.add_argument("--alpha-deg", type=float,
                   help="leg angle of the model tests, deg (default 60, within the limits)")
    p.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    p.set_defaults(func=_hydraulics)


def _add_traction(sub: argparse._SubParsersAction) -> None:
    """The ``traction`` subcommand's arguments."""
    p = sub.add_parser("traction", help="tractive performance on a soil: drawbar pull against "
                       "slip on the MuJoCo plant beside Wong's closed form, gradeability")
    p.add_argument("machine", help="machine file, or a shipped name (default)")
    p.add_argument("--soil", required=True,
                   help="a named soil, or a TOML file with a [terrain.soil] table")
    p.add_argument("--no-grade", action="store_true",
                   help="skip the plant's gradeability bisection (closed form only)")
    p.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    p.set_defaults(func=_traction)


def _add_identify(sub: argparse._SubParsersAction) -> None:
    """The ``identify`` subcommand's arguments."""
    p = sub.add_parser("identify", help="fit the slip model to a measured trajectory CSV")
    p.add_argument("trajectory", type=Path,
                   help="trajectory.csv (columns of docs/conventions.md, 'Trajectory CSV')")
    p.add_argument("--scenario", required=True,
                   help="the scenario it was driven in (machine, terrain, outriggers)")
    p.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    p.set_defaults(func=_identify)


def _add_control(sub: argparse._SubParsersAction) -> None:
    """The ``control`` subcommand's arguments."""
    p = sub.add_parser("control", help="closed-loop posture control")
    p.add_argument("scenario", help="scenario file, or a shipped name (course, slope, ...)")
    p.add_argument("--engine", choices=("kinematic", "mujoco"), default="mujoco",
                   help="plant the controller runs against (default mujoco)")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--duration", type=float, default=None,
                   help="run only this long (s; default the scenario's duration)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.add_argument("--rerun", type=Path, metavar="FILE.rrd",
                   help="also write a Rerun recording (controlled and passive machine)")
    p.set_defaults(func=_control)


def _add_view(sub: argparse._SubParsersAction) -> None:
    """The ``view`` subcommand's arguments."""
    p = sub.add_parser("view", help="turn a run's output folder into a Rerun recording")
    p.add_argument("run_dir", type=Path,
                   help="output folder of simulate or control (trajectory.csv, metrics.json)")
    p.add_argument("-o", "--output", type=Path, metavar="FILE.rrd",
                   help="recording to write (default RUN_DIR/run.rrd)")
    p.add_argument("--scenario",
                   help="the scenario the run used (default: the one metrics.json names)")
    p.add_argument("--open", action="store_true",
                   help="open the native Rerun viewer afterwards (needs a display)")
    p.add_argument("--web", action="store_true",
                   help="serve the recording to the Rerun web viewer afterwards (blocks)")
    p.set_defaults(func=_view)


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    """The ``sweep`` subcommand's arguments."""
    p = sub.add_parser("sweep", help="design sweeps on Dask (resumable)")
    p.add_argument("sweep", help="sweep file, or a shipped name (design)")
    p.add_argument("--out", required=True, type=Path,
                   help="output folder (created; a rerun resumes into it)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask cluster (tcp://host:port); default a "
                   "local cluster, one worker process per core")
    p.add_argument("--workers", type=int, metavar="N",
                   help="workers of the local cluster (default: one per core)")
    p.add_argument("--retry-failed", action="store_true",
                   help="run again the cases recorded as failed")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=_sweep)


def _add_convert(sub: argparse._SubParsersAction) -> None:
    """The ``convert`` subcommand's arguments."""
    p = sub.add_parser("convert", help="a bus log decoded as MCAP (Foxglove) or CSV")
    p.add_argument("log", type=Path, help="bus log (.blf or .asc)")
    p.add_argument("--to", required=True, choices=("mcap", "csv"))
    p.add_argument("--out", required=True, type=Path,
                   help="output file (mcap) or folder of one CSV per message (csv)")
    p.set_defaults(func=_convert)


def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    """The ``calibrate plan|record|fit`` subcommands' arguments."""
    p = sub.add_parser("calibrate", help="calibrate the twin: a test plan, its recording, "
                       "the fit of a machine file to a bus log")
    cal = p.add_subparsers(dest="step", required=True, parser_class=_Parser)
    q = cal.add_parser("plan", help="the test plan to drive (plan.toml, plan.md, plan.csv)")
    q.add_argument("machine", help="shipped machine name or machine file")
    q.add_argument("--short", action="store_true", help="two step openings per end, a "
                   "shorter sweep and drive (80 s against 107: a quick check, or for tests)")
    q.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    q.set_defaults(func=_calibrate)
    q = cal.add_parser("record", help="play a plan over a virtual bus against a SIMULATED "
                       "machine (the stand-in for driving a real one): run.blf, truth.csv")
    q.add_argument("plan", type=Path, help="plan folder (or its plan.toml)")
    q.add_argument("--machine", required=True, help="the simulated (true) machine")
    q.add_argument("--engine", default="kinematic", help="kinematic or mujoco")
    q.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    q.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    q.set_defaults(func=_calibrate)
    q = cal.add_parser("fit", help="fit a machine file to a bus log: machine.toml, "
                       "calibration.json, validation.json, plots")
    q.add_argument("log", type=Path, help="bus log of the plan (.blf or .asc)")
    q.add_argument("--machine", required=True, help="the machine file to start from")
    q.add_argument("--truth", type=Path, default=None,
                   help="ground-speed reference, a t,x,y CSV (the sprocket radius)")
    q.add_argument("--engine", default="kinematic", help="the engine of the held-out "
                   "replay (kinematic or mujoco: a simulated log's own)")
    q.add_argument("--no-plots", action="store_true")
    q.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    q.set_defaults(func=_calibrate)


def _add_list(sub: argparse._SubParsersAction) -> None:
    """The ``list`` subcommand (no arguments)."""
    sub.add_parser("list", help="list the shipped machines and scenarios").set_defaults(
        func=_list)


@functools.cache
def _parser() -> argparse.ArgumentParser:
    """The parser, built once a process (parsing does not change it; building one costs
    about 7 ms, mostly argparse's message catalogue look-ups, which the tests that run the
    command in-process paid at every call)."""
    return _build_parser()


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    # MuJoCo picks its GL backend at first import: headless EGL unless the user chose
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = _parser().parse_args(argv)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            status = args.func(args)
        for w in caught:
            if issubclass(w.category, UserWarning):
                print(f"quadcrawler: warning: {w.message}", file=sys.stderr)
        return status
    except InputError as exc:
        print(f"quadcrawler: error: {exc.one_line()}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("quadcrawler: interrupted; no output written", file=sys.stderr)
        return 130


def _simulate(args: argparse.Namespace) -> int:
    from .simulate_report import run_simulate

    run = run_simulate(args.scenario, args.out, engine=args.engine, video=args.video,
                       plots=not args.no_plots, progress=not args.quiet, rerun=args.rerun)
    if run.recording is not None and not args.quiet:
        print(run.recording.one_line())
    if not args.quiet:
        m = run.result.metrics()
        print(
            f"{run.scenario.name} ({m['engine']}): {m['rows']} rows over {m['duration_s']:g} s; "
            f"max |roll| {m['max_abs_roll_deg']:.3f} deg, max |pitch| "
            f"{m['max_abs_pitch_deg']:.3f} deg, max residual {m['max_residual_m_s']:.3g} m/s; "
            f"{m['realtime_factor']:.0f}x real time -> {args.out}"
        )
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from .output import check_output_dir, check_rerun
    from .reproduce import reproduce

    check_output_dir(args.out)
    rerun = check_rerun(args.rerun, args.out)
    summary = reproduce(args.out, progress=not args.quiet, recording=rerun)
    if not args.quiet:
        _print_reproduce_summary(summary)
        print(f"report: {args.out / 'report.html'}")
        if rerun is not None:
            print(f"recording: {rerun}")
    return 0


def _print_reproduce_summary(summary: dict) -> None:
    """The verification's verdicts, one line each: cases, tip-over angles, soil, HF content."""
    for case, data in summary.get("cases", {}).items():
        if data.get("kind") == "coordinated":
            print(f"{case}: verified={data.get('verified')}")
        else:
            print(f"{case}: reported, no pass threshold (inputs that need slip)")
    tip = summary.get("tipover_validation", {})
    if tip:
        print(f"tip-over angles, plant against prediction: within 1 deg = "
              f"{tip.get('agrees_within_1_deg')}")
    soil = summary.get("soil", {})
    if soil:
        errs = soil.get("gradeability_errors_deg", {})
        print(f"soil: sinkage on {soil.get('sinkage_soil')} within "
              f"{100 * soil.get('sinkage_max_relative_error', float('nan')):.2f} % of Bekker; "
              "gradeability plant - closed form (deg): "
              + ", ".join(f"{k} {v:+.2f}" for k, v in errs.items()))
    for case, data in summary.get("cases", {}).items():
        hf = data.get("hf_rms", {}).get("mujoco", {})
        if hf:
            print(f"{case}: HF (> {data['hf_rms']['cutoff_hz']:g} Hz) RMS vz "
                  f"{1e3 * hf['vz']:.3f} mm/s, wx {1e3 * hf['wx']:.3f} mrad/s")


def _export(args: argparse.Namespace) -> int:
    from ..engines.mujoco import export_mjcf
    from ..machine import load_machine
    from .output import atomic_output_file, check_output_file

    out = check_output_file(args.output)
    machine = load_machine(args.machine)
    scenario = None
    if args.scenario is not None:
        import dataclasses

        from ..scenario import load_scenario

        scenario = dataclasses.replace(load_scenario(args.scenario), machine=machine)
    with atomic_output_file(out) as tmp:
        if scenario is not None:
            export_mjcf(machine, tmp, terrain=scenario.terrain, scenario=scenario)
        else:
            export_mjcf(machine, tmp)
    print(f"wrote {out}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    import json

    from .bench import (
        closed_loop_benchmarks,
        figures_markdown,
        run_benchmarks,
        two_process_benchmarks,
    )

    if not 1 <= args.repeat <= 1000:
        raise InputError("must be from 1 to 1000", file="<argument>", key="--repeat",
                         value=args.repeat)
    if args.from_json is not None:
        try:
            figures = json.loads(Path(args.from_json).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"not a bench --json file: {exc}", file=str(args.from_json)) from None
        if not isinstance(figures, dict):
            raise InputError("expected a JSON object", file=str(args.from_json))
    elif args.only == "closed-loop":
        figures = closed_loop_benchmarks()
    elif args.only == "two-process":
        figures = two_process_benchmarks()
    else:
        figures = run_benchmarks(repeat=args.repeat)
    if args.markdown:
        print(figures_markdown(figures), end="")
    elif args.json:
        print(json.dumps(figures, indent=2))
    else:
        for key, value in figures.items():
            print(f"{key:32s} {value}")
    return 0


def _stability(args: argparse.Namespace) -> int:
    from ..machine import load_machine
    from ..scenario import load_scenario
    from ..stability import stability_analysis, start_state
    from .output import check_output_dir
    from .stability_report import format_table, stability_report

    check_output_dir(args.out)
    machine = load_machine(args.machine)
    scenario = load_scenario(args.scenario) if args.scenario is not None else None
    state, terrain = start_state(machine, scenario, alpha_deg=args.alpha_deg,
                                 rpy_deg=args.rpy_deg, outrigger=args.outrigger)
    result = stability_analysis(machine, state, terrain)
    data = stability_report(machine, state, terrain, out_dir=args.out)
    print(format_table(result))
    axle = data.get("tipover_angles_axle_deg")
    if axle:
        print("tip-over angles with the crawlers pivoting freely at their axles (what the "
              "multibody plant shows; docs/stability.md): "
              + ", ".join(f"{d} {v:.2f} deg" for d, v in axle.items()))
    print(f"-> {args.out}")
    return 0


def _control(args: argparse.Namespace) -> int:
    from ..scenario import load_scenario
    from .control_report import run_control
    from .output import check_output_dir, check_rerun

    check_output_dir(args.out)
    rerun = check_rerun(args.rerun, args.out)
    scenario = load_scenario(args.scenario)
    metrics = run_control(scenario, args.out, args.engine, duration=args.duration)
    if rerun is not None:
        from ..viz.rerun import write_recording
        from ..viz.run_folder import load_run_folder

        rec = write_recording(rerun, load_run_folder(args.out, scenario))
        if not args.quiet:
            print(rec.one_line())
    if not args.quiet:
        p = metrics["passive"]
        print(
            f"{scenario.name} ({args.engine}): roll rms/max {metrics['roll_rms_deg']:.2f}/"
            f"{metrics['roll_max_deg']:.2f} deg (passive {p['roll_rms_deg']:.2f}/"
            f"{p['roll_max_deg']:.2f}), pitch rms/max {metrics['pitch_rms_deg']:.2f}/"
            f"{metrics['pitch_max_deg']:.2f} deg (passive {p['pitch_rms_deg']:.2f}/"
            f"{p['pitch_max_deg']:.2f}), {len(metrics['interlock_events'])} interlock "
            f"event(s) -> {args.out}"
        )
    return 0


def _view(args: argparse.Namespace) -> int:
    from ..viz.rerun import check_recording_path, open_viewer, require_rerun, write_recording
    from ..viz.run_folder import load_run_folder

    require_rerun("view")
    if args.open and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise InputError("no display to open the viewer on (DISPLAY is not set); use --web, "
                         "or open the file later with `rerun FILE.rrd`", file="<argument>",
                         key="--open")
    tracks = load_run_folder(args.run_dir, args.scenario)
    out = check_recording_path(args.output if args.output is not None
                               else args.run_dir / "run.rrd", key="--output")
    rec = write_recording(out, tracks)
    print(rec.one_line())
    if args.open or args.web:
        open_viewer(out, web=args.web)
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from ..sweep import check_sweep_dir, connect, load_sweep, run_sweep
    from ..sweep.runner import check_workers

    check_workers(args.workers, args.scheduler)
    sweep = load_sweep(args.sweep)
    check_sweep_dir(args.out, sweep)
    client = connect(args.scheduler) if args.scheduler is not None else None
    try:
        result = run_sweep(sweep, args.out, client=client, n_workers=args.workers,
                           retry_failed=args.retry_failed, progress=not args.quiet)
    except KeyboardInterrupt:
        print("quadcrawler: interrupted; finished cases are kept, rerun the same command to "
              "resume", file=sys.stderr)
        return 130
    finally:
        if client is not None:
            client.close()
    if not args.quiet:
        s = result.summary or {}
        rate = s.get("rollover_rate")
        faults = ""
        if s.get("faults_tried") is not None:
            faults = (f"; faults tried {s['faults_tried']}, survived {s['faults_survived']}, "
                      f"detected {s['faults_detected']}")
        print(f"sweep {sweep.name}: {result.n_cases} cases ({result.n_skipped} already done, "
              f"{result.n_run} run, {result.n_failed} failed); rollover rate "
              f"{'n/a' if rate is None else f'{100 * rate:.1f}%'}{faults} -> {args.out}")
    return 0


def _hydraulics(args: argparse.Namespace) -> int:
    from ..hydraulics.sheet import hydraulic_sheet, sheet_alpha
    from ..machine import load_machine
    from .hydraulics_sheet import (
        format_measured,
        format_sheet,
        measured_frequencies,
        steepest_grade,
        write_hydraulic_sheet,
    )
    from .output import check_output_dir

    check_output_dir(args.out)
    machine = load_machine(args.machine)
    sheet = hydraulic_sheet(machine, sheet_alpha(machine, args.alpha_deg),
                            grade=steepest_grade(machine))
    measured = measured_frequencies(machine)
    write_hydraulic_sheet(sheet, args.out, measured)
    print(format_sheet(sheet) + format_measured(measured), end="")
    print(f"-> {args.out}")
    return 0


def _traction(args: argparse.Namespace) -> int:
    from ..machine import load_machine
    from ..verification.traction import traction_performance
    from .output import check_output_dir
    from .traction_report import format_traction, read_soil, write_traction

    check_output_dir(args.out)
    load_machine(args.machine)  # a bad machine file exits 2 before any run
    soil = read_soil(args.soil)
    tp = traction_performance(args.machine, soil, grade=not args.no_grade)
    write_traction(tp, args.out)
    print(format_traction(tp), end="")
    print(f"-> {args.out}")
    return 0


def _identify(args: argparse.Namespace) -> int:
    from ..identify import identify_slip, load_measurements
    from ..scenario import load_scenario
    from .output import atomic_output_dir, check_output_dir, write_json

    check_output_dir(args.out)
    scenario = load_scenario(args.scenario)
    data = load_measurements(args.trajectory)
    result = identify_slip(scenario.machine, data, scenario.terrain, scenario.initial_outrigger)
    with atomic_output_dir(args.out) as tmp:
        write_json(tmp / "identified.json", result.as_dict())
        (tmp / "model.toml").write_text(
            "# paste into a scenario file to use the identified slip model\n"
            "[model]\n"
            'forward = "slip"\n'
            f"slip_ratio = {result.model.slip_ratio:.6g}\n"
            f"lateral_ratio = {result.model.lateral_ratio:.6g}\n"
        )
    print(f"slip_ratio = {result.model.slip_ratio:.4g}, lateral_ratio = "
          f"{result.model.lateral_ratio:.4g} ({result.rows} rows, converged: "
          f"{result.converged})")
    for name in result.rmse_plain:
        print(f"  {name}: RMSE {result.rmse_plain[name]:.4g} -> {result.rmse_fitted[name]:.4g}")
    print(f"-> {args.out}")
    return 0


def _convert(args: argparse.Namespace) -> int:
    from ..calibration.convert import convert_log

    log, out = convert_log(args.log, args.to, args.out)
    print(f"{sum(m.time.size for m in log.messages.values())} frames of "
          f"{len(log.messages)} messages -> {out}")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from . import calibration_report as cr

    if args.step == "plan":
        plan = cr.run_plan(args.machine, args.out, short=args.short)
        print(f"plan of {plan.duration:.1f} s, {len(plan.segments)} segments -> {args.out}")
    elif args.step == "record":
        rec = cr.run_record(args.plan, args.machine, args.out, engine=args.engine,
                            seed=args.seed)
        print(f"recorded {rec.cycles} cycles in simulation ({args.engine} engine, not a real "
              f"machine) -> {args.out}")
    else:
        cal = cr.run_fit(args.log, args.machine, args.out, truth=args.truth,
                         plots=not args.no_plots, engine=args.engine)
        print(cr.format_fit(cal), end="")
        print(f"-> {args.out}")
    return 0


def _list(args: argparse.Namespace) -> int:
    from .._files import shipped_names

    print("machines: " + ", ".join(shipped_names("machine")))
    print("scenarios: " + ", ".join(shipped_names("scenario")))
    print("sweeps: " + ", ".join(shipped_names("sweep")))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
