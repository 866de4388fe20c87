"""The ``quadcrawler`` command (conventions sections 5-6): outputs, bad input, argument errors.

Bad input must end with exit status 2 and exactly one stderr line naming the
file and the key (and the value), no traceback, and nothing partial in the
output folder: a new folder is not created, an existing one is untouched,
and no ``.DIR.tmp-*`` folder is left beside it.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import os
import string
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from quadcrawler import load_machine, load_scenario
from quadcrawler.app.cli import main
from quadcrawler.errors import InputError

from conftest import default_machine_dict, dump_toml, get_path, key_paths, table_paths

SPEC_COLUMNS = (
    "t,x,y,z,roll,pitch,yaw,vx,vy,vz,wx,wy,wz,alpha1,alpha2,alpha3,alpha4,"
    "alpha_rate1,alpha_rate2,alpha_rate3,alpha_rate4,"
    "sprocket_rate1,sprocket_rate2,sprocket_rate3,sprocket_rate4,residual"
).split(",")

METRIC_KEYS = (
    "duration_s", "max_abs_roll_deg", "max_abs_pitch_deg", "max_residual_m_s",
    "wall_time_s", "realtime_factor", "joint_limit_events",
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- helpers





def short_scenario_dict(**over: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "machine": "default",
        "duration": 0.05,
        "dt": 0.01,
        "initial": {"alpha_deg": [60.0, 60.0, 60.0, 60.0]},
        "terrain": {"kind": "flat"},
        "inputs": {
            "time": [0.0, 0.05],
            "alpha_rate_deg_s": [[2.0, 2.0, -2.0, -2.0], [2.0, 2.0, -2.0, -2.0]],
            "sprocket": "coordinated",
            "forward_speed": [0.0, 0.1],
        },
    }
    data.update(over)
    return data


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``main(argv)`` with its exit status (SystemExit included), stdout and stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return code, out.getvalue(), err.getvalue()


def snapshot(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else b"<dir>")
        for p in sorted(folder.rglob("*"))
    }


def leftovers(out: Path) -> list[str]:
    """Temporary folders of an atomic write left beside ``out``."""
    return sorted(
        p.name for p in out.parent.iterdir()
        if p.name.startswith(f".{out.name}.tmp-") or p.name.startswith(f".{out.name}.old-")
    )


def assert_one_error_line(err: str, *needles: str) -> str:
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, f"expected one stderr line, got {lines!r}"
    line = lines[0]
    assert line.startswith("quadcrawler"), line
    assert "error" in line
    for needle in needles:
        assert needle in line, f"{needle!r} not in {line!r}"
    return line


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, encoding="utf-8") as fh:
        header = fh.readline().rstrip("\n").split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def write_case(tmp: Path, machine: dict | bytes | None, scenario: dict | bytes) -> Path:
    """Write ``m.toml`` (when given) and ``s.toml`` into ``tmp``; return the scenario path."""
    if machine is not None:
        (tmp / "m.toml").write_bytes(
            machine if isinstance(machine, bytes) else dump_toml(machine).encode()
        )
    sp = tmp / "s.toml"
    sp.write_bytes(scenario if isinstance(scenario, bytes) else dump_toml(scenario).encode())
    return sp


# --------------------------------------------------------------------------- success


@pytest.mark.slow
def test_simulate_shipped_scenario(tmp_path):
    out = tmp_path / "pitch-run"
    code, stdout, stderr = run_cli(["simulate", "pitch", "--out", str(out), "--quiet"])
    assert code == 0, stderr
    assert "Traceback" not in stderr
    assert stdout == ""
    header, data = read_csv(out / "trajectory.csv")
    assert header[: len(SPEC_COLUMNS)] == SPEC_COLUMNS
    assert len(set(header)) == len(header)
    s = load_scenario("pitch")
    assert data.shape == (s.n_steps + 1, len(header))
    col = {name: data[:, k] for k, name in enumerate(header)}
    np.testing.assert_allclose(col["t"], np.arange(s.n_steps + 1) * s.dt, atol=1e-9)
    assert np.all(np.isfinite(data))
    np.testing.assert_allclose(col["alpha1"][0], math.radians(60.0), atol=1e-9)
    assert np.max(np.abs(col["pitch"])) > math.radians(1.0)  # it does pitch

    metrics = json.loads((out / "metrics.json").read_text())
    for key in METRIC_KEYS:
        assert key in metrics
    assert metrics["duration_s"] == pytest.approx(s.duration)
    assert metrics["max_abs_pitch_deg"] == pytest.approx(
        math.degrees(np.max(np.abs(col["pitch"]))), rel=1e-6)
    assert metrics["max_abs_roll_deg"] == pytest.approx(
        math.degrees(np.max(np.abs(col["roll"]))), rel=1e-6, abs=1e-9)
    assert metrics["max_residual_m_s"] == pytest.approx(np.max(col["residual"]), rel=1e-6,
                                                        abs=1e-12)
    assert metrics["wall_time_s"] >= 0.0
    assert metrics["realtime_factor"] is None or metrics["realtime_factor"] > 0.0
    assert metrics["joint_limit_events"] == []

    pngs = sorted(out.glob("*.png"))
    assert pngs
    for p in pngs:
        assert p.read_bytes()[:8] == PNG_MAGIC
    assert leftovers(out) == []


def test_simulate_scenario_file_prints_summary(tmp_path):
    sp = write_case(tmp_path, None, short_scenario_dict())
    out = tmp_path / "run"
    code, stdout, stderr = run_cli(["simulate", str(sp), "--out", str(out)])
    assert code == 0, stderr
    assert stderr == ""
    assert str(out) in stdout
    header, data = read_csv(out / "trajectory.csv")
    assert header[:26] == SPEC_COLUMNS
    assert data.shape[0] == 6
    assert {"trajectory.csv", "metrics.json", "twist.png", "pose.png", "inputs.png",
            "joints.png"} <= {p.name for p in out.iterdir()}


def test_simulate_user_machine_relative_to_scenario(tmp_path, monkeypatch):
    machine = default_machine_dict()
    machine["name"] = "narrow"
    for leg, y in zip(machine["leg"], (0.7, -0.7, 0.7, -0.7), strict=True):
        leg["hip"][1] = y
        leg["link_length"] = 1.0
    machine["leg"][2]["direction"] = "forward"
    case = tmp_path / "case"
    case.mkdir()
    sp = write_case(case, machine, short_scenario_dict(machine="m.toml"))
    monkeypatch.chdir(tmp_path)
    code, _, stderr = run_cli(["simulate", "case/s.toml", "--out", "run", "--quiet",
                               "--no-plots"])
    assert code == 0, stderr
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["machine"] == "narrow"
    assert sp.exists()


def test_joint_limit_warning_and_event(tmp_path):
    data = short_scenario_dict(duration=0.1, dt=0.01)
    data["initial"]["alpha_deg"] = [84.0, 60.0, 21.0, 60.0]
    # a warped stance: keep it as given (no settling) and let only the pose follow
    data["initial"]["settle"] = False
    data["contact"] = {"correction": "pose"}
    data["inputs"] = {
        "time": [0.0, 0.1],
        "alpha_rate_deg_s": [[50.0, 0.0, -50.0, 0.0]] * 2,
        "sprocket": "coordinated",
    }
    sp = write_case(tmp_path, None, data)
    out = tmp_path / "run"
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out), "--quiet", "--no-plots"])
    assert code == 0
    assert "Traceback" not in stderr
    lines = stderr.splitlines()
    assert all(ln.startswith("quadcrawler: warning:") for ln in lines), stderr
    warn = [ln for ln in lines if "limit" in ln]
    assert len(warn) == 2, stderr
    assert any("leg 1" in ln and "upper" in ln for ln in warn)
    assert any("leg 3" in ln and "lower" in ln for ln in warn)

    events = json.loads((out / "metrics.json").read_text())["joint_limit_events"]
    by_leg = {e["leg"]: e for e in events}
    assert set(by_leg) == {1, 3}
    assert by_leg[1]["limit"] == "upper"
    assert by_leg[1]["angle_deg"] == pytest.approx(85.0)
    assert by_leg[3]["limit"] == "lower"
    assert by_leg[3]["angle_deg"] == pytest.approx(20.0)
    for e in events:
        assert 0.0 < e["t_start_s"] <= e["t_end_s"] == pytest.approx(0.1)

    header, table = read_csv(out / "trajectory.csv")
    col = {name: table[:, k] for k, name in enumerate(header)}
    hi, lo = math.radians(85.0), math.radians(20.0)
    assert np.all(col["alpha1"] <= hi + 1e-9)
    assert np.all(col["alpha3"] >= lo - 1e-9)
    assert col["alpha1"][-1] == pytest.approx(hi, abs=1e-9)
    assert col["alpha3"][-1] == pytest.approx(lo, abs=1e-9)
    assert col["alpha_rate1"][-1] == 0.0 and col["alpha_rate3"][-1] == 0.0
    # held at the limit from when it got there to the end
    held = np.flatnonzero(np.abs(col["alpha1"] - hi) < 1e-9)
    assert held.size >= 5 and np.all(np.diff(held) == 1) and held[-1] == len(table) - 1
    # the legs not pushed stay where they were
    np.testing.assert_allclose(col["alpha2"], math.radians(60.0), atol=1e-9)
    np.testing.assert_allclose(col["alpha4"], math.radians(60.0), atol=1e-9)


def test_list_verb():
    code, stdout, stderr = run_cli(["list"])
    assert code == 0 and stderr == ""
    assert "default" in stdout
    for name in ("pitch", "roll", "heave", "drive"):
        assert name in stdout


# --------------------------------------------------------------------------- bad input


def setp(path: tuple, value: Any) -> Callable[[dict], dict]:
    def change(d: dict) -> dict:
        d = copy.deepcopy(d)
        node = d
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
        return d
    return change


def delp(path: tuple) -> Callable[[dict], dict]:
    def change(d: dict) -> dict:
        d = copy.deepcopy(d)
        node = d
        for k in path[:-1]:
            node = node[k]
        del node[path[-1]]
        return d
    return change


NAN, INF = math.nan, math.inf

# (id, broken file "m" or "s", change: bytes or dict -> dict, key shown, value shown)
BAD_CASES: list[tuple[str, str, Any, str | None, str | None]] = [
    # machine file
    ("m-malformed", "m", b"[platform\nmass = 1\n", None, None),
    ("m-duplicate-key", "m", b"name = 'a'\nname = 'b'\n", None, None),
    ("m-binary", "m", bytes(range(256)) * 4, None, None),
    ("m-nul", "m", b"\x00\x00\x00\x00", None, None),
    ("m-wrong-type", "m", setp(("platform", "mass"), "heavy"), "platform.mass", "'heavy'"),
    ("m-bool", "m", setp(("platform", "mass"), True), "platform.mass", "True"),
    ("m-table-type", "m", setp(("platform",), 3.0), "platform", "3.0"),
    ("m-negative", "m", setp(("leg", 1, "link_length"), -1.5), "leg[2].link_length", "-1.5"),
    ("m-zero", "m", setp(("crawler", "sprocket_radius"), 0.0), "crawler.sprocket_radius", "0.0"),
    ("m-nan", "m", setp(("platform", "size"), [NAN, 2.0, 0.8]), "platform.size[0]", "nan"),
    ("m-inf", "m", setp(("leg", 0, "hip"), [1.5, INF, -0.4]), "leg[1].hip[1]", "inf"),
    ("m-neg-inf", "m", setp(("platform", "mass"), -INF), "platform.mass", "-inf"),
    ("m-short-list", "m", setp(("leg", 3, "hip"), [1.0, 2.0]), "leg[4].hip", "[1.0, 2.0]"),
    ("m-long-list", "m", setp(("platform", "size"), [1.0, 2.0, 3.0, 4.0]), "platform.size",
     "[1.0, 2.0, 3.0, 4.0]"),
    ("m-unknown-dym", "m", setp(("platform", "mas"), 1.0), "platform.mas", "did you mean 'mass'"),
    ("m-unknown-top", "m", setp(("legs",), []), "legs", "did you mean 'leg'"),
    ("m-missing-key", "m", delp(("leg", 2, "link_length")), "leg[3].link_length", None),
    ("m-three-legs", "m", lambda d: {**d, "leg": d["leg"][:3]}, "leg", None),
    ("m-direction", "m", setp(("leg", 0, "direction"), "forwards"), "leg[1].direction",
     "'forwards'"),
    ("m-leg-order", "m", lambda d: {**d, "leg": [d["leg"][i] for i in (1, 0, 2, 3)]},
     "leg[1].hip", None),
    ("m-limits-reversed", "m", setp(("leg", 1, "alpha_limits_deg"), [85.0, 20.0]),
     "leg[2].alpha_limits_deg", "[85.0, 20.0]"),
    ("m-outrigger-outside", "m", setp(("leg", 0, "outrigger"), 0.9), "leg[1].outrigger", "0.9"),
    # scenario file
    ("s-malformed", "s", b"duration = = 1\n", None, None),
    ("s-unclosed-array", "s", b"duration = 1\n[inputs]\ntime = [0, 1\n", None, None),
    ("s-binary", "s", bytes(range(255, -1, -1)), None, None),
    ("s-not-utf8", "s", "duration = 1 # caf\u00e9\n".encode("latin-1"), None, None),
    ("s-empty", "s", b"", "duration", None),
    ("s-machine-missing", "s", setp(("machine",), "nowhere.toml"), "machine", "'nowhere.toml'"),
    ("s-machine-type", "s", setp(("machine",), 1), "machine", "1"),
    ("s-duration-type", "s", setp(("duration",), "long"), "duration", "'long'"),
    ("s-duration-negative", "s", setp(("duration",), -1.0), "duration", "-1.0"),
    ("s-duration-nan", "s", setp(("duration",), NAN), "duration", "nan"),
    ("s-dt-inf", "s", setp(("dt",), INF), "dt", "inf"),
    ("s-dt-divide", "s", setp(("dt",), 0.03), "dt", "0.03"),
    ("s-alpha-outside", "s", setp(("initial", "alpha_deg"), [60, 60, 95, 60]),
     "initial.alpha_deg[2]", "95"),
    ("s-alpha-length", "s", setp(("initial", "alpha_deg"), [60, 60, 60]), "initial.alpha_deg",
     "[60, 60, 60]"),
    ("s-alpha-nan", "s", setp(("initial", "alpha_deg"), [60, NAN, 60, 60]),
     "initial.alpha_deg[1]", "nan"),
    ("s-missing-initial", "s", delp(("initial",)), "initial", None),
    ("s-row-of-three", "s", setp(("inputs", "alpha_rate_deg_s"), [[0, 0, 0, 0], [0, 0, 0]]),
     "inputs.alpha_rate_deg_s[1]", "[0, 0, 0]"),
    ("s-time-decreasing", "s", setp(("inputs", "time"), [0.05, 0.0]), "inputs.time",
     "[0.05, 0.0]"),
    ("s-rows-vs-time", "s", setp(("inputs", "alpha_rate_deg_s"), [[0, 0, 0, 0]] * 3),
     "inputs.alpha_rate_deg_s", None),
    ("s-speed-vs-time", "s", setp(("inputs", "forward_speed"), [0.0]),
     "inputs.forward_speed", None),
    ("s-both-sprocket", "s", setp(("inputs", "sprocket_rate"), [[0, 0, 0, 0]] * 2),
     "inputs.sprocket_rate", None),
    ("s-no-sprocket", "s", delp(("inputs", "sprocket")), "inputs.sprocket", None),
    ("s-sprocket-dym", "s", setp(("inputs", "sprocket"), "coordinatd"), "inputs.sprocket",
     "did you mean 'coordinated'"),
    ("s-terrain-kind", "s", setp(("terrain", "kind"), "hilly"), "terrain.kind", "'hilly'"),
    ("s-unknown-dym", "s", setp(("durration",), 1.0), "durration", "did you mean 'duration'"),
    ("s-unknown-initial", "s", setp(("initial", "rpy"), [0, 0, 0]), "initial.rpy",
     "did you mean 'rpy_deg'"),
]


def make_bad_case(tmp: Path, which: str, change: Any) -> tuple[Path, str]:
    """Files for one case; returns the scenario path and the name of the broken file."""
    machine: Any = default_machine_dict()
    scenario: Any = short_scenario_dict(machine="m.toml")
    if which == "m":
        machine = change if isinstance(change, bytes) else change(machine)
    else:
        scenario = change if isinstance(change, bytes) else change(scenario)
    return write_case(tmp, machine, scenario), ("m.toml" if which == "m" else "s.toml")


@pytest.mark.parametrize(
    ("which", "change", "key", "value"),
    [c[1:] for c in BAD_CASES],
    ids=[c[0] for c in BAD_CASES],
)
def test_bad_input_exits_2_one_line(tmp_path, which, change, key, value):
    sp, broken = make_bad_case(tmp_path, which, change)
    out = tmp_path / "out"
    code, stdout, stderr = run_cli(["simulate", str(sp), "--out", str(out)])
    assert code == 2
    needles = [broken] + ([f"'{key}'"] if key else []) + ([value] if value else [])
    assert_one_error_line(stderr, *needles)
    assert stdout == ""
    assert not out.exists()
    assert leftovers(out) == []


@pytest.mark.parametrize(
    ("which", "change", "key", "value"),
    [c[1:] for c in BAD_CASES[::6]],
    ids=[c[0] for c in BAD_CASES[::6]],
)
def test_bad_input_leaves_existing_output_untouched(tmp_path, which, change, key, value):
    out = tmp_path / "out"
    (out / "sub").mkdir(parents=True)
    (out / "keep.txt").write_text("previous run")
    (out / "sub" / "trajectory.csv").write_text("t\n0\n")
    before = snapshot(out)
    sp, _ = make_bad_case(tmp_path, which, change)
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out)])
    assert code == 2
    assert_one_error_line(stderr)
    assert snapshot(out) == before
    assert leftovers(out) == []


def test_missing_scenario_file(tmp_path):
    out = tmp_path / "out"
    code, _, stderr = run_cli(["simulate", str(tmp_path / "nope.toml"), "--out", str(out)])
    assert code == 2
    assert_one_error_line(stderr, "nope.toml")
    assert not out.exists()


def test_unknown_shipped_name(tmp_path):
    out = tmp_path / "out"
    code, _, stderr = run_cli(["simulate", "pich", "--out", str(out)])
    assert code == 2
    assert_one_error_line(stderr, "pich", "pitch")
    assert not out.exists()


def test_scenario_is_a_folder(tmp_path):
    (tmp_path / "s.toml").mkdir()
    out = tmp_path / "out"
    code, _, stderr = run_cli(["simulate", str(tmp_path / "s.toml"), "--out", str(out)])
    assert code == 2
    assert_one_error_line(stderr, "s.toml")
    assert not out.exists()


def test_out_is_an_existing_file(tmp_path):
    sp = write_case(tmp_path, None, short_scenario_dict())
    out = tmp_path / "out"
    out.write_text("not a folder")
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out)])
    assert code == 2
    assert_one_error_line(stderr, "out")
    assert out.read_text() == "not a folder"
    assert leftovers(out) == []


@pytest.mark.slow
def test_out_parents_are_created(tmp_path):
    """A fresh checkout has no runs/ folder: `--out runs/x` creates it."""
    sp = write_case(tmp_path, None, short_scenario_dict())
    out = tmp_path / "no" / "such" / "out"
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out), "--quiet"])
    assert code == 0, stderr
    assert (out / "trajectory.csv").is_file()


def test_out_parent_is_a_file(tmp_path):
    sp = write_case(tmp_path, None, short_scenario_dict())
    (tmp_path / "plain.txt").write_text("x")
    out = tmp_path / "plain.txt" / "out"
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out)])
    assert code == 2
    assert_one_error_line(stderr, str(out))


def test_created_parents_are_removed_on_failure(tmp_path, monkeypatch):
    import quadcrawler.viz.plots

    def broken(*args, **kw):
        raise RuntimeError("disk full")

    monkeypatch.setattr(quadcrawler.viz.plots, "write_run_plots", broken)
    sp = write_case(tmp_path, None, short_scenario_dict())
    out = tmp_path / "no" / "such" / "out"
    with pytest.raises(RuntimeError):
        run_cli(["simulate", str(sp), "--out", str(out), "--quiet"])
    assert not (tmp_path / "no").exists()


def test_video_needs_mujoco(tmp_path):
    sp = write_case(tmp_path, None, short_scenario_dict())
    out = tmp_path / "out"
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out), "--video"])
    assert code == 2
    assert_one_error_line(stderr, "--video")
    assert not out.exists()


@pytest.mark.parametrize(("duration", "key"), [(1e8, "dt"), (1e307, "duration")])
def test_overflowing_step_count_exits_2(tmp_path, duration, key):
    """Too many steps names dt; an absurd duration (beyond +-1e9) names the duration."""
    sp = write_case(tmp_path, None, short_scenario_dict(duration=duration))
    out = tmp_path / "out"
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out)])
    assert code == 2
    assert_one_error_line(stderr, "s.toml", f"key '{key}'")


def test_huge_integer_exits_2(tmp_path):
    sp = write_case(tmp_path, None, b"duration = 1" + b"0" * 400 + b"\n")
    out = tmp_path / "out"
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out)])
    assert code == 2
    assert_one_error_line(stderr, "s.toml", "duration")


def test_deeply_nested_toml_exits_2(tmp_path):
    sp = write_case(tmp_path, None, b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n")
    out = tmp_path / "out"
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out)])
    assert code == 2
    assert_one_error_line(stderr, "s.toml")


# --------------------------------------------------------------------------- arguments


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        ([], "verb"),
        (["frobnicate"], "frobnicate"),
        (["simulate", "pitch"], "--out"),
        (["simulate", "--out", "OUT"], "scenario"),
        (["simulate", "pitch", "--out", "OUT", "--engine", "warp"], "warp"),
        (["simulate", "pitch", "--out", "OUT", "--bogus"], "--bogus"),
        (["simulate", "pitch", "--out"], "--out"),
        (["bench", "--repeat", "x"], "--repeat"),
        (["bench", "--repeat", "0"], "--repeat"),
    ],
    ids=["no-verb", "unknown-verb", "missing-out", "missing-scenario", "bad-engine",
         "unknown-option", "out-without-value", "repeat-not-int", "repeat-zero"],
)
def test_argument_errors(tmp_path, argv, needle):
    out = tmp_path / "out"
    argv = [str(out) if a == "OUT" else a for a in argv]
    code, stdout, stderr = run_cli(argv)
    assert code == 2
    assert_one_error_line(stderr, needle)
    assert stdout == ""
    assert not out.exists()


# --------------------------------------------------------------------------- output folder


def test_existing_output_replaced_whole_on_success(tmp_path):
    out = tmp_path / "out"
    (out / "old-sub").mkdir(parents=True)
    (out / "stale.txt").write_text("old")
    (out / "old-sub" / "x.png").write_bytes(b"old")
    (out / "trajectory.csv").write_text("old,csv\n")
    (out / ".quadcrawler-output").write_text("")  # an earlier run's folder
    sp = write_case(tmp_path, None, short_scenario_dict())
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out), "--quiet", "--no-plots"])
    assert code == 0, stderr
    names = {p.name for p in out.iterdir()}
    assert "stale.txt" not in names and "old-sub" not in names
    assert {"trajectory.csv", "metrics.json"} <= names
    header, _ = read_csv(out / "trajectory.csv")
    assert header[:26] == SPEC_COLUMNS
    assert leftovers(out) == []


def test_foreign_non_empty_folder_is_not_replaced(tmp_path):
    """A non-empty folder that quadcrawler did not write is refused, not deleted."""
    out = tmp_path / "mydata"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    sp = write_case(tmp_path, None, short_scenario_dict())
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out), "--quiet"])
    assert code == 2 and "not written by quadcrawler" in stderr
    assert len(stderr.strip().splitlines()) == 1
    assert (out / "precious.txt").read_text() == "keep me"


def test_rerun_into_same_folder(tmp_path):
    sp = write_case(tmp_path, None, short_scenario_dict())
    out = tmp_path / "out"
    for _ in range(2):
        code, _, stderr = run_cli(["simulate", str(sp), "--out", str(out), "--quiet",
                                   "--no-plots"])
        assert code == 0, stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "s.toml"]


@pytest.mark.parametrize("existing", [False, True], ids=["new", "existing"])
@pytest.mark.parametrize(
    ("exc", "code"),
    [(InputError("cannot plot", file="<plot>", key="k"), 2), (KeyboardInterrupt(), 130)],
    ids=["input-error", "interrupt"],
)
def test_failure_while_writing_leaves_nothing(tmp_path, monkeypatch, existing, exc, code):
    import quadcrawler.viz.plots

    def broken(traj, folder, *args, **kw):
        (Path(folder) / "half.png").write_bytes(b"partial")
        raise exc

    monkeypatch.setattr(quadcrawler.viz.plots, "write_run_plots", broken)
    sp = write_case(tmp_path, None, short_scenario_dict())
    out = tmp_path / "out"
    if existing:
        out.mkdir()
        (out / "keep.txt").write_text("previous")
        (out / ".quadcrawler-output").write_text("")  # an earlier run's folder
    before = snapshot(out) if existing else None
    got, _, stderr = run_cli(["simulate", str(sp), "--out", str(out), "--quiet"])
    assert got == code
    assert "Traceback" not in stderr
    assert len(stderr.splitlines()) == 1
    if existing:
        assert snapshot(out) == before
    else:
        assert not out.exists()
    assert leftovers(out) == []


def test_unexpected_error_while_writing_still_cleans_up(tmp_path, monkeypatch):
    import quadcrawler.viz.plots

    def broken(traj, folder, *args, **kw):
        (Path(folder) / "half.png").write_bytes(b"partial")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(quadcrawler.viz.plots, "write_run_plots", broken)
    sp = write_case(tmp_path, None, short_scenario_dict())
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        main(["simulate", str(sp), "--out", str(out), "--quiet"])
    assert not out.exists()
    assert leftovers(out) == []


def test_out_folder_holding_the_scenario_is_refused(tmp_path):
    case = tmp_path / "case"
    case.mkdir()
    sp = write_case(case, None, short_scenario_dict())
    (case / "notes.txt").write_text("mine")
    code, _, stderr = run_cli(["simulate", str(sp), "--out", str(case), "--quiet"])
    assert sp.exists() and (case / "notes.txt").exists()
    assert code == 2
    assert_one_error_line(stderr)


# --------------------------------------------------------------------------- real processes


def run_process(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop("PYTHONWARNINGS", None)
    return subprocess.run(
        [sys.executable, "-m", "quadcrawler", *args], cwd=cwd, capture_output=True, text=True,
        timeout=120, env=env,
    )


def test_process_bad_input(tmp_path):
    data = short_scenario_dict()
    data["initial"]["alpha_deg"] = [60, 60, 60, "sixty"]
    sp = write_case(tmp_path, None, data)
    r = run_process(["simulate", str(sp), "--out", "out"], tmp_path)
    assert r.returncode == 2
    assert_one_error_line(r.stderr, "s.toml", "initial.alpha_deg[3]", "'sixty'")
    assert r.stdout == ""
    assert not (tmp_path / "out").exists()
    assert leftovers(tmp_path / "out") == []


def test_process_binary_garbage_and_argument_error(tmp_path):
    sp = tmp_path / "s.toml"
    sp.write_bytes(os.urandom(64) + b"\xff")
    r = run_process(["simulate", str(sp), "--out", "out"], tmp_path)
    assert r.returncode == 2
    assert_one_error_line(r.stderr, "s.toml")
    r = run_process(["simulate", "pitch", "--out", "out", "--engine", "steam"], tmp_path)
    assert r.returncode == 2
    assert_one_error_line(r.stderr, "steam")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


@pytest.mark.slow
def test_process_success(tmp_path):
    sp = write_case(tmp_path, None, short_scenario_dict())
    r = run_process(["simulate", "s.toml", "--out", "run"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    header, _ = read_csv(tmp_path / "run" / "trajectory.csv")
    assert header[:26] == SPEC_COLUMNS
    assert sp.exists()


# --------------------------------------------------------------------------- properties

_KEY_ALPHABET = string.ascii_letters + string.digits + "_-"

BAD_VALUES = st.one_of(
    st.sampled_from([
        math.nan, math.inf, -math.inf, -1.0, 0.0, -1e6, 1e6, "", "x", "forward", True, False,
        [], [1.0], [1.0, 2.0], [1.0, 2.0, 3.0, 4.0, 5.0], [math.nan] * 4, [[1.0, 2.0, 3.0]],
        {}, {"a": 1}, [{"a": 1}], [[0, 0, 0, 0]] * 5,
    ]),
    st.floats(min_value=-1e6, max_value=1e6),
    st.floats(allow_nan=True, allow_infinity=True, width=32).filter(
        lambda x: not math.isfinite(x) or abs(x) < 1e6),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.text(alphabet=_KEY_ALPHABET, max_size=8),
    st.lists(st.floats(min_value=-1e3, max_value=1e3), max_size=6),
    st.lists(st.lists(st.floats(min_value=-1e3, max_value=1e3), max_size=5), max_size=3),
).map(copy.deepcopy)  # never share (and then mutate) the sampled constants


@st.composite
def mutated(draw, base: dict) -> dict:
    """``base`` with one to three mutations: drop, add an unknown key, replace a value."""
    data = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["drop", "add", "replace", "replace", "replace"]))
        if op == "add":
            path = draw(st.sampled_from(table_paths(data)))
            key = draw(st.text(alphabet=_KEY_ALPHABET, min_size=1, max_size=12))
            get_path(data, path)[key] = draw(BAD_VALUES)
            continue
        paths = key_paths(data)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = get_path(data, path[:-1])
        if op == "drop":
            del parent[path[-1]]
        else:
            parent[path[-1]] = draw(BAD_VALUES)
    return data


def _check_cli_fails(folder: Path, scenario: Path, err: InputError) -> None:
    out = folder / "out"
    code, stdout, stderr = run_cli(["simulate", str(scenario), "--out", str(out), "--quiet"])
    assert code == 2
    assert stdout == ""
    needles = [Path(err.file).name] if err.file else []
    if err.key:
        needles.append(err.key)
    assert_one_error_line(stderr, *needles)
    assert not out.exists()
    assert leftovers(out) == []


_PROPERTY = settings(
    max_examples=200, deadline=None, derandomize=True, database=None,
    suppress_health_check=[HealthCheck.too_slow],
)


_QUICK = settings(_PROPERTY, max_examples=15)
"""The edit loop's share of a property test: its first 15 (derandomized) examples; the
full 200 run with the slow tests."""


def _malformed_machine_case(data):
    from quadcrawler import machine_from_dict

    try:
        machine_from_dict(data, file="<dict>")
    except InputError:
        pass
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "m.toml").write_text(dump_toml(data))
        sp = write_case(folder, None, short_scenario_dict(machine="m.toml"))
        try:
            load_machine(folder / "m.toml")
        except InputError as err:
            event("input error")
            _check_cli_fails(folder, sp, err)
        else:
            event("still valid")


@pytest.mark.slow
@_PROPERTY
@given(data=mutated(short_scenario_dict()))
def test_property_malformed_scenario(data):
    from quadcrawler import scenario_from_dict

    try:
        scenario_from_dict(data, file="<dict>")
    except InputError:
        pass
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        sp = write_case(folder, None, dump_toml(data).encode())
        try:
            load_scenario(sp)
        except InputError as err:
            event("input error")
            _check_cli_fails(folder, sp, err)
        else:
            event("still valid")


@pytest.mark.slow
@_PROPERTY
@given(data=mutated(default_machine_dict()))
def test_property_malformed_machine(data):
    _malformed_machine_case(data)


@_QUICK
@given(data=mutated(default_machine_dict()))
def test_property_malformed_machine_quick(data):
    _malformed_machine_case(data)


_GARBAGE = st.one_of(
    st.binary(max_size=300),
    st.text(alphabet='[]{}=".,#\n abc01-+eE_:', max_size=120).map(str.encode),
)


@pytest.mark.slow
@_PROPERTY
@given(content=_GARBAGE, kind=st.sampled_from(["machine", "scenario"]))
def test_property_garbage_files(content, kind):
    _garbage_case(content, kind)


@_QUICK
@given(content=_GARBAGE, kind=st.sampled_from(["machine", "scenario"]))
def test_property_garbage_files_quick(content, kind):
    _garbage_case(content, kind)


def _garbage_case(content, kind):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        if kind == "machine":
            (folder / "m.toml").write_bytes(content)
            sp = write_case(folder, None, short_scenario_dict(machine="m.toml"))
            with pytest.raises(InputError) as info:
                load_machine(folder / "m.toml")
        else:
            sp = write_case(folder, None, content)
            with pytest.raises(InputError) as info:
                load_scenario(sp)
        _check_cli_fails(folder, sp, info.value)
