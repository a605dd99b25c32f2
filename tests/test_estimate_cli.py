"""``stepsight estimate`` end to end on synthetic (ray-cast, noise-free) frames written to files."""

import json
import math

import cv2
import numpy as np
import pytest

from perception.camera import Intrinsics
from perception.cli import main
from perception.leg import LegState
from perception.scene import Box, Scene, raycast_depth

INTR = Intrinsics.d435_default()
STATE = LegState(1.5, True, -0.2, 0.0, 0.15, 0.2, 650.0, 0.0, 0.0)
T = STATE.world_from_camera()
BOX = Box.on_ground(0.45, 0.3, 0.4, 0.08)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("estimate")
    depth_m = raycast_depth(Scene((BOX,)), INTR, T)
    counts = np.round(depth_m / 0.001).astype(np.uint16)
    cv2.imwrite(str(d / "frame.png"), counts)
    np.save(d / "frame.npy", counts)
    np.save(d / "frame_m.npy", depth_m.astype(np.float32))
    np.save(d / "frame_100um.npy", np.round(depth_m / 1e-4).astype(np.uint16))
    np.save(d / "zeros.npy", np.zeros((480, 848), np.uint16))
    np.save(d / "small.npy", np.ones((240, 424), np.uint16))
    (d / "pose.json").write_text(json.dumps(T.tolist()))
    (d / "pose_obj.json").write_text(json.dumps({"T_world_camera": T.tolist()}))
    (d / "leg.json").write_text(json.dumps(STATE.to_dict()))
    (d / "intr.json").write_text(json.dumps(INTR.to_dict()))
    bad = T.copy()
    bad[2, 3] = -0.2
    (d / "below.json").write_text(json.dumps(bad.tolist()))
    return d


@pytest.fixture(autouse=True)
def only_perception_commands(monkeypatch):
    # other packages' subcommands (entry points) are not under test here, and one that fails to
    # import must not fail these tests
    import perception.cli

    monkeypatch.setattr(perception.cli, "entry_points", lambda group: [])


def run_cli(*argv):
    return main([str(a) for a in argv])


def read(path):
    return json.loads(path.read_text())


@pytest.mark.parametrize("name, extra", [("frame.png", []), ("frame.npy", ["--intrinsics", "intr.json"]),
                                         ("frame_m.npy", []), ("frame_100um.npy", ["--depth-units", "100um"])])
def test_estimate_from_image_and_pose(files, name, extra, capsys):
    extra = [files / e if e.endswith(".json") else e for e in extra]
    out = files / f"{name}.json"
    assert run_cli("estimate", files / name, "--pose", files / "pose.json", "--toe", "0,0", "--mode", "refined",
                   "--json", out, *extra) == 0
    d = read(out)
    for key in ("z_m", "x_c", "z_m_raw", "x_c_raw", "fallback", "valid", "reason", "keypoints", "rises"):
        assert key in d
    assert d["valid"] and not d["fallback"]
    assert abs(d["x_c"] - 0.45) <= 0.005 and abs(d["z_m_raw"] - 0.08) <= 0.003
    assert abs(d["z_m"] - 0.09) <= 0.003
    assert all(len(k) == 2 for k in d["keypoints"])
    assert {"height_m", "distance_m"} <= set(d["rises"][0])
    text = capsys.readouterr().out
    assert "z_m = 9.0 cm" in text and "x_c" in text


def test_pose_object_and_leg_give_the_same_estimate(files):
    a, b = files / "a.json", files / "b.json"
    assert run_cli("estimate", files / "frame.png", "--pose", files / "pose_obj.json", "--toe", "0,0", "--json", a) == 0
    assert run_cli("estimate", files / "frame.png", "--leg", files / "leg.json", "--json", b) == 0
    da, db = read(a), read(b)
    assert da["z_m"] == pytest.approx(db["z_m"]) and da["x_c"] == pytest.approx(db["x_c"])
    assert da["mode"] == "paper"


def test_accel_pose_with_ground_plane_height(files):
    # the accelerometer reads the reaction to gravity (world up) in the camera frame
    accel = T[:3, :3].T @ np.array([0.0, 0.0, 9.80665])
    out = files / "accel.json"
    # world x = 0 at the camera's ground projection, so the toe (x = 0 in the leg's world) is at -T[0, 3]
    toe = f"{-T[0, 3]:.6f},0"
    # "--opt=VALUE": a value starting with "-" would read as an option
    assert run_cli("estimate", files / "frame.png", "--accel=" + ",".join(f"{v:.6f}" for v in accel),
                   f"--toe={toe}", "--mode", "refined", "--json", out) == 0
    d = read(out)
    assert abs(d["z_m_raw"] - 0.08) <= 0.003 and abs(d["x_c"] - 0.45) <= 0.005
    assert d["world_from_camera"][2][3] == pytest.approx(T[2, 3], abs=0.002)


def test_recording_frame(files, tmp_path):
    from perception.recording import write_recording

    counts = np.load(files / "frame.npy")
    rec = write_recording(tmp_path / "rec.db3", INTR, [(0.0, np.zeros_like(counts)), (1 / 30, counts)])
    out = tmp_path / "rec.json"
    assert run_cli("estimate", rec, "--frame", 1, "--pose", files / "pose.json", "--toe", "0,0", "--mode", "refined",
                   "--json", out) == 0
    d = read(out)
    assert abs(d["x_c"] - 0.45) <= 0.005 and d["timestamp_s"] == pytest.approx(1 / 30, abs=1e-3)


def test_default_toe_is_the_camera_ground_projection(files):
    out = files / "default_toe.json"
    assert run_cli("estimate", files / "frame.png", "--pose", files / "pose.json", "--mode", "refined", "--json", out) == 0
    d = read(out)
    assert d["toe_m"] == [pytest.approx(T[0, 3]), 0.0]
    assert abs(d["x_c"] - (0.45 - T[0, 3])) <= 0.005


def test_invalid_estimate_exits_1(files, tmp_path):
    depth = np.zeros((480, 848), np.uint16)
    depth[:, :40] = 900  # depth only at the image edge, far outside the strip
    np.save(tmp_path / "edge.npy", depth)
    out = tmp_path / "edge.json"
    assert run_cli("estimate", tmp_path / "edge.npy", "--pose", files / "pose.json", "--json", out) == 1
    d = read(out)
    assert not d["valid"] and d["reason"] == "no_points_in_strip" and d["x_c"] == 0.2


@pytest.mark.parametrize("argv, message", [
    (["missing.png", "--pose", "pose.json"], "depth input not found"),
    (["frame.png", "--pose", "missing.json"], "pose file not found"),
    (["small.npy", "--pose", "pose.json"], "expected 848x480 pixels .* got 424x240"),
    (["zeros.npy", "--pose", "pose.json"], "every pixel is 0"),
    (["frame.npy", "--pose", "pose.json", "--depth-units", "furlongs"], "unknown unit 'furlongs'"),
    (["frame.npy", "--accel", "0,0"], "--accel: expected 3 comma-separated"),
    (["frame.npy", "--pose", "pose.json", "--toe", "a,b"], "--toe: expected 2"),
    (["frame.npy", "--pose", "pose.json", "--frame", "3"], "--frame: only for a .bag/.db3"),
    (["frame.npy", "--pose", "below.json"], "camera below floor"),
])
def test_errors_exit_2_with_one_line(files, argv, message, capsys):
    argv = [files / a if a.endswith((".png", ".npy", ".json")) else a for a in argv]
    assert run_cli("estimate", *argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert err.startswith("stepsight estimate: error:")
    import re
    assert re.search(message, err), err


def test_refine_ground_corrects_a_tilted_pose(files, tmp_path, capsys):
    from perception.leg import rot_y

    err = np.eye(4)
    err[:3, :3] = rot_y(np.radians(2.0))  # a mount off by 2 deg: the far ground reads 3 cm off
    (tmp_path / "tilted.json").write_text(json.dumps((err @ T).tolist()))
    out = tmp_path / "refined.json"
    assert run_cli("estimate", files / "frame.png", "--pose", tmp_path / "tilted.json", "--toe", "0,0",
                   "--refine-ground", "--mode", "refined", "--json", out) == 0
    d = read(out)
    assert d["ground_correction_deg"] == pytest.approx(2.0, abs=0.2)
    assert abs(d["z_m_raw"] - 0.08) <= 0.003 and abs(d["x_c"] - 0.45) <= 0.005
    assert "ground-plane pose correction" in capsys.readouterr().out
