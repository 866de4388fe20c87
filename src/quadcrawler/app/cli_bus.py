"""The bus commands of ``quadcrawler``: ``dbc``, ``replay``, ``sil``, ``controller`` and
``machine`` (their parsers and their thin functions over :mod:`quadcrawler.hardware`), put
on the command's parser by :func:`add_bus_commands`; the rest of the command line is
:mod:`quadcrawler.app.cli`.

Bad input ends as there: :class:`~quadcrawler.errors.InputError` (exit status 2, one line
naming the file, the key and the value), outputs written to a temporary folder and renamed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import InputError

__all__ = ["add_bus_commands"]


def add_bus_commands(sub: argparse._SubParsersAction) -> None:
    """Add the ``dbc``, ``replay``, ``sil``, ``controller`` and ``machine`` subcommands."""
    _add_dbc(sub)
    _add_replay(sub)
    _add_sil(sub)
    _add_controller(sub)
    _add_machine(sub)


def _add_dbc(sub: argparse._SubParsersAction) -> None:
    """The ``dbc`` subcommand's arguments."""
    p = sub.add_parser("dbc", help="write the machine's CAN database (DBC file)")
    p.add_argument("-o", "--output", required=True, type=Path, help="DBC file to write")
    for node, default in (("controller", "0x80"), ("ecu", "0x10"), ("operator", "0x30"),
                          ("inclinometer", "0xE2")):
        p.add_argument(f"--{node}-address", default=None, metavar="SA",
                       help=f"the {node}'s J1939 source address (default {default}; "
                       "decimal or 0x hex)")
    p.set_defaults(func=_dbc)


def _add_replay(sub: argparse._SubParsersAction) -> None:
    """The ``replay`` subcommand's arguments."""
    p = sub.add_parser("replay", help="replay a logged bus run; compare the command frames")
    p.add_argument("log", type=Path, help="bus log of a run (.blf or .asc)")
    p.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    p.add_argument("--scenario", default=None,
                   help="the scenario whose posture controller made the log (default: the "
                   "one its provenance sidecar LOG.json names; must agree with it)")
    p.add_argument("--machine", default=None,
                   help="machine the run's controller was made for (default: the sidecar's; "
                   "without a sidecar: the stand-in controller of this machine)")
    p.add_argument("--dbc", type=Path, default=None,
                   help="CAN database of the run (default: the shipped one)")
    p.set_defaults(func=_replay)


def _add_sil(sub: argparse._SubParsersAction) -> None:
    """The ``sil`` subcommand's arguments."""
    p = sub.add_parser("sil", help="both sides of the CAN bus: a scenario's engine behind the "
                       "ECU emulator, the posture controller on the node (docs/hardware.md)")
    p.add_argument("scenario", nargs="?", default=None,
                   help="scenario file or shipped name (course, slope, ...); absent: the "
                   "fake plant with the stand-in controller")
    p.add_argument("--engine", choices=("kinematic", "mujoco"), default="mujoco",
                   help="plant behind the ECU for a scenario (default mujoco)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                   help="a scenario's run: both sides stepped in turn on the simulated clock "
                   "(default), or two threads on the wall clock")
    p.add_argument("--plant", choices=("fake",), default="fake",
                   help="plant behind the ECU without a scenario (the fake plant)")
    p.add_argument("--bus", default="virtual", help="python-can interface (default virtual)")
    p.add_argument("--channel", default=None,
                   help="python-can channel (default: a fresh virtual channel)")
    p.add_argument("--duration", type=float, default=None,
                   help="run length, s (default: the scenario's; 10 for the fake plant)")
    p.add_argument("--log-format", choices=("blf", "asc"), default="blf")
    p.add_argument("--fault", action="append", default=[], metavar="SWEEP:NAME",
                   help="inject the fault [faults.NAME] of a sweep file or shipped sweep "
                   "(the fault campaigns' tables, e.g. faults_hydraulic:spool_closed_fr); "
                   "repeatable; the node's fault monitor broadcasts its detections as DM1")
    p.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    p.set_defaults(func=_sil)


def _add_controller(sub: argparse._SubParsersAction) -> None:
    """The ``controller`` subcommand's arguments."""
    p = sub.add_parser("controller", help="the controller node alone on a CAN bus "
                       "(docs/hardware.md)")
    p.add_argument("--bus", required=True, help="python-can interface (socketcan, virtual, ...)")
    p.add_argument("--channel", required=True, help="python-can channel (can0, ...)")
    p.add_argument("--scenario", default=None,
                   help="run the posture controller of this scenario (its machine and "
                   "[control] table); absent: the stand-in controller of --machine")
    p.add_argument("--machine", default="default", help="machine (default: default)")
    p.add_argument("--duration", type=float, default=10.0,
                   help="run length from the machine's first feedback, s (default 10)")
    p.add_argument("--wait", type=float, default=None, metavar="S",
                   help="give up after S s without the machine's feedback (default: wait "
                   "until SIGINT/SIGTERM)")
    p.add_argument("--log-format", choices=("blf", "asc"), default="blf")
    _add_realtime_options(p)
    p.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    p.set_defaults(func=_controller)


def _add_realtime_options(p: argparse.ArgumentParser) -> None:
    """``--cpu`` and ``--realtime-priority`` (the controller's and the machine's)."""
    p.add_argument("--cpu", type=int, default=None, metavar="N",
                   help="pin the process to core N (os.sched_setaffinity; a warning where "
                   "refused)")
    p.add_argument("--realtime-priority", type=int, default=None, metavar="P",
                   help="run at SCHED_FIFO priority P, 1-99 (needs the privilege; a warning "
                   "where refused)")


def _realtime_setup(args: argparse.Namespace) -> None:
    """Check ``--cpu`` and ``--realtime-priority`` (exit 2 on a bad value) and apply them
    (one warning line for each the OS refuses)."""
    from ..hardware.loop import realtime_setup

    if args.cpu is not None and args.cpu < 0:
        raise InputError("must be a core index >= 0", file="<argument>", key="--cpu",
                         value=args.cpu)
    if args.realtime_priority is not None and not 1 <= args.realtime_priority <= 99:
        raise InputError("must be from 1 to 99", file="<argument>", key="--realtime-priority",
                         value=args.realtime_priority)
    for line in realtime_setup(args.cpu, args.realtime_priority):
        print(f"quadcrawler: warning: {line}", file=sys.stderr)


def _add_machine(sub: argparse._SubParsersAction) -> None:
    """The ``machine`` subcommand's arguments."""
    p = sub.add_parser("machine", help="the simulated machine alone on a CAN bus in real time: "
                       "ECU emulator, engine, scripted operator (docs/hardware.md)")
    p.add_argument("scenario", help="scenario file or shipped name (course, slope, ...)")
    p.add_argument("--engine", choices=("kinematic", "mujoco"), default="mujoco",
                   help="plant behind the ECU (default mujoco)")
    p.add_argument("--bus", required=True, help="python-can interface (udp_multicast, "
                   "socketcan, virtual, ...)")
    p.add_argument("--channel", required=True, help="python-can channel (a multicast group "
                   "such as 239.74.163.2, can0, ...)")
    p.add_argument("--duration", type=float, default=None,
                   help="the course, s from the first command frame (default the scenario's)")
    p.add_argument("--wait", type=float, default=None, metavar="S",
                   help="end after S s without a command frame (default: wait until "
                   "SIGINT/SIGTERM)")
    p.add_argument("--no-operator", action="store_true",
                   help="send no operator frames (an operator station elsewhere on the bus)")
    p.add_argument("--log-format", choices=("blf", "asc"), default="blf")
    _add_realtime_options(p)
    p.add_argument("--out", required=True, type=Path, help="output folder (replaced)")
    p.set_defaults(func=_machine)


def _dbc(args: argparse.Namespace) -> int:
    from .bus_report import write_dbc

    addresses = {}
    for node in ("controller", "ecu", "operator", "inclinometer"):
        text = getattr(args, f"{node}_address")
        if text is not None:
            try:
                addresses[node.upper()] = int(text, 0)
            except ValueError:
                raise InputError("not an integer source address", file="<argument>",
                                 key=f"--{node}-address", value=text) from None
    print(f"wrote {write_dbc(args.output, addresses or None)}")
    return 0


def _bus_controller(scenario_name: str | None, machine_name: str):
    """The controller a bus command runs: the scenario's posture controller, or the stand-in."""
    if scenario_name is not None:
        from ..hardware.posture import PostureController
        from ..scenario import load_scenario

        return PostureController(load_scenario(scenario_name))
    from ..hardware.node import HoldPostureController
    from ..machine import load_machine

    return HoldPostureController.for_machine(load_machine(machine_name))


def _replay(args: argparse.Namespace) -> int:
    from ..hardware.codec import load_database
    from ..hardware.provenance import package_version, replay_controller
    from ..hardware.replay import read_log, replay_log
    from .bus_report import write_replay
    from .output import atomic_output_dir, check_output_dir

    check_output_dir(args.out)
    db = load_database(args.dbc)  # a malformed DBC or log: exit 2 before any work
    read_log(args.log)
    # the controller the sidecar names (missing, or disagreeing with the arguments: exit 2)
    controller, view, info = replay_controller(args.log, args.scenario, args.machine)
    if info is not None and info.get("package_version") != package_version():
        print(f"quadcrawler: warning: {args.log.name} was written by quadcrawler "
              f"{info.get('package_version')}, this is {package_version()}", file=sys.stderr)
    result = replay_log(args.log, controller, db=db, view=view)
    with atomic_output_dir(args.out) as tmp:
        write_replay(result, tmp, title=f"{args.log.name}: replayed commands")
    print(f"{args.log.name}: {result.frames} frames, {result.cycles} cycles, commands "
          f"identical: {str(result.commands_identical).lower()} ({result.mismatches} "
          f"mismatches) -> {args.out}")
    for c in result.metrics()["dm1_codes"]:  # the diagnostics the nodes broadcast
        print(f"  DM1 from {c['source']} at {c['first_s']:.2f} s: SPN {c['spn']} FMI "
              f"{c['fmi']} ({c['key'] or 'not in the fault table'}), in {c['messages']} "
              "messages")
    return 0 if result.commands_identical else 1


def _sil(args: argparse.Namespace) -> int:
    from ..hardware.can_bus import open_bus
    from .output import atomic_output_dir, check_output_dir, write_json

    check_output_dir(args.out)
    if args.duration is not None and not 0.1 <= args.duration <= 3600.0:
        raise InputError("must be from 0.1 to 3600 s", file="<argument>", key="--duration",
                         value=args.duration)
    if args.channel is None and args.bus != "virtual":
        raise InputError(f"interface {args.bus!r} needs --channel", file="<argument>",
                         key="--channel")
    if args.channel is not None:  # an unknown interface or a missing channel: exit 2 now
        open_bus(args.bus, args.channel).shutdown()
    if args.scenario is not None:
        return _sil_engine(args)
    if args.fault:
        raise InputError("faults need a scenario (the fake plant takes none)",
                         file="<argument>", key="--fault", value=args.fault[0])
    from ..hardware.sil import run_fake_sil

    with atomic_output_dir(args.out) as tmp:
        run = run_fake_sil(10.0 if args.duration is None else args.duration,
                           tmp / f"bus.{args.log_format}", interface=args.bus,
                           channel=args.channel)
        metrics = run.metrics()
        write_json(tmp / "metrics.json", metrics)
    print(f"sil (fake plant, {args.bus}): {metrics['cycles']} cycles at "
          f"{metrics['rate_hz']:.1f} Hz, deadline misses {metrics['deadline_misses']} "
          f"(ECU {metrics['ecu']['deadline_misses']}), latency median/p99/max "
          f"{metrics['latency_median_ms']:.3f}/{metrics['latency_p99_ms']:.3f}/"
          f"{metrics['latency_max_ms']:.3f} ms, frames sent {metrics['frames_sent']}, "
          f"received {metrics['frames_received']}, checksum errors "
          f"{metrics['checksum_errors']} -> {args.out}")
    return 0


def _sil_engine(args: argparse.Namespace) -> int:
    from ..hardware.sil import BusSetup, run_engine_sil
    from ..scenario import load_scenario
    from .bus_report import write_engine_run
    from .output import atomic_output_dir

    scenario = load_scenario(args.scenario)
    faults = tuple(_campaign_fault(ref, scenario) for ref in args.fault)
    with atomic_output_dir(args.out) as tmp:
        bus = BusSetup(args.bus, args.channel, tmp / f"bus.{args.log_format}")
        run = run_engine_sil(scenario, args.engine, duration=args.duration, bus=bus,
                             clock=args.clock, faults=faults)
        m = run.metrics
        m["log"] = str(args.out / f"bus.{args.log_format}")
        m["replay_command"] = f"quadcrawler replay {m['log']} --out DIR"
        write_engine_run(run, tmp)
    lat = m["latency_p99_ms"]
    print(f"sil {scenario.name} ({args.engine}, {args.bus}, {m['clock']}): "
          f"{m['cycles']} cycles, roll rms/max {m['roll_rms_deg']:.3f}/{m['roll_max_deg']:.3f}"
          f" deg, pitch rms/max {m['pitch_rms_deg']:.3f}/{m['pitch_max_deg']:.3f} deg, "
          f"deadline misses {m['deadline_misses']}, latency p99 "
          f"{'n/a' if lat is None else f'{lat:.3f} ms'}, frames sent {m['frames_sent']}, "
          f"received {m['frames_received']}, checksum errors {m['checksum_errors_total']}, "
          f"safe-state events {m['safe_state_events']} -> {args.out}")
    return 0


def _check_seconds(value: float | None, key: str, high: float) -> None:
    if value is not None and not 0.1 <= value <= high:
        raise InputError(f"must be from 0.1 to {high:g} s", file="<argument>", key=key,
                         value=value)


def _campaign_fault(ref: str, scenario):
    """The fault ``SWEEP:NAME``: the ``[faults.NAME]`` table of a sweep file or shipped sweep,
    read as the fault campaigns read it
    (:func:`~quadcrawler.control.faults.spec.fault_from_table`), checked against the scenario.

    Raises
    ------
    InputError
        No ``:``, a sweep that does not exist, no such table, a bad table.
    """
    from .._files import read_toml, resolve
    from .._validate import Table
    from ..control.faults.injection import check_fault_for_scenario
    from ..control.faults.spec import fault_from_table

    sweep, sep, name = ref.rpartition(":")
    if not sep or not sweep or not name:
        raise InputError("expected SWEEP:NAME (a sweep file or shipped sweep, and one of its "
                         "[faults.NAME] tables)", file="<argument>", key="--fault", value=ref)
    file = resolve(sweep, "sweep")
    top = Table(read_toml(file), file)
    faults = top.table("faults") if top.has("faults") else None
    if faults is None or name not in faults.data:
        known = ", ".join(faults.data) if faults is not None else "none"
        raise InputError(f"no [faults.{name}] table (known: {known})", file=str(file),
                         key=f"faults.{name}", value=ref)
    table = faults.table(name)
    fault = fault_from_table(table, name)
    check_fault_for_scenario(fault, scenario, table)
    return fault


def _controller(args: argparse.Namespace) -> int:
    from ..hardware.can_bus import open_bus
    from ..hardware.codec import FrameCodec
    from ..hardware.machine_node import stop_on_signals
    from ..hardware.node import command_latency
    from ..hardware.provenance import controller_info, log_provenance
    from ..hardware.replay import read_log
    from ..hardware.sil import run_controller_side
    from .output import atomic_output_dir, check_output_dir, write_json

    check_output_dir(args.out)
    _check_seconds(args.duration, "--duration", 86400.0)
    _check_seconds(args.wait, "--wait", 86400.0)
    controller = _bus_controller(args.scenario, args.machine)
    if args.scenario is not None:
        from ..scenario import load_scenario

        sc = load_scenario(args.scenario)
        prov = log_provenance("controller", view="node", scenario=sc,
                              controller=controller_info(scenario=sc,
                                                         scenario_given=args.scenario),
                              scenario_given=args.scenario)
    else:
        from ..machine import load_machine

        mach = load_machine(args.machine)
        prov = log_provenance("controller", view="node", machine=mach,
                              controller=controller_info(machine=mach))
    open_bus(args.bus, args.channel).shutdown()  # an unknown interface or channel: exit 2 now
    _realtime_setup(args)  # bad values: exit 2; refused: a warning
    with atomic_output_dir(args.out) as tmp, stop_on_signals() as stop:
        log = tmp / f"bus.{args.log_format}"
        _, metrics = run_controller_side(controller, args.duration, interface=args.bus,
                                         channel=args.channel, log_path=log,
                                         stop=stop, wait_timeout=args.wait, provenance=prov)
        metrics["log"] = str(args.out / log.name)
        ids = FrameCodec().frame_ids  # the node's latency again, from the logged frames
        try:
            frames = read_log(log)
        except InputError:  # nothing logged (no bus traffic at all)
            frames = []
        metrics.update(command_latency(frames, ids["ECU_STATUS"],
                                       {ids["VALVE_CMD"], ids["DRIVE_CMD"]}))
        write_json(tmp / "metrics.json", metrics)
    after = metrics["safe_state_after_last_feedback_ms"]
    if metrics["latched"] is not None:
        when = "" if after is None else f" {after:.0f} ms after the machine's last feedback"
        print(f"controller: safe state latched{when} ({metrics['latched']})", file=sys.stderr)
    lat, bus_lat = metrics["latency_p99_ms"], metrics["bus_latency_p99_ms"]
    print(f"controller ({args.bus} {args.channel}): {metrics['cycles']} cycles "
          f"(waited {metrics['waited_for_machine_s']:.1f} s for the machine), "
          f"{metrics['cycles_without_feedback']} without feedback, deadline misses "
          f"{metrics['deadline_misses']}, latency p99 "
          f"{'n/a' if lat is None else f'{lat:.3f} ms'} (from the bus log: "
          f"{'n/a' if bus_lat is None else f'{bus_lat:.3f} ms'}), latched: {metrics['latched']}, "
          f"ended by {metrics['ended_by']} -> {args.out}")
    return 0


def _machine(args: argparse.Namespace) -> int:
    from ..hardware.can_bus import open_bus
    from ..hardware.machine_node import check_no_other_machine, run_machine, stop_on_signals
    from ..hardware.provenance import log_provenance
    from ..scenario import load_scenario
    from .bus_report import write_machine_run
    from .output import atomic_output_dir, check_output_dir

    check_output_dir(args.out)
    _check_seconds(args.duration, "--duration", 86400.0)
    _check_seconds(args.wait, "--wait", 86400.0)
    scenario = load_scenario(args.scenario)
    open_bus(args.bus, args.channel).shutdown()  # an unknown interface or channel: exit 2 now
    check_no_other_machine(args.bus, args.channel)
    _realtime_setup(args)  # bad values: exit 2; refused: a warning
    prov = log_provenance("machine", scenario=scenario, engine=args.engine,
                          scenario_given=args.scenario)
    with atomic_output_dir(args.out) as tmp, stop_on_signals() as stop:
        log = tmp / f"bus.{args.log_format}"
        run = run_machine(scenario, args.engine, interface=args.bus, channel=args.channel,
                          duration=args.duration, log_path=log, stop=stop,
                          operator=not args.no_operator, wait_timeout=args.wait,
                          provenance=prov)
        m = run.metrics()
        m["log"] = str(args.out / log.name)
        write_machine_run(run, tmp, m)
    rms = m["roll_rms_deg"]
    att = ("no course run" if rms is None else
           f"roll rms/max {m['roll_rms_deg']:.3f}/{m['roll_max_deg']:.3f} deg, pitch rms/max "
           f"{m['pitch_rms_deg']:.3f}/{m['pitch_max_deg']:.3f} deg")
    trips = ", ".join(f"{t['state']} at {t['t_s']:.2f} s" for t in m["watchdog_trips"])
    print(f"machine {scenario.name} ({args.engine}, {args.bus} {args.channel}): waited "
          f"{m['waited_for_controller_s']:.1f} s for a controller, {m['truth_rows']} cycles "
          f"of course, {att}, deadline misses {m['loop']['deadline_misses']}, watchdog "
          f"trips: {trips or 'none'}, ended by {m['ended_by']} -> {args.out}")
    return 0
