"""RealSense recordings: .db3 through the SDK's recorder, ROS 1 .bag, both read back by SDK playback."""

import numpy as np
import pytest

from perception.camera import Intrinsics
from perception.recording import RecordingError, read_depth_frame, read_recording, write_recording
from perception.simulator import LateStanceMotion, Scenario, simulate_trial
from perception.scene import Box, Scene

INTR = Intrinsics.d435_default(424, 240)


@pytest.fixture(scope="module")
def trial():
    box = Box.on_ground(0.4, 0.2, 0.5, 0.08)
    sc = Scenario(Scene((box,)), LateStanceMotion(), "step_over", box)
    return simulate_trial(sc, np.random.default_rng(3), n_frames=4, intrinsics=INTR)


@pytest.mark.parametrize("suffix", [".db3", ".bag"])
def test_round_trip_is_exact(tmp_path, trial, suffix):
    frames = [(f.timestamp_s, f.depth_counts) for f in trial.frames]
    path = write_recording(tmp_path / f"rec{suffix}", INTR, frames, trial.accel, trial.gyro)
    rec = read_recording(path)
    # depth: every frame, every count
    assert len(rec.depth_frames) == len(frames)
    for (t0, a), (t1, b) in zip(frames, rec.depth_frames):
        assert b.dtype == np.uint16 and np.array_equal(a, b)
        assert t1 == pytest.approx(t0, abs=1e-9)
    assert rec.depth_frame_numbers == list(range(len(frames)))
    # depth units and intrinsics as the SDK stores them (float32)
    assert rec.depth_units_m == 0.001
    for name in ("width", "height", "fx", "fy", "ppx", "ppy"):
        assert np.float32(getattr(rec.intrinsics, name)) == np.float32(getattr(INTR, name)), name
    assert rec.intrinsics.model == "brown_conrady" and rec.fps == 30
    # every IMU sample, exactly (float32 on disk)
    for sent, got in ((trial.accel, rec.accel), (trial.gyro, rec.gyro)):
        assert len(got) == len(sent) > 10
        assert np.array_equal(np.float32([v for _, v in sent]), np.float32([v for _, v in got]))
        assert np.allclose([t for t, _ in sent], [t for t, _ in got], atol=1e-9, rtol=0)
    assert "D435I" in rec.device_name


def test_other_depth_units_and_mode(tmp_path):
    intr = Intrinsics(640, 360, 320.1, 320.1, 318.5, 180.2, depth_units_m=0.0001)
    img = (np.arange(640 * 360) % 60000).astype(np.uint16).reshape(360, 640)
    for suffix in (".db3", ".bag"):
        p = write_recording(tmp_path / f"u{suffix}", intr, [(1.0, img), (1.0 + 1 / 30, img[::-1].copy())])
        rec = read_recording(p)
        assert rec.depth_units_m == 0.0001 and rec.intrinsics.depth_units_m == 0.0001
        assert np.array_equal(rec.depth_frames[1][1], img[::-1]) and rec.accel == []


def test_read_one_frame_and_out_of_range(tmp_path, trial):
    frames = [(f.timestamp_s, f.depth_counts) for f in trial.frames]
    p = write_recording(tmp_path / "r.db3", INTR, frames, trial.accel, trial.gyro)
    t, img, intr = read_depth_frame(p, 2)
    assert np.array_equal(img, frames[2][1]) and intr.width == 424
    with pytest.raises(IndexError, match="frame 9 out of range .* 4 depth frames"):
        read_depth_frame(p, 9)
    rec = read_recording(p, frames=[1])
    assert rec.depth_frames[0][1] is None and rec.depth_frames[1][1] is not None


def test_missing_and_corrupt_files(tmp_path, trial):
    with pytest.raises(FileNotFoundError, match="recording not found"):
        read_recording(tmp_path / "none.db3")
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"not a bag at all")
    with pytest.raises(RecordingError, match="bad.bag: the RealSense SDK cannot open it"):
        read_recording(bad)
    frames = [(f.timestamp_s, f.depth_counts) for f in trial.frames]
    good = write_recording(tmp_path / "t.db3", INTR, frames)
    trunc = tmp_path / "trunc.db3"
    trunc.write_bytes(good.read_bytes()[:5000])
    with pytest.raises(RecordingError, match="trunc.db3"):
        read_recording(trunc)


def test_writer_validates_and_refuses_to_overwrite(tmp_path, trial):
    frames = [(f.timestamp_s, f.depth_counts) for f in trial.frames]
    p = write_recording(tmp_path / "a.db3", INTR, frames)
    with pytest.raises(FileExistsError, match="exists"):
        write_recording(p, INTR, frames)
    with pytest.raises(ValueError, match="suffix"):
        write_recording(tmp_path / "a.mp4", INTR, frames)
    with pytest.raises(ValueError, match=r"depth_frames\[0\]: expected uint16"):
        write_recording(tmp_path / "b.db3", INTR, [(0.0, np.zeros((240, 424), np.float32))])
    with pytest.raises(ValueError, match="increasing"):
        write_recording(tmp_path / "c.db3", INTR, [frames[1], frames[0]])


def test_bag_writer_is_byte_reproducible(tmp_path, trial):
    # .db3 files also hold the SDK recorder's wall-clock times; the ROS 1 writer uses frame times only
    frames = [(f.timestamp_s, f.depth_counts) for f in trial.frames]
    a = write_recording(tmp_path / "a.bag", INTR, frames, trial.accel, trial.gyro)
    b = write_recording(tmp_path / "b.bag", INTR, frames, trial.accel, trial.gyro)
    assert a.read_bytes() == b.read_bytes()


def test_depth_only_reading(tmp_path, trial):
    frames = [(f.timestamp_s, f.depth_counts) for f in trial.frames]
    p = write_recording(tmp_path / "d.db3", INTR, frames, trial.accel, trial.gyro)
    rec = read_recording(p, imu=False)
    assert rec.accel == [] and rec.gyro == [] and len(rec.depth_frames) == len(frames)
    assert np.array_equal(rec.depth_frames[-1][1], frames[-1][1])
