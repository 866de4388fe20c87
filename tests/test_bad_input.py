"""Bad input on every path (issue 12): one regression test per defect kind.

1. an invalid machine file is reported against the machine file, however the
   path is spelled; 2. malformed trajectory CSVs; 3. unwritable output paths
   of every command; 4. finite but absurd values, and stale temporary
   folders. Each ends in exit status 2 and one stderr line naming the file
   and the key, with nothing partial written.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quadcrawler import load_scenario
from quadcrawler.constants import MAX_FORWARD_SPEED, MAX_JOINT_RATE_DEG_S, MAX_SPROCKET_RATE
from quadcrawler.errors import InputError
from quadcrawler.trajectory import CSV_COLUMNS, read_trajectory_csv

from conftest import default_machine_dict, dump_toml
from test_cli import (
    assert_one_error_line,
    leftovers,
    run_cli,
    short_scenario_dict,
)

# --------------------------------------------------------------------------- 1. machine files


def _broken_machine(folder: Path, name: str = "mach.toml") -> Path:
    machine = default_machine_dict()
    machine["leg"][0]["link_length"] = -1.2
    path = folder / name
    path.write_text(dump_toml(machine))
    return path


@pytest.mark.parametrize("spelling", ["relative", "absolute", "dotted", "subfolder"])
def test_invalid_machine_named_by_its_own_file(tmp_path, monkeypatch, spelling):
    """The machine file, its key and its value; never the scenario's 'machine' key."""
    _broken_machine(tmp_path)
    monkeypatch.chdir(tmp_path)
    ref = {"relative": "mach.toml", "absolute": str(tmp_path / "mach.toml"),
           "dotted": "./mach.toml", "subfolder": "../mach.toml"}[spelling]
    folder = tmp_path / "sub" if spelling == "subfolder" else tmp_path
    folder.mkdir(exist_ok=True)
    (folder / "scen.toml").write_text(dump_toml(short_scenario_dict(machine=ref)))
    scen = "sub/scen.toml" if spelling == "subfolder" else "scen.toml"
    code, out, err = run_cli(["simulate", scen, "--out", "run", "--quiet"])
    assert code == 2 and out == ""
    line = assert_one_error_line(err, "key 'leg[1].link_length'", "must be positive",
                                 "(got -1.2)")
    assert line.split(": ")[2].endswith("mach.toml"), line
    assert "key 'machine'" not in line
    assert not (tmp_path / "run").exists()


def test_missing_machine_named_by_the_scenario_key(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("scen.toml").write_text(dump_toml(short_scenario_dict(machine="nope.toml")))
    code, _, err = run_cli(["simulate", "scen.toml", "--out", "run", "--quiet"])
    assert code == 2
    assert_one_error_line(err, "scen.toml: key 'machine'", "nope.toml")


def test_sweep_naming_an_invalid_machine(tmp_path, monkeypatch):
    _broken_machine(tmp_path)
    monkeypatch.chdir(tmp_path)
    Path("scen.toml").write_text(dump_toml(short_scenario_dict()))
    Path("w.toml").write_text(dump_toml({"scenario": "scen.toml", "machine": "mach.toml",
                                         "grid": {"link_length": [1.0, 1.2]}}))
    code, _, err = run_cli(["sweep", "w.toml", "--out", "sw", "--quiet"])
    assert code == 2
    line = assert_one_error_line(err, "mach.toml: key 'leg[1].link_length'", "(got -1.2)")
    assert "w.toml" not in line
    assert not Path("sw").exists()


def test_long_path_keeps_the_file_name():
    """A value longer than the line's budget is cut in the middle, not at the end."""
    ref = "/" + "/".join(["a_rather_long_folder_name"] * 8) + "/mach.toml"
    line = InputError("no such machine file", file="s.toml", key="machine",
                      value=ref).one_line()
    assert line.endswith("mach.toml')")
    assert "..." in line and len(line) < 150


def test_long_missing_machine_path_on_the_command_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ref = "/" + "/".join(["nowhere_to_be_found"] * 8) + "/my_machine.toml"
    Path("scen.toml").write_text(dump_toml(short_scenario_dict(machine=ref)))
    code, _, err = run_cli(["simulate", "scen.toml", "--out", "run", "--quiet"])
    assert code == 2
    assert_one_error_line(err, "scen.toml: key 'machine'", "my_machine.toml'")


# --------------------------------------------------------------------------- 3. output paths

_UNWRITABLE = "/proc/quadcrawler-out"  # a pseudo file system: no new entries, even for root

_OUTPUT_COMMANDS = {
    "simulate": ["simulate", "pitch", "--quiet", "--out"],
    "reproduce": ["reproduce", "--quiet", "--out"],
    "export-mjcf": ["export-mjcf", "default", "-o"],
    "stability": ["stability", "default", "--out"],
    "identify": ["identify", "t.csv", "--scenario", "turn", "--out"],
    "control": ["control", "course", "--engine", "kinematic", "--quiet", "--out"],
    "sweep": ["sweep", "design", "--quiet", "--out"],
}


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux /proc")
@pytest.mark.parametrize("command", sorted(_OUTPUT_COMMANDS))
def test_unwritable_output_of_every_command(tmp_path, monkeypatch, command):
    """Every output path is probed before any work: exit 2, one line naming it."""
    monkeypatch.chdir(tmp_path)
    Path("t.csv").write_text("t\n0\n")
    target = _UNWRITABLE + (".xml" if command == "export-mjcf" else "")
    code, stdout, err = run_cli([*_OUTPUT_COMMANDS[command], target])
    assert code == 2, err
    assert stdout == ""
    assert_one_error_line(err, target, "not writable")


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="root writes into read-only folders")
def test_read_only_folder_for_export(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        code, _, err = run_cli(["export-mjcf", "default", "-o", str(folder / "m.xml")])
    finally:
        folder.chmod(0o700)
    assert code == 2
    assert_one_error_line(err, "m.xml", "not writable")
    assert list(folder.iterdir()) == []


def test_export_into_missing_folders_creates_them(tmp_path):
    out = tmp_path / "no" / "such" / "m.xml"
    code, stdout, err = run_cli(["export-mjcf", "default", "-o", str(out)])
    assert code == 0, err
    assert stdout.strip() == f"wrote {out}"
    assert out.read_text().lstrip().startswith("<mujoco")
    assert [p.name for p in out.parent.iterdir()] == ["m.xml"]


@pytest.mark.parametrize("target", ["folder", "device"])
def test_export_onto_a_folder_or_device(tmp_path, target):
    path = str(tmp_path) if target == "folder" else os.devnull
    code, _, err = run_cli(["export-mjcf", "default", "-o", path])
    assert code == 2
    assert_one_error_line(err, path)


def test_export_write_failure_leaves_nothing(tmp_path, monkeypatch):
    """A permission error while writing (after the checks) is exit 2, no temp file."""
    import errno

    import quadcrawler.engines.mujoco

    def refuse(machine, path, **kw):
        raise PermissionError(errno.EACCES, "Permission denied", str(path))

    monkeypatch.setattr(quadcrawler.engines.mujoco, "export_mjcf", refuse)
    out = tmp_path / "sub" / "m.xml"
    code, _, err = run_cli(["export-mjcf", "default", "-o", str(out)])
    assert code == 2
    assert_one_error_line(err, "m.xml", "Permission denied")
    assert list(tmp_path.iterdir()) == []  # neither the file, a temp file, nor 'sub'


def test_export_replaces_a_file_whole(tmp_path):
    out = tmp_path / "m.xml"
    out.write_text("old")
    code, _, err = run_cli(["export-mjcf", "default", "-o", str(out)])
    assert code == 0, err
    assert out.read_text().lstrip().startswith("<mujoco")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.xml"]


# --------------------------------------------------------------------------- 4. stale temps


def _stale(folder: Path, name: str, *files: str) -> Path:
    path = folder / name
    path.mkdir()
    for f in files:
        (path / f).write_text("x")
    return path


def test_stale_temporary_folders_are_cleaned_by_the_next_run(tmp_path):
    """What a killed run left beside --out goes with the next run; others' stay."""
    from quadcrawler.app.output import MARKER

    sp = tmp_path / "s.toml"
    sp.write_text(dump_toml(short_scenario_dict()))
    out = tmp_path / "run"
    dead = 999_999_999  # above any pid_max: no such process
    killed = _stale(tmp_path, f".run.tmp-{dead}-abc", MARKER, "trajectory.csv")
    swapped = _stale(tmp_path, f".run.old-{dead}-abc")
    (swapped / "previous").mkdir()
    older = _stale(tmp_path, ".run.tmp-k2j4h5", MARKER)  # no pid: an older version's
    running = _stale(tmp_path, f".run.tmp-{os.getppid()}-abc", MARKER)  # still writing
    foreign = _stale(tmp_path, ".run.tmp-notes", "mine.txt")  # not quadcrawler's
    other = _stale(tmp_path, f".other.tmp-{dead}-abc", MARKER)  # another output's
    code, _, err = run_cli(["simulate", str(sp), "--out", str(out), "--quiet", "--no-plots"])
    assert code == 0, err
    for gone in (killed, swapped, older):
        assert not gone.exists(), gone
    for kept in (running, foreign, other):
        assert kept.exists(), kept
    assert (out / "trajectory.csv").is_file()


def test_stale_temporary_file_is_cleaned_by_the_next_export(tmp_path):
    stale = tmp_path / ".m.xml.tmp-999999999-abc"
    stale.write_text("half a file")
    mine = tmp_path / ".m.xml.tmp-notes"  # no process id: not quadcrawler's
    mine.write_text("keep me")
    code, _, err = run_cli(["export-mjcf", "default", "-o", str(tmp_path / "m.xml")])
    assert code == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == [".m.xml.tmp-notes", "m.xml"]


def test_crash_while_plotting_leaves_no_temporary_folder(tmp_path, monkeypatch):
    import quadcrawler.viz.plots

    def crash(*args, **kw):
        raise FloatingPointError("overflow in a plot")

    monkeypatch.setattr(quadcrawler.viz.plots, "write_run_plots", crash)
    sp = tmp_path / "s.toml"
    sp.write_text(dump_toml(short_scenario_dict()))
    out = tmp_path / "run"
    with pytest.raises(FloatingPointError):
        run_cli(["simulate", str(sp), "--out", str(out), "--quiet"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


# --------------------------------------------------------------------------- 2. trajectory CSVs

_HEADER = ",".join(CSV_COLUMNS)


def _row(t: float) -> list[str]:
    values = {c: "0" for c in CSV_COLUMNS}
    values.update(t=repr(t), z="1", vx="0.1", **{f"alpha{i}": "1" for i in range(1, 5)},
                  **{f"sprocket_rate{i}": "1" for i in range(1, 5)})
    return [values[c] for c in CSV_COLUMNS]


def _csv(rows: list[list[str]], header: str = _HEADER) -> str:
    return "\n".join([header, *(",".join(r) for r in rows)]) + "\n"


def _good_rows(n: int = 12) -> list[list[str]]:
    return [_row(0.1 * k) for k in range(n)]


def _with(rows: list[list[str]], r: int, column: str, value: str) -> list[list[str]]:
    rows = [list(x) for x in rows]
    rows[r - 1][CSV_COLUMNS.index(column)] = value
    return rows


_CSV_CASES = {
    "empty": ("", None),
    "header-only": (_csv([]), "row[1]"),
    "short-row": (_csv([*_good_rows(3), _row(0.3)[:-1]]), "row[4]"),
    "long-row": (_csv([_row(0.0), [*_row(0.1), "7"]]), "row[2]"),
    "missing-column": (_csv([r[:-1] for r in _good_rows()], _HEADER.rsplit(",", 1)[0]),
                       "residual"),
    "text-in-number": (_csv(_with(_good_rows(), 5, "vx", "fast")), "row[5].vx"),
    "empty-field": (_csv(_with(_good_rows(), 2, "alpha3", "")), "row[2].alpha3"),
    "nan-row": (_csv([*_good_rows(4), ["nan"] * len(CSV_COLUMNS)]), "row[5].t"),
    "inf-value": (_csv(_with(_good_rows(), 7, "wz", "inf")), "row[7].wz"),
    "absurd-value": (_csv(_with(_good_rows(), 3, "sprocket_rate2", "1e300")),
                     "row[3].sprocket_rate2"),
    "time-repeats": (_csv(_with(_good_rows(), 4, "t", "0.2")), "row[4].t"),
    "time-goes-back": (_csv(_with(_good_rows(), 9, "t", "-1")), "row[9].t"),
    "duplicate-column": (_csv(_good_rows(), _HEADER.replace("vy", "vx")), "vx"),
    "too-few-rows": (_csv(_good_rows(5)), "t"),
    "binary": (b"\xff\xfe\x00garbage", None),
}


@pytest.mark.parametrize("case", sorted(_CSV_CASES))
def test_identify_malformed_csv_names_file_row_and_column(tmp_path, case):
    content, key = _CSV_CASES[case]
    path = tmp_path / "measured.csv"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    out = tmp_path / "id"
    code, stdout, err = run_cli(["identify", str(path), "--scenario", "turn", "--out", str(out)])
    assert code == 2, err
    assert stdout == ""
    needles = ["measured.csv"] + ([f"key '{key}'"] if key else [])
    assert_one_error_line(err, *needles)
    assert not out.exists() and leftovers(out) == []


def test_identify_well_formed_csv_still_fits(tmp_path):
    path = tmp_path / "measured.csv"
    path.write_text(_csv(_good_rows()))
    code, stdout, err = run_cli(["identify", str(path), "--scenario", "turn", "--out",
                                 str(tmp_path / "id")])
    assert code == 0, err
    assert "12 rows" in stdout
    assert (tmp_path / "id" / "identified.json").is_file()


def test_read_trajectory_csv_round_trip(tmp_path):
    """What the simulator writes reads back, extra columns included."""
    from quadcrawler.engines.kinematic import simulate

    result = simulate(load_scenario(tmp_path_scenario(tmp_path)), progress=False)
    path = tmp_path / "t.csv"
    result.trajectory.write_csv(path)
    cols = read_trajectory_csv(path)
    assert set(CSV_COLUMNS) | {"beta1", "gap4"} <= set(cols)
    np.testing.assert_allclose(cols["t"], result.trajectory.t, rtol=1e-9, atol=1e-12)


def tmp_path_scenario(folder: Path) -> Path:
    path = folder / "s.toml"
    path.write_text(dump_toml(short_scenario_dict()))
    return path


# --------------------------------------------------------------------------- 4. absurd values

_RATES = {"alpha_rate_deg_s": MAX_JOINT_RATE_DEG_S, "sprocket_rate": MAX_SPROCKET_RATE,
          "forward_speed": MAX_FORWARD_SPEED}


def _rate_inputs(kind: str, value: float) -> dict:
    time = [0.0, 0.05, 0.1]
    zero = [[0.0] * 4] * 3
    if kind == "alpha_rate_deg_s":
        rows = [[value, -value, value, -value], [-value, value, -value, value], [0.0] * 4]
        return {"time": time, "alpha_rate_deg_s": rows, "sprocket": "coordinated"}
    if kind == "sprocket_rate":
        rows = [[value, -value, value, value], [-value, value, value, -value], [0.0] * 4]
        return {"time": time, "alpha_rate_deg_s": zero, "sprocket_rate": rows}
    return {"time": time, "alpha_rate_deg_s": zero, "sprocket": "coordinated",
            "forward_speed": [value, -value, 0.0]}


@pytest.mark.parametrize("kind", sorted(_RATES))
@pytest.mark.parametrize("value", [1.0001, 1e3, 1e300], ids=["just-over", "x1000", "1e300"])
def test_rates_beyond_the_physical_bounds_exit_2(tmp_path, kind, value):
    sp = tmp_path / "s.toml"
    sp.write_text(dump_toml(short_scenario_dict(duration=0.1, inputs=_rate_inputs(
        kind, value * _RATES[kind]))))
    out = tmp_path / "run"
    code, _, err = run_cli(["simulate", str(sp), "--out", str(out), "--quiet"])
    assert code == 2, err
    assert_one_error_line(err, "s.toml", f"key 'inputs.{kind}[0]", f"{_RATES[kind]:g}")
    assert not out.exists() and leftovers(out) == []


@pytest.mark.parametrize(
    ("kind", "engine"),
    [(k, e) if (k, e) == ("sprocket_rate", "kinematic") else
     pytest.param(k, e, marks=pytest.mark.slow)  # one case in the edit loop
     for k in sorted(_RATES) for e in ("kinematic", "mujoco")])
def test_rates_at_the_bounds_run(tmp_path, kind, engine):
    """At the bounds, every solve returns (no LinAlgError) and the outputs are finite."""
    if engine == "mujoco":
        pytest.importorskip("mujoco")
    sp = tmp_path / "s.toml"
    sp.write_text(dump_toml(short_scenario_dict(duration=0.1, inputs=_rate_inputs(
        kind, _RATES[kind]))))
    out = tmp_path / "run"
    code, _, err = run_cli(["simulate", str(sp), "--out", str(out), "--quiet", "--engine",
                            engine])
    assert code == 0, err
    assert "Traceback" not in err
    _, table = _read(out / "trajectory.csv")
    assert np.all(np.isfinite(table))


def _read(path: Path) -> tuple[list[str], np.ndarray]:
    header = path.read_text().splitlines()[0].split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


@pytest.mark.parametrize(
    ("where", "key", "value"),
    [
        ("machine", "leg[2].link_length", 1e6),
        ("machine", "leg[1].sprocket_radius", 1e-300),
        ("machine", "platform.mass", 1e300),
        ("machine", "leg[3].hip", [1e12, 1.0, -0.4]),
        ("scenario", "initial.position", [1e300, 0.0]),
        ("scenario", "initial.rpy_deg", [1e300, 0.0, 0.0]),
        ("scenario", "duration", 1e300),
    ],
)
def test_absurd_machine_and_scenario_values_exit_2(tmp_path, monkeypatch, where, key, value):
    machine = default_machine_dict()
    scenario = short_scenario_dict(machine="m.toml")
    data = machine if where == "machine" else scenario
    node, path = data, key.replace("]", "").replace("[", ".").split(".")
    for part in path[:-1]:
        node = node[int(part) - 1] if part.isdigit() else node[part]
    node[path[-1]] = value
    (tmp_path / "m.toml").write_text(dump_toml(machine))
    (tmp_path / "s.toml").write_text(dump_toml(scenario))
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(["simulate", "s.toml", "--out", "run", "--quiet"])
    assert code == 2, err
    assert_one_error_line(err, f"{where[0]}.toml: key '{key}")
    assert not Path("run").exists()


@pytest.mark.parametrize(
    ("argv", "key"),
    [
        (["stability", "default", "--rpy-deg", "1e308", "0", "0"], "--rpy-deg"),
        (["stability", "default", "--rpy-deg", "0", "0", "181"], "--rpy-deg"),
        (["stability", "default", "--alpha-deg", "1e308", "60", "60", "60"], "--alpha-deg"),
        (["control", "course", "--duration", "1e308"], "--duration"),
        (["bench", "--repeat", "1000000000"], "--repeat"),
    ],
)
def test_absurd_arguments_exit_2(tmp_path, argv, key):
    out = tmp_path / "out"
    code, _, err = run_cli([*argv] + ([] if argv[0] == "bench" else ["--out", str(out)]))
    assert code == 2, err
    assert_one_error_line(err, "<argument>", f"key '{key}'")
    assert not out.exists() and leftovers(out) == []


def test_solves_never_raise_on_non_finite_matrices():
    from quadcrawler.model import lstsq_min_norm

    for A in (np.full((12, 6), np.nan), np.full((12, 6), np.inf), np.full((12, 6), 1e308)):
        x, rank, cond = lstsq_min_norm(A, np.ones(12))
        assert x.shape == (6,) and np.all(np.isfinite(x))
        assert rank <= 6
    x, rank, cond = lstsq_min_norm(np.full((12, 6), np.nan), np.ones(12))
    assert rank == 0 and cond == float("inf") and not np.any(x)


# --------------------------------------------------------------------------- 4. within the bounds

_RATE = st.floats(-MAX_JOINT_RATE_DEG_S, MAX_JOINT_RATE_DEG_S)
_SPROCKET = st.floats(-MAX_SPROCKET_RATE, MAX_SPROCKET_RATE)
_SPEED = st.floats(-MAX_FORWARD_SPEED, MAX_FORWARD_SPEED)
_EXTREME = st.sampled_from([0.0, 1.0, -1.0])


def _edge(strategy: st.SearchStrategy, bound: float) -> st.SearchStrategy:
    """Values in the range, often at its ends."""
    return st.one_of(strategy, _EXTREME.map(lambda s: s * bound))


@pytest.mark.slow
@settings(max_examples=100, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(
    rates=st.lists(st.lists(_edge(_RATE, MAX_JOINT_RATE_DEG_S), min_size=4, max_size=4),
                   min_size=3, max_size=3),
    sprockets=st.one_of(st.none(), st.lists(st.lists(_edge(_SPROCKET, MAX_SPROCKET_RATE),
                                                     min_size=4, max_size=4),
                                            min_size=3, max_size=3)),
    speeds=st.lists(_edge(_SPEED, MAX_FORWARD_SPEED), min_size=3, max_size=3),
    rpy=st.lists(st.floats(-30.0, 30.0), min_size=3, max_size=3),
    link=st.sampled_from([0.3, 1.2, 5.0, 50.0]),
    radius=st.sampled_from([1e-3, 0.3, 2.0]),
)
def test_no_solve_raises_within_the_bounds(rates, sprockets, speeds, rpy, link, radius):
    """Any input within the accepted ranges runs to the end with finite outputs.

    Through the Python API (the CLI's plots make it 2 s an example);
    ``test_rates_at_the_bounds_run`` covers the command with its plots.
    """
    from quadcrawler.engines.kinematic import simulate

    machine = default_machine_dict()
    machine.pop("hydraulics")  # defaults fitted to whatever links are drawn
    machine["crawler"]["sprocket_radius"] = radius
    for leg in machine["leg"]:
        leg["link_length"] = link
    inputs: dict = {"time": [0.0, 0.02, 0.04], "alpha_rate_deg_s": rates}
    if sprockets is None:
        inputs.update(sprocket="coordinated", forward_speed=speeds)
    else:
        inputs["sprocket_rate"] = sprockets
    scenario = short_scenario_dict(machine="m.toml", duration=0.05, inputs=inputs)
    scenario["initial"]["rpy_deg"] = rpy
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "m.toml").write_text(dump_toml(machine))
        (folder / "s.toml").write_text(dump_toml(scenario))
        loaded = load_scenario(folder / "s.toml")  # accepted: all within the ranges
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # joint limits and contact warnings are expected
        result = simulate(loaded, progress=False)
    assert np.all(np.isfinite(result.trajectory.table()))
    assert result.trajectory.t.size == loaded.n_steps + 1
