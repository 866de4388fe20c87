"""Design sweeps: expansion, seeded sampling, Dask runs, resume, determinism, bad input.

The Dask tests run a local cluster of two single-threaded worker processes on
loopback (127.0.0.1) shared by the module. Bad input must end with exit
status 2 and one stderr line naming the file and the key, no traceback, no
cluster started and nothing written.

Byte-identical tables are claimed (docs/sweeps.md, "Determinism") and tested
only on the same machine with the same library versions: every comparison
below is between runs made in this test session, never against a stored file.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import string
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from quadcrawler import sweep as sw
from quadcrawler.app.cli import main
from quadcrawler.errors import InputError
from quadcrawler.sweep import case as sweep_case
from quadcrawler.sweep import run_sweep
from quadcrawler.sweep.spec import Case, case_id, expand_cases, load_sweep, sweep_from_dict

from conftest import default_machine_dict, dump_toml, get_path, key_paths, table_paths

# --------------------------------------------------------------------------- helpers





def scenario_dict(**over: Any) -> dict[str, Any]:
    """A short drive over a small rough field (cheap to build and to run)."""
    data: dict[str, Any] = {
        "machine": "m.toml",
        "duration": 1.0,
        "dt": 0.01,
        "initial": {"alpha_deg": [60.0, 60.0, 60.0, 60.0], "position": [-1.0, 0.0]},
        "terrain": {"kind": "rough", "seed": 3, "amplitude": 0.05, "wavelength": 2.0,
                    "size": [8.0, 5.0]},
        "inputs": {"time": [0.0, 0.2, 1.0],
                   "alpha_rate_deg_s": [[0.0] * 4, [0.0] * 4, [0.0] * 4],
                   "sprocket": "coordinated", "forward_speed": [0.0, 0.3, 0.3]},
    }
    data.update(over)
    return data


def sweep_dict(**over: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "name": "t",
        "scenario": "s.toml",
        "machine": "m.toml",
        "engine": "kinematic",
        "run": {"margin_stride": 10},
        "grid": {"link_length": [1.1, 1.3], "terrain_seed": [1, 2]},
        "random": {"seed": 4, "samples": 2, "payload": {"uniform": [0.0, 800.0]}},
    }
    data.update(over)
    return data


def write_case(folder: Path, sweep: dict | bytes, scenario: dict | bytes | None = None,
               machine: dict | bytes | None = None) -> Path:
    """Write m.toml, s.toml and w.toml into ``folder``; returns the sweep file."""
    for name, content in (("m.toml", machine if machine is not None else default_machine_dict()),
                          ("s.toml", scenario if scenario is not None else scenario_dict()),
                          ("w.toml", sweep)):
        data = content if isinstance(content, bytes) else dump_toml(content).encode()
        (folder / name).write_bytes(data)
    return folder / "w.toml"


def run_command(argv: list[str]) -> tuple[int, str, str]:
    """The ``quadcrawler sweep`` verb as the CLI wires it: InputError -> one line, exit 2."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(["sweep", *argv])
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return code, out.getvalue(), err.getvalue()


def assert_one_error_line(err: str, *needles: str) -> str:
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, f"expected one stderr line, got {lines!r}"
    for needle in needles:
        assert needle in lines[0], f"{needle!r} not in {lines[0]!r}"
    return lines[0]


def leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}"))


def check_refused(folder: Path, sweep_file: Path, err: InputError | None = None,
                  extra: list[str] | None = None) -> str:
    out = folder / "out"
    code, stdout, stderr = run_command([str(sweep_file), "--out", str(out), "--quiet",
                                        *(extra or [])])
    assert code == 2, stderr
    assert stdout == ""
    needles = []
    if err is not None:
        if err.file:
            needles.append(Path(err.file).name)
        if err.key:
            needles.append(err.key)
    line = assert_one_error_line(stderr, *needles)
    assert not out.exists()
    assert leftovers(out) == []
    return line


def table_bytes(out: Path) -> tuple[bytes, bytes]:
    return (out / "results.csv").read_bytes(), (out / "results.parquet").read_bytes()


# --------------------------------------------------------------------------- expansion by hand


def test_grid_expansion_order_and_ids():
    cases = expand_cases({"link_length": [1.0, 1.2], "terrain_seed": [5, 6, 7]}, [])
    assert [c.params for c in cases] == [
        {"link_length": 1.0, "terrain_seed": 5}, {"link_length": 1.0, "terrain_seed": 6},
        {"link_length": 1.0, "terrain_seed": 7}, {"link_length": 1.2, "terrain_seed": 5},
        {"link_length": 1.2, "terrain_seed": 6}, {"link_length": 1.2, "terrain_seed": 7},
    ]
    # the id is the hash of the canonical JSON of the parameters, whatever the order
    import hashlib

    text = '{"link_length":1.0,"terrain_seed":5}'
    assert cases[0].case_id == hashlib.sha256(text.encode()).hexdigest()[:12]
    assert case_id({"terrain_seed": 5, "link_length": 1.0}) == cases[0].case_id
    assert len({c.case_id for c in cases}) == 6


def test_grid_crossed_with_samples_and_duplicates_merged():
    cases = expand_cases({"a": [1]}, [{"b": 2}, {"b": 3}, {"b": 2}])
    assert cases == (Case(case_id({"a": 1, "b": 2}), {"a": 1, "b": 2}),
                     Case(case_id({"a": 1, "b": 3}), {"a": 1, "b": 3}))


def test_degenerate_uniform_with_negative_zero(tmp_path):
    """uniform = [0.0, -0.0] is a valid (empty-width) range (found by hypothesis)."""
    data = sweep_dict(grid={}, random={"seed": 4, "samples": 2,
                                       "payload": {"uniform": [0.0, -0.0]}})
    sweep = load_sweep(write_case(tmp_path, data))
    assert {c.params["payload"] for c in sweep.cases} == {0.0}


def test_seeded_random_sampling_by_hand(tmp_path):
    data = sweep_dict(grid={}, random={
        "seed": 11, "samples": 3, "link_length": {"uniform": [1.0, 1.4]},
        "terrain_seed": {"integers": [0, 9]}, "payload": {"choice": [0.0, 500.0]}})
    sweep = load_sweep(write_case(tmp_path, data))
    rng = np.random.default_rng(11)
    want = []
    for _ in range(3):  # keys drawn in sorted order: link_length, payload, terrain_seed
        ll = float(rng.uniform(1.0, 1.4))
        pay = [0.0, 500.0][int(rng.integers(2))]
        seed = int(rng.integers(0, 9, endpoint=True))
        want.append({"link_length": ll, "payload": pay, "terrain_seed": seed})
    assert [c.params for c in sweep.cases] == want
    assert sweep.parameters == ("link_length", "payload", "terrain_seed")
    # the same file gives the same cases; another seed other ones
    assert load_sweep(tmp_path / "w.toml").cases == sweep.cases
    data["random"]["seed"] = 12
    other = load_sweep(write_case(tmp_path, data))
    assert [c.case_id for c in other.cases] != [c.case_id for c in sweep.cases]


def test_case_variants_applied(tmp_path):
    data = sweep_dict(grid={
        "link_length": [1.3], "outrigger": [0.2], "track_width": [2.4], "hip_height": [-0.3],
        "mass": [6000.0], "payload": [100.0], "terrain_seed": [9], "terrain_amplitude": [0.02],
    })
    del data["random"]
    sweep = load_sweep(write_case(tmp_path, data))
    (case,) = sweep.cases
    sc = sweep_case.case_scenario(sweep.base, case.params)
    m = sc.machine
    assert np.all(m.link_lengths == 1.3)
    assert np.all(m.outriggers == 0.2) and np.all(sc.initial_outrigger == 0.2)
    assert np.allclose(m.hips_b[:, 1], [1.2, -1.2, 1.2, -1.2])
    assert np.all(m.hips_b[:, 2] == -0.3)
    assert m.platform_mass == 6000.0 and m.payload_mass == 100.0
    assert np.isclose(np.max(np.abs(sc.terrain.heights)), 0.02)


# --------------------------------------------------------------------------- Dask runs


@pytest.fixture(scope="module")
def client():
    c = sw.local_client(2)
    assert all(addr.startswith("tcp://127.0.0.1:") for addr in c.scheduler_info()["workers"])
    yield c
    cluster = c.cluster
    c.close()
    cluster.close()


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sweep")
    data = sweep_dict(run={"margin_stride": 10, "trajectory": True})
    return load_sweep(write_case(folder, data)), folder


@pytest.fixture(scope="module")
def first_run(client, small):
    sweep, folder = small
    run = run_sweep(sweep, folder / "run1", client=client)
    return run, folder / "run1"


@pytest.mark.slow
def test_sweep_on_local_cluster_writes_table(first_run, small):
    import pyarrow.parquet as pq

    sweep, _ = small
    run, out = first_run
    assert run.complete and run.n_cases == 8 and run.n_run == 8 and run.n_failed == 0
    table = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["case_id"] for r in table] == [c.case_id for c in sweep.cases]
    assert all(r["status"] == "ok" for r in table)
    for row, case in zip(table, sweep.cases, strict=True):
        for p in ("link_length", "terrain_seed", "payload"):
            assert row[p] == case.params[p]
        metrics = json.loads((out / "cases" / case.case_id / "metrics.json").read_text())
        assert row["max_abs_roll_deg"] == metrics["max_abs_roll_deg"]
        assert row["min_static_margin_m"] == metrics["min_static_margin_m"] > 0.0
        assert row["rolled_over"] is False
        assert "wall_time_s" not in metrics and "wall_time_s" not in row
        assert (out / "cases" / case.case_id / "trajectory.csv").is_file()
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 9 and csv_lines[0].startswith("case_id,status,error,link_length")
    timing = (out / "timing.csv").read_text().splitlines()
    assert timing[0] == "case_id,wall_time_s,realtime_factor,case_time_s" and len(timing) == 9
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_cases"] == 8 and summary["n_ok"] == 8 and summary["rollover_rate"] == 0.0
    assert summary["description"] == sweep.description  # the file's own words
    assert (out / "summary.png").read_bytes()[:4] == b"\x89PNG"
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["sweep_sha256"] == sweep.sha256
    assert manifest["case_ids"] == [c.case_id for c in sweep.cases]


def test_rollover_margin_matches_stability_module(first_run, small):
    """The recorded minimum margin is stability_margins' over the sampled rows."""
    from quadcrawler.stability.fast import stability_margins
    from quadcrawler.state import State
    from quadcrawler.trajectory import read_trajectory_csv

    sweep, _ = small
    _, out = first_run
    case = sweep.cases[0]
    sc = sweep_case.case_scenario(sweep.base, case.params)
    tr = read_trajectory_csv(out / "cases" / case.case_id / "trajectory.csv")
    from quadcrawler.rotations import rpy_to_matrix

    margins = []
    for k in range(0, tr["t"].size, 10):
        R = rpy_to_matrix(np.array([tr["roll"][k], tr["pitch"][k], tr["yaw"][k]]))
        alpha = np.array([tr[f"alpha{i}"][k] for i in range(1, 5)])
        pos = np.array([tr["x"][k], tr["y"][k], tr["z"][k]])
        state = State(pos, R, alpha, outrigger=sc.initial_outrigger)
        margins.append(stability_margins(sc.machine, state, sc.terrain).static_margin_m)
    row = json.loads((out / "cases" / case.case_id / "case.json").read_text())["row"]
    assert row["min_static_margin_m"] == pytest.approx(min(margins), abs=1e-6)  # CSV rounding


@pytest.mark.slow  # first_run and the rollover test keep the runner in the edit loop
def test_two_runs_give_identical_tables(client, first_run, small):
    """Bit for bit, on the same machine and library versions (two runs of this session)."""
    sweep, folder = small
    run = run_sweep(sweep, folder / "run2", client=client)
    assert run.complete
    assert table_bytes(folder / "run2") == table_bytes(first_run[1])
    for case in sweep.cases:
        a = (first_run[1] / "cases" / case.case_id / "metrics.json").read_bytes()
        assert (folder / "run2" / "cases" / case.case_id / "metrics.json").read_bytes() == a


@pytest.mark.slow
def test_killed_sweep_resumes_to_the_same_table(client, first_run, small):
    sweep, folder = small
    out = folder / "run3"
    part = run_sweep(sweep, out, client=client, stop_after=3)
    assert not part.complete and part.n_run == 3
    assert not (out / "results.csv").exists()
    done = sorted(p.name for p in (out / "cases").iterdir())
    assert len(done) == 3
    (out / "cases" / ".tmp-deadbeef0000-x").mkdir()  # a write cut short by the kill
    rest = run_sweep(sweep, out, client=client)
    assert rest.complete and rest.n_skipped == 3 and rest.n_run == 5
    assert table_bytes(out) == table_bytes(first_run[1])
    assert not any(p.name.startswith(".") for p in (out / "cases").iterdir())
    # a finished sweep rerun does nothing and rewrites the same table
    again = run_sweep(sweep, out, client=client)
    assert again.n_run == 0 and table_bytes(out) == table_bytes(first_run[1])
    # a case lost after the table was written is run again
    import shutil

    shutil.rmtree(out / "cases" / sweep.cases[5].case_id)
    (out / "results.csv").unlink()
    manifest = json.loads((out / "sweep.json").read_text())
    manifest["code_sha256"] = "0" * 64  # begun by other sources: resumed with a warning
    (out / "sweep.json").write_text(json.dumps(manifest))
    with pytest.warns(sw.SweepCodeWarning, match="other quadcrawler sources"):
        again = run_sweep(sweep, out, client=client)
    assert again.n_run == 1 and table_bytes(out) == table_bytes(first_run[1])


@pytest.mark.slow  # its own Dask cluster
@pytest.mark.filterwarnings("ignore:Port 8787 is already in use")
def test_failing_case_is_recorded(monkeypatch, small, first_run):
    """A case that raises is recorded with its error; the others finish; retry reruns it."""
    from distributed import Client, LocalCluster

    sweep, folder = small
    bad = sweep.cases[2]
    real = sweep_case._simulate

    def flaky(scenario, engine):
        if np.all(scenario.machine.link_lengths == bad.params["link_length"]) and \
                scenario.machine.payload_mass == bad.params["payload"] and \
                scenario.terrain.heights.sum() == sweep_case.case_scenario(
                    sweep.base, bad.params).terrain.heights.sum():
            raise RuntimeError("hydraulics on fire")
        return real(scenario, engine)

    monkeypatch.setattr(sweep_case, "_simulate", flaky)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster, Client(cluster) as c:
        out = folder / "failing"
        run = run_sweep(sweep, out, client=c)
        assert run.complete and run.n_failed == 1
        rows = (out / "results.csv").read_text().splitlines()
        failed = [r for r in rows if r.startswith(bad.case_id)]
        assert failed and ",failed,RuntimeError: hydraulics on fire," in failed[0]
        assert sum(",ok,," in r for r in rows) == 7
        assert "hydraulics on fire" in (out / "cases" / bad.case_id / "error.txt").read_text()
        summary = json.loads((out / "summary.json").read_text())
        assert summary["failed_cases"] == [bad.case_id] and summary["n_ok"] == 7
        # a plain rerun keeps the failure; --retry-failed runs it again
        assert run_sweep(sweep, out, client=c).n_run == 0
        monkeypatch.setattr(sweep_case, "_simulate", real)
        retry = run_sweep(sweep, out, client=c, retry_failed=True)
        assert retry.n_run == 1 and retry.n_failed == 0
    assert table_bytes(out)[0] == table_bytes(first_run[1])[0]


@pytest.mark.slow
@pytest.mark.mujoco
def test_mujoco_engine_deterministic(client, tmp_path):
    """Bit for bit on the same machine and library versions; across CPUs MuJoCo may differ."""
    data = sweep_dict(engine="mujoco", grid={"link_length": [1.2]}, random={
        "seed": 1, "samples": 1, "terrain_seed": {"integers": [0, 99]}},
        run={"duration": 0.3, "margin_stride": 10})
    sweep = load_sweep(write_case(tmp_path, data))
    a = run_sweep(sweep, tmp_path / "a", client=client)
    b = run_sweep(sweep, tmp_path / "b", client=client)
    assert a.complete and b.complete and a.n_failed == 0
    assert table_bytes(tmp_path / "a") == table_bytes(tmp_path / "b")
    metrics = json.loads(next((tmp_path / "a" / "cases").glob("*/metrics.json")).read_text())
    assert metrics["engine"] == "mujoco"


def test_command_refuses_other_sweep_in_same_folder(first_run, small, tmp_path):
    _, out = first_run
    data = sweep_dict(grid={"link_length": [1.0]})
    sweep_file = write_case(tmp_path, data)
    before = sorted(p.name for p in out.rglob("*"))
    code, stdout, stderr = run_command([str(sweep_file), "--out", str(out), "--quiet"])
    assert code == 2 and stdout == ""
    assert_one_error_line(stderr, out.name, "different sweep", "sweep_sha256")
    assert sorted(p.name for p in out.rglob("*")) == before


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("over", "key"),
    [
        ({"grid": {"link_length": [1.0, math.nan]}}, "grid.link_length[1]"),
        ({"grid": {"link_length": [math.inf]}}, "grid.link_length[0]"),
        ({"grid": {"link_length": [-1.0]}}, "grid.link_length[0]"),
        ({"grid": {"outrigger": [0.9]}}, "grid.outrigger[0]"),
        ({"grid": {"mass": [0.0]}}, "grid.mass[0]"),
        ({"grid": {"link_length": []}}, "grid.link_length"),
        ({"grid": {"link_length": [1.0, 1.0]}}, "grid.link_length"),
        ({"grid": {"link_length": 1.0}}, "grid.link_length"),
        ({"grid": {"link_lenght": [1.0]}}, "grid.link_lenght"),
        ({"grid": {"terrain_seed": [1.5]}}, "grid.terrain_seed[0]"),
        ({"grid": {"terrain_seed": [-1]}}, "grid.terrain_seed[0]"),
        ({"grid": {"engine": ["kinematik"]}}, "grid.engine[0]"),
        ({"grid": {"gain": [1.0]}}, "grid.gain"),
        ({"grid": {"link_length": np.linspace(1, 1.4, 400).tolist(),
                   "terrain_seed": list(range(400))}}, "grid"),
        ({"random": {"seed": -1, "samples": 2, "payload": {"uniform": [0, 1]}}}, "random.seed"),
        ({"random": {"seed": 1, "samples": 0, "payload": {"uniform": [0, 1]}}},
         "random.samples"),
        ({"random": {"seed": 1, "samples": 2, "payload": {"uniform": [1, 0]}}},
         "random.payload.uniform"),
        ({"random": {"seed": 1, "samples": 2, "payload": {"uniform": [0, 1], "choice": [1]}}},
         "random.payload"),
        ({"random": {"seed": 1, "samples": 2, "link_length": {"uniform": [1, 2]}}},
         "random.link_length"),
        ({"random": {"seed": 1, "samples": 2, "terrain_seed": {"uniform": [1, 2]}}},
         "random.terrain_seed"),
        ({"grid": {"link_length": [1.2]},
          "random": {"seed": 1, "samples": 2, "terrain_seed": {"uniform": [1, 2]}}},
         "random.terrain_seed.uniform"),
        ({"engine": "fast"}, "engine"),
        ({"scenario": "nope.toml"}, "scenario"),
        ({"scenrio": "s.toml"}, "scenrio"),
        ({"run": {"duration": 0.015}}, "run.duration"),
        ({"run": {"margin_stride": 0}}, "run.margin_stride"),
        ({"run": {"trajectory": 1}}, "run.trajectory"),
        ({"faults": {"stuck": {"kind": "stuck_cylinder", "leg": 2, "t_start": 1.0}}},
         "faults.stuck"),
        ({"faults": {"stuck": {"kind": "stuck_cylinder", "leg": 5}}}, "faults.stuck.leg"),
        ({"grid": {}, "random": None}, "grid"),
    ],
)
def test_bad_sweep_refused(tmp_path, over, key):
    data = sweep_dict(**over)
    data = {k: v for k, v in data.items() if v is not None}
    sweep_file = write_case(tmp_path, data)
    with pytest.raises(InputError) as info:
        load_sweep(sweep_file)
    assert info.value.key == key, info.value.one_line()
    line = check_refused(tmp_path, sweep_file, info.value)
    assert "w.toml" in line


def test_terrain_seed_needs_rough_scenario(tmp_path):
    sweep_file = write_case(tmp_path, sweep_dict(), scenario=scenario_dict(terrain={}))
    line = check_refused(tmp_path, sweep_file)
    assert "w.toml" in line and "rough" in line and "grid.terrain_seed[0]" in line


@pytest.mark.parametrize(
    ("argv", "needle"),
    [(["--workers", "0"], "--workers"), (["--scheduler", "not an address"], "--scheduler"),
     (["--workers", "x"], "<argument>")],
)
def test_bad_arguments_refused(tmp_path, argv, needle):
    line = check_refused(tmp_path, write_case(tmp_path, sweep_dict()), extra=argv)
    assert needle in line


def test_output_folder_refused(tmp_path):
    sweep_file = write_case(tmp_path, sweep_dict())
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    code, _, stderr = run_command([str(sweep_file), "--out", str(busy), "--quiet"])
    assert code == 2
    assert_one_error_line(stderr, "busy", "manifest")
    assert sorted(p.name for p in busy.iterdir()) == ["notes.txt"]
    code, _, stderr = run_command([str(sweep_file), "--out", str(tmp_path / "w.toml"),
                                   "--quiet"])
    assert code == 2
    assert_one_error_line(stderr, "not a folder")
    code, _, stderr = run_command([str(tmp_path / "missing.toml"), "--out",
                                   str(tmp_path / "o"), "--quiet"])
    assert code == 2
    assert_one_error_line(stderr, "missing.toml", "no such sweep file")


def test_shipped_design_sweep_loads():
    sweep = load_sweep("design")
    assert len(sweep.cases) == 27
    assert sweep.parameters == ("link_length", "outrigger", "terrain_seed")
    assert sweep.base.terrain_table["kind"] == "rough"


# --------------------------------------------------------------------------- properties

_KEY_ALPHABET = string.ascii_letters + string.digits + "_-"

BAD_VALUES = st.one_of(
    st.sampled_from([
        math.nan, math.inf, -math.inf, -1.0, 0.0, -1e6, 1e6, 1e300, "", "x", "rough",
        "kinematic", True, False, [], [1.0], [1.0, 2.0], [1.0, 1.0], [math.nan], [-1.0, 2.0],
        [[1.0, 2.0, 3.0]], {}, {"a": 1}, {"uniform": [0.0, 1.0]}, {"choice": []},
        {"integers": [3, 1]}, [{"a": 1}], [2**63], [1, 2.5, "x"],
    ]),
    st.floats(min_value=-1e6, max_value=1e6),
    st.floats(allow_nan=True, allow_infinity=True, width=32).filter(
        lambda x: not math.isfinite(x) or abs(x) < 1e6),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.text(alphabet=_KEY_ALPHABET, max_size=8),
    st.lists(st.floats(min_value=-1e3, max_value=1e3), max_size=6),
    st.lists(st.integers(min_value=-5, max_value=10**6), max_size=6),
).map(copy.deepcopy)


@st.composite
def mutated(draw, base: dict) -> dict:
    """``base`` with one to three mutations: drop, add an unknown key, replace a value."""
    data = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["drop", "add", "replace", "replace", "replace"]))
        if op == "add":
            path = draw(st.sampled_from(table_paths(data)))
            key = draw(st.one_of(
                st.sampled_from(sorted(sw.PARAMETERS) + ["gain", "fault", "seed", "samples",
                                                         "uniform", "choice", "integers"]),
                st.text(alphabet=_KEY_ALPHABET, min_size=1, max_size=12)))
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


def _property_case(sweep=None, scenario=None, machine=None) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        sweep_file = write_case(folder, sweep if sweep is not None else sweep_dict(),
                                scenario, machine)
        try:
            load_sweep(sweep_file)
        except InputError as err:
            event("input error")
            check_refused(folder, sweep_file, err)
        else:
            event("still valid")


def _settings(n: int):
    return settings(max_examples=n, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.slow
@_settings(450)
@given(data=mutated(sweep_dict()))
def test_property_malformed_sweep(data):
    try:
        sweep_from_dict(data, file="<dict>")
    except InputError:
        pass
    _property_case(sweep=data)


@pytest.mark.slow
@_settings(200)
@given(data=mutated(scenario_dict()))
def test_property_malformed_referenced_scenario(data):
    _property_case(scenario=data)


@pytest.mark.slow
@_settings(200)
@given(data=mutated(default_machine_dict()))
def test_property_malformed_referenced_machine(data):
    _property_case(machine=data)


@pytest.mark.slow  # fast siblings: test_bad_sweep_refused, tests/test_bad_input.py
@_settings(200)
@given(
    content=st.one_of(
        st.binary(max_size=300),
        st.text(alphabet='[]{}=".,#\n abc01-+eE_:', max_size=120).map(str.encode),
    ),
    kind=st.sampled_from(["sweep", "scenario", "machine"]),
)
def test_property_garbage_files(content, kind):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        files = {"sweep": sweep_dict(), "scenario": None, "machine": None}
        files[kind] = content
        sweep_file = write_case(folder, files["sweep"], files["scenario"], files["machine"])
        with pytest.raises(InputError) as info:
            load_sweep(sweep_file)
        check_refused(folder, sweep_file, info.value)
