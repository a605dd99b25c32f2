"""Dataset format, generation and evaluation (all data here is synthetic)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from perception.camera import Intrinsics
from perception.dataset import (DatasetError, _stats, bin_key, evaluate, format_report, load_dataset,
                                make_dataset, parse_sample)
from perception.leg import world_from_camera_leg
from perception.recording import read_recording
from perception.scene import Box, Scene, raycast_depth


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "tiny"
    make_dataset(out, "paper", 6, seed=3, frames_per_recording=2, width=424, height=240, progress=False)
    return out


def test_generated_dataset_follows_the_format(tiny):
    doc = json.loads((tiny / "dataset.json").read_text())
    assert doc["format"] == "stepsight-dataset" and doc["version"] == 1 and doc["synthetic"] is True
    assert len(doc["samples"]) == 6
    ds = load_dataset(tiny)
    for s in ds.samples:
        assert s.recording.is_file() and s.recording.suffix == ".db3"
        assert s.T_world_camera.shape == (4, 4) and s.leg is not None and s.leg_true is not None
        lab = s.label
        assert lab.task in ("level", "step_over", "step_on")
        if lab.obstacle:
            assert lab.height_m in (0.04, 0.08, 0.16) and 0.15 <= lab.front_distance_m <= 0.70
    # the recording's frame matches the sample's pose timestamp
    s = ds.samples[0]
    rec = read_recording(s.recording)
    assert len(rec.depth_frames) == 2 and rec.accel and rec.gyro
    assert rec.depth_frames[s.frame][0] == pytest.approx(s.timestamp_s, abs=1e-6)


def test_generation_is_reproducible_and_refuses_to_overwrite(tiny, tmp_path):
    with pytest.raises(FileExistsError, match="exists"):
        make_dataset(tiny, "paper", 6, seed=3, frames_per_recording=2, width=424, height=240, progress=False)
    other = tmp_path / "again"
    make_dataset(other, "paper", 6, seed=3, frames_per_recording=2, width=424, height=240, progress=False, jobs=2)
    a = json.loads((tiny / "dataset.json").read_text())["samples"]
    b = json.loads((other / "dataset.json").read_text())["samples"]
    assert a == b
    ra = read_recording(tiny / a[0]["recording"])
    rb = read_recording(other / b[0]["recording"])
    assert all(np.array_equal(x[1], y[1]) for x, y in zip(ra.depth_frames, rb.depth_frames))
    assert np.array_equal(ra.accel_array, rb.accel_array)


def _doc(samples):
    return {"format": "stepsight-dataset", "version": 1, "name": "t", "synthetic": True, "samples": samples}


GOOD = {"id": "a", "recording": "r.db3", "frame": 0, "T_world_camera": np.eye(4).tolist(), "toe_m": [0, 0],
        "label": {"task": "level", "obstacle": False, "height_m": 0, "front_distance_m": 0, "length_m": 0,
                  "width_m": 0, "in_view": False}}


@pytest.mark.parametrize("change, message", [
    ({"frame": -1}, "frame: expected a 0-based integer"),
    ({"recording": "r.mp4"}, "recording: expected a .db3 or .bag"),
    ({"toe_m": [0]}, r"toe_m: expected \[x, z\]"),
    ({"T_world_camera": [[1, 0], [0, 1]]}, "T_world_camera: expected a finite 4x4"),
    ({"label": {"task": "jump"}}, "label: missing field"),
    ({"label": dict(GOOD["label"], task="jump")}, "label.task: expected one of"),
    ({"label": dict(GOOD["label"], obstacle=True, task="step_over", height_m=0)}, "label.height_m: expected > 0"),
])
def test_validation_names_the_sample_and_field(tmp_path, change, message):
    (tmp_path / "dataset.json").write_text(json.dumps(_doc([dict(GOOD, **change)])))
    with pytest.raises(DatasetError, match=f"sample a: {message}"):
        load_dataset(tmp_path)


def test_file_level_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no dataset.json"):
        load_dataset(tmp_path)
    (tmp_path / "dataset.json").write_text("{")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_dataset(tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps(dict(_doc([GOOD, GOOD]))))
    with pytest.raises(DatasetError, match="duplicate sample ids"):
        load_dataset(tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps(dict(_doc([]), format="other")))
    with pytest.raises(DatasetError, match="format: expected 'stepsight-dataset'"):
        load_dataset(tmp_path)


def _image_dataset(root, broken_recording=True):
    """Exact (noise-free) .npy frames: a box and level ground, plus a missing and a corrupt recording."""
    intr = Intrinsics.d435_default()
    T = world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0))
    samples = []
    for sid, boxes, lab in (
        ("box", (Box.on_ground(0.40, 0.2, 0.5, 0.08),),
         {"task": "step_over", "obstacle": True, "height_m": 0.08, "front_distance_m": 0.40, "length_m": 0.2,
          "width_m": 0.5, "in_view": True}),
        ("level", (), {"task": "level", "obstacle": False, "height_m": 0.0, "front_distance_m": 0.0,
                       "length_m": 0.0, "width_m": 0.0, "in_view": False}),
    ):
        depth = np.rint(raycast_depth(Scene(boxes), intr, T) / 0.001).astype(np.uint16)
        if sid == "box":
            np.save(root / f"{sid}.npy", depth)
            name = f"{sid}.npy"
        else:  # a 16-bit PNG
            import cv2

            cv2.imwrite(str(root / f"{sid}.png"), depth)
            name = f"{sid}.png"
        d = intr.to_dict()
        samples.append({"id": sid, "depth": name, "intrinsics": d, "depth_units": 0.001,
                        "T_world_camera": T.tolist(), "toe_m": [0.0, 0.0], "label": lab})
    if broken_recording:
        (root / "corrupt.db3").write_bytes(b"\x00" * 3000)
        for sid, rec in (("missing", "nothere.db3"), ("corrupt", "corrupt.db3")):
            samples.append(dict(GOOD, id=sid, recording=rec))
    (root / "dataset.json").write_text(json.dumps(_doc(samples)))
    return load_dataset(root)


def test_evaluate_exact_frames_and_broken_recordings(tmp_path):
    ds = _image_dataset(tmp_path)
    rep = evaluate(ds, mode="refined", pose="gt", progress=False)
    assert rep["n_samples"] == 4 and rep["synthetic"] is True
    assert rep["detection_rate"] == 1.0 and rep["false_obstacle_rate"] == 0.0
    assert rep["height_max_abs_m"] < 0.003 and rep["distance_max_abs_m"] < 0.01
    reasons = {i["id"]: i["reason"] for i in rep["invalid"]}
    assert reasons["missing"].startswith("recording_missing") and "nothere.db3" in reasons["missing"]
    assert reasons["corrupt"].startswith("recording_unreadable")
    assert set(reasons) == {"missing", "corrupt"}
    assert {b["task"] for b in rep["bins"]} == {"step_over", "level"}
    text = format_report(rep)
    assert "SYNTHETIC" in text and "recording_missing x1" in text and "samples/s" in text


def test_stats_rules():
    from perception.dataset import Label

    obst = Label("step_over", True, 0.08, 0.4, 0.2, 0.5, True)
    hidden = Label("step_over", True, 0.08, 1.4, 0.2, 0.5, False)
    level = Label("level", False, 0.0, 0.0, 0.0, 0.0, False)

    def r(z, x=0.4, fallback=False, valid=True):
        return {"status": "ok" if valid else "invalid", "valid": valid, "z_m_raw": z, "x_c": x, "fallback": fallback,
                "toe_z_m": 0.0}

    s = _stats([(obst, r(0.083, 0.41)), (obst, r(0.015)), (obst, r(0.0, valid=False)), (hidden, r(0.0)),
                (level, r(0.025)), (level, r(0.01, fallback=True))])
    assert s["n_obstacle_in_view"] == 3 and s["n_detected"] == 1 and s["detection_rate"] == pytest.approx(1 / 3)
    assert s["n_false_obstacles"] == 1 and s["false_obstacle_rate"] == 0.5
    assert s["height_mae_m"] == pytest.approx(0.003) and s["distance_max_abs_m"] == pytest.approx(0.01)
    assert s["n_fallbacks"] == 1 and s["n_invalid"] == 1 and s["n_obstacle_out_of_view"] == 1
    assert bin_key(obst) == ("step_over", "6-10 cm", "30-50 cm") and bin_key(level) == ("level", "-", "-")


@pytest.mark.parametrize("pose", ["leg", "accel"])
def test_other_pose_sources_run(tiny, pose):
    rep = evaluate(load_dataset(tiny), mode="refined", pose=pose, progress=False)
    assert rep["pose"] == pose and rep["n_evaluated"] == 6
    assert rep["n_invalid"] < 6


def test_bad_arguments(tiny):
    ds = load_dataset(tiny)
    with pytest.raises(ValueError, match="pose: expected one of"):
        evaluate(ds, pose="gps")
    with pytest.raises(ValueError, match="mode: expected"):
        evaluate(ds, mode="magic")
    with pytest.raises(ValueError, match="preset"):
        make_dataset(tiny.parent / "x", "nope", 2, 0)


def test_a_worker_that_dies_does_not_end_the_evaluation(tmp_path):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from _crashing_worker import crash_on_corrupt

    ds = _image_dataset(tmp_path)
    rep = evaluate(ds, jobs=2, progress=False, _group_fn=crash_on_corrupt)
    reasons = {i["id"]: i["reason"] for i in rep["invalid"]}
    assert reasons["corrupt"].startswith("worker_crashed")
    assert reasons["missing"].startswith("recording_missing")
    assert rep["n_detected"] == 1 and rep["n_level"] == 1  # the others were evaluated
