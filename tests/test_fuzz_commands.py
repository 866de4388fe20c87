"""One fuzz test per command (issue 12): bad files in, exit 2 and one line out.

Each test mutates the files its command reads (machine, scenario, sweep,
height map, trajectory CSV) and runs ``quadcrawler.app.cli.main`` in-process. A
mutation is invalid *by construction*, and the test knows which file and key
it broke without asking the package: a value of the wrong type, NaN or
infinite, 1e300 (beyond every accepted range), an unknown key, a required key
dropped, a broken height map or CSV. So each example must end with exit
status 2, nothing on stdout, exactly one stderr line ``FILE: key 'KEY': ...``
with the broken file's base name and key (and the value where one was
replaced), no traceback, and nothing written: no output, no ``.OUT.tmp-*``,
no new file at all in the folder.

File references are spelled relative to the working folder or absolute
(drawn), since the machine-not-found check once depended on the spelling.

The bases are checked to be valid (``test_bases_are_valid``), so that the
mutation is what makes each example fail. The commands without input files
get the same treatment for what they do read: ``reproduce`` its output path,
``bench`` its ``--repeat``, ``list`` its (absent) arguments.
"""

from __future__ import annotations

import contextlib
import copy
import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from quadcrawler.trajectory import CSV_BOUNDS, CSV_COLUMNS

from conftest import default_machine_dict, dump_toml, get_path
from test_cli import assert_one_error_line, leftovers, run_cli

FUZZ = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])
"""200 examples per command, the same ones on every run (derandomized)."""

pytestmark = pytest.mark.slow

# --------------------------------------------------------------------------- the bases


def machine_base() -> dict[str, Any]:
    return default_machine_dict()


def scenario_base(machine: str = "m.toml", terrain: str = "flat") -> dict[str, Any]:
    data: dict[str, Any] = {
        "name": "fuzz",
        "machine": machine,
        "duration": 0.05,
        "dt": 0.01,
        "initial": {"alpha_deg": [60.0, 60.0, 60.0, 60.0], "rpy_deg": [0.0, 0.0, 0.0],
                    "position": [0.0, 0.0], "settle": True},
        "terrain": {"kind": "flat", "height": 0.0},
        "inputs": {
            "time": [0.0, 0.05],
            "alpha_rate_deg_s": [[2.0, 2.0, -2.0, -2.0], [2.0, 2.0, -2.0, -2.0]],
            "sprocket": "coordinated",
            "forward_speed": [0.0, 0.1],
        },
        "contact": {"correction": "pose_and_legs"},
        "model": {"forward": "least-squares", "slip_ratio": 0.0, "lateral_ratio": 1.0},
    }
    if terrain == "heightmap":
        data["terrain"] = {"kind": "heightmap", "file": "hm.npy", "cell": 0.1,
                           "origin": [-5.0, -5.0], "scale": 1.0}
    return data


def control_base() -> dict[str, Any]:
    data = scenario_base()
    data["control"] = {"rate_hz": 50.0, "k_attitude": 2.0, "k_height": 1.0, "roll_deg": 0.0,
                       "seed": 1, "solver": "daqp"}
    return data


def sweep_base() -> dict[str, Any]:
    return {
        "name": "fuzz",
        "scenario": "s.toml",
        "machine": "m.toml",
        "engine": "kinematic",
        "run": {"margin_stride": 10},
        "grid": {"link_length": [1.1, 1.3]},
        "random": {"seed": 4, "samples": 2, "payload": {"uniform": [0.0, 800.0]}},
    }


HEIGHTMAP = np.zeros((100, 100))
"""The base height map: flat, 10 m x 10 m around the start."""

# keys a file must hold, and the key the message names when one is dropped
REQUIRED = {
    "machine": {("platform",): "platform", ("platform", "mass"): "platform.mass",
                ("platform", "size"): "platform.size", ("leg",): "leg",
                ("leg", 1, "hip"): "leg[2].hip", ("leg", 0, "link_length"): "leg[1].link_length",
                ("leg", 3, "direction"): "leg[4].direction",
                ("leg", 2, "alpha_limits_deg"): "leg[3].alpha_limits_deg"},
    "scenario": {("duration",): "duration", ("initial",): "initial",
                 ("initial", "alpha_deg"): "initial.alpha_deg", ("inputs",): "inputs",
                 ("inputs", "time"): "inputs.time",
                 ("inputs", "alpha_rate_deg_s"): "inputs.alpha_rate_deg_s",
                 ("inputs", "sprocket"): "inputs.sprocket"},
    "sweep": {("scenario",): "scenario", ("random", "seed"): "random.seed",
              ("random", "samples"): "random.samples",
              ("random", "payload", "uniform"): "random.payload"},
}
REQUIRED["heightmap"] = {**REQUIRED["scenario"], ("terrain", "file"): "terrain.file",
                         ("terrain", "cell"): "terrain.cell"}
REQUIRED["control"] = REQUIRED["scenario"]

INT_KEYS = frozenset({"seed", "samples", "margin_stride"})

# --------------------------------------------------------------------------- mutations


@dataclass(frozen=True)
class Broken:
    """A file broken on purpose: its new content and what the message must name."""

    name: str  # base name of the broken file
    content: bytes
    key: str | None  # the key the message names (None: the whole file)
    value_shown: bool  # whether the message must show the value ("(got ...)")
    needles: tuple[str, ...] = ()  # anything else the line must hold
    reported: str = ""  # the file the message is against, when not the broken one

    @property
    def file(self) -> str:
        return self.reported or self.name


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    out: list[tuple] = []
    items = node.items() if isinstance(node, dict) else (
        enumerate(node) if isinstance(node, list) else ())
    for k, v in items:
        out.append((*prefix, k))
        out.extend(_paths(v, (*prefix, k)))
    return out


def key_of(data: dict, path: tuple) -> str:
    """The dotted key the package names for ``path`` (legs count from 1, lists from 0)."""
    text, node = "", data
    for part in path:
        if isinstance(part, int):
            text += f"[{part + 1}]" if isinstance(node[part], dict) else f"[{part}]"
        else:
            text += f".{part}" if text else part
        node = node[part]
    return text


def _invalid_values(path: tuple, value: Any) -> list[Any]:
    """Values that no key of ``value``'s kind accepts."""
    if isinstance(value, bool):
        return ["yes", 1, 0.5]
    if isinstance(value, int) and isinstance(path[-1], str) and path[-1] in INT_KEYS:
        return ["x", -1, 1.5, True, [1]]
    if isinstance(value, int | float):
        return ["x", True, math.nan, math.inf, -math.inf, 1e300, -1e300, [1.0], {"a": 1.0}]
    if isinstance(value, str):
        return [1.0, True, [], {"a": 1}]
    if isinstance(value, list):
        return ["x", 1.0, [], [["a"]]]
    return ["x", 1.0, [1.0]]  # a table


@st.composite
def broken_toml(draw, base: dict, kind: str, name: str) -> Broken:
    """``base`` with one invalid change: a replaced value, an unknown key or a dropped one."""
    data = copy.deepcopy(base)
    op = draw(st.sampled_from(["replace", "replace", "replace", "unknown", "drop"]))
    if op == "drop":
        path, key = draw(st.sampled_from(sorted(REQUIRED[kind].items(), key=str)))
        del get_path(data, path[:-1])[path[-1]]
        return Broken(name, dump_toml(data).encode(), key, False)
    if op == "unknown":
        tables = [()] + [p for p in _paths(data) if isinstance(get_path(data, p), dict)]
        path = draw(st.sampled_from(tables))
        get_path(data, path)["zz_unknown"] = draw(st.sampled_from([1.0, "x", [1.0]]))
        key = key_of(data, (*path, "zz_unknown"))
        return Broken(name, dump_toml(data).encode(), key, False, ("unknown",))
    path = draw(st.sampled_from(_paths(data)))
    old = get_path(data, path)
    new = draw(st.sampled_from(_invalid_values(path, old)))
    parent = get_path(data, path[:-1])
    # a table inside a list (a [[leg]]) is named by the list
    key_path = path[:-1] if isinstance(old, dict) and isinstance(parent, list) else path
    key = key_of(data, key_path)
    parent[path[-1]] = copy.deepcopy(new)
    return Broken(name, dump_toml(data).encode(), key, True)


def _npy(array: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=array.dtype == object)
    return buf.getvalue()


@st.composite
def broken_heightmap(draw) -> Broken:
    """The height map file broken: named by the scenario's key terrain.file and its name."""
    z = HEIGHTMAP.copy()
    op = draw(st.sampled_from(["nan", "inf", "huge", "1d", "thin", "3d", "garbage", "empty",
                               "complex", "bool", "text", "object"]))
    r, c = draw(st.integers(0, 99)), draw(st.integers(0, 99))
    if op in ("nan", "inf", "huge"):
        z[r, c] = {"nan": math.nan, "inf": -math.inf, "huge": draw(st.sampled_from(
            [1.5e3, -2e4, 1e300]))}[op]
        content = _npy(z)
    elif op == "1d":
        content = _npy(z[0])
    elif op == "thin":
        content = _npy(z[:1])
    elif op == "3d":
        content = _npy(z[None])
    elif op == "garbage":
        content = b"\x93NUMPY" + draw(st.binary(max_size=40))
    elif op == "empty":
        content = b""
    elif op == "complex":
        content = _npy(z.astype(complex))
    elif op == "bool":
        content = _npy(z > 0)
    elif op == "text":
        content = _npy(np.full((4, 4), "a"))
    else:
        content = _npy(np.array([[{"a": 1}, None], [None, None]], dtype=object))
    return Broken("hm.npy", content, "terrain.file", True, ("hm.npy",), reported="s.toml")


_CSV_TEXT = st.text(alphabet="abcdefxyzE_-+ ", min_size=1, max_size=6).filter(
    lambda s: not _is_float(s))


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _csv_row(t: float) -> list[str]:
    values = {c: "0" for c in CSV_COLUMNS}
    values.update(t=repr(t), z="1", vx="0.1", **{f"alpha{i}": "1" for i in range(1, 5)},
                  **{f"sprocket_rate{i}": "1" for i in range(1, 5)})
    return [values[c] for c in CSV_COLUMNS]


CSV_ROWS = 12


def csv_text(header: list[str], rows: list[list[str]]) -> bytes:
    return ("\n".join([",".join(header), *(",".join(r) for r in rows)]) + "\n").encode()


def csv_base() -> tuple[list[str], list[list[str]]]:
    return list(CSV_COLUMNS), [_csv_row(0.1 * k) for k in range(CSV_ROWS)]


@st.composite
def broken_csv(draw) -> Broken:
    """A trajectory CSV broken in one place; the message names its row and column."""
    header, rows = csv_base()
    op = draw(st.sampled_from(["text", "nonfinite", "beyond", "empty_cell", "short", "long",
                               "time", "drop_column", "duplicate", "header_only", "few",
                               "empty"]))
    r = draw(st.integers(1, CSV_ROWS))
    col = draw(st.sampled_from(CSV_COLUMNS))
    k = CSV_COLUMNS.index(col)
    cell = f"row[{r}].{col}"
    if op == "empty":
        return Broken("m.csv", b"", None, False)
    if op == "header_only":
        return Broken("m.csv", csv_text(header, []), "row[1]", False)
    if op == "few":
        n = draw(st.integers(1, 9))
        return Broken("m.csv", csv_text(header, rows[:n]), "t", True)
    if op == "drop_column":
        return Broken("m.csv", csv_text(header[:k] + header[k + 1:],
                                        [x[:k] + x[k + 1:] for x in rows]), col, False)
    if op == "duplicate":
        other = draw(st.sampled_from([c for c in CSV_COLUMNS if c != col]))
        j = CSV_COLUMNS.index(other)
        first = min(j, k)
        header[max(j, k)] = header[first]
        return Broken("m.csv", csv_text(header, rows), header[first], False)
    if op in ("short", "long"):
        rows[r - 1] = rows[r - 1][:-1] if op == "short" else [*rows[r - 1], "0"]
        return Broken("m.csv", csv_text(header, rows), f"row[{r}]", True)
    if op == "time":
        r = max(r, 2)
        back = draw(st.sampled_from([0.0, 0.05, 1.0]))
        rows[r - 1][0] = repr(float(rows[r - 2][0]) - back)
        return Broken("m.csv", csv_text(header, rows), f"row[{r}].t", True)
    if op == "text":
        rows[r - 1][k] = draw(_CSV_TEXT).strip() or "x"
    elif op == "empty_cell":
        rows[r - 1][k] = ""
    elif op == "nonfinite":
        rows[r - 1][k] = draw(st.sampled_from(["nan", "inf", "-inf", "NaN", "1e999"]))
    else:
        rows[r - 1][k] = repr(float(np.nextafter(CSV_BOUNDS[col], np.inf) * draw(
            st.sampled_from([1.0, -1.0, 10.0]))))
    return Broken("m.csv", csv_text(header, rows), cell, True)


# --------------------------------------------------------------------------- running


@contextlib.contextmanager
def case_folder(relative: bool):
    """A fresh folder, made the working folder when files are spelled relative to it."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        with contextlib.chdir(folder) if relative else contextlib.nullcontext():
            yield folder


def write_files(folder: Path, files: dict[str, bytes | dict | np.ndarray]) -> None:
    for name, content in files.items():
        if isinstance(content, dict):
            content = dump_toml(content).encode()
        elif isinstance(content, np.ndarray):
            content = _npy(content)
        (folder / name).write_bytes(content)


def spell(folder: Path, relative: bool) -> Callable[[str], str]:
    return (lambda name: name) if relative else (lambda name: str(folder / name))


def check_fails(argv: list[str], folder: Path, broken: Broken, outputs: list[str]) -> None:
    before = sorted(p.name for p in folder.iterdir())
    code, stdout, stderr = run_cli(argv)
    assert code == 2, stderr
    assert stdout == ""
    line = assert_one_error_line(stderr, broken.file, *broken.needles)
    head = line.split(": error: ", 1)[1]
    if broken.key is not None:
        assert f"{broken.file}: key '{broken.key}" in head, (head, broken.key)
    else:
        assert head.split(": ", 1)[0].endswith(broken.file), head
    if broken.value_shown:
        assert "(got " in line, line
    for out in outputs:
        path = folder / out
        assert not path.exists(), out
        assert leftovers(path) == [], out
    assert sorted(p.name for p in folder.iterdir()) == before  # nothing new written


def _pick(draw, kinds: list[str], files: dict[str, Any]) -> Broken:
    kind = draw(st.sampled_from(kinds))
    if kind == "machine":
        return draw(broken_toml(files["m.toml"], "machine", "m.toml"))
    if kind == "scenario":
        return draw(broken_toml(files["s.toml"], "scenario", "s.toml"))
    if kind == "heightmap-table":
        return draw(broken_toml(files["s.toml"], "heightmap", "s.toml"))
    if kind == "control":
        return draw(broken_toml(files["s.toml"], "control", "s.toml"))
    if kind == "heightmap":
        return draw(broken_heightmap())
    if kind == "sweep":
        return draw(broken_toml(files["w.toml"], "sweep", "w.toml"))
    if kind == "csv":
        return draw(broken_csv())
    raise AssertionError(kind)


def _files(terrain: str = "flat", *, control: bool = False) -> dict[str, Any]:
    files: dict[str, Any] = {"m.toml": machine_base(),
                             "s.toml": control_base() if control else scenario_base(
                                 terrain=terrain)}
    if terrain == "heightmap":
        files["hm.npy"] = HEIGHTMAP
    return files


# --------------------------------------------------------------------------- the bases work


def test_bases_are_valid(tmp_path, monkeypatch):
    """Unmutated, every command's files are accepted: the fuzz's failures are the mutations'."""
    monkeypatch.chdir(tmp_path)
    write_files(tmp_path, {**_files("heightmap"), "w.toml": sweep_base(),
                           "m.csv": csv_text(*csv_base()), "c.toml": control_base()})
    assert run_cli(["simulate", "s.toml", "--out", "o1", "--quiet"])[0] == 0
    assert run_cli(["export-mjcf", "m.toml", "-o", "o.xml", "--scenario", "s.toml"])[0] == 0
    assert run_cli(["stability", "m.toml", "--scenario", "s.toml", "--out", "o2"])[0] == 0
    code, _, err = run_cli(["identify", "m.csv", "--scenario", "s.toml", "--out", "o3"])
    assert code == 0, err
    from quadcrawler import load_scenario
    from quadcrawler.control import control_config
    from quadcrawler.sweep import load_sweep

    control_config(load_scenario("c.toml"))
    assert len(load_sweep("w.toml").cases) == 4


# --------------------------------------------------------------------------- one per command


@FUZZ
@given(data=st.data(), relative=st.booleans(),
       terrain=st.sampled_from(["flat", "heightmap"]))
def test_fuzz_simulate(data, relative, terrain):
    files = _files(terrain)
    kinds = ["machine", "scenario"] + (["heightmap", "heightmap-table"]
                                       if terrain == "heightmap" else [])
    broken = _pick(data.draw, kinds, files)
    with case_folder(relative) as folder:
        write_files(folder, {**files, broken.name: broken.content})
        name = spell(folder, relative)
        check_fails(["simulate", name("s.toml"), "--out", name("out"), "--quiet"], folder,
                    broken, ["out"])


@FUZZ
@given(data=st.data(), relative=st.booleans(), with_scenario=st.booleans())
def test_fuzz_export_mjcf(data, relative, with_scenario):
    files = _files()
    broken = _pick(data.draw, ["machine", "scenario"] if with_scenario else ["machine"], files)
    with case_folder(relative) as folder:
        write_files(folder, {**files, broken.name: broken.content})
        name = spell(folder, relative)
        argv = ["export-mjcf", name("m.toml"), "-o", name("out.xml")]
        if with_scenario:
            argv += ["--scenario", name("s.toml")]
        check_fails(argv, folder, broken, ["out.xml"])


@FUZZ
@given(data=st.data(), relative=st.booleans(),
       terrain=st.sampled_from(["flat", "heightmap"]))
def test_fuzz_stability(data, relative, terrain):
    files = _files(terrain)
    kinds = ["machine", "scenario"] + (["heightmap"] if terrain == "heightmap" else [])
    broken = _pick(data.draw, kinds, files)
    with case_folder(relative) as folder:
        write_files(folder, {**files, broken.name: broken.content})
        name = spell(folder, relative)
        check_fails(["stability", name("m.toml"), "--scenario", name("s.toml"), "--out",
                     name("out")], folder, broken, ["out"])


@FUZZ
@given(data=st.data(), relative=st.booleans())
def test_fuzz_hydraulics(data, relative):
    files = _files()
    broken = _pick(data.draw, ["machine"], files)
    with case_folder(relative) as folder:
        write_files(folder, {**files, broken.name: broken.content})
        name = spell(folder, relative)
        check_fails(["hydraulics", name("m.toml"), "--out", name("out")], folder, broken,
                    ["out"])


@FUZZ
@given(data=st.data(), relative=st.booleans())
def test_fuzz_traction(data, relative):
    files = _files()
    broken = _pick(data.draw, ["machine"], files)
    with case_folder(relative) as folder:
        write_files(folder, {**files, broken.name: broken.content})
        name = spell(folder, relative)
        check_fails(["traction", name("m.toml"), "--soil", "dry_sand", "--no-grade", "--out",
                     name("out")], folder, broken, ["out"])


@FUZZ
@given(data=st.data(), relative=st.booleans())
def test_fuzz_identify(data, relative):
    files = {**_files(), "m.csv": csv_text(*csv_base())}
    broken = _pick(data.draw, ["csv", "csv", "csv", "machine", "scenario"], files)
    with case_folder(relative) as folder:
        write_files(folder, {**files, broken.name: broken.content})
        name = spell(folder, relative)
        check_fails(["identify", name("m.csv"), "--scenario", name("s.toml"), "--out",
                     name("out")], folder, broken, ["out"])


@FUZZ
@given(data=st.data(), relative=st.booleans())
def test_fuzz_control(data, relative):
    files = _files(control=True)
    broken = _pick(data.draw, ["machine", "control", "control"], files)
    with case_folder(relative) as folder:
        write_files(folder, {**files, broken.name: broken.content})
        name = spell(folder, relative)
        check_fails(["control", name("s.toml"), "--engine", "kinematic", "--out", name("out"),
                     "--quiet"], folder, broken, ["out"])


@FUZZ
@given(data=st.data(), relative=st.booleans())
def test_fuzz_sweep(data, relative, monkeypatch_cluster):
    files = {**_files(), "w.toml": sweep_base()}
    files["s.toml"]["machine"] = "default"  # the sweep names the machine
    broken = _pick(data.draw, ["sweep", "sweep", "machine", "scenario"], files)
    with case_folder(relative) as folder:
        write_files(folder, {**files, broken.name: broken.content})
        name = spell(folder, relative)
        check_fails(["sweep", name("w.toml"), "--out", name("out"), "--quiet"], folder,
                    broken, ["out"])
    assert monkeypatch_cluster == []  # validation failed before any cluster started


@pytest.fixture(scope="module")
def monkeypatch_cluster():
    """Record every attempt to start a Dask cluster (there must be none)."""
    import quadcrawler.sweep.runner as runner

    started: list[Any] = []
    real = runner.local_client

    def refuse(*args: Any, **kw: Any) -> Any:
        started.append((args, kw))
        raise AssertionError("a cluster was started")

    runner.local_client = refuse
    try:
        yield started
    finally:
        runner.local_client = real


_BAD_OUT = st.sampled_from(["file", "foreign", "parent-file", "proc", "cwd"])


@FUZZ
@given(kind=_BAD_OUT, name=st.text(alphabet="abcXYZ019_-.", min_size=1, max_size=12).filter(
    lambda s: s not in (".", "..") and not s.startswith("-")))
def test_fuzz_reproduce(kind, name):
    """reproduce reads no file: every output path it cannot use is exit 2, before any work."""
    with case_folder(True) as folder:
        if kind == "file":
            (folder / name).write_text("mine")
            out = name
        elif kind == "foreign":
            (folder / name).mkdir()
            (folder / name / "notes.txt").write_text("mine")
            out = name
        elif kind == "parent-file":
            (folder / "plain").write_text("mine")
            out = f"plain/{name}"
        elif kind == "proc":
            if not Path("/proc/self").is_dir():
                return
            out = f"/proc/{name}"
        else:
            out = "."
        before = sorted(p.name for p in folder.iterdir())
        code, stdout, stderr = run_cli(["reproduce", "--out", out, "--quiet"])
        assert code == 2 and stdout == ""
        assert_one_error_line(stderr, out)
        assert sorted(p.name for p in folder.iterdir()) == before


def _accepted_repeat(text: str) -> bool:
    try:
        return 1 <= int(text) <= 1000
    except ValueError:
        return False


@FUZZ
@given(repeat=st.one_of(st.integers(max_value=0).map(str), st.integers(min_value=1001).map(str),
                        st.text(max_size=6).filter(lambda s: not _accepted_repeat(s))))
def test_fuzz_bench(repeat):
    """bench reads only --repeat: anything but 1 to 1000 is exit 2, before timing."""
    code, stdout, stderr = run_cli(["bench", f"--repeat={repeat}"])
    assert code == 2 and stdout == ""
    assert_one_error_line(stderr, "--repeat")


@FUZZ
@given(extra=st.lists(st.text(alphabet="abc-=_x1", min_size=1, max_size=8).filter(
    lambda s: s != "--"), min_size=1, max_size=3))
def test_fuzz_list(extra):
    """list takes no argument: any is exit 2 and one line."""
    code, stdout, stderr = run_cli(["list", *extra])
    assert code == 2 and stdout == ""
    assert_one_error_line(stderr, "<argument>")


@FUZZ
@given(data=st.data(), relative=st.booleans())
def test_fuzz_view(data, relative):
    """A run folder whose trajectory.csv or metrics.json is broken: exit 2, nothing written."""
    import json

    which = data.draw(st.sampled_from(["csv", "csv", "csv", "metrics"]))
    metrics = {"scenario": "pitch", "engine": "kinematic"}
    csv = csv_text(*csv_base())
    if which == "csv":
        broken = data.draw(broken_csv())
        assume(broken.key != "t" or not broken.value_shown)  # "few rows": view needs only 2
        broken = replace(broken, name="trajectory.csv")
        csv = broken.content
        meta = json.dumps(metrics).encode()
    else:
        bad = data.draw(st.sampled_from(["json", "scenario", "unknown"]))
        if bad == "json":
            meta, broken = b"{not json", Broken("metrics.json", b"", None, False)
        elif bad == "scenario":
            meta = json.dumps({"engine": "kinematic"}).encode()
            broken = Broken("metrics.json", b"", "scenario", False)
        else:
            meta = json.dumps({**metrics, "scenario": "no_such_scenario"}).encode()
            broken = Broken("metrics.json", b"", None, False, ("no_such_scenario",))
    with case_folder(relative) as folder:
        (folder / "run").mkdir()
        write_files(folder / "run", {"trajectory.csv": csv, "metrics.json": meta})
        name = spell(folder, relative)
        check_fails(["view", name("run"), "-o", name("out.rrd")], folder, broken, ["out.rrd"])


_BUS_FUZZ = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                     suppress_health_check=[HealthCheck.too_slow])
"""The bus commands fail before any work, so fewer examples cover them."""


@_BUS_FUZZ
@given(kind=st.sampled_from(["folder", "parent-file", "proc"]),
       name=st.text(alphabet="abcXYZ019_-.", min_size=1, max_size=12).filter(
           lambda s: s not in (".", "..") and not s.startswith("-")))
def test_fuzz_dbc(kind, name):
    """dbc reads no file: an output path that cannot be a file is exit 2, nothing written."""
    with case_folder(True) as folder:
        if kind == "folder":
            (folder / name).mkdir()
            out = name
        elif kind == "parent-file":
            (folder / "plain").write_text("mine")
            out = f"plain/{name}"
        else:
            if not Path("/proc/self").is_dir():
                return
            out = f"/proc/{name}"
        before = sorted(p.name for p in folder.iterdir())
        code, stdout, stderr = run_cli(["dbc", "-o", out])
        assert code == 2 and stdout == ""
        assert_one_error_line(stderr, out)
        assert sorted(p.name for p in folder.iterdir()) == before


@_BUS_FUZZ
@given(suffix=st.sampled_from([".blf", ".asc", ".txt", ".log"]),
       content=st.one_of(st.binary(max_size=300).filter(lambda b: not b.startswith(b"LOGG")),
                         st.text(alphabet="abcxyz:;_- \n", max_size=300).map(str.encode),
                         st.binary(max_size=200).map(lambda b: b"LOGG" + b)))
def test_fuzz_replay(suffix, content):
    """replay of a log that is not a bus log (garbage, truncated BLF, no frames): exit 2."""
    with case_folder(True) as folder:
        (folder / f"run{suffix}").write_bytes(content)
        before = sorted(p.name for p in folder.iterdir())
        code, stdout, stderr = run_cli(["replay", f"run{suffix}", "--out", "out"])
        assert code == 2 and stdout == ""
        assert_one_error_line(stderr, f"run{suffix}")
        assert sorted(p.name for p in folder.iterdir()) == before


@_BUS_FUZZ
@given(case=st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).filter(
        lambda x: not 0.1 <= x <= 3600.0).map(lambda x: ["--duration", repr(x)]),
    st.text(alphabet="abcdefxyz-_", min_size=1, max_size=10).filter(
        lambda s: not s.startswith("-")).map(lambda b: ["--bus", f"q{b}", "--channel", "c"])))
def test_fuzz_sil(case):
    """sil: a duration out of range, an unknown interface: exit 2, nothing written."""
    with case_folder(True) as folder:
        code, stdout, stderr = run_cli(["sil", *case, "--out", "out"])
        assert code == 2 and stdout == ""
        assert_one_error_line(stderr, case[0])
        assert sorted(p.name for p in folder.iterdir()) == []


@_BUS_FUZZ
@given(case=st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).filter(
        lambda x: not 0.1 <= x <= 86400.0).map(lambda x: ["--bus", "virtual", "--channel", "c",
                                                         "--duration", repr(x)]),
    st.text(alphabet="abcdefxyz-_", min_size=1, max_size=10).filter(
        lambda s: not s.startswith("-")).map(lambda b: ["--bus", f"q{b}", "--channel", "c"])))
def test_fuzz_controller(case):
    """controller: a duration out of range, an unknown interface: exit 2, nothing written."""
    with case_folder(True) as folder:
        code, stdout, stderr = run_cli(["controller", *case, "--out", "out"])
        assert code == 2 and stdout == ""
        assert_one_error_line(stderr, "--duration" if "--duration" in case else "--bus")
        assert sorted(p.name for p in folder.iterdir()) == []


@_BUS_FUZZ
@given(case=st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).filter(
        lambda x: not 0.1 <= x <= 86400.0).map(lambda x: ["--bus", "virtual", "--channel", "c",
                                                         "--duration", repr(x)]),
    st.floats(allow_nan=True, allow_infinity=True).filter(
        lambda x: not 0.1 <= x <= 86400.0).map(lambda x: ["--bus", "virtual", "--channel", "c",
                                                         "--wait", repr(x)]),
    st.text(alphabet="abcdefxyz-_", min_size=1, max_size=10).filter(
        lambda s: not s.startswith("-")).map(lambda b: ["--bus", f"q{b}", "--channel", "c"])))
def test_fuzz_machine(case):
    """machine: a duration or wait out of range, an unknown interface: exit 2, nothing
    written."""
    with case_folder(True) as folder:
        code, stdout, stderr = run_cli(["machine", "course", "--engine", "kinematic", *case,
                                        "--out", "out"])
        assert code == 2 and stdout == ""
        key = next(k for k in ("--duration", "--wait") if k in case) if (
            "--duration" in case or "--wait" in case) else "--bus"
        assert_one_error_line(stderr, key)
        assert sorted(p.name for p in folder.iterdir()) == []


def test_fuzz_covers_every_command():
    from quadcrawler.app.cli import _build_parser

    verbs = set(_build_parser()._subparsers._group_actions[0].choices)
    tested = {n[len("test_fuzz_"):].replace("_", "-") for n in globals()
              if n.startswith("test_fuzz_") and n != "test_fuzz_covers_every_command"}
    assert verbs <= tested, verbs - tested


@_BUS_FUZZ
@given(blob=st.binary(max_size=300), to=st.sampled_from(["mcap", "csv"]))
def test_fuzz_convert(blob, to):
    """convert: a log of random bytes (cut, corrupt, empty) is exit 2, nothing written."""
    with case_folder(True) as folder:
        (folder / "run.blf").write_bytes(blob)
        code, stdout, stderr = run_cli(["convert", "run.blf", "--to", to, "--out", "out"])
        assert code == 2 and stdout == ""
        assert_one_error_line(stderr, "run.blf")
        assert sorted(p.name for p in folder.iterdir()) == ["run.blf"]


@_BUS_FUZZ
@given(blob=st.binary(max_size=300))
def test_fuzz_calibrate(blob):
    """calibrate fit: a log of random bytes is exit 2, no output folder."""
    with case_folder(True) as folder:
        (folder / "run.blf").write_bytes(blob)
        code, stdout, stderr = run_cli(["calibrate", "fit", "run.blf", "--machine", "default",
                                        "--out", "out"])
        assert code == 2 and stdout == ""
        assert_one_error_line(stderr, "run.blf")
        assert sorted(p.name for p in folder.iterdir()) == ["run.blf"]
