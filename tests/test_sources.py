"""Frame sources: playback of real .db3 files written through a pyrealsense2 software device, the live
source's error paths with a real rs.context (no camera on this machine), synthetic frames, leg-state sidecars."""

import time

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

from perception.camera import Intrinsics
from perception.leg import LegState
from perception.sources import (Frame, FrameSource, LiveSource, PlaybackSource, SourceError, SyntheticSource,
                                exact_renderer, legstates_path, read_legstates, write_legstates)


def record_db3(path, n_frames, fps=90, width=212, height=120, imu_per_frame=0, skip_numbers=(), t0_ms=5000.0):
    """Write a small recording through a software device + rs.recorder; depth pixel (0, 0) = 1000 + i."""
    dev = rs.software_device()
    dev.register_info(rs.camera_info.serial_number, "000000000000")
    dev.register_info(rs.camera_info.name, "Intel RealSense D435I (synthetic test)")
    depth_sensor = dev.add_sensor("Stereo Module")
    intr = Intrinsics.d435_default(width, height).to_rs()
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp = rs.stream.depth, 0, 0, width, height, fps, 2
    vs.fmt, vs.intrinsics = rs.format.z16, intr
    prof = depth_sensor.add_video_stream(vs)
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    sensors = [(depth_sensor, prof)]
    aprof = None
    if imu_per_frame:
        motion = dev.add_sensor("Motion Module")
        mi = rs.motion_device_intrinsic()
        mi.data = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
        mi.noise_variances, mi.bias_variances = [0, 0, 0], [0, 0, 0]
        ms = rs.motion_stream()
        ms.type, ms.index, ms.uid, ms.fps, ms.fmt, ms.intrinsics = rs.stream.accel, 0, 1, 250, rs.format.motion_xyz32f, mi
        aprof = motion.add_motion_stream(ms)
        sensors.append((motion, aprof))
    rec = rs.recorder(str(path), dev)
    q = rs.frame_queue(1000)
    for s, p in sensors:
        s.open(p)
        s.start(q)
    number = 0
    for i in range(n_frames):
        number += 1 + (i in skip_numbers)
        d = np.full((height, width), 1000 + i, np.uint16)
        f = rs.software_video_frame()
        f.pixels, f.bpp, f.stride = d, 2, width * 2
        f.timestamp, f.domain, f.frame_number = t0_ms + i * 1000.0 / fps, rs.timestamp_domain.hardware_clock, number
        f.profile = prof.as_video_stream_profile()
        depth_sensor.on_video_frame(f)
        for k in range(imu_per_frame):
            mf = rs.software_motion_frame()
            v = rs.vector()
            v.x, v.y, v.z = 0.0, -9.8, float(i)
            mf.data, mf.timestamp = v, t0_ms + i * 1000.0 / fps + k
            mf.domain, mf.frame_number, mf.profile = rs.timestamp_domain.hardware_clock, i * 10 + k, aprof.as_motion_stream_profile()
            sensors[1][0].on_motion_frame(mf)
    rec.pause()
    for s, _ in sensors:
        s.stop()
        s.close()
    del rec
    return path


@pytest.fixture(scope="module")
def rec90(tmp_path_factory):
    return record_db3(tmp_path_factory.mktemp("rec") / "walk.db3", 45, fps=90, imu_per_frame=2)


def test_playback_as_fast_as_possible_delivers_every_frame_in_order_with_imu(rec90):
    src = PlaybackSource(rec90, real_time=False)
    assert isinstance(src, FrameSource)
    frames = []
    with src:
        while (f := src.read(2.0)) is not None:
            frames.append(f)
    assert [int(f.depth[0, 0]) for f in frames] == [1000 + i for i in range(45)]
    assert all(isinstance(f, Frame) and f.depth.dtype == np.uint16 and f.depth.shape == (120, 212) for f in frames)
    assert frames[1].timestamp_s - frames[0].timestamp_s == pytest.approx(1 / 90, abs=1e-5)
    assert frames[0].timestamp_s == pytest.approx(5.0)
    assert frames[0].intrinsics.width == 212 and frames[0].intrinsics.depth_units_m == pytest.approx(0.001)
    assert frames[3].depth_m[0, 0] == pytest.approx(1.003)
    # Every IMU sample arrives (sensor callbacks), attached to a frame.
    imu = [s for f in frames for s in f.imu]
    assert src.stats.imu_samples == 90 and len(imu) >= 88
    assert imu[0].kind == "accel" and imu[0].xyz[1] == pytest.approx(-9.8, abs=1e-5)
    assert src.stats.eof and src.stats.dropped == 0 and src.stats.corrupt == 0
    assert src.stats.frames_in == src.stats.frames_out == 45
    assert "end of file True" in src.summary()


def test_playback_real_time_paces_by_device_timestamps_and_drops_old_frames(rec90):
    # The recorder wrote the file in a burst; pacing must follow the frames' device clock (45 frames = 0.5 s).
    src = PlaybackSource(rec90, real_time=True)
    got = []
    t0 = time.perf_counter()
    with src:
        while (f := src.read(2.0)) is not None:
            got.append(int(f.depth[0, 0]))
            time.sleep(0.03)  # a consumer slower than 90 fps
    elapsed = time.perf_counter() - t0
    assert elapsed >= 44 / 90 * 0.9
    assert src.stats.eof and src.stats.frames_in == 45
    assert src.stats.dropped > 0 and src.stats.frames_out + src.stats.dropped == 45
    assert got == sorted(got) and len(set(got)) == len(got)   # always newer, never a backlog


def test_device_side_frame_number_gaps_are_counted(tmp_path):
    path = record_db3(tmp_path / "gaps.db3", 10, skip_numbers=(3, 7))
    with PlaybackSource(path, real_time=False, imu=False) as src:
        n = 0
        while src.read(2.0) is not None:
            n += 1
    assert n == 10 and src.stats.device_gaps == 2


def test_playback_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="recording not found: .*nope.db3"):
        PlaybackSource(tmp_path / "nope.db3").start()
    with pytest.raises(ValueError, match=r"expected a \.db3 or \.bag file, got suffix '\.mp4'"):
        PlaybackSource(tmp_path / "x.mp4")
    bad = tmp_path / "garbage.bag"
    bad.write_bytes(b"\x00not a rosbag" * 100)
    with pytest.raises(SourceError, match="garbage.bag: librealsense cannot open it"):
        PlaybackSource(bad).start()
    with pytest.raises(ValueError, match="speed: expected a positive factor"):
        PlaybackSource(tmp_path / "a.db3", speed=0)
    with pytest.raises(RuntimeError, match="call start"):
        PlaybackSource(tmp_path / "a.db3").read()


def test_live_source_reports_no_device_with_a_real_context():
    ctx = rs.context()
    if len(ctx.query_devices()) > 0:
        pytest.skip("a RealSense device is connected")
    with pytest.raises(SourceError, match="no RealSense device connected .*--bag FILE"):
        LiveSource(serial="123456789").start()
    with pytest.raises(ValueError, match=r"fps: expected one of \(6, 15, 30, 60, 90\), got 45"):
        LiveSource(fps=45)
    with pytest.raises(ValueError, match="serial: expected a serial number"):
        LiveSource(serial="  ")


def test_synthetic_source_renders_the_scene_at_the_pose():
    from perception.scene import Box, Scene

    intr = Intrinsics.d435_default(106, 60)
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [-1, 0, 0], [0, 0, -1]]   # looking straight down, 1 m up
    T[2, 3] = 1.0
    scene = Scene((Box(-5, 5, -5, 5, 0.2),))             # a 20 cm platform under the camera
    poses = iter([None, (T, 1.0), (T, 1.1)])
    with SyntheticSource(exact_renderer(scene, intr), lambda: next(poses), intr, fps=200) as src:
        assert src.read(0.5) is None                    # no pose yet: no frame
        f1, f2 = src.read(0.5), src.read(0.5)
    assert int(f1.depth[30, 53]) == 800 and f2.timestamp_s == 1.1 and f2.frame_number == f1.frame_number + 1
    assert src.stats.frames_in == 2


def test_legstate_sidecar_round_trip_and_errors(tmp_path):
    rec = tmp_path / "s.db3"
    states = [LegState(5.0 + i / 100, i < 5, -0.2, 0.0, 0.1 * i, 0.05, 600.0 - 50 * i, 0.0, 0.0) for i in range(10)]
    p = write_legstates(legstates_path(rec), reversed(states))
    assert p.name == "s.db3.legstates.jsonl"
    back = read_legstates(p)
    assert [s.timestamp_s for s in back] == [s.timestamp_s for s in states] and back[0].stance
    p.write_text(p.read_text() + '{"timestamp_s": 1.0}\n')
    with pytest.raises(ValueError, match=r"s.db3.legstates.jsonl:11: bad leg state \(leg state: missing field"):
        read_legstates(p)
    with pytest.raises(FileNotFoundError, match="leg-state sidecar not found"):
        read_legstates(tmp_path / "none.jsonl")


def test_live_source_frame_path_with_a_software_device():
    """The live source's sensors, profile choice and callbacks, fed by a software device (no camera here)."""
    dev = rs.software_device()
    dev.register_info(rs.camera_info.serial_number, "SW0001")
    dev.register_info(rs.camera_info.name, "Intel RealSense D435I (software)")
    depth = dev.add_sensor("Stereo Module")
    for fps in (30, 90):
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp = rs.stream.depth, 0, fps, 848, 480, fps, 2
        vs.fmt, vs.intrinsics = rs.format.z16, Intrinsics.d435_default().to_rs()
        prof = depth.add_video_stream(vs)
        if fps == 90:
            prof90 = prof
    depth.add_read_only_option(rs.option.depth_units, 0.001)
    motion = dev.add_sensor("Motion Module")
    mi = rs.motion_device_intrinsic()
    mi.data = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
    mi.noise_variances, mi.bias_variances = [0, 0, 0], [0, 0, 0]
    profs = {}
    for uid, (st, hz) in enumerate(((rs.stream.accel, 250), (rs.stream.gyro, 400)), start=100):
        ms = rs.motion_stream()
        ms.type, ms.index, ms.uid, ms.fps, ms.fmt, ms.intrinsics = st, 0, uid, hz, rs.format.motion_xyz32f, mi
        profs[st] = motion.add_motion_stream(ms)
    with pytest.raises(SourceError, match=r"depth mode 848x480 at 60 fps: not offered .*\(848, 480, 90\)"):
        LiveSource(fps=60, device=dev).start()
    src = LiveSource(fps=90, device=dev).start()
    try:
        assert src.serial == "SW0001" and src.intrinsics.width == 848
        got = []
        for i in range(6):
            for k, st in enumerate((rs.stream.accel, rs.stream.gyro, rs.stream.gyro)):
                mf = rs.software_motion_frame()
                v = rs.vector()
                v.x, v.y, v.z = 0.0, -9.8, float(i)
                mf.data, mf.timestamp, mf.domain = v, i * 11.1 + k, rs.timestamp_domain.hardware_clock
                mf.frame_number, mf.profile = i * 3 + k, profs[st].as_motion_stream_profile()
                motion.on_motion_frame(mf)
            f = rs.software_video_frame()
            img = np.full((480, 848), 500 + i, np.uint16)
            f.pixels, f.bpp, f.stride = img, 2, 848 * 2
            f.timestamp, f.domain, f.frame_number = i * 11.1 + 5, rs.timestamp_domain.hardware_clock, i + (i >= 4)
            f.profile = prof90.as_video_stream_profile()
            depth.on_video_frame(f)
            if i % 2 == 1:                      # the consumer reads every other frame: one dropped each time
                fr = src.read(1.0)
                got.append(fr)
        assert [int(f.depth[0, 0]) for f in got] == [501, 503, 505]
        assert src.stats.frames_in == 6 and src.stats.dropped == 3 and src.stats.device_gaps == 1
        assert src.stats.imu_samples == 18 and sum(len(f.imu) for f in got) == 18   # none lost with dropped frames
        assert {s.kind for f in got for s in f.imu} == {"accel", "gyro"}
    finally:
        src.stop()


def test_peek_intrinsics_does_not_start_playback(rec90):
    src = PlaybackSource(rec90)
    intr = src.peek_intrinsics()
    assert (intr.width, intr.height) == (212, 120) and not src.started and src.stats.frames_in == 0
