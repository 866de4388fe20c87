"""Rerun recordings of runs (issue 18): read back with the SDK's own reader.

The recording is read with ``rerun.chunk.RrdReader`` (through
:func:`quadcrawler.viz.rerun.read_recording`) and checked against the
trajectory CSV the same run wrote: entity paths, the number of samples per
timeline (the stated decimation), and the 3D poses at sampled rows.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun  # noqa: F401  (the test extra installs rerun-sdk: fail loudly without it)

from quadcrawler import load_scenario
from quadcrawler.app.cli import main
from quadcrawler.engines.kinematic import simulate
from quadcrawler.kinematics import sprocket_positions
from quadcrawler.rotations import rpy_to_matrix
from quadcrawler.terrain import StepTerrain, rough_terrain
from quadcrawler.viz.rerun import (
    SCALAR_RATE_HZ,
    SCENE_RATE_HZ,
    Track,
    comparison_tracks,
    read_recording,
    terrain_mesh,
    track_from_result,
    write_recording,
)
from quadcrawler.viz.run_folder import read_trajectory_columns
from quadcrawler.viz.scene import decimate, scene_frames, track_slip

POSE_TOL_M = 1e-5      # positions are stored as float32 by Rerun (about 1e-7 relative)
ROT_TOL = 1e-5         # rotation-matrix entries from float32 quaternions

SCENE_ENTITIES = ("terrain", "platform", "platform/box", "legs", "crawlers", "contacts",
                  "normals", "support_polygon", "cog_ground")
PLOT_ENTITIES = (
    "twist/vx_m_s", "twist/vy_m_s", "twist/vz_m_s", "twist/wx_rad_s", "twist/wy_rad_s",
    "twist/wz_rad_s", "attitude/roll_deg", "attitude/pitch_deg", "height/z_m",
    "joints/alpha1_deg", "sprocket_rate/track4_rad_s", "slip/track1/longitudinal_m_s",
    "slip/track4/lateral_m_s", "slip/residual_m_s", "margins/static_m", "margins/fasm_n_m",
    "margins/nesm_m",
)


def _quat_matrix(q_xyzw) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(q_xyzw, dtype=float)).as_matrix()


@pytest.fixture(scope="module")
def pitch_run(tmp_path_factory) -> tuple[Path, Path]:
    """``simulate pitch --rerun`` through the command: (output folder, recording)."""
    base = tmp_path_factory.mktemp("rerun")
    out, rrd = base / "pitch", base / "pitch.rrd"
    assert main(["simulate", "pitch", "--out", str(out), "--rerun", str(rrd), "--quiet",
                 "--no-plots"]) == 0  # no figure is checked here
    return out, rrd


def test_recording_reads_back_with_the_csv_poses(pitch_run):
    out, rrd = pitch_run
    cols = read_trajectory_columns(out / "trajectory.csv")
    n = cols["t"].size
    data = read_recording(rrd)

    # entity paths
    for name in SCENE_ENTITIES:
        assert f"/run/world/{name}" in data, name
    for name in PLOT_ENTITIES:
        assert f"/run/plots/{name}" in data, name
    assert "/run/events" in data and "/meta/recording" in data

    # samples per timeline, against the trajectory's rows and the stated decimation
    meta = json.loads(data["/meta/recording"].static["TextDocument:text"][0])
    dec = meta["decimation"]["run"]
    assert dec["rows"] == n == 10001
    scene_rows, scene_step = decimate(cols["t"], SCENE_RATE_HZ)
    plot_rows, plot_step = decimate(cols["t"], SCALAR_RATE_HZ)
    assert (scene_step, plot_step) == (dec["scene_every_rows"], dec["plots_every_rows"]) == (20, 5)
    assert dec["scene_rate_hz"] == pytest.approx(50.0)
    assert dec["plots_rate_hz"] == pytest.approx(200.0)
    assert scene_rows.size == 501 and plot_rows.size == 2001
    for name in ("platform", "legs", "crawlers", "contacts", "normals", "support_polygon",
                 "cog_ground"):
        e = data[f"/run/world/{name}"]
        np.testing.assert_array_equal(e.row, scene_rows, err_msg=name)
        np.testing.assert_allclose(e.time, cols["t"][scene_rows], atol=1e-9, err_msg=name)
    for name in PLOT_ENTITIES:
        e = data[f"/run/plots/{name}"]
        expected = scene_rows if name.startswith("margins/") else plot_rows
        np.testing.assert_array_equal(e.row, expected, err_msg=name)
    vx = data["/run/plots/twist/vx_m_s"]
    np.testing.assert_allclose([v[0] for v in vx.components["Scalars:scalars"]],
                               cols["vx"][plot_rows], rtol=1e-9, atol=1e-12)

    # 3D poses at three sampled times equal the CSV's
    machine = load_scenario("pitch").machine
    plat, crawlers = data["/run/world/platform"], data["/run/world/crawlers"]
    legs = data["/run/world/legs"]
    tilted = 0
    for t_s in (2.5, 3.3, 7.7):
        j = int(np.flatnonzero(np.isclose(plat.time, t_s, atol=1e-9))[0])
        k = int(plat.row[j])
        p = np.array([cols["x"][k], cols["y"][k], cols["z"][k]])
        R = rpy_to_matrix(np.array([cols["roll"][k], cols["pitch"][k], cols["yaw"][k]]))
        tilted += abs(cols["pitch"][k]) > math.radians(0.5)
        np.testing.assert_allclose(plat.components["Transform3D:translation"][j][0], p,
                                   atol=POSE_TOL_M)
        np.testing.assert_allclose(_quat_matrix(plat.components["Transform3D:quaternion"][j][0]),
                                   R, atol=ROT_TOL)
        alpha = np.array([cols[f"alpha{i}"][k] for i in range(1, 5)])
        s_a = p + sprocket_positions(machine, alpha) @ R.T
        np.testing.assert_allclose(crawlers.components["Boxes3D:centers"][j], s_a,
                                   atol=POSE_TOL_M)
        strips = np.array(legs.components["LineStrips3D:strips"][j])  # (4, 2, 3)
        np.testing.assert_allclose(strips[:, 0], p + machine.hips_b @ R.T, atol=POSE_TOL_M)
        np.testing.assert_allclose(strips[:, 1], s_a, atol=POSE_TOL_M)
    assert tilted >= 2  # the sampled poses are not all level: the check can fail


def test_view_of_the_folder_gives_the_same_scene(pitch_run, tmp_path, capsys):
    out, rrd = pitch_run
    again = tmp_path / "view.rrd"
    assert main(["view", str(out), "-o", str(again)]) == 0
    assert "scene every 20 (50 Hz)" in capsys.readouterr().out
    a, b = read_recording(rrd), read_recording(again)
    assert set(a) == set(b)
    pa, pb = a["/run/world/platform"], b["/run/world/platform"]
    np.testing.assert_array_equal(pa.row, pb.row)
    np.testing.assert_allclose(np.array(pa.components["Transform3D:translation"])[:, 0],
                               np.array(pb.components["Transform3D:translation"])[:, 0],
                               atol=POSE_TOL_M)
    ma = [v[0] for v in a["/run/plots/margins/static_m"].components["Scalars:scalars"]]
    mb = [v[0] for v in b["/run/plots/margins/static_m"].components["Scalars:scalars"]]
    np.testing.assert_allclose(ma, mb, atol=1e-6)
    # the static margin's minimum is the one metrics.json reports (same 50 Hz grid)
    metrics = json.loads((out / "metrics.json").read_text())
    assert min(ma) == pytest.approx(metrics["min_static_margin_m"], abs=1e-9)


def test_crawlers_take_the_support_plane_on_a_slope():
    """The crawlers are not drawn level: their z axis is the slope's normal."""
    sc = load_scenario("slope")
    res = simulate(sc)
    tr = track_from_result(res)
    rows = np.array([0, tr.rows // 2, tr.rows - 1])
    fr = scene_frames(sc, tr.columns, rows)
    z_c = fr.crawler_R_ac[..., :, 2]
    normal = sc.terrain.normal(fr.sprockets_a[..., :2])
    np.testing.assert_allclose(z_c, normal, atol=1e-9)
    tilt = np.degrees(np.arccos(z_c[..., 2]))
    assert np.all(tilt > 1.0)  # a slope, not level ground
    # x_C is x_B projected on the plane (docs/conventions.md section 1)
    x_b = fr.R_ab[:, None, :, 0]
    assert np.all(np.sum(fr.crawler_R_ac[..., :, 0] * x_b, axis=-1) > 0.9)
    np.testing.assert_allclose(np.einsum("nkji,nkjl->nkil", fr.crawler_R_ac, fr.crawler_R_ac),
                               np.broadcast_to(np.eye(3), fr.crawler_R_ac.shape), atol=1e-12)


@pytest.mark.mujoco
def test_plant_crawlers_are_drawn_as_the_plant_measured_them(tmp_path):
    """A plant run carries each crawler's measured attitude; the scene draws that one."""
    import dataclasses

    from quadcrawler.engines.mujoco import simulate_mujoco
    from quadcrawler.trajectory import CRAWLER_COLUMNS

    sc = dataclasses.replace(load_scenario("slope"), duration=1.0)
    res = simulate_mujoco(sc)
    tr = res.trajectory
    assert tr.crawler_rpy_a is not None and tr.crawler_rpy_a.shape == (tr.t.size, 4, 3)
    track = track_from_result(res)
    assert set(CRAWLER_COLUMNS) <= set(track.columns)
    rows = np.array([0, track.rows // 2, track.rows - 1])
    fr = scene_frames(sc, track.columns, rows)
    np.testing.assert_allclose(fr.crawler_R_ac, rpy_to_matrix(tr.crawler_rpy_a[rows]),
                               atol=1e-12)
    # resting on the 6 deg slope, each crawler's measured normal is the slope's (its
    # hinges let it conform), within a degree, and its x axis points along the track
    normal = sc.terrain.normal(fr.sprockets_a[..., :2])
    angle = np.degrees(np.arccos(np.clip(np.sum(fr.crawler_R_ac[..., 2] * normal, -1), -1, 1)))
    assert np.all(angle < 1.0), angle
    assert np.all(np.sum(fr.crawler_R_ac[..., 0] * fr.R_ab[:, None, :, 0], axis=-1) > 0.9)
    # the written CSV carries the columns, and view reads them back
    path = tmp_path / "trajectory.csv"
    tr.write_csv(path)
    cols = read_trajectory_columns(path)
    np.testing.assert_allclose(cols["crawler_pitch2"], tr.crawler_rpy_a[:, 1, 1], atol=1e-9)


@pytest.mark.filterwarnings("ignore::quadcrawler.engines.result.ContactWarning")
def test_scene_polygon_and_margins_agree_with_the_stability_package():
    """The vectorised patch corners and hull give support_polygon's vertices (rough ground)."""
    from quadcrawler.stability import stability_analysis, support_polygon
    from quadcrawler.state import State
    from quadcrawler.viz.scene import LIFT_M

    sc = load_scenario("rough")
    tr = track_from_result(simulate(sc))
    rows = np.array([0, 1234, 2500, tr.rows - 1])
    fr = scene_frames(sc, tr.columns, rows)
    for j, k in enumerate(rows):
        c = tr.columns
        state = State([c["x"][k], c["y"][k], c["z"][k]], fr.R_ab[j],
                      [c[f"alpha{i}"][k] for i in range(1, 5)], outrigger=sc.initial_outrigger)
        poly = support_polygon(sc.machine, state, sc.terrain)
        np.testing.assert_allclose(fr.polygons_a[j] - [0, 0, LIFT_M], poly.vertices_a,
                                   atol=1e-9)
        np.testing.assert_allclose(fr.contacts_a[j], poly.patch_centres_a, atol=1e-9)
        plain = stability_analysis(sc.machine, state, sc.terrain)
        assert fr.static_margin_m[j] == pytest.approx(plain.static.margin_m, abs=1e-9)


def test_track_slip_is_the_residual_of_eq_7():
    """For the kinematic engine the per-track slips' root sum square is the CSV residual."""
    sc = load_scenario("roll")
    tr = track_from_result(simulate(sc))
    slip = track_slip(sc, tr.columns)
    rss = np.sqrt(np.sum(slip**2, axis=(1, 2)))
    assert tr.columns["residual"].max() > 1e-3  # the roll inputs need slip
    np.testing.assert_allclose(rss, tr.columns["residual"], atol=1e-9)


def test_terrain_mesh_follows_the_terrain():
    step = StepTerrain(x0=1.0, height_m=0.3, ramp=0.0)
    v, tri, nrm = terrain_mesh(step, (-2.0, 3.0, -1.0, 1.0))
    np.testing.assert_allclose(v[:, 2], step.height(v[:, :2]), atol=1e-12)
    assert tri.max() < v.shape[0] and tri.shape[1] == 3
    assert np.any(np.isclose(v[:, 0], 1.0)) and {0.0, 0.3} <= set(np.round(v[:, 2], 9))
    rough = rough_terrain(seed=3, amplitude=0.2, wavelength=2.0, size=(8.0, 8.0))
    v, tri, nrm = terrain_mesh(rough, (-3.0, 3.0, -3.0, 3.0))
    np.testing.assert_allclose(v[:, 2], rough.height(v[:, :2]), atol=1e-12)
    assert np.ptp(v[:, 2]) > 0.05
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-9)


def test_events_and_two_trees(tmp_path):
    """Events become text logs at their times; two runs go on two entity trees."""
    sc = load_scenario("pitch")
    res = simulate(sc)
    metrics = dict(res.metrics())
    metrics["interlock_events"] = [{"t_s": 4.25, "margin_m": 0.21, "action": "stop_and_level"}]
    metrics["fault_events"] = [{"t": 6.5, "kind": "stuck_cylinder", "leg": 2,
                                "evidence": {"stroke_error_m": 0.03}}]
    model = track_from_result(res, "model/pitch")
    cols = dict(model.columns)
    cols["pitch_est"] = cols["pitch"] + 0.01  # an estimator's column: its error is plotted
    plant = Track("plant/pitch", sc, cols, metrics)
    path = tmp_path / "two.rrd"
    summary = write_recording(path, [model, plant], comparison=True)
    data = read_recording(path)
    for top in ("model", "plant"):
        assert f"/{top}/pitch/world/platform" in data
        assert f"/{top}/pitch/plots/twist/wz_rad_s" in data
    ev = data["/plant/pitch/events"]
    texts = [v[0] for v in ev.components["TextLog:text"]]
    assert any("interlock stop_and_level" in s for s in texts)
    k = next(i for i, s in enumerate(texts) if "stuck_cylinder" in s)
    assert ev.time[k] == pytest.approx(6.5) and "leg 2" in texts[k]
    err = data["/plant/pitch/plots/estimator/pitch_error"].components["Scalars:scalars"]
    np.testing.assert_allclose([v[0] for v in err], 0.01, atol=1e-12)
    assert "/model/pitch/plots/estimator/pitch_error" not in data
    assert summary.size_bytes == path.stat().st_size > 0
    assert not list(tmp_path.glob(".*tmp*"))  # nothing left beside the file


def test_comparison_puts_cases_in_lanes(tmp_path):
    pitch, roll = simulate(load_scenario("pitch")), simulate(load_scenario("roll"))
    tracks = comparison_tracks([("pitch", pitch, pitch), ("roll", roll, roll)])
    assert [t.root for t in tracks] == ["model/pitch", "plant/pitch", "model/roll", "plant/roll"]
    assert tracks[0].offset_a == tracks[1].offset_a != tracks[2].offset_a == tracks[3].offset_a


@pytest.mark.parametrize(("argv", "needle"), [
    (["simulate", "pitch", "--out", "{d}/o", "--rerun", "{d}/x.txt"], "--rerun"),
    (["simulate", "pitch", "--out", "{d}/o", "--rerun", "{d}/missing/x.rrd"], "missing"),
    (["view", "{d}/nothing"], "nothing"),
    (["view", "{d}/run", "--open"], "--open"),
])
def test_bad_recording_arguments_exit_2(tmp_path, capsys, monkeypatch, argv, needle):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    argv = [a.format(d=tmp_path) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
    assert not (tmp_path / "o").exists()
    assert not list(tmp_path.glob("**/*.rrd"))


def test_recording_inside_the_output_folder(tmp_path):
    out = tmp_path / "new" / "run"
    assert main(["simulate", "pitch", "--out", str(out), "--rerun", str(out / "run.rrd"),
                 "--quiet", "--no-plots"]) == 0
    assert (out / "run.rrd").is_file() and (out / "trajectory.csv").is_file()
    assert "/run/world/platform" in read_recording(out / "run.rrd")
    assert main(["simulate", "pitch", "--out", str(out), "--rerun",
                 str(out / "sub" / "run.rrd"), "--quiet"]) == 2


def _bad_folder(pitch_run, tmp_path: Path, what: str) -> Path:
    out, _ = pitch_run
    folder = tmp_path / "run"
    folder.mkdir()
    metrics = json.loads((out / "metrics.json").read_text())
    lines = (out / "trajectory.csv").read_text().splitlines()[:50]
    if what == "scenario":
        metrics.pop("scenario")
    elif what == "unknown":
        metrics["scenario"] = "no_such_scenario"
    elif what == "nan":
        cells = lines[3].split(",")
        cells[4] = "nan"
        lines[3] = ",".join(cells)
    elif what == "column":
        lines = [",".join(c for c in line.split(",")[:5]) for line in lines]
    elif what == "event":
        metrics["joint_limit_events"] = [{"t_start_s": "soon"}]
    (folder / "metrics.json").write_text(json.dumps(metrics))
    (folder / "trajectory.csv").write_text("\n".join(lines) + "\n")
    return folder


@pytest.mark.parametrize(("what", "needle"), [
    ("scenario", "key 'scenario'"), ("unknown", "no_such_scenario"), ("nan", "key 'row[3].roll'"),
    ("column", "key 'pitch'"), ("event", "joint_limit_events[0].t_start_s"),
])
def test_view_of_a_bad_folder_exits_2(pitch_run, tmp_path, capsys, what, needle):
    folder = _bad_folder(pitch_run, tmp_path, what)
    assert main(["view", str(folder)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert str(folder) in err[0]
    assert not (folder / "run.rrd").exists()


@pytest.mark.slow  # test_events_and_two_trees is its fast sibling
def test_control_run_records_controlled_and_passive(tmp_path):
    rrd = tmp_path / "course.rrd"
    assert main(["control", "course", "--engine", "kinematic", "--duration", "1", "--out",
                 str(tmp_path / "c"), "--rerun", str(rrd), "--quiet"]) == 0
    data = read_recording(rrd)
    rows = read_trajectory_columns(tmp_path / "c" / "trajectory.csv")["t"].size
    for tree in ("controlled", "passive"):
        assert data[f"/{tree}/plots/cylinders/stroke1_m"].row.size == rows
        assert f"/{tree}/plots/height/reference_m" in data
        assert f"/{tree}/plots/attitude/roll_ref_deg" in data
    off_c = data.get("/controlled/world")
    off_p = data["/passive/world"].static["Transform3D:translation"][0]
    assert off_c is None and off_p[1] < -5.0  # the passive machine drawn beside


def test_the_module_imports_no_rerun():
    code = ("import sys, quadcrawler.viz.rerun, quadcrawler.viz.scene, "
            "quadcrawler.viz.run_folder; print('rerun' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"
