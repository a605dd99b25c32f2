"""RealSense recordings: write ``.db3`` (and legacy ROS 1 ``.bag``), read both through pyrealsense2.

Reading always goes through the RealSense SDK's own playback (``rs.context().load_device``), with
``set_real_time(False)`` so that no frame is dropped, and sensor callbacks so that every IMU sample
comes back (a pipeline frameset carries only one IMU sample per depth frame).

Writing:

- ``.db3`` (ROS 2 / rosbag2, what pyrealsense2 2.59 records): a ``rs.software_device`` with a depth
  sensor ("Stereo Module", z16, the ``depth_units`` option) and a motion sensor ("Motion Module",
  accel and gyro, ``motion_xyz32f``), recorded by ``rs.recorder``. This is the SDK's own writer.
- ``.bag`` (ROS 1, librealsense file format version 3, what older SDKs and devices in the field
  wrote): pyrealsense2 2.59 no longer records it, so it is written with the pure-Python ``rosbags``
  ROS 1 writer, with librealsense's topics and message layouts (standard ROS messages plus
  ``realsense_msgs/StreamInfo`` and ``realsense_msgs/ImuIntrinsic``, whose MD5 sums match the SDK's).
  The SDK's ROS 1 reader then plays it like any D435i recording; the tests check that it does.

Units: timestamps here are seconds of the device clock (the SDK reports milliseconds); depth
frames are uint16 counts of ``depth_units_m`` metres; accel in m/s^2 and gyro in rad/s, camera
(IMU) frame, as the SDK reports them.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Intrinsics

#: Playback is over once the frame callbacks have been quiet this long after "stopped" (seconds).
QUIET_S = 0.002
#: File suffixes the reader accepts.
SUFFIXES = (".db3", ".bag")


class RecordingError(ValueError):
    """A recording that cannot be read (corrupt, wrong content); the message names the file."""


@dataclass(frozen=True)
class Recording:
    """What a RealSense recording holds, as numpy data.

    Attributes
    ----------
    path : str
    intrinsics : Intrinsics
        Depth stream intrinsics (float32 values as the SDK stores them) with ``depth_units_m``.
    depth_units_m : float
        Metres per depth count.
    fps : int
        Depth stream rate.
    depth_frames : list of (timestamp_s, (H, W) uint16)
        In playback order; timestamps in seconds of the device clock.
    depth_frame_numbers : list of int
    accel, gyro : list of (timestamp_s, (3,) float64)
        Every IMU sample, in playback order (m/s^2, rad/s, camera frame).
    device_name : str
    """

    path: str
    intrinsics: Intrinsics
    depth_units_m: float
    fps: int
    depth_frames: list
    depth_frame_numbers: list
    accel: list = field(default_factory=list)
    gyro: list = field(default_factory=list)
    device_name: str = ""

    @property
    def accel_array(self) -> np.ndarray:
        """(N, 4) float64: timestamp_s, x, y, z."""
        return np.array([[t, *v] for t, v in self.accel], float).reshape(-1, 4)

    @property
    def gyro_array(self) -> np.ndarray:
        """(N, 4) float64: timestamp_s, x, y, z."""
        return np.array([[t, *v] for t, v in self.gyro], float).reshape(-1, 4)


def _check_inputs(intrinsics: Intrinsics, depth_frames, accel, gyro):
    if not isinstance(intrinsics, Intrinsics):
        raise ValueError(f"intrinsics: expected perception.camera.Intrinsics, got {type(intrinsics).__name__}")
    if len(depth_frames) == 0:
        raise ValueError("depth_frames: expected at least one (timestamp_s, uint16 array) frame")
    last = -math.inf
    for i, (t, img) in enumerate(depth_frames):
        img = np.asarray(img)
        if img.dtype != np.uint16 or img.shape != (intrinsics.height, intrinsics.width):
            raise ValueError(f"depth_frames[{i}]: expected uint16 of shape {(intrinsics.height, intrinsics.width)}, "
                             f"got {img.dtype} {img.shape}")
        if not math.isfinite(t) or t <= last:
            raise ValueError(f"depth_frames[{i}]: timestamps must be finite and increasing, got {t} after {last}")
        last = t
    for name, samples in (("accel", accel), ("gyro", gyro)):
        last = -math.inf
        for i, (t, v) in enumerate(samples):
            v = np.asarray(v, float)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or not math.isfinite(t) or t <= last:
                raise ValueError(f"{name}[{i}]: expected increasing finite timestamps and 3 finite values, got {t}, {v}")
            last = t


def _merged_events(depth_frames, accel, gyro):
    """All frames and samples in timestamp order (depth first on ties): (t_s, kind, index, value)."""
    ev = [(float(t), 0, i, img) for i, (t, img) in enumerate(depth_frames)]
    ev += [(float(t), 1, i, v) for i, (t, v) in enumerate(accel)]
    ev += [(float(t), 2, i, v) for i, (t, v) in enumerate(gyro)]
    ev.sort(key=lambda e: (e[0], e[1], e[2]))
    return ev


def write_recording(path, intrinsics: Intrinsics, depth_frames, accel=(), gyro=(), *, fps: int = 30,
                    accel_fps: int = 250, gyro_fps: int = 400,
                    device_name: str = "Intel RealSense D435I (stepsight synthetic)", overwrite: bool = False) -> Path:
    """Write a RealSense recording: ``.db3`` through the SDK's recorder, ``.bag`` as ROS 1 (format v3).

    Parameters
    ----------
    path : str or Path
        Output file; the suffix (``.db3`` or ``.bag``) picks the format.
    intrinsics : Intrinsics
        Depth intrinsics and ``depth_units_m``.
    depth_frames : sequence of (timestamp_s, (H, W) uint16)
        Device-clock seconds, increasing.
    accel, gyro : sequence of (timestamp_s, (3,) float)
        IMU samples (m/s^2, rad/s, camera frame); empty for a D435 without IMU.
    fps, accel_fps, gyro_fps : int
        Nominal stream rates stored in the stream profiles.
    overwrite : bool
        Replace an existing file; otherwise an existing file is an error.

    Returns
    -------
    Path of the written file.
    """
    path = Path(path)
    if path.suffix not in SUFFIXES:
        raise ValueError(f"recording path {path}: expected a .db3 or .bag suffix, got {path.suffix!r}")
    if path.exists() and not overwrite:
        raise FileExistsError(f"recording {path} exists (pass overwrite=True to replace it)")
    _check_inputs(intrinsics, depth_frames, accel, gyro)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()
    if path.suffix == ".db3":
        _write_db3(path, intrinsics, depth_frames, accel, gyro, fps, accel_fps, gyro_fps, device_name)
    else:
        _write_bag(path, intrinsics, depth_frames, accel, gyro, fps, accel_fps, gyro_fps, device_name)
    return path


def _write_db3(path, intr, depth_frames, accel, gyro, fps, accel_fps, gyro_fps, device_name):
    import pyrealsense2 as rs

    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, device_name)
    dev.register_info(rs.camera_info.serial_number, "000000000000")
    dev.register_info(rs.camera_info.product_line, "D400")
    depth = dev.add_sensor("Stereo Module")
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid = rs.stream.depth, 0, 0
    vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = intr.width, intr.height, int(fps), 2, rs.format.z16
    vs.intrinsics = intr.to_rs()
    depth_profile = depth.add_video_stream(vs, True).as_video_stream_profile()
    depth.add_read_only_option(rs.option.depth_units, float(intr.depth_units_m))
    motion = profiles = None
    if len(accel) or len(gyro):
        motion = dev.add_sensor("Motion Module")
        mi = rs.motion_device_intrinsic()
        mi.data = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]
        mi.noise_variances = [0.0, 0.0, 0.0]
        mi.bias_variances = [0.0, 0.0, 0.0]
        profiles = []
        for uid, (stype, rate) in enumerate(((rs.stream.accel, accel_fps), (rs.stream.gyro, gyro_fps)), start=1):
            ms = rs.motion_stream()
            ms.type, ms.index, ms.uid, ms.fps, ms.fmt = stype, 0, uid, int(rate), rs.format.motion_xyz32f
            ms.intrinsics = mi
            profiles.append(motion.add_motion_stream(ms, True).as_motion_stream_profile())
    recorder = rs.recorder(str(path), dev)
    started = []  # sensors to stop and close, whatever fails from here on (the file must be closed)
    keep = []  # the SDK reads the pixels after on_video_frame returns: keep them alive
    try:
        for sensor, prof in ((depth, depth_profile), (motion, profiles)):
            if sensor is not None:
                sensor.open(prof)
                sensor.start(lambda f: None)
                started.append(sensor)
        for t, kind, i, val in _merged_events(depth_frames, accel, gyro):
            if kind == 0:
                img = np.ascontiguousarray(val, dtype=np.uint16)
                keep.append(img)
                f = rs.software_video_frame()
                f.pixels, f.bpp, f.stride = img, 2, intr.width * 2
                f.timestamp, f.domain, f.frame_number = t * 1000.0, rs.timestamp_domain.hardware_clock, i
                f.depth_units = float(intr.depth_units_m)
                f.profile = depth_profile
                depth.on_video_frame(f)
            else:
                v = rs.vector()
                v.x, v.y, v.z = (float(c) for c in val)
                f = rs.software_motion_frame()
                f.data, f.timestamp, f.domain, f.frame_number = v, t * 1000.0, rs.timestamp_domain.hardware_clock, i
                f.profile = profiles[kind - 1]
                motion.on_motion_frame(f)
    finally:
        for sensor in started:
            sensor.stop()
            sensor.close()
        # pausing the recorder and dropping it is what closes the file
        recorder.pause()
        del recorder
    keep.clear()


def _bag_typestore():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg("uint32 fps\nstring encoding\nbool is_recommended\n", "realsense_msgs/msg/StreamInfo"))
    ts.register(get_types_from_msg("float32[12] data\nfloat32[3] noise_variances\nfloat32[3] bias_variances\n",
                                   "realsense_msgs/msg/ImuIntrinsic"))
    return ts


def _write_bag(path, intr, depth_frames, accel, gyro, fps, accel_fps, gyro_fps, device_name):
    from rosbags.rosbag1 import Writer

    ts = _bag_typestore()
    T = ts.types
    Header, Time, KV = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"], T["diagnostic_msgs/msg/KeyValue"]
    V3, Q, TF = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Transform"]
    SI, II = T["realsense_msgs/msg/StreamInfo"], T["realsense_msgs/msg/ImuIntrinsic"]

    def header(seq, t_s):
        sec = int(math.floor(t_s))
        nsec = min(int(round((t_s - sec) * 1e9)), 999_999_999)
        return Header(seq=int(seq) & 0xFFFFFFFF, stamp=Time(sec=sec, nanosec=nsec), frame_id="")

    static_ns = 1  # the SDK reads messages at ROS 1's minimum time as static file information
    t_start = min([float(depth_frames[0][0])] + [float(t) for t, _ in list(accel)[:1] + list(gyro)[:1]])
    identity = TF(translation=V3(x=0.0, y=0.0, z=0.0), rotation=Q(x=0.0, y=0.0, z=0.0, w=1.0))
    zero9 = np.zeros(9)
    with Writer(path) as w:
        conns = {}

        def put(topic, msgtype, msg, t_ns):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], int(t_ns), ts.serialize_ros1(msg, msgtype))

        put("/file_version", "std_msgs/msg/UInt32", T["std_msgs/msg/UInt32"](data=3), static_ns)
        for k, v in (("Name", device_name), ("Serial Number", "000000000000"), ("Product Line", "D400"),
                     ("Product Id", "0B3A")):
            put("/device_0/info", "diagnostic_msgs/msg/KeyValue", KV(key=k, value=v), static_ns)
        put("/device_0/sensor_0/info", "diagnostic_msgs/msg/KeyValue", KV(key="Name", value="Stereo Module"), static_ns)
        put("/device_0/sensor_0/option/Depth Units/value", "std_msgs/msg/Float32",
            T["std_msgs/msg/Float32"](data=float(intr.depth_units_m)), static_ns)
        put("/device_0/sensor_0/option/Depth Units/description", "std_msgs/msg/String",
            T["std_msgs/msg/String"](data="Number of meters represented by a single depth unit"), static_ns)
        put("/device_0/sensor_0/Depth_0/info", "realsense_msgs/msg/StreamInfo",
            SI(fps=int(fps), encoding="mono16", is_recommended=True), static_ns)
        K = np.array([intr.fx, 0.0, intr.ppx, 0.0, intr.fy, intr.ppy, 0.0, 0.0, 1.0])
        model = {"none": "None", "brown_conrady": "Brown Conrady", "inverse_brown_conrady": "Inverse Brown Conrady",
                 "modified_brown_conrady": "Modified Brown Conrady"}[intr.model]
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        put("/device_0/sensor_0/Depth_0/info/camera_info", "sensor_msgs/msg/CameraInfo",
            T["sensor_msgs/msg/CameraInfo"](header=header(0, 0.0), height=intr.height, width=intr.width,
                                            distortion_model=model, D=np.array(intr.coeffs, float), K=K,
                                            R=np.zeros(9), P=np.zeros(12), binning_x=0, binning_y=0, roi=roi),
            static_ns)
        put("/device_0/sensor_0/Depth_0/tf/0", "geometry_msgs/msg/Transform", identity, static_ns)
        if len(accel) or len(gyro):
            put("/device_0/sensor_1/info", "diagnostic_msgs/msg/KeyValue", KV(key="Name", value="Motion Module"), static_ns)
            for name, rate in (("Accel", accel_fps), ("Gyro", gyro_fps)):
                put(f"/device_0/sensor_1/{name}_0/info", "realsense_msgs/msg/StreamInfo",
                    SI(fps=int(rate), encoding="MOTION_XYZ32F", is_recommended=True), static_ns)
                put(f"/device_0/sensor_1/{name}_0/imu_intrinsic", "realsense_msgs/msg/ImuIntrinsic",
                    II(data=np.array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0], np.float32),
                       noise_variances=np.zeros(3, np.float32), bias_variances=np.zeros(3, np.float32)), static_ns)
                put(f"/device_0/sensor_1/{name}_0/tf/0", "geometry_msgs/msg/Transform", identity, static_ns)
        Image, Imu = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/Imu"]
        for t, kind, i, val in _merged_events(depth_frames, accel, gyro):
            # bag time: since the first frame, 1 ms after the static information
            t_ns = 1_000_000 + int(round((t - t_start) * 1e9))
            if kind == 0:
                img = np.ascontiguousarray(val, dtype="<u2")
                put("/device_0/sensor_0/Depth_0/image/data", "sensor_msgs/msg/Image",
                    Image(header=header(i, t), height=intr.height, width=intr.width, encoding="mono16",
                          is_bigendian=0, step=intr.width * 2, data=img.view(np.uint8).ravel()), t_ns)
                topic = "/device_0/sensor_0/Depth_0/image/metadata"
            else:
                name = "Accel" if kind == 1 else "Gyro"
                v = V3(x=float(val[0]), y=float(val[1]), z=float(val[2]))
                z3 = V3(x=0.0, y=0.0, z=0.0)
                put(f"/device_0/sensor_1/{name}_0/imu/data", "sensor_msgs/msg/Imu",
                    Imu(header=header(i, t), orientation=Q(x=0.0, y=0.0, z=0.0, w=0.0), orientation_covariance=zero9,
                        angular_velocity=v if kind == 2 else z3, angular_velocity_covariance=zero9,
                        linear_acceleration=v if kind == 1 else z3, linear_acceleration_covariance=zero9), t_ns)
                topic = f"/device_0/sensor_1/{name}_0/imu/metadata"
            put(topic, "diagnostic_msgs/msg/KeyValue", KV(key="timestamp_domain", value="Hardware Clock"), t_ns)
            put(topic, "diagnostic_msgs/msg/KeyValue", KV(key="system_time", value=f"{t * 1000.0:.6f}"), t_ns)


def _units(value: float) -> float:
    """The SDK stores depth units as float32: give back the decimal the writer meant (7 digits)."""
    return float(f"{float(value):.7g}")


_CONTEXT = None
_CONTEXT_LOCK = threading.Lock()


def _shared_context():
    """One SDK context per process: building and destroying one per file costs about 35 ms."""
    global _CONTEXT
    import pyrealsense2 as rs

    if _CONTEXT is None:
        _CONTEXT = rs.context()
    return _CONTEXT


def read_recording(path, *, depth: bool = True, frames=None, imu: bool = True,
                   timeout_s: float | None = None) -> Recording:
    """Read a ``.db3`` or ``.bag`` RealSense recording through pyrealsense2 playback.

    Parameters
    ----------
    path : str or Path
    depth : bool
        Keep the depth images (False keeps only timestamps, intrinsics and IMU samples).
    frames : iterable of int, optional
        Keep only these depth frame indices (0-based, playback order); others are timestamps only
        (their image slot is None).
    imu : bool
        Play the motion sensor too (False: ``accel`` and ``gyro`` stay empty; the SDK spends about
        0.2 ms of CPU on each IMU sample, a third of the reading time of a late-stance recording).
    timeout_s : float, optional
        Give up after this long (default: 10 s plus 1 s per 20 MB).

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    RecordingError
        The SDK cannot open it, it has no depth stream, or playback did not finish.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording not found: {path}")
    with _CONTEXT_LOCK:
        ctx = _shared_context()
        try:
            return _read_recording(ctx, path, depth=depth, frames=frames, imu=imu, timeout_s=timeout_s)
        finally:
            try:
                ctx.unload_device(str(path))
            except RuntimeError:
                pass


def _read_recording(ctx, path, *, depth: bool = True, frames=None, imu: bool = True,
                    timeout_s: float | None = None) -> Recording:
    """The body of :func:`read_recording` with the shared context held."""
    import pyrealsense2 as rs

    if path.suffix not in SUFFIXES:
        raise RecordingError(f"recording {path}: expected a .db3 or .bag file, got suffix {path.suffix!r}")
    keep = None if frames is None else set(int(i) for i in frames)
    if timeout_s is None:
        timeout_s = 10.0 + path.stat().st_size / 20e6
    try:
        dev = ctx.load_device(str(path))
    except RuntimeError as e:
        raise RecordingError(f"recording {path}: the RealSense SDK cannot open it ({e})") from None
    pb = dev.as_playback()
    pb.set_real_time(False)
    sensors = list(dev.query_sensors())
    depth_sensor = intr = units = None
    fps = 0
    for s in sensors:
        for p in s.get_stream_profiles():
            if p.stream_type() == rs.stream.depth and intr is None:
                depth_sensor = s
                intr_rs = p.as_video_stream_profile().get_intrinsics()
                fps = int(p.fps())
                units = _units(s.get_option(rs.option.depth_units)) if s.supports(rs.option.depth_units) else 0.001
                intr = Intrinsics.from_rs(intr_rs, depth_units_m=units)
    if depth_sensor is None:
        raise RecordingError(f"recording {path}: no depth stream")
    try:
        name = dev.get_info(rs.camera_info.name)
    except RuntimeError:
        name = ""
    depth_frames, numbers, accel, gyro = [], [], [], []
    errors = []
    lock = threading.Lock()
    done = threading.Event()
    seen_playing = threading.Event()

    def on_status(status):
        if status == rs.playback_status.playing:
            seen_playing.set()
        elif status == rs.playback_status.stopped and seen_playing.is_set():
            done.set()

    def on_frame(f):
        try:
            st = f.get_profile().stream_type()
            t = f.get_timestamp() / 1000.0
            if st == rs.stream.depth:
                with lock:
                    idx = len(depth_frames)
                    img = None
                    if depth and (keep is None or idx in keep):
                        img = np.asanyarray(f.get_data()).copy().reshape(intr.height, intr.width)
                    depth_frames.append((t, img))
                    numbers.append(int(f.get_frame_number()))
            elif st in (rs.stream.accel, rs.stream.gyro):
                m = f.as_motion_frame().get_motion_data()
                with lock:
                    (accel if st == rs.stream.accel else gyro).append((t, np.array([m.x, m.y, m.z], float)))
        except Exception as e:  # noqa: BLE001 - a callback must not throw into the SDK; reported below
            errors.append(repr(e))

    pb.set_status_changed_callback(on_status)
    started = []
    try:
        # Playback begins when the first sensor starts, and frames of a sensor not yet started are
        # dropped: hold it paused until every sensor is started.
        pb.pause()
        for s in sensors:
            profs = list(s.get_stream_profiles())
            if not imu:
                profs = [p for p in profs if p.stream_type() == rs.stream.depth]
            if profs:
                s.open(profs)
                s.start(on_frame)
                started.append(s)
        pb.resume()
        if not done.wait(timeout_s):
            raise RecordingError(f"recording {path}: playback did not finish within {timeout_s:.0f} s")
        # "stopped" can come while the sensors' frame queues still hold the last samples: wait
        # until the callbacks have been quiet for QUIET_S before stopping the sensors
        last = -1
        while True:
            with lock:
                n = len(depth_frames) + len(accel) + len(gyro)
            if n == last:
                break
            last = n
            time.sleep(QUIET_S)
    finally:
        for s in started:
            try:
                s.stop()
                s.close()
            except RuntimeError:
                pass
    if errors:
        raise RecordingError(f"recording {path}: reading frames failed: {errors[0]}")
    if not depth_frames:
        raise RecordingError(f"recording {path}: no depth frames")
    order = sorted(range(len(accel)), key=lambda i: accel[i][0])
    accel = [accel[i] for i in order]
    order = sorted(range(len(gyro)), key=lambda i: gyro[i][0])
    gyro = [gyro[i] for i in order]
    return Recording(str(path), intr, units, fps, depth_frames, numbers, accel, gyro, name)


def read_depth_frame(path, index: int):
    """One depth frame of a recording: ``(timestamp_s, (H, W) uint16, intrinsics)``.

    Raises IndexError naming the number of frames when ``index`` is out of range.
    """
    rec = read_recording(path, frames=[index])
    if not 0 <= index < len(rec.depth_frames):
        raise IndexError(f"recording {path}: frame {index} out of range (it has {len(rec.depth_frames)} depth frames)")
    t, img = rec.depth_frames[index]
    return t, img, rec.intrinsics
