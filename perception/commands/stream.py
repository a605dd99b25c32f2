"""``stepsight stream``: live perception. Frames in, obstacle messages (``SSOB``) out over UDP.

Sources (one of): ``--bag FILE`` plays a ``.db3``/``.bag`` recording (real time by default,
``--fast`` as fast as possible) with the leg states recorded beside it (``FILE.legstates.jsonl``,
:func:`perception.sources.legstates_path`); ``--serial SN`` opens a live D435/D435i and takes leg
states from the controller (``SSLG`` on ``--listen``); ``--synthetic COURSE`` renders synthetic
frames (labelled synthetic: ray cast plus the D435 error model) of the course that
``stepsight controller --course COURSE`` simulates, at the pose of the received leg states, so the
whole loop runs on one machine over loopback. Synthetic frames are rendered only in the
late-stance window (the only frames used), at most ``--fps`` a second.

What is sent, and when:

- Every frame captured in late stance (:class:`LateStanceWindow` on the leg state at the frame:
  thigh extended, until it flexes back towards toe-off; or every frame with ``--every-frame``) is
  run through :func:`perception.pipeline.estimate_obstacle` with the camera pose from the leg
  state at that frame, and the estimate is sent at once.
- Between estimates, every ``--heartbeat-ms``, the last estimate is sent again under a new sequence
  number, with the *stale* flag (and no valid bit) once its frame is older than
  ``--max-frame-age-ms``; before the first estimate a *no data* message is sent. A controller that
  keeps the newest message therefore always holds the newest estimate and knows its age.
- No leg state (none received within ``--leg-timeout-ms``, or none recorded near the frame): the
  frame is not used (no pose), counted as ``no_leg_state``.

Latency is measured from the frame's arrival at the source to the return of ``sendto`` for its
message (median and p99 printed at the end); frames that arrive while one is being processed are
dropped by the source (only the newest is kept) and counted.
"""

from __future__ import annotations

import bisect
import gc
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..leg import CameraMount, LegGeometry, LegState

#: Defaults: perception sends to the controller's port, listens on its own.
DEFAULT_TO = "127.0.0.1:5006"
DEFAULT_LISTEN = "127.0.0.1:5005"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "stream", help="live perception: frames from a D435/D435i, a recording or synthetic, obstacle messages over UDP",
        description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--bag", metavar="FILE", help="play a .db3/.bag recording (leg states from FILE.legstates.jsonl)")
    src.add_argument("--serial", metavar="SN", help="live RealSense device by serial number ('any' for the only one)")
    src.add_argument("--synthetic", metavar="COURSE",
                     help="synthetic frames of the course written by `stepsight controller --course COURSE`")
    src.add_argument("--make-recording", metavar="FILE",
                     help="write a synthetic late-stance session (.db3/.bag, --steps steps at --fps) with its "
                          "leg-state sidecar, to try the command without a camera, and exit")
    p.add_argument("--to", default=DEFAULT_TO, help="HOST:PORT to send SSOB obstacle messages to (default %(default)s)")
    p.add_argument("--listen", default=DEFAULT_LISTEN,
                   help="HOST:PORT to receive SSLG leg states on (default %(default)s; loopback unless asked)")
    p.add_argument("--fps", type=int, default=90, help="live/synthetic depth rate: 30, 60 or 90 (default %(default)s)")
    p.add_argument("--fast", action="store_true", help="play the recording as fast as possible (no frame dropped)")
    p.add_argument("--speed", type=float, default=1.0, help="real-time playback speed factor (default %(default)s)")
    p.add_argument("--no-imu", action="store_true", help="do not open the D435i motion streams")
    p.add_argument("--mode", choices=("paper", "refined"), default="paper", help="obstacle extraction mode")
    p.add_argument("--every-frame", action="store_true",
                   help="estimate every frame, not only at late stance (benchmark of frame-to-message latency)")
    p.add_argument("--max-frame-age-ms", type=float, default=300.0,
                   help="an estimate whose frame is older than this is sent as stale (default %(default)s)")
    p.add_argument("--heartbeat-ms", type=float, default=100.0,
                   help="re-send the last estimate (or no-data) this often when nothing new (default %(default)s)")
    p.add_argument("--leg-timeout-ms", type=float, default=100.0,
                   help="leg states older than this give no pose: frames are not used (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="synthetic sensor-noise seed (default %(default)s)")
    p.add_argument("--resolution", default=None,
                   help="synthetic depth resolution WxH (default 640x360 for --synthetic, a D435 depth mode whose "
                        "ray casting costs half of 848x480's, so frames are ready within late stance; 424x240 on a "
                        "busy machine; 848x480 for --make-recording)")
    p.add_argument("--steps", type=int, default=10, help="--make-recording: number of late-stance stretches")
    p.add_argument("--noise", choices=("d435", "harder", "exact"), default="d435",
                   help="synthetic depth error model (perception.simulator.D435Noise; default %(default)s)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--status-s", type=float, default=1.0, help="status line period, 0 for none (default %(default)s)")
    p.add_argument("--json", metavar="FILE", help="write the summary (counts, latency) as JSON")
    p.set_defaults(func=run)


# --------------------------------------------------------------------------------------- leg states
class RecordedLegStates:
    """Leg states recorded beside a recording, looked up at a frame's device timestamp."""

    def __init__(self, states, max_gap_s: float = 0.1):
        self.states = list(states)
        self.times = [s.timestamp_s for s in self.states]
        self.max_gap_s = max_gap_s
        self.received = len(self.states)
        self.listeners = []     # called with every state, in time order, as the frames reach it
        self._fed = 0

    def poll(self) -> None:
        """Nothing to receive: the states are all known."""

    def state_for(self, frame) -> LegState | None:
        """The last state at or before the frame (within ``max_gap_s``), else None."""
        i = bisect.bisect_right(self.times, frame.timestamp_s + 1e-6) - 1
        while self._fed <= i:
            for fn in self.listeners:
                fn(self.states[self._fed])
            self._fed += 1
        if i < 0 or frame.timestamp_s - self.times[i] > self.max_gap_s:
            return None
        return self.states[i]

    def counters(self) -> dict:
        return {"recorded_leg_states": self.received}


class UdpLegStates:
    """Leg states from the controller (``SSLG``), matched to frames by host arrival time.

    Frames and leg states are on different clocks (device, controller), so a frame gets the newest
    state that had arrived when the frame arrived (host clock), and none if that state was then
    older than ``timeout_s`` (the watchdog: no pose, the frame is not used). States are kept for
    ``history_s``.
    """

    def __init__(self, endpoint, timeout_s: float = 0.1, history_s: float = 1.0):
        from collections import deque

        from ..link import Receiver

        self.endpoint = endpoint
        self.timeout_s = timeout_s
        self.receiver = Receiver("leg", stale_after_s=timeout_s)
        self.history_s = history_s
        self._t = deque()
        self._states = deque()
        self.listeners = []     # called with every newly accepted state, in order

    def poll(self) -> None:
        now = time.perf_counter()
        for d in self.endpoint.drain():
            m = self.receiver.feed(d)
            if m is not None and m is self.receiver.latest:
                self._t.append(now)
                self._states.append(m)
                if self.listeners:
                    st = m.to_state()
                    for fn in self.listeners:
                        fn(st)
        while self._t and self._t[0] < now - self.history_s:
            self._t.popleft()
            self._states.popleft()

    def latest(self) -> LegState | None:
        """The newest state, or None if none arrived within ``timeout_s``."""
        if not self._t or time.perf_counter() - self._t[-1] > self.timeout_s:
            return None
        return self._states[-1].to_state()

    def state_for(self, frame) -> LegState | None:
        i = bisect.bisect_right(self._t, frame.arrival_s) - 1
        if i < 0 or frame.arrival_s - self._t[i] > self.timeout_s:
            return None
        return self._states[i].to_state()

    def counters(self) -> dict:
        return self.receiver.counters.to_dict()


# --------------------------------------------------------------------------------------- the session
@dataclass(frozen=True)
class StreamConfig:
    """Timing parameters of :class:`StreamSession` (seconds)."""

    max_frame_age_s: float = 0.3
    heartbeat_s: float = 0.1
    every_frame: bool = False
    status_s: float = 1.0
    read_timeout_s: float = 0.005

    def __post_init__(self):
        for name in ("max_frame_age_s", "heartbeat_s", "read_timeout_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"StreamConfig.{name}: expected a positive time in seconds, got {v!r}")
        if not (isinstance(self.status_s, (int, float)) and self.status_s >= 0):
            raise ValueError(f"StreamConfig.status_s: expected >= 0 s, got {self.status_s!r}")


@dataclass
class StreamSummary:
    """What a session did: counts, latency (ms, frame arrival to message sent), the source's counts."""

    frames: int = 0
    estimated: int = 0
    valid: int = 0
    fallback: int = 0
    invalid_reasons: dict = field(default_factory=dict)
    no_leg_state: int = 0
    not_triggered: int = 0
    sent: int = 0
    heartbeats: int = 0
    frame_errors: list = field(default_factory=list)
    stale_sent: int = 0
    send_errors: int = 0
    latency_ms: list = field(default_factory=list)
    pipeline_ms: list = field(default_factory=list)
    source: dict = field(default_factory=dict)
    legs: dict = field(default_factory=dict)
    wall_s: float = 0.0
    end: str = ""

    def latency_stats(self) -> dict:
        lat = np.asarray(self.latency_ms, float)
        pipe = np.asarray(self.pipeline_ms, float)
        if lat.size == 0:
            return {"n": 0}
        return {"n": int(lat.size), "median_ms": float(np.median(lat)), "p99_ms": float(np.percentile(lat, 99)),
                "max_ms": float(lat.max()), "pipeline_median_ms": float(np.median(pipe)),
                "pipeline_p99_ms": float(np.percentile(pipe, 99))}

    def to_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k not in ("latency_ms", "pipeline_ms")}
        d["latency"] = self.latency_stats()
        return d

    def text(self) -> str:
        ls = self.latency_stats()
        src = self.source
        lines = [
            f"stream: {self.end}; {self.wall_s:.1f} s; frames {self.frames} (source: in {src.get('frames_in', 0)}, "
            f"dropped {src.get('dropped', 0)}, device gaps {src.get('device_gaps', 0)}, corrupt {src.get('corrupt', 0)}, "
            f"IMU samples {src.get('imu_samples', 0)}, device lost {src.get('device_lost', 0)}, "
            f"reconnects {src.get('reconnects', 0)})",
            f"  estimates {self.estimated} (valid {self.valid}, fallback {self.fallback}, invalid {dict(self.invalid_reasons)}), "
            f"frames without leg state {self.no_leg_state}, outside late stance {self.not_triggered}",
            f"  messages sent {self.sent} (heartbeats {self.heartbeats}, stale {self.stale_sent}, send errors {self.send_errors})",
        ]
        if ls["n"]:
            lines.append(f"  frame arrival to message sent: median {ls['median_ms']:.2f} ms, p99 {ls['p99_ms']:.2f} ms, "
                         f"max {ls['max_ms']:.2f} ms over {ls['n']} estimates (pipeline median "
                         f"{ls['pipeline_median_ms']:.2f} ms, p99 {ls['pipeline_p99_ms']:.2f} ms)")
        if self.legs:
            lines.append(f"  leg states: {self.legs}")
        if self.frame_errors:
            lines.append(f"  frames skipped after an error: {len(self.frame_errors)} (first: {self.frame_errors[0]})")
        return "\n".join(lines)


class StreamSession:
    """The perception side of the loop: read frames, pick late stance, estimate, send.

    Parameters
    ----------
    source : FrameSource (started by the session)
    legs : RecordedLegStates or UdpLegStates
    sender : perception.link.UdpEndpoint with its peer set
    trigger : object or None
        ``update(state)`` is called with every leg state as it arrives (in order) and
        ``window_at(state) -> bool`` decides for a frame from its own leg state (True: use it).
        None with ``config.every_frame``.
    pipeline_config : perception.pipeline.PipelineConfig
    """

    def __init__(self, source, legs, sender, trigger=None, pipeline_config=None, config: StreamConfig = StreamConfig(),
                 geometry: LegGeometry = LegGeometry(), mount: CameraMount = CameraMount(), out=None):
        from ..pipeline import PipelineConfig

        if trigger is None and not config.every_frame:
            raise ValueError("StreamSession: expected a trigger, or config.every_frame=True")
        self.source, self.legs, self.sender, self.trigger = source, legs, sender, trigger
        if trigger is not None and trigger.update not in legs.listeners:
            legs.listeners.append(trigger.update)
        self.pipeline_config = pipeline_config or PipelineConfig()
        self.config, self.geometry, self.mount = config, geometry, mount
        self.out = out if out is not None else sys.stderr
        self.summary = StreamSummary()
        self._seq = 0
        self._last_est = None
        self._last_est_arrival_s = None
        self._last_send_s = -math.inf
        self.stop_event = threading.Event()

    # -------------------------------------------------------------- sending
    def _send(self, msg) -> None:
        if self.sender.send(msg.pack()):
            self.summary.sent += 1
        else:
            self.summary.send_errors += 1
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._last_send_s = time.perf_counter()

    def _heartbeat(self, now: float) -> None:
        from ..link import ObstacleMessage
        from ..obstacle import ObstacleEstimate

        if self._last_est is None:
            msg = ObstacleMessage.from_estimate(ObstacleEstimate.invalid("no_data"), self._seq, no_data=True)
        else:
            stale = now - self._last_est_arrival_s > self.config.max_frame_age_s
            msg = ObstacleMessage.from_estimate(self._last_est, self._seq, stale=stale)
            self.summary.stale_sent += int(stale)
        self._send(msg)
        self.summary.heartbeats += 1

    # -------------------------------------------------------------- one frame
    def process(self, frame) -> None:
        from ..link import ObstacleMessage
        from ..pipeline import estimate_obstacle
        from ..transform import world_from_camera_from_leg

        s = self.summary
        s.frames += 1
        state = frame.leg_state if frame.leg_state is not None else self.legs.state_for(frame)
        if state is None:
            s.no_leg_state += 1
            return
        capture = self.config.every_frame
        if self.trigger is not None:
            capture = bool(self.trigger.window_at(state)) or capture
        if not capture:
            s.not_triggered += 1
            return
        t0 = time.perf_counter()
        T = world_from_camera_from_leg(state, self.geometry, self.mount)
        est = estimate_obstacle(frame.depth, frame.intrinsics, T, (state.toe_x_m, state.toe_z_m),
                                self.pipeline_config, foot_y_m=state.foot_y_m, timestamp_s=max(0.0, frame.timestamp_s))
        t1 = time.perf_counter()
        stale = t1 - frame.arrival_s > self.config.max_frame_age_s
        msg = ObstacleMessage.from_estimate(est, self._seq, stale=stale)
        self._send(msg)
        t2 = time.perf_counter()
        s.estimated += 1
        s.valid += int(est.valid)
        s.fallback += int(est.fallback and est.valid)
        s.stale_sent += int(stale)
        if not est.valid:
            s.invalid_reasons[est.reason] = s.invalid_reasons.get(est.reason, 0) + 1
        s.latency_ms.append((t2 - frame.arrival_s) * 1e3)
        s.pipeline_ms.append((t1 - t0) * 1e3)
        self._last_est, self._last_est_arrival_s = est, frame.arrival_s

    # -------------------------------------------------------------- the loop
    def _status(self, t_start: float) -> None:
        s = self.summary
        st = self.source.stats
        lat = s.latency_ms[-200:]
        med = f"{np.median(lat):.1f}" if lat else "-"
        p99 = f"{np.percentile(lat, 99):.1f}" if lat else "-"
        # One line rewritten in place on a terminal; a line each in a log file.
        tty = getattr(self.out, "isatty", lambda: False)()
        self.out.write(("\r" if tty else "") + f"[stream {time.perf_counter() - t_start:6.1f} s] {st.fps():5.1f} fps  "
                       f"frames {st.frames_in}  dropped {st.dropped}  estimates {s.estimated} (valid {s.valid})  "
                       f"latency median {med} ms p99 {p99} ms (last 200)  sent {s.sent}" + ("   " if tty else "\n"))
        self.out.flush()

    def warm_up(self, intrinsics=None) -> float:
        """Run the pipeline once on a synthetic frame so that the first real frame is not slowed by
        first-call costs (imports, caches, thread pools). Returns the time it took (s)."""
        from ..camera import Intrinsics
        from ..pipeline import estimate_obstacle
        from ..scene import Box, Scene, raycast_depth

        intr = intrinsics or getattr(self.source, "intrinsics", None) or Intrinsics.d435_default()
        t0 = time.perf_counter()
        st = LegState(0.0, True, -0.2, 0.0, 0.15, 0.2, 600.0, 0.0, 0.0)
        from ..transform import world_from_camera_from_leg

        T = world_from_camera_from_leg(st, self.geometry, self.mount)
        d = raycast_depth(Scene((Box.on_ground(0.4, 0.2, 0.4, 0.08),)), intr, T)
        counts = np.round(d / intr.depth_units_m).astype(np.uint16)
        for _ in range(2):
            estimate_obstacle(counts, intr, T, (0.0, 0.0), self.pipeline_config, timestamp_s=0.0)
        return time.perf_counter() - t0

    def run(self, duration_s: float | None = None, warm_up: bool = True, freeze_gc: bool = False) -> StreamSummary:
        """Run until the source ends, ``duration_s`` passes, ``stop_event`` is set or Ctrl-C.

        ``freeze_gc`` moves every object alive after the warm-up out of the garbage collector's
        generations (``gc.freeze``), so that its full collections stay short during the loop: a
        process-wide change, which the ``stream`` command makes and a library caller may not want.
        """
        cfg = self.config
        end = "stopped"
        if warm_up:
            # Before the source starts, so that no frame waits for (or is dropped during) the warm-up.
            peek = getattr(self.source, "peek_intrinsics", None)
            self.warm_up(peek() if peek is not None else getattr(self.source, "intrinsics", None))
        if freeze_gc:
            gc.collect()
            gc.freeze()
        self.source.start()
        t_start = time.perf_counter()
        next_status = t_start + cfg.status_s if cfg.status_s > 0 else math.inf
        try:
            while not self.stop_event.is_set():
                now = time.perf_counter()
                if duration_s is not None and now - t_start >= duration_s:
                    end = f"duration {duration_s:g} s reached"
                    break
                self.legs.poll()
                frame = self.source.read(cfg.read_timeout_s)
                if frame is not None:
                    if frame.leg_state is None:
                        self.legs.poll()  # states that came while waiting for the frame
                    try:
                        self.process(frame)
                    except Exception as e:  # noqa: BLE001 - one bad frame is reported and skipped, the stream goes on
                        self.summary.frame_errors.append(f"frame {frame.frame_number}: {type(e).__name__}: {e}")
                elif self.source.stats.eof:
                    end = "end of source"
                    break
                now = time.perf_counter()
                if now - self._last_send_s >= cfg.heartbeat_s:
                    self._heartbeat(now)
                if now >= next_status:
                    self._status(t_start)
                    next_status = now + cfg.status_s
        except KeyboardInterrupt:
            end = "interrupted (Ctrl-C)"
        finally:
            self.source.stop()
            if cfg.status_s > 0:
                self.out.write("\n")
        s = self.summary
        s.end = "stopped (Ctrl-C or SIGTERM)" if end == "stopped" and self.stop_event.is_set() else end
        s.wall_s = time.perf_counter() - t_start
        s.source = self.source.stats.to_dict()
        s.legs = self.legs.counters()
        s.send_errors = max(s.send_errors, self.sender.send_errors)
        return s


# --------------------------------------------------------------------------------------- command
def _parse_resolution(text: str) -> tuple:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--resolution: expected WxH such as 848x480, got {text!r}") from None
    if not (16 <= w <= 1280 and 16 <= h <= 720):
        raise ValueError(f"--resolution: expected 16x16 to 1280x720, got {text!r}")
    return w, h


def run(args) -> int:
    from ..cli import CommandError
    from ..link import UdpEndpoint, parse_host_port
    from ..pipeline import PipelineConfig
    from ..sources import LiveSource, PlaybackSource, SourceError, legstates_path, read_legstates

    if args.make_recording:
        from ..camera import Intrinsics
        from ..sources import write_synthetic_recording

        if not 1 <= args.steps <= 1000:
            raise CommandError(f"--steps: expected 1 to 1000, got {args.steps}")
        intr = Intrinsics.d435_default(*_parse_resolution(args.resolution or "848x480"))
        path = write_synthetic_recording(args.make_recording, "paper", args.seed, args.steps, args.fps, intr)
        print(f"wrote {path} and {legstates_path(path).name} ({args.steps} late-stance stretches at {args.fps} fps, "
              f"{intr.width}x{intr.height}; synthetic)")
        return 0
    to = parse_host_port(args.to, "--to")
    listen = parse_host_port(args.listen, "--listen")
    if args.fps not in (30, 60, 90):
        raise CommandError(f"--fps: expected 30, 60 or 90, got {args.fps}")
    cfg = StreamConfig(max_frame_age_s=args.max_frame_age_ms / 1e3, heartbeat_s=args.heartbeat_ms / 1e3,
                       every_frame=args.every_frame, status_s=args.status_s)
    if not args.leg_timeout_ms > 0:
        raise CommandError(f"--leg-timeout-ms: expected > 0, got {args.leg_timeout_ms}")
    sender = UdpEndpoint(("127.0.0.1" if to[0] in ("127.0.0.1", "localhost") else "0.0.0.0", 0), peer=to)
    listener = None
    try:
        trigger = None if args.every_frame else LateStanceWindow()
        if args.bag:
            if not Path(args.bag).is_file():
                raise FileNotFoundError(f"recording not found: {args.bag}")
            src = PlaybackSource(args.bag, real_time=not args.fast, speed=args.speed, imu=not args.no_imu)
            legs = RecordedLegStates(read_legstates(legstates_path(args.bag)))
            if args.fast:
                cfg = StreamConfig(**{**cfg.__dict__, "read_timeout_s": 1.0})
        else:
            listener = UdpEndpoint(listen)
            legs = UdpLegStates(listener, timeout_s=args.leg_timeout_ms / 1e3)
            if args.serial:
                src = LiveSource(serial=None if args.serial == "any" else args.serial, fps=args.fps, imu=not args.no_imu)
            else:
                from ..simulator import D435Noise

                noise = {"d435": D435Noise(), "harder": D435Noise.harder(), "exact": D435Noise.exact()}[args.noise]
                src = synthetic_source(args.synthetic, legs, _parse_resolution(args.resolution or "640x360"), args.fps, args.seed,
                                       noise=noise, window=trigger)
        session = StreamSession(src, legs, sender, trigger, PipelineConfig(mode=args.mode), cfg)
        # Ctrl-C and SIGTERM end the session cleanly, with its summary (a handler of our own, also
        # where the shell started us with SIGINT ignored).
        prev = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
        for sig in prev:
            signal.signal(sig, lambda *_: session.stop_event.set())
        try:
            summary = session.run(args.duration_s, freeze_gc=True)
        except SourceError as e:
            raise CommandError(str(e)) from None
        finally:
            for sig, h in prev.items():
                signal.signal(sig, h)
    finally:
        sender.close()
        if listener is not None:
            listener.close()
    print(summary.text())
    if args.json:
        from ..jsonio import write_json

        write_json(args.json, summary.to_dict(), indent=2)
    return 0


class LateStanceWindow:
    """Capture window on the leg states: True while the camera has its late-stance view.

    Late stance is what :class:`perception.capture.LateStanceTrigger` says (stance by the ground
    reaction force with hysteresis, at least ``min_stance_s`` into it, the thigh extended behind
    the vertical). The window also closes once the thigh has flexed back by ``rebound_rad`` from
    its greatest extension in this stance: as the hip flexes towards toe-off the camera tilts up
    and near obstacles leave the frame (synthetic: a 4 cm box 23 cm ahead is measured to 0.5 cm
    until about 0.13 s before toe-off and lost 20 ms later). The default 0.01 rad (0.6 deg) is
    several times a thigh IMU's noise. Every frame in the window is used; the controller holds the
    last one's estimate at toe-off. A missing leg state is not late stance (no frame is used
    without a pose).

    ``update(state)`` must see every leg state in time order (the stream registers it with the
    leg-state source); ``window_at(state)`` answers for a frame taken at one of those states, as
    it was decided then, so a frame processed a little later is judged as when it was taken.

    Examples
    --------
    >>> from perception.capture import CaptureConfig
    >>> w = LateStanceWindow(CaptureConfig(min_stance_s=0.0))
    >>> st = lambda t, pitch, grf=600.0: LegState(t, grf > 50, pitch, 0.0, 0.1, 0.0, grf, 0.0, 0.0)
    >>> [w.update(st(0.01 * i, p)) for i, p in enumerate((0.2, -0.1, -0.3, -0.295, -0.28))]
    [False, True, True, True, False]
    >>> w.window_at(st(0.03, -0.295)), w.update(st(0.05, -0.2, 0.0))
    (True, False)
    """

    def __init__(self, capture_config=None, rebound_rad: float = 0.01):
        from ..capture import CaptureConfig, LateStanceTrigger

        if not 0 < rebound_rad < 1.0:
            raise ValueError(f"rebound_rad: expected 0 to 1 rad, got {rebound_rad!r}")
        self.capture_config = capture_config or CaptureConfig()
        self._new_trigger = lambda: LateStanceTrigger(self.capture_config)
        self.trigger = self._new_trigger()
        self.rebound_rad = rebound_rad
        self._min_pitch = math.inf
        self._t = []        # timestamps of the states fed, and the decision for each
        self._open = []

    def update(self, state) -> bool:
        """Feed the next leg state; returns whether a frame taken now is in the window."""
        if self._t and state.timestamp_s < self._t[-1]:
            # The controller's clock went back (a new session): start afresh rather than fail.
            self.trigger = self._new_trigger()
            self._t, self._open = [], []
        late = self.trigger.update(state)
        if not self.trigger.in_stance:
            self._min_pitch = math.inf
        else:
            self._min_pitch = min(self._min_pitch, state.thigh_pitch_rad)
        is_open = bool(late and state.thigh_pitch_rad <= self._min_pitch + self.rebound_rad)
        self._t.append(state.timestamp_s)
        self._open.append(is_open)
        if len(self._t) > 20000:
            self._t, self._open = self._t[-10000:], self._open[-10000:]
        return is_open

    def window_at(self, state) -> bool:
        """The decision made when ``state`` was fed (False for a state never fed, or None)."""
        if state is None:
            return False
        i = bisect.bisect_right(self._t, state.timestamp_s + 1e-9) - 1
        return bool(i >= 0 and abs(self._t[i] - state.timestamp_s) <= 1e-6 and self._open[i])


def synthetic_source(course_path, legs, resolution=(848, 480), fps: float = 90, seed: int = 0, noise=None,
                     window=None):
    """A :class:`perception.sources.SyntheticSource` of a course, posed by the newest received leg state."""
    from ..camera import Intrinsics
    from ..sources import SyntheticSource, d435_renderer, load_course
    from ..transform import world_from_camera_from_leg

    course = load_course(course_path)
    intr = Intrinsics.d435_default(*resolution)
    render = d435_renderer(course, intr, seed, noise=noise)
    if window is None:
        window = LateStanceWindow()
        legs.listeners.append(window.update)

    def pose():
        legs.poll()
        st = legs.latest()
        # Rendering costs tens of milliseconds: only frames that late stance will use are rendered.
        if st is None or not window.window_at(st):
            return None
        return world_from_camera_from_leg(st), st.timestamp_s, st

    return SyntheticSource(render, pose, intr, fps)
