"""The rerun debug viewer: files verify, read back with the logged data, blueprint, screenshots.

Every ``.rrd`` here is written by the real rerun SDK, checked with the real ``rerun rrd verify`` and
read back with rerun's own chunk reader (:func:`perception.viewer.read_rrd`).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal

import numpy as np
import pytest

from perception import viewer
from perception.commands import view as view_cmd


def _parse(argv):
    p = argparse.ArgumentParser()
    view_cmd.register(p.add_subparsers())
    return p.parse_args(["view", *argv])


def _positions(entity, component):
    """All logged rows of a component as arrays."""
    return [np.asarray(v, dtype=np.float64) for v in entity["values"][component]]


@pytest.fixture(scope="module")
def box_run(tmp_path_factory):
    """One exact ray-cast frame (8 cm box 45 cm ahead) through the CLI path, saved to .rrd."""
    d = tmp_path_factory.mktemp("view_box")
    path = d / "box.rrd"
    rec = viewer.new_recording("test-box")
    viewer.save(rec, path)
    info = view_cmd.log_box(rec, 0.08, 0.45)
    viewer.finish(rec)
    return path, info, viewer.read_rrd(path)


def test_box_rrd_verifies(box_run):
    path, _, _ = box_run
    out = viewer.verify_rrd(path)
    assert "without error" in out


def test_box_rrd_holds_every_view_with_the_logged_data(box_run):
    _, info, summary = box_run
    ents = summary["entities"]
    est = info["estimate"]
    assert est.valid and abs(est.z_m_raw - 0.08) < 0.005

    # 3D: camera pose per frame, intrinsics static, depth image, strip, leg, truth box.
    cam = ents["/world/camera"]
    assert "Pinhole:image_from_camera" in cam["components"] and "Transform3D:translation" in cam["components"]
    assert {"time", "sample"} <= cam["timelines"]
    assert ents["/world/camera/depth"]["components"]["DepthImage:buffer"] == [1]
    strip = _positions(ents["/world/strip"], "Points3D:positions")[0]
    assert len(strip) == info["strip"] > 10000
    # The viewer's strip (every pixel) is the pipeline's strip (pre-selected blocks): same count.
    assert len(strip) == est.n_points["cropped"]
    assert np.all(np.abs(strip[:, 1]) <= 0.075 + 1e-6)
    assert len(_positions(ents["/world/leg/toe"], "Points3D:positions")[0]) == 1
    assert ents["/world/obstacle/true"]["components"]["Boxes3D:half_sizes"] == [1]

    # Sagittal map: points, key points (x, -z), z_m line, truth; static axes.
    sag = ents["/sagittal/points"]
    assert _positions(sag, "Points2D:positions")[0].shape == (info["points"], 2)
    kp = _positions(ents["/sagittal/keypoints"], "Points2D:positions")[0]
    np.testing.assert_allclose(kp, np.c_[est.keypoints[:, 0], -est.keypoints[:, 1]], atol=1e-9)
    zm = _positions(ents["/sagittal/z_m"], "LineStrips2D:strips")[0]
    np.testing.assert_allclose(zm[0][:, 1], -est.z_m)
    assert "Boxes2D:half_sizes" in ents["/sagittal/truth"]["components"]
    assert ents["/sagittal/axes/grid"]["static"]
    # Joint space: the capture point only (no swing in a single frame).
    p = _positions(ents["/joint/p"], "Points2D:positions")[0]
    np.testing.assert_allclose(p, [[-20.0, -5.0]], atol=1e-9)


def test_blueprint_names_the_views(box_run):
    _, _, summary = box_run
    views = {name: (cls, origin) for cls, name, origin in summary["views"] if name}
    assert views[viewer.VIEW_3D] == ("3D", "world")
    assert views[viewer.VIEW_SAGITTAL] == ("2D", "sagittal")
    assert views[viewer.VIEW_JOINT] == ("2D", "joint")
    assert views[viewer.VIEW_ANGLES][0] == views[viewer.VIEW_HEIGHT][0] == "TimeSeries"


def test_joint_space_and_series_read_back(tmp_path):
    path = tmp_path / "joint.rrd"
    rec = viewer.new_recording("test-joint")
    viewer.save(rec, path)
    viewer.log_static(rec)
    mx = np.radians([[-30.0, 0.0], [10.0, 0.0], [5.0, 85.0], [-30.0, 85.0]])
    mz = np.radians([[-30.0, 0.0], [40.0, 0.0], [40.0, 30.0], [10.0, 60.0], [-30.0, 40.0]])
    t = np.linspace(0.0, 0.6, 61)
    traj = np.radians(np.c_[-15 + 40 * t, 120 * t * (1 - t)])
    ph = np.where(t < 0.2, 1, np.where(t < 0.4, 2, 3))
    for i in range(0, 61, 10):
        f = viewer.JointSpaceFrame(float(t[i]), *traj[i], int(ph[i]), mx, mz, math.radians(10.0), 0.5, traj[i, 1])
        c = viewer.log_joint_frame(rec, f, traj[: i + 1], ph[: i + 1])
        assert c == {"m_x": 4, "m_z": 5, "trajectory": i + 1}
    n = viewer.log_series(rec, viewer.SwingSeries(t, traj[:, 0], traj[:, 1], traj[:, 1], ph, 0.05 * t, 0.09 + 0 * t))
    viewer.finish(rec)
    viewer.verify_rrd(path)
    ents = viewer.read_rrd(path)["entities"]

    m_x = ents["/joint/m_x"]
    assert m_x["timelines"] == {"time"} and m_x["rows"] == 7
    outline = _positions(m_x, "LineStrips2D:strips")[0][0]
    # Closed outline in degrees, knee negated for the y-down view.
    np.testing.assert_allclose(outline, [[-30, 0], [10, 0], [5, -85], [-30, -85], [-30, 0]], atol=1e-9)
    assert ents["/joint/m_z/fill"]["rows"] == 7
    assert len(_positions(ents["/joint/m_z/fill"], "LineStrips2D:strips")[0]) > 50
    last = ents["/joint/trajectory"]["values"]["LineStrips2D:strips"][-1]
    assert [len(s) for s in last] == [20, 21, 22]  # three phases, joined by one shared sample
    assert ents["/joint/tangent"]["rows"] == 7
    for path_ in ("/series/angles/theta_h_deg", "/series/angles/theta_k_cmd_deg", "/series/angles/theta_k_deg",
                  "/series/phase/phase", "/series/height/toe_z_m", "/series/height/z_m"):
        assert ents[path_]["components"]["Scalars:scalars"].count(1) == n == 61, path_
    np.testing.assert_allclose(np.ravel(ents["/series/angles/theta_h_deg"]["values"]["Scalars:scalars"]),
                               np.degrees(traj[:, 0]))


def test_hatch_fills_inside_the_polygon_only():
    tri = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    seg = viewer.hatch_polygon(tri, 0.5)
    assert len(seg) == 7
    for (x0, y0), (x1, y1) in seg:
        assert x0 == x1 and 0 <= y0 < y1 <= 4 - x0 + 1e-9
        assert y1 - y0 == pytest.approx(4 - x0)
    assert len(viewer.hatch_polygon(np.zeros((2, 2)), 0.5)) == 0


def test_bad_inputs_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="JointSpaceFrame.theta_h_rad"):
        viewer.JointSpaceFrame(0.0, math.nan, 0.0, 1)
    with pytest.raises(ValueError, match="JointSpaceFrame.phase"):
        viewer.JointSpaceFrame(0.0, 0.0, 0.0, 7)
    with pytest.raises(ValueError, match="SwingSeries.theta_h_rad: expected 3"):
        viewer.SwingSeries(np.zeros(3), np.zeros(2), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    rec = viewer.new_recording("test-bad")
    with pytest.raises(ValueError, match="world_from_camera: expected a finite 4x4"):
        viewer.log_camera(rec, np.eye(3))
    with pytest.raises(ValueError, match="expected a .rrd file name"):
        viewer.save(rec, tmp_path / "x.txt")
    with pytest.raises(FileNotFoundError, match="recording not found"):
        viewer.screenshot(tmp_path / "missing.rrd", tmp_path / "x.png")
    with pytest.raises(view_cmd.CommandError, match="exactly one input"):
        view_cmd.run(_parse(["--box", "0.08", "0.4", "--simulate"]))
    with pytest.raises(view_cmd.CommandError, match="--box DISTANCE_M"):
        view_cmd.run(_parse(["--box", "0.08", "3.0", "--save", str(tmp_path / "b.rrd")]))


@pytest.mark.parametrize("extra", [[], ["--spawn"]])
def test_cli_without_display_saves_and_says_how_to_open(tmp_path, monkeypatch, capsys, extra):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    assert view_cmd.run(_parse(["--box", "0.04", "0.3", *extra])) == 0
    out = capsys.readouterr().out
    assert (tmp_path / view_cmd.DEFAULT_RRD).is_file()
    assert f"rerun {view_cmd.DEFAULT_RRD}" in out and "no display" in out


def _has_renderer() -> bool:
    return viewer.has_display() or shutil.which("Xvfb") is not None


@pytest.mark.skipif(not _has_renderer(), reason="no display and no Xvfb binary")
def test_screenshot_is_not_blank(box_run, tmp_path):
    import cv2

    path, _, _ = box_run
    png = viewer.screenshot(path, tmp_path / "shot.png", window_size="800x450", max_width_px=800)
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] == 800
    # The viewer's chrome is grey; logged data (turbo depth, orange strip, coloured lines) is not.
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    coloured = float(np.mean((hsv[..., 1] > 80) & (hsv[..., 2] > 80)))
    assert coloured > 0.02, f"only {coloured:.3%} coloured pixels: the data did not render"
    assert float(img.std()) > 10.0


@pytest.fixture(scope="module")
def dataset_run(tmp_path_factory):
    """A two-sample synthetic dataset (one .db3 recording) viewed through the CLI path."""
    from perception.dataset import make_dataset

    d = tmp_path_factory.mktemp("view_ds")
    make_dataset(d / "ds", "paper", 2, 3, frames_per_recording=2, progress=False)
    path = d / "ds.rrd"
    assert view_cmd.run(_parse([str(d / "ds"), "--mode", "paper", "--save", str(path)])) == 0
    return d / "ds", path, viewer.read_rrd(path)


def test_dataset_rrd_verifies_and_holds_each_sample_with_its_label(dataset_run):
    from perception.dataset import evaluate, load_dataset

    root, path, summary = dataset_run
    assert "without error" in viewer.verify_rrd(path)
    ents = summary["entities"]
    data = load_dataset(root)
    for p in ("/world/camera", "/world/camera/depth", "/world/strip", "/sagittal/points", "/sagittal/keypoints",
              "/sagittal/z_m_raw", "/sagittal/truth", "/joint/p"):
        assert "sample" in ents[p]["timelines"], p
        assert ents[p]["rows"] >= len(data.samples), p
    # Each sample's label box is drawn; the sagittal truth outline has the label's height.
    boxes = _positions(ents["/sagittal/truth"], "Boxes2D:half_sizes")
    assert [round(2 * b[0][1], 6) for b in boxes] == [s.label.height_m for s in data.samples]
    # What the viewer shows is what `stepsight eval` scored (same pose source, same pipeline).
    report = evaluate(data, mode="paper", pose="gt", progress=False)
    assert report["n_detected"] == 2
    z_raw_logged = np.array([-s[0][0, 1] for s in _positions(ents["/sagittal/z_m_raw"], "LineStrips2D:strips")])
    x_c_logged = np.array([v[0][0] for v in _positions(ents["/sagittal/x_c"], "Arrows2D:vectors")])
    heights = np.array([s.label.height_m for s in data.samples])
    fronts = np.array([s.label.front_distance_m for s in data.samples])
    assert np.mean(np.abs(z_raw_logged - heights)) == pytest.approx(report["height_mae_m"], abs=1e-6)
    assert np.mean(np.abs(x_c_logged - fronts)) == pytest.approx(report["distance_mae_m"], abs=1e-6)
    true_h = np.ravel(ents["/series/height/true_height_m"]["values"]["Scalars:scalars"])
    np.testing.assert_allclose(true_h[~np.isnan(true_h)], heights)
    strip_counts = [len(p) for p in _positions(ents["/world/strip"], "Points3D:positions")]
    assert all(n > 1000 for n in strip_counts)
    views = {name for _, name, _ in summary["views"] if name}
    assert set(viewer.VIEW_NAMES) <= views


def test_dataset_with_a_missing_recording_is_reported_not_fatal(tmp_path, capsys):
    from perception.dataset import make_dataset

    make_dataset(tmp_path / "ds", "paper", 2, 3, frames_per_recording=1, progress=False)
    (tmp_path / "ds" / "recordings" / "00000.db3").unlink()
    out = tmp_path / "v.rrd"
    assert view_cmd.run(_parse([str(tmp_path / "ds"), "--save", str(out)])) == 0
    assert "samples 1, skipped 1" in capsys.readouterr().out
    logs = viewer.read_rrd(out)["entities"]["/log/estimate"]["values"]["TextLog:text"]
    assert sum("skipped" in t[0] and "not found" in t[0] for t in logs) == 1


@pytest.fixture(scope="module")
def trial_run(tmp_path_factory):
    """A simulated step-over (8 cm, 40 cm) through `stepsight view --simulate` (ground-truth capture)."""
    d = tmp_path_factory.mktemp("view_sim")
    path = d / "sim.rrd"
    args = _parse(["--simulate", "--task", "step-over", "--height-m", "0.08", "--distance-m", "0.4", "--seed", "1",
                   "--perception", "gt", "--save", str(path)])
    rec = viewer.new_recording("test-sim")
    viewer.save(rec, path, viewer.blueprint())
    info = view_cmd.log_simulated(rec, args)  # what run() does for --simulate, keeping the summary
    viewer.finish(rec)
    return path, info, viewer.read_rrd(path)


def test_simulate_goes_through_the_viewers_entry_point():
    from importlib.metadata import entry_points

    eps = {ep.name: ep.value for ep in entry_points(group="stepsight.viewers")}
    assert eps.get("trial") == "control.view_trial:log_trial"


def test_simulated_trial_rrd_holds_regions_trajectory_and_series(trial_run):
    path, info, summary = trial_run
    assert "without error" in viewer.verify_rrd(path)
    assert info["success"] and info["data"] == "synthetic"
    ents = summary["entities"]
    n = info["joint_frames"]
    assert n > 30
    for p in ("/joint/m_x", "/joint/m_z", "/joint/m_x/fill", "/joint/m_z/fill", "/joint/p", "/joint/trajectory",
              "/world/swing_leg"):
        assert ents[p]["timelines"] == {"time"}, p
        assert ents[p]["rows"] >= n - 1, p  # one row a joint frame (M_x clears once the toe is past x_obs)
    polys = [np.asarray(v[0]) for v in ents["/joint/m_z"]["values"]["LineStrips2D:strips"] if v]
    assert len(polys) >= n - 1
    for poly in polys:
        assert poly.shape[1] == 2 and len(poly) > 10
        assert np.all((poly[:, 0] >= -30 - 1e-6) & (poly[:, 0] <= 50 + 1e-6))  # degrees of hip angle
        assert np.all((-poly[:, 1] >= -1e-6) & (-poly[:, 1] <= 85 + 1e-6))  # knee, negated for the y-down view
    # The trajectory grows; its last row holds every swing tick logged, in phase-coloured pieces.
    last = ents["/joint/trajectory"]["values"]["LineStrips2D:strips"][-1]
    pieces = len(last)
    assert 3 <= pieces <= 4
    assert ents["/joint/tangent"]["components"]["LineStrips2D:strips"].count(1) > 0  # phase two drew it
    ticks = info["ticks"]
    for p in ("/series/angles/theta_h_deg", "/series/angles/theta_k_cmd_deg", "/series/phase/phase",
              "/series/height/toe_z_m", "/series/height/z_m"):
        assert ents[p]["components"]["Scalars:scalars"].count(1) == ticks, p
    phases = np.ravel(ents["/series/phase/phase"]["values"]["Scalars:scalars"])
    assert {1, 2, 3} <= set(phases.astype(int).tolist())
    knee = np.ravel(ents["/series/angles/theta_k_deg"]["values"]["Scalars:scalars"])
    assert knee.max() == pytest.approx(info["peak_knee_deg"], abs=0.2)
    views = {name for _, name, _ in summary["views"] if name}
    assert set(viewer.VIEW_NAMES) <= views


def test_region_polygons_agree_with_forward_kinematics():
    from control.kinematics import SwingModel
    from control.regions import in_mx, in_mz
    from control.view_trial import mx_polygon, mz_polygon

    m = SwingModel.from_geometry()
    rng = np.random.default_rng(0)
    for _ in range(20):
        z_h, z_m = rng.uniform(0.80, 0.92), rng.uniform(0.02, 0.20)
        x_h, x_obs = rng.uniform(-0.3, 0.2), rng.uniform(0.1, 0.8)
        for poly, inside in ((mz_polygon(z_h, z_m, m), lambda h, k: in_mz(h, k, z_h, z_m, m)),
                             (mx_polygon(x_h, x_obs, m), lambda h, k: in_mx(h, k, x_h, x_obs, m))):
            if len(poly) == 0:
                continue
            # Interior points of the outline (vertical midpoints of the hatch) lie in the region.
            for (x0, y0), (x1, y1) in viewer.hatch_polygon(poly, math.radians(2.0)):
                assert inside(x0, 0.5 * (y0 + y1)), (x0, y0, y1)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A synthetic D435i recording (.db3 via the SDK's recorder, and .bag) with its leg-state sidecar."""
    from perception.camera import Intrinsics
    from perception.recording import write_recording
    from perception.scene import Box, Scene
    from perception.simulator import LateStanceMotion, Scenario, simulate_trial
    from perception.sources import legstates_path, write_legstates

    d = tmp_path_factory.mktemp("view_rec")
    motion = LateStanceMotion()
    box = Box.on_ground(0.45, 0.2, 0.5, 0.08)
    trial = simulate_trial(Scenario(Scene((box,)), motion, "step_over", box, "box"), np.random.default_rng(5),
                           n_frames=3, intrinsics=Intrinsics.d435_default(424, 240))
    frames = [(f.timestamp_s, f.depth_counts) for f in trial.frames]
    paths = {}
    for suffix in (".db3", ".bag"):
        p = write_recording(d / f"walk{suffix}", trial.intrinsics, frames, trial.accel, trial.gyro)
        write_legstates(legstates_path(p), [f.leg_measured for f in trial.frames])
        paths[suffix] = p
    return paths


@pytest.mark.parametrize("suffix,pose", [(".db3", "legstates"), (".bag", "accel")])
def test_recording_with_a_pose_source_verifies_and_reads_back(recorded, tmp_path, suffix, pose, capsys):
    out = tmp_path / "rec.rrd"
    argv = [str(recorded[suffix]), "--save", str(out)] + ([] if pose == "legstates" else ["--pose", pose])
    assert view_cmd.run(_parse(argv)) == 0
    assert "frames 3, invalid 0" in capsys.readouterr().out
    viewer.verify_rrd(out)
    summary = viewer.read_rrd(out)
    ents = summary["entities"]
    for p in ("/world/camera", "/world/camera/depth", "/world/strip", "/sagittal/points", "/sagittal/keypoints"):
        assert {"frame", "time"} <= ents[p]["timelines"], p
        assert ents[p]["rows"] >= 3, p
    z_raw = [-s[0][0, 1] for s in _positions(ents["/sagittal/z_m_raw"], "LineStrips2D:strips")]
    assert len(z_raw) == 3 and all(abs(z - 0.08) < 0.02 for z in z_raw), z_raw
    if pose == "legstates":  # the leg's chain, joint-space point and angles come with the leg states
        assert ents["/world/leg/toe"]["rows"] == 3 and ents["/joint/p"]["rows"] == 3
        knee = np.ravel(ents["/series/angles/theta_k_deg"]["values"]["Scalars:scalars"])
        assert len(knee[~np.isnan(knee)]) == 3 and np.all((knee[~np.isnan(knee)] > 0) & (knee[~np.isnan(knee)] < 40))
    assert ents["/series/height/z_m"]["components"]["Scalars:scalars"].count(1) == 3
    assert ("2D", viewer.VIEW_SAGITTAL, "sagittal") in summary["views"]


def test_recording_without_leg_states_says_where_it_looked(recorded, tmp_path):
    from perception.sources import legstates_path

    lonely = tmp_path / "lonely.db3"
    shutil.copy(recorded[".db3"], lonely)
    with pytest.raises(FileNotFoundError, match="leg-state sidecar not found: .*lonely.db3.legstates.jsonl"):
        view_cmd.run(_parse([str(lonely), "--save", str(tmp_path / "x.rrd")]))
    assert not legstates_path(lonely).exists()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_hosts_the_web_viewer_on_loopback(box_run):
    import subprocess
    import time
    import urllib.request

    path, _, _ = box_run
    web, grpc = _free_port(), _free_port()
    cmd = viewer.serve_command(path, web_port=web, grpc_port=grpc)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline, status = time.monotonic() + 60, None
        while time.monotonic() < deadline and status is None:
            try:
                status = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2).status
            except OSError:
                assert proc.poll() is None, "rerun --web-viewer exited"
                time.sleep(0.5)
        assert status == 200
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # the viewer and anything it started
        proc.wait(10)
