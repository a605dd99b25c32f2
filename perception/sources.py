"""Frame sources: a live RealSense D435/D435i, playback of a recording, or synthetic frames.

One interface, :class:`FrameSource`: ``start()``, ``stop()``, ``read(timeout_s) -> Frame | None``,
used as a context manager. A :class:`Frame` carries the depth image (uint16 counts), its device
timestamp, frame number, intrinsics, the IMU samples that arrived since the previous frame, and the
host time it arrived (for latency figures).

No backlog: a source keeps only the newest frame. A frame that is replaced before anyone read it is
*dropped* and counted (``stats.dropped``), so a slow consumer always works on the newest frame and
never on a queue of old ones. Frame-number jumps on the device side are counted separately
(``stats.device_gaps``). Playback "as fast as possible" is the exception: there the reader waits
for the consumer (no frame is dropped), as an offline evaluation wants.

IMU: every accelerometer and gyro sample is taken through the motion sensor's callback (a pipeline
frameset carries only one per depth frame); samples are attached to the next depth frame.

Failures are reported and survived: a frame that cannot be converted is counted in
``stats.corrupt`` and skipped; the end of a recording sets ``stats.eof`` and ``read`` returns None
from then on; a live device that disappears is counted in ``stats.device_lost`` and, with
``reconnect=True``, reopened when it comes back (``stats.reconnects``). :meth:`FrameSource.summary`
gives the counts.

Recorded leg states live beside a recording in ``FILE.legstates.jsonl`` (see
:func:`legstates_path`): one JSON object a line, the fields of :class:`perception.leg.LegState`
(``LegState.to_dict``), ``timestamp_s`` on the **device clock** of the recording's frames.
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from .camera import Intrinsics
from .jsonio import load_json
from .leg import LegState

RECORDING_SUFFIXES = (".db3", ".bag")
DEPTH_FPS = (6, 15, 30, 60, 90)


class SourceError(ValueError):
    """A source cannot start: no device, wrong serial, unreadable recording, unsupported mode."""


@dataclass(frozen=True)
class ImuSample:
    """One D435i motion sample: ``kind`` "accel" (m/s^2) or "gyro" (rad/s), camera frame, device clock (s)."""

    timestamp_s: float
    kind: str
    xyz: tuple


@dataclass(frozen=True)
class Frame:
    """One depth frame.

    Attributes
    ----------
    depth : (H, W) uint16
        Depth counts; metres = counts * ``intrinsics.depth_units_m``; 0 = no data.
    timestamp_s : float
        Capture time, device clock, seconds.
    frame_number : int
    intrinsics : Intrinsics
    imu : tuple of ImuSample
        Every motion sample that arrived since the previously *delivered* depth frame (the samples
        of a dropped frame move to the next one); empty on a D435.
    arrival_s : float
        Host ``time.perf_counter()`` when the frame reached the source (latency reference).
    leg_state : LegState or None
        The leg state a synthetic frame was rendered at (its exact pose); None from a camera.
    """

    depth: np.ndarray
    timestamp_s: float
    frame_number: int
    intrinsics: Intrinsics
    imu: tuple = ()
    arrival_s: float = 0.0
    leg_state: LegState | None = None

    @property
    def depth_m(self) -> np.ndarray:
        return self.depth.astype(np.float64) * self.intrinsics.depth_units_m


@dataclass
class SourceStats:
    """Counts a source keeps (see the module docstring)."""

    frames_in: int = 0
    frames_out: int = 0
    dropped: int = 0
    device_gaps: int = 0
    imu_samples: int = 0
    corrupt: int = 0
    device_lost: int = 0
    reconnects: int = 0
    eof: bool = False
    last_error: str = ""
    first_arrival_s: float = math.nan
    last_arrival_s: float = math.nan

    def fps(self) -> float:
        """Mean arrival rate so far (frames per second of host time)."""
        if self.frames_in < 2 or not self.last_arrival_s > self.first_arrival_s:
            return 0.0
        return (self.frames_in - 1) / (self.last_arrival_s - self.first_arrival_s)

    def to_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k not in ("first_arrival_s", "last_arrival_s")}
        d["fps"] = round(self.fps(), 2)
        return d


@runtime_checkable
class FrameSource(Protocol):
    """What ``stepsight stream`` reads frames from."""

    stats: SourceStats

    def start(self) -> "FrameSource": ...

    def stop(self) -> None: ...

    def read(self, timeout_s: float = 1.0) -> Frame | None: ...

    def __enter__(self): ...

    def __exit__(self, *exc): ...


class _LatestSlot:
    """Holds the newest frame (a newer one replaces it: dropped, counted).

    ``blocking`` (playback as fast as possible) keeps every frame instead: a FIFO of up to
    ``capacity`` frames, and ``put`` waits for the consumer only when it is full. (A single blocking
    slot would deadlock with the SDK while a source starts: the playback thread can deliver the
    first frame while the consumer's thread is still inside the SDK starting the other sensors.)
    """

    def __init__(self, stats: SourceStats, blocking: bool = False, capacity: int = 64):
        from collections import deque

        self._cv = threading.Condition()
        self._frames = deque()
        self._closed = False
        self.blocking = blocking
        self.capacity = capacity if blocking else 1
        self.stats = stats

    def put(self, frame: Frame) -> None:
        with self._cv:
            while self.blocking and len(self._frames) >= self.capacity and not self._closed:
                self._cv.wait(0.1)
            if self._closed:
                return
            if not self.blocking and self._frames:
                old = self._frames.popleft()
                self.stats.dropped += 1
                if old.imu:
                    # The dropped frame's IMU samples stay with the stream: every sample is delivered.
                    frame = replace(frame, imu=old.imu + frame.imu)
            self._frames.append(frame)
            self._cv.notify_all()

    def get(self, timeout_s: float, done: Callable[[], bool]):
        deadline = time.perf_counter() + max(0.0, timeout_s)
        with self._cv:
            while not self._frames:
                if self._closed or done():
                    return None
                left = deadline - time.perf_counter()
                if left <= 0:
                    return None
                self._cv.wait(min(left, 0.05))
            f = self._frames.popleft()
            self._cv.notify_all()
            return f

    def wake(self):
        with self._cv:
            self._cv.notify_all()

    def close(self):
        with self._cv:
            self._closed = True
            self._frames.clear()
            self._cv.notify_all()

    def reopen(self):
        with self._cv:
            self._closed = False


class _SourceBase:
    def __init__(self, blocking: bool = False):
        self.stats = SourceStats()
        self._slot = _LatestSlot(self.stats, blocking)
        self._lock = threading.Lock()
        self._imu: list = []
        self._last_frame_number = None
        self.started = False
        self._stopping = False

    # Called from librealsense's threads: never raise out of a callback.
    def _on_motion(self, f) -> None:
        if self._stopping:
            return
        try:
            import pyrealsense2 as rs

            md = f.as_motion_frame().get_motion_data()
            st = f.get_profile().stream_type()
            kind = "accel" if st == rs.stream.accel else "gyro" if st == rs.stream.gyro else str(st)
            s = ImuSample(f.get_timestamp() * 1e-3, kind, (float(md.x), float(md.y), float(md.z)))
            with self._lock:
                self._imu.append(s)
                self.stats.imu_samples += 1
        except Exception as e:  # noqa: BLE001 - reported, the stream goes on
            self.stats.corrupt += 1
            self.stats.last_error = f"motion frame: {e}"

    def _make_frame(self, depth: np.ndarray, timestamp_s: float, frame_number: int, intrinsics: Intrinsics,
                    arrival_s: float) -> Frame:
        with self._lock:
            imu, self._imu = tuple(self._imu), []
        if self._last_frame_number is not None and frame_number > self._last_frame_number + 1:
            self.stats.device_gaps += 1
        self._last_frame_number = frame_number
        st = self.stats
        st.frames_in += 1
        if st.frames_in == 1:
            st.first_arrival_s = arrival_s
        st.last_arrival_s = arrival_s
        return Frame(depth=depth, timestamp_s=timestamp_s, frame_number=frame_number, intrinsics=intrinsics,
                     imu=imu, arrival_s=arrival_s)

    def _done(self) -> bool:
        return self.stats.eof

    def read(self, timeout_s: float = 1.0) -> Frame | None:
        """The newest frame, waiting up to ``timeout_s``; None on timeout or after the end."""
        if not self.started:
            raise RuntimeError(f"{type(self).__name__}.read: call start() first")
        f = self._slot.get(timeout_s, self._done)
        if f is not None:
            self.stats.frames_out += 1
        return f

    def summary(self) -> str:
        s = self.stats
        return (f"frames in {s.frames_in}, processed-or-read {s.frames_out}, dropped (superseded) {s.dropped}, "
                f"device frame gaps {s.device_gaps}, corrupt {s.corrupt}, IMU samples {s.imu_samples}, "
                f"device lost {s.device_lost}, reconnects {s.reconnects}, end of file {s.eof}, "
                f"mean rate {s.fps():.1f} fps")

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


# --------------------------------------------------------------------------------------- RealSense
def _depth_from_rs(f) -> np.ndarray:
    depth = np.array(f.get_data(), dtype=np.uint16, copy=True)  # own the pixels: librealsense recycles them
    if depth.ndim != 2:
        raise ValueError(f"depth frame: expected a 2-D z16 image, got shape {depth.shape}")
    return depth


def _find_depth_sensor(device):
    import pyrealsense2 as rs

    for s in device.query_sensors():
        for p in s.get_stream_profiles():
            if p.stream_type() == rs.stream.depth and p.format() == rs.format.z16:
                return s
    return None


def _find_motion(device):
    """(sensor, [accel profile, gyro profile]) of the D435i motion module, or (None, [])."""
    import pyrealsense2 as rs

    for s in device.query_sensors():
        best = {}
        for p in s.get_stream_profiles():
            st = p.stream_type()
            if st in (rs.stream.accel, rs.stream.gyro):
                if st not in best or p.fps() > best[st].fps():
                    best[st] = p
        if best:
            return s, list(best.values())
    return None, []


def _intrinsics_of(depth_sensor, depth_profile) -> Intrinsics:
    import pyrealsense2 as rs

    units = 0.001
    if depth_sensor.supports(rs.option.depth_units):
        units = float(depth_sensor.get_option(rs.option.depth_units))
    vp = depth_profile.as_video_stream_profile()
    return Intrinsics.from_rs(vp.get_intrinsics(), depth_units_m=round(units, 7))


class _RealSenseSource(_SourceBase):
    """Depth and motion sensors of one rs.device (live or playback) opened with callbacks."""

    def __init__(self, blocking: bool = False, imu: bool = True):
        super().__init__(blocking)
        self._last_put_s = time.perf_counter()
        self.want_imu = imu
        self._opened = []
        self.intrinsics = None
        self.device_name = ""
        self.serial = ""

    def _open_sensors(self, device, depth_profile) -> None:
        import pyrealsense2 as rs

        self.device_name = device.get_info(rs.camera_info.name) if device.supports(rs.camera_info.name) else "?"
        self.serial = (device.get_info(rs.camera_info.serial_number)
                       if device.supports(rs.camera_info.serial_number) else "")
        depth_sensor = _find_depth_sensor(device)
        self.intrinsics = _intrinsics_of(depth_sensor, depth_profile)
        if self.want_imu:
            motion, profiles = _find_motion(device)
            if motion is not None:
                motion.open(profiles)
                motion.start(self._on_motion)
                self._opened.append(motion)
        depth_sensor.open(depth_profile)
        depth_sensor.start(self._on_depth)
        self._opened.append(depth_sensor)

    def _close_sensors(self) -> None:
        for s in self._opened:
            for call in (s.stop, s.close):
                try:
                    call()
                except RuntimeError:
                    pass  # already stopped (device gone or playback ended)
        self._opened = []

    def _pace(self, timestamp_s: float) -> None:
        """Hook for playback's real-time pacing (live frames come at the device's pace)."""

    def _on_depth(self, f) -> None:
        if self._stopping:
            return
        try:
            arrival = time.perf_counter()
            ts = f.get_timestamp() * 1e-3
            self._pace(ts)
            arrival = max(arrival, time.perf_counter())
            depth = _depth_from_rs(f)
            intr = self.intrinsics
            if depth.shape != (intr.height, intr.width):
                raise ValueError(f"depth frame {f.get_frame_number()}: expected {intr.width}x{intr.height}, "
                                 f"got {depth.shape[1]}x{depth.shape[0]}")
            frame = self._make_frame(depth, ts, int(f.get_frame_number()), intr, arrival)
        except Exception as e:  # noqa: BLE001 - a corrupt frame is reported and skipped
            self.stats.corrupt += 1
            self.stats.last_error = str(e)
            return
        self._slot.put(frame)
        self._last_put_s = time.perf_counter()


def legstates_path(recording) -> Path:
    """The leg-state sidecar of a recording: ``FILE.legstates.jsonl`` beside ``FILE``.

    Examples
    --------
    >>> legstates_path("walk/session1.db3").name
    'session1.db3.legstates.jsonl'
    """
    p = Path(recording)
    return p.with_name(p.name + ".legstates.jsonl")


def write_legstates(path, states) -> Path:
    """Write leg states (timestamps on the recording's device clock) as JSON lines."""
    path = Path(path)
    with path.open("w") as fh:
        for s in states:
            fh.write(json.dumps(s.to_dict()) + "\n")
    return path


def read_legstates(path) -> list:
    """Read a ``.legstates.jsonl`` sidecar; errors name the file and line. Sorted by timestamp."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"leg-state sidecar not found: {path} (expected beside the recording, "
                                f"one LegState JSON object a line)")
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(LegState.from_dict(json.loads(line)))
        except (json.JSONDecodeError, ValueError, TypeError) as e:
            raise ValueError(f"{path}:{i}: bad leg state ({e})") from None
    out.sort(key=lambda s: s.timestamp_s)
    return out


class PlaybackSource(_RealSenseSource):
    """Frames from a ``.db3`` (ROS 2, SDK 2.59) or ``.bag`` (ROS 1) recording, through pyrealsense2 playback.

    Parameters
    ----------
    path : str or Path
    real_time : bool
        True (default): frames arrive at the pace of their device timestamps (times ``speed``), and
        a slow consumer loses old frames (counted as dropped). False: as fast as possible, and the
        reader waits for the consumer, so no frame is dropped.
    speed : float
        Playback speed factor in real-time mode.
    imu : bool
        Deliver the recorded motion streams, if present.

    The pacing follows the frames' device timestamps rather than librealsense's own real-time mode,
    which follows the recorder's host clock (a recording written faster than real time would play
    back too fast).
    """

    def __init__(self, path, real_time: bool = True, speed: float = 1.0, imu: bool = True):
        super().__init__(blocking=not real_time, imu=imu)
        self.path = Path(path)
        if self.path.suffix.lower() not in RECORDING_SUFFIXES:
            raise ValueError(f"recording {self.path}: expected a {' or '.join(RECORDING_SUFFIXES)} file, "
                             f"got suffix {self.path.suffix!r}")
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
            raise ValueError(f"PlaybackSource.speed: expected a positive factor, got {speed!r}")
        self.real_time = real_time
        self.speed = float(speed)
        self._t0 = None
        self._device = self._playback = None
        self._last_put_s = time.perf_counter()

    def _pace(self, timestamp_s: float) -> None:
        if not self.real_time:
            return
        now = time.perf_counter()
        if self._t0 is None:
            self._t0 = (now, timestamp_s)
            return
        target = self._t0[0] + (timestamp_s - self._t0[1]) / self.speed
        if target - now > 1.0 or target < now - 1.0:
            self._t0 = (now, timestamp_s)  # a time jump in the file: re-anchor rather than stall or race
            return
        left = target - time.perf_counter()
        if left > 0:
            # A plain sleep: spinning here would fight the consumer for the interpreter lock.
            time.sleep(left)

    def start(self) -> "PlaybackSource":
        import pyrealsense2 as rs

        if not self.path.exists():
            raise FileNotFoundError(f"recording not found: {self.path}")
        try:
            ctx = rs.context()
            dev = ctx.load_device(str(self.path))
        except RuntimeError as e:
            raise SourceError(f"recording {self.path}: librealsense cannot open it ({e})") from None
        pb = dev.as_playback()
        pb.set_real_time(False)  # pacing is ours (see the class docstring)
        depth = _find_depth_sensor(dev)
        if depth is None:
            raise SourceError(f"recording {self.path}: no z16 depth stream in it")
        profile = next(p for p in depth.get_stream_profiles() if p.format() == rs.format.z16)
        self._ctx, self._device, self._playback = ctx, dev, pb
        self._started_playing = threading.Event()
        pb.set_status_changed_callback(self._on_status)
        self._slot.reopen()
        self._stopping = False
        self.started = True
        # Playback starts with the first sensor started: hold it until both are, so that neither
        # stream loses its first samples.
        pb.pause()
        try:
            self._open_sensors(dev, profile)
        except BaseException:
            self.stop()  # a sensor opened before the failure must not keep streaming into our callbacks
            raise
        pb.resume()
        return self

    def peek_intrinsics(self) -> Intrinsics:
        """The recording's depth intrinsics, without starting playback (for a warm-up before start)."""
        import pyrealsense2 as rs

        if not self.path.exists():
            raise FileNotFoundError(f"recording not found: {self.path}")
        try:
            dev = rs.context().load_device(str(self.path))
        except RuntimeError as e:
            raise SourceError(f"recording {self.path}: librealsense cannot open it ({e})") from None
        depth = _find_depth_sensor(dev)
        if depth is None:
            raise SourceError(f"recording {self.path}: no z16 depth stream in it")
        profile = next(p for p in depth.get_stream_profiles() if p.format() == rs.format.z16)
        return _intrinsics_of(depth, profile)

    def _on_status(self, status) -> None:
        import pyrealsense2 as rs

        if status == rs.playback_status.playing:
            self._started_playing.set()
        elif status == rs.playback_status.stopped and self._started_playing.is_set():
            self.stats.eof = True
            self._slot.wake()

    def _done(self) -> bool:
        if self.stats.eof or self._playback is None:
            return True
        # The status callback is the normal end; polling the status as well covers a missed callback.
        try:
            import pyrealsense2 as rs

            if (self._started_playing.is_set() and self._playback.current_status() == rs.playback_status.stopped
                    and time.perf_counter() - self._last_put_s > 0.5):
                self.stats.eof = True
        except RuntimeError:
            pass
        return self.stats.eof

    def duration_s(self) -> float:
        return self._playback.get_duration().total_seconds() if self._device is not None else math.nan

    def stop(self) -> None:
        self._stopping = True
        self._slot.close()
        if self._device is not None:
            try:
                self._playback.pause()  # the reader thread stops handing out frames before the sensors stop
            except RuntimeError:
                pass
            self._close_sensors()
            # Release the device now: it holds our callbacks (a cycle through C++ that the garbage
            # collector cannot see); left to interpreter exit, its status callback would fire then.
            self._device = self._playback = self._ctx = None
        self.started = False


class LiveSource(_RealSenseSource):
    """A D435/D435i through pyrealsense2: depth 848x480 z16 at 30/60/90 fps, every IMU sample by callback.

    Parameters
    ----------
    serial : str, optional
        The device's serial number; None takes the only connected device (an error if several).
    fps : int
        Depth rate, one of :data:`DEPTH_FPS` the device offers at ``width`` x ``height``.
    reconnect : bool
        On device loss, keep looking for the same serial and reopen it (``stats.reconnects``);
        otherwise the source ends (``read`` returns None).

    device : rs.device, optional
        Use this device instead of enumerating the context (the tests pass a ``rs.software_device``,
        which exercises the sensor, profile and callback path; ``software_device.add_to(context)``
        does not make it enumerable in SDK 2.59).

    Without hardware, device loss and reconnection are not tested; the tests cover argument
    checks, the "no device" error with a real ``rs.context`` that sees zero devices, and the frame
    path with a software device.
    """

    def __init__(self, serial: str | None = None, fps: int = 90, width: int = 848, height: int = 480,
                 imu: bool = True, reconnect: bool = True, context=None, device=None):
        super().__init__(blocking=False, imu=imu)
        if fps not in DEPTH_FPS:
            raise ValueError(f"LiveSource.fps: expected one of {DEPTH_FPS}, got {fps!r}")
        if serial is not None and not (isinstance(serial, str) and serial.strip()):
            raise ValueError(f"LiveSource.serial: expected a serial number string, got {serial!r}")
        self.want_serial = serial
        self.fps, self.width, self.height = fps, width, height
        self.reconnect = reconnect
        self._ctx = context
        self._device = None
        self._given_device = device
        self._lost = threading.Event()
        self._gone_for_good = False
        self._next_try_s = 0.0

    def _connected(self):
        import pyrealsense2 as rs

        devs = list(self._ctx.query_devices())
        serials = [d.get_info(rs.camera_info.serial_number) for d in devs
                   if d.supports(rs.camera_info.serial_number)]
        return devs, serials

    def _pick_device(self):
        devs, serials = self._connected()
        if not devs:
            raise SourceError("no RealSense device connected (librealsense sees 0 devices): plug in a "
                              "D435/D435i, check the USB 3 cable and udev rules, or use --bag FILE")
        if self.want_serial is None:
            if len(devs) > 1:
                raise SourceError(f"several RealSense devices connected {serials}: choose one with --serial")
            return devs[0]
        for d, s in zip(devs, serials):
            if s == self.want_serial:
                return d
        raise SourceError(f"--serial {self.want_serial}: no such RealSense device; connected: {serials}")

    def _depth_profile(self, device):
        import pyrealsense2 as rs

        sensor = _find_depth_sensor(device)
        if sensor is None:
            raise SourceError(f"device {self.want_serial or ''}: has no z16 depth stream")
        modes = []
        for p in sensor.get_stream_profiles():
            if p.stream_type() != rs.stream.depth or p.format() != rs.format.z16:
                continue
            v = p.as_video_stream_profile()
            modes.append((v.width(), v.height(), p.fps()))
            if (v.width(), v.height(), p.fps()) == (self.width, self.height, self.fps):
                return p
        raise SourceError(f"depth mode {self.width}x{self.height} at {self.fps} fps: not offered by the device; "
                          f"offered: {sorted(set(modes))}")

    def start(self) -> "LiveSource":
        import pyrealsense2 as rs

        if self._ctx is None:
            self._ctx = rs.context()
        dev = self._given_device if self._given_device is not None else self._pick_device()
        profile = self._depth_profile(dev)
        self._device = dev
        self._ctx.set_devices_changed_callback(self._on_devices_changed)
        self._slot.reopen()
        self._stopping = False
        self.started = True
        try:
            self._open_sensors(dev, profile)
        except BaseException:
            self.stop()  # a sensor opened before the failure must not keep streaming into our callbacks
            raise
        return self

    def peek_intrinsics(self) -> Intrinsics:
        """The chosen depth mode's intrinsics, without starting the device (for a warm-up before start)."""
        import pyrealsense2 as rs

        if self._ctx is None:
            self._ctx = rs.context()
        dev = self._given_device if self._given_device is not None else self._pick_device()
        return _intrinsics_of(_find_depth_sensor(dev), self._depth_profile(dev))

    def _on_devices_changed(self, info) -> None:
        try:
            if self._device is not None and info.was_removed(self._device):
                self.stats.device_lost += 1
                self.stats.last_error = f"device {self.serial} disconnected"
                self._lost.set()
                self._slot.wake()
        except Exception as e:  # noqa: BLE001
            self.stats.last_error = f"devices-changed callback: {e}"

    def _try_reconnect(self) -> None:
        now = time.perf_counter()
        if now < self._next_try_s:
            return
        self._next_try_s = now + 0.5
        try:
            _, serials = self._connected()
            if self.serial not in serials:
                return
            self._close_sensors()
            self.want_serial = self.serial
            dev = self._pick_device()
            self._device = dev
            self._last_frame_number = None
            self._open_sensors(dev, self._depth_profile(dev))
            self._lost.clear()
            self.stats.reconnects += 1
        except (RuntimeError, SourceError) as e:
            self.stats.last_error = f"reconnect: {e}"

    def _done(self) -> bool:
        return self._gone_for_good

    def read(self, timeout_s: float = 1.0) -> Frame | None:
        if self._lost.is_set():
            if not self.reconnect:
                self._gone_for_good = True
                self.stats.eof = True
                return None
            self._try_reconnect()
            if self._lost.is_set():
                time.sleep(min(timeout_s, 0.05))
                return None
        return super().read(timeout_s)

    def stop(self) -> None:
        self._slot.close()
        self._close_sensors()
        self.started = False


# --------------------------------------------------------------------------------------- synthetic
class SyntheticSource(_SourceBase):
    """Synthetic depth frames (labelled synthetic) rendered on demand from a camera pose provider.

    Each :meth:`read` waits for the next frame period (``fps``) and renders the scene as seen from
    ``pose_fn()``, which returns ``(world_from_camera, timestamp_s)`` or None (no pose yet: no frame).
    Rendering on demand keeps the cost to the frames that are used (a full 848x480 ray cast takes
    tens of milliseconds on this machine).

    Parameters
    ----------
    render_fn : callable(world_from_camera, timestamp_s) -> (H, W) float64 metres
        Depth renderer; :func:`exact_renderer` ray casts a :class:`perception.scene.Scene`.
    pose_fn : callable() -> (4x4, float) or (4x4, float, LegState) or None
        The pose and timestamp of the next frame (and the leg state it came from, kept in
        ``Frame.leg_state``), or None for no frame now.
    intrinsics : Intrinsics
    fps : float

    Examples
    --------
    >>> from perception.scene import Scene
    >>> intr = Intrinsics.d435_default(212, 120)
    >>> T = np.eye(4); T[:3, :3] = [[0, -1, 0], [-1, 0, 0], [0, 0, -1]]; T[2, 3] = 1.0
    >>> with SyntheticSource(exact_renderer(Scene(), intr), lambda: (T, 0.5), intr, fps=90) as src:
    ...     f = src.read(1.0)
    >>> f.depth.dtype, int(f.depth[60, 100]), f.timestamp_s
    (dtype('uint16'), 1000, 0.5)
    """

    def __init__(self, render_fn, pose_fn, intrinsics: Intrinsics, fps: float = 30.0):
        super().__init__()
        if not (isinstance(fps, (int, float)) and 0 < fps <= 1000):
            raise ValueError(f"SyntheticSource.fps: expected 0 to 1000 frames per second, got {fps!r}")
        self.render_fn, self.pose_fn, self.intrinsics, self.fps = render_fn, pose_fn, intrinsics, float(fps)
        self._next_s = 0.0
        self._n = 0

    def start(self) -> "SyntheticSource":
        self.started = True
        self._next_s = time.perf_counter()
        return self

    def stop(self) -> None:
        self.started = False

    def read(self, timeout_s: float = 1.0) -> Frame | None:
        if not self.started:
            raise RuntimeError("SyntheticSource.read: call start() first")
        now = time.perf_counter()
        wait = self._next_s - now
        if wait > timeout_s:
            time.sleep(max(0.0, timeout_s))
            return None
        if wait > 0:
            time.sleep(wait)
        period = 1.0 / self.fps
        self._next_s = max(self._next_s + period, time.perf_counter())
        pose = self.pose_fn()
        if pose is None:
            return None
        world_from_camera, ts = pose[0], pose[1]
        try:
            depth_m = np.asarray(self.render_fn(world_from_camera, ts), dtype=np.float64)
            counts = np.clip(np.round(depth_m / self.intrinsics.depth_units_m), 0, 65535).astype(np.uint16)
        except Exception as e:  # noqa: BLE001 - a failed render is a corrupt frame
            self.stats.corrupt += 1
            self.stats.last_error = f"render: {e}"
            return None
        frame = self._make_frame(counts, float(ts), self._n, self.intrinsics, time.perf_counter())
        if len(pose) > 2:
            frame = replace(frame, leg_state=pose[2])
        self._n += 1
        self.stats.frames_out += 1
        return frame


def exact_renderer(scene, intrinsics: Intrinsics, noise_sigma_at_1m_m: float = 0.0, seed: int = 0):
    """A ``render_fn`` ray casting ``scene`` (noise-free, or Gaussian depth noise growing with Z^2).

    ``noise_sigma_at_1m_m`` scales the D435's RMS error model sigma(Z) = sigma_1m * Z^2 (about
    3.8 mm at 1 m at 848x480, reading notes); 0 gives exact depth.
    """
    from .camera import pixel_rays
    from .scene import raycast_depth

    rays = pixel_rays(intrinsics)
    rng = np.random.default_rng(seed)

    def render(world_from_camera, timestamp_s):
        d = raycast_depth(scene, intrinsics, world_from_camera, rays=rays)
        if noise_sigma_at_1m_m > 0:
            d = np.where(d > 0, d + rng.normal(0.0, 1.0, d.shape) * noise_sigma_at_1m_m * d * d, 0.0)
        return d

    return render


# --------------------------------------------------------------------------------------- synthetic sessions
#: Distance between the toe-off points of consecutive steps of a synthetic course (world x, metres):
#: far enough that a step's camera never sees the next step's obstacle.
COURSE_SPACING_M = 5.0


@dataclass(frozen=True)
class CourseStep:
    """One step of a synthetic course (labelled synthetic): the obstacles around ``origin_x_m``.

    ``origin_x_m`` is where the prosthesis toe stands in late stance (world x); ``boxes`` are
    :class:`perception.scene.Box` in the world frame; ``task`` names what the user does there.
    """

    index: int
    origin_x_m: float
    task: str
    boxes: tuple = ()


def write_course(path, steps) -> Path:
    """Write a course as JSON: the world ``stepsight controller`` simulates and ``stream --synthetic`` renders.

    Format: ``{"synthetic": true, "steps": [{"index", "origin_x_m", "task", "boxes": [[x_min_m,
    x_max_m, y_min_m, y_max_m, z_max_m, z_min_m], ...]}, ...]}`` (world frame, metres).
    """
    path = Path(path)
    doc = {"synthetic": True, "steps": [
        {"index": int(s.index), "origin_x_m": float(s.origin_x_m), "task": str(s.task),
         "boxes": [[b.x_min_m, b.x_max_m, b.y_min_m, b.y_max_m, b.z_max_m, b.z_min_m] for b in s.boxes]}
        for s in steps]}
    path.write_text(json.dumps(doc, indent=1))
    return path


def load_course(path) -> tuple:
    """Read a course written by :func:`write_course`; errors name the file and the step.

    Examples
    --------
    >>> import tempfile, os
    >>> from perception.scene import Box
    >>> p = os.path.join(tempfile.mkdtemp(), "c.json")
    >>> _ = write_course(p, [CourseStep(0, 0.0, "over", (Box.on_ground(0.4, 0.12, 0.4, 0.08),))])
    >>> load_course(p)[0].boxes[0].z_max_m
    0.08
    """
    from .scene import Box

    path = Path(path)
    doc = load_json(path, "course file", " (write one with stepsight controller --course)")
    if not isinstance(doc, dict) or not isinstance(doc.get("steps"), list):
        raise ValueError(f"course file {path}: expected an object with a 'steps' list")
    out = []
    for i, st in enumerate(doc["steps"]):
        try:
            boxes = tuple(Box(*[float(v) for v in b]) for b in st.get("boxes", []))
            out.append(CourseStep(int(st["index"]), float(st["origin_x_m"]), str(st.get("task", "")), boxes))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"course file {path}: step {i}: {e}") from None
    return tuple(out)


def course_scene(course, toe_x_m: float, reach_m: float = 4.0):
    """The scene near the toe: the ground plus the course's boxes within ``reach_m`` of it."""
    from .scene import Scene

    boxes = [b for step in course for b in step.boxes
             if b.x_max_m > toe_x_m - 1.0 and b.x_min_m < toe_x_m + reach_m]
    return Scene(tuple(boxes))


def _raycast_rays(scene, intrinsics: Intrinsics, world_from_camera, rays: np.ndarray) -> np.ndarray:
    """Ray cast an arbitrary (N, 3) set of unit-z rays: :func:`raycast_depth` on an N x 1 "image"."""
    from .scene import raycast_depth

    n = len(rays)
    if n == 0:
        return np.zeros(0)
    line = Intrinsics(n, 1, intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy, intrinsics.model,
                      intrinsics.coeffs, intrinsics.depth_units_m)
    return raycast_depth(scene, line, world_from_camera, rays=rays.reshape(1, n, 3)).reshape(n)


def strip_block_mask(scene, intrinsics: Intrinsics, world_from_camera, foot_y_m: float = 0.0,
                     half_width_m: float = 0.2, block_px: int = 8, rays=None) -> np.ndarray:
    """Which ``block_px`` blocks of the image can hold points of the foot's strip.

    Each block's centre ray is cast; a block is kept when its centre lands within ``half_width_m``
    of the foot's plane (the strip is 7.5 cm either side; the margin covers the block's extent and
    the box faces beside the centre). Returns (H // block_px, W // block_px) bool.

    Examples
    --------
    >>> from perception.scene import Scene
    >>> from perception.leg import world_from_camera_leg
    >>> intr = Intrinsics.d435_default()
    >>> m = strip_block_mask(Scene(), intr, world_from_camera_leg(-0.3, 0.1, -0.1, (0.0, 0.0)))
    >>> m.shape, 0.05 < float(m.mean()) < 0.6
    ((60, 106), True)
    """
    from .camera import pixel_rays

    rays = pixel_rays(intrinsics) if rays is None else rays
    H, W = intrinsics.height // block_px, intrinsics.width // block_px
    c = block_px // 2
    centres = rays[c:H * block_px:block_px, c:W * block_px:block_px].reshape(-1, 3)
    T = np.asarray(world_from_camera, float)
    t = _raycast_rays(scene, intrinsics, T, centres)
    y = T[1, 3] + (centres @ T[:3, :3].T)[:, 1] * t
    return ((t > 0) & (np.abs(y - foot_y_m) <= half_width_m)).reshape(H, W)


def d435_renderer(course, intrinsics: Intrinsics, seed: int = 0, noise=None, foot_y_m: float = 0.0,
                  block_px: int = 8):
    """A ``render_fn`` for :class:`SyntheticSource`: the course ray cast near the camera, D435 noise on top.

    Only the image blocks that can see the foot's strip (:func:`strip_block_mask`, 20 cm either
    side of the foot's plane; the strip is 7.5 cm) are ray cast at full resolution; the rest of the
    frame has no depth (0). The pipeline crops those pixels away anyway, and the ray cast is the
    costly part of a synthetic frame (the D435 error model is applied to the whole frame).
    """
    from .camera import pixel_rays
    from .simulator import D435Noise, apply_d435_noise

    rays = pixel_rays(intrinsics)
    H, W = intrinsics.height // block_px, intrinsics.width // block_px
    blocks = rays[:H * block_px, :W * block_px].reshape(H, block_px, W, block_px, 3).transpose(0, 2, 1, 3, 4)
    rng = np.random.default_rng(seed)
    noise = D435Noise() if noise is None else noise

    def render(world_from_camera, timestamp_s):
        scene = course_scene(course, float(world_from_camera[0, 3]))
        keep = strip_block_mask(scene, intrinsics, world_from_camera, foot_y_m, block_px=block_px, rays=rays)
        sel = blocks[keep].reshape(-1, 3)
        d = _raycast_rays(scene, intrinsics, world_from_camera, sel)
        out_blocks = np.zeros((H, W, block_px, block_px))
        out_blocks[keep] = d.reshape(-1, block_px, block_px)
        exact = np.zeros((intrinsics.height, intrinsics.width))
        exact[:H * block_px, :W * block_px] = out_blocks.transpose(0, 2, 1, 3).reshape(H * block_px, W * block_px)
        return apply_d435_noise(exact, intrinsics, noise, rng).astype(np.float64) * intrinsics.depth_units_m

    return render


def write_synthetic_recording(path, preset: str = "paper", seed: int = 0, n_steps: int = 10, fps: int = 90,
                              intrinsics: Intrinsics | None = None, gap_s: float = 0.4) -> Path:
    """Write a synthetic late-stance session (labelled synthetic) as a RealSense recording plus its sidecar.

    Each step is :func:`perception.simulator.simulate_trial` of a drawn scenario: every frame of its
    late-stance stretch at ``fps`` with D435i IMU samples; steps follow each other on one device
    clock, ``gap_s`` apart (the swing, when the camera is not used and nothing is recorded). The
    sidecar ``FILE.legstates.jsonl`` holds a mid-stance state 0.3 s (at most half the gap) before each stretch (thigh
    vertical, full load: the stance began before the recorded frames), the measured leg state of
    every frame (stance) and a swing state at each toe-off. Returns the recording's path.
    """
    from .camera import pixel_rays
    from .recording import write_recording
    from .simulator import draw_scenario, simulate_trial

    intr = intrinsics or Intrinsics.d435_default()
    rng = np.random.default_rng(seed)
    rays = pixel_rays(intr)
    frames, accel, gyro, states = [], [], [], []
    t = 10.0
    for _ in range(n_steps):
        sc = draw_scenario(preset, rng)
        n = max(1, int(sc.motion.duration_s * fps))
        trial = simulate_trial(sc, rng, n_frames=n, fps=fps, intrinsics=intr, rays=rays)
        shift = t - trial.frames[0].timestamp_s
        # The leg states cover the whole stance; the camera recorded only its late part.
        first = trial.frames[0].leg_measured
        states.append(LegState(t - min(0.3, 0.5 * gap_s), True, 0.0, first.thigh_roll_rad, 0.1, 0.0, 700.0, first.toe_x_m,
                               first.toe_z_m, first.foot_y_m))
        for f in trial.frames:
            frames.append((f.timestamp_s + shift, f.depth_counts))
            states.append(_replace_ts(f.leg_measured, f.timestamp_s + shift))
        accel += [(ts + shift, v) for ts, v in trial.accel if ts + shift > (accel[-1][0] if accel else -1)]
        gyro += [(ts + shift, v) for ts, v in trial.gyro if ts + shift > (gyro[-1][0] if gyro else -1)]
        t_off = frames[-1][0] + 1.0 / fps
        last = states[-1]
        states.append(LegState(t_off, False, last.thigh_pitch_rad, last.thigh_roll_rad, last.knee_rad,
                               last.ankle_rad, 0.0, last.toe_x_m, last.toe_z_m, last.foot_y_m))
        t = t_off + gap_s
    path = write_recording(path, intr, frames, accel, gyro, fps=fps, overwrite=True)
    write_legstates(legstates_path(path), states)
    return Path(path)


def _replace_ts(state: LegState, timestamp_s: float) -> LegState:
    from dataclasses import replace

    return replace(state, timestamp_s=float(timestamp_s))
