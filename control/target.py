"""Software controller target over UDP: ``stepsight controller``.

Stands in for the lab's Simulink Real-Time model or an Open Source Leg's Python loop: it runs the
simulated user (:mod:`control.user`) and the swing controller (:mod:`control.controller`) tick by
tick at 1 kHz in real time, the same closed-loop trials as the offline simulation
(:func:`control.trials.run_trial`), but the obstacle estimates come over UDP from
``stepsight stream`` (``SSOB`` on ``--listen``) and every tick's leg state goes out (``SSLG`` to
``--to``). So the whole loop, camera (synthetic), perception, link and controller, runs on one
machine over loopback. Everything here is synthetic: the user, the scene and the camera's frames.

The world: step ``k`` of the session is a trial whose toe stands at ``x = k * 5 m`` in late stance
(:data:`perception.sources.COURSE_SPACING_M`), with its obstacle ahead. ``--course FILE`` writes
the course (the boxes in the world frame) for ``stepsight stream --synthetic FILE`` to render.

Which estimate the controller gets: a message is used once, when its frame timestamp is new (a
re-sent heartbeat copy is not news), and never when it has the no-data flag; a message with the
stale flag, or without the valid bit, is passed on as invalid (reason ``"stale_frame"`` or the
link's), never as valid (the controller then lifts off for level walking, as it does with no
estimate). The toe position at the frame's capture, which the message does not carry, is the
target's own toe position at that time (the controller knows where its foot stood). The link's
watchdog (``--stale-ms``): while no message has been accepted for that long, the controller's
estimate is cleared at every tick, so a toe-off then treats it as missing (level-walking lift-off,
``obstacle_source`` ``"missing"``), never as fresh; such toe-offs are counted.

Each trial simulates the last 0.3 s of stance; the target first holds the trial's first pose for
``--preroll-ms`` (leg states at 1 kHz), standing for the earlier part of a real stance, so that
perception's capture trigger (which wants 0.15 s of stance) sees late stance as it would.

1 kHz in Python: each tick sleeps until shortly before its deadline and spins the rest; the
summary gives the achieved tick rate, the period's jitter and the ticks that were late.
"""

from __future__ import annotations

import bisect
import math
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

DEFAULT_LISTEN = "127.0.0.1:5006"
DEFAULT_TO = "127.0.0.1:5005"


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "controller", help="software controller target: simulated user + swing controller at 1 kHz over UDP",
        description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", default=DEFAULT_LISTEN,
                   help="HOST:PORT to receive SSOB obstacle messages on (default %(default)s, loopback)")
    p.add_argument("--to", default=DEFAULT_TO, help="HOST:PORT to send SSLG leg states to (default %(default)s)")
    p.add_argument("--preset", default="paper", help="trial preset of the session (as `stepsight simulate`)")
    p.add_argument("--steps", type=int, default=50, help="number of steps (trials) in the session (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="session seed (default %(default)s)")
    p.add_argument("--course", metavar="FILE", help="write the session's course (world boxes) for `stream --synthetic`")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="control rate (default %(default)s)")
    p.add_argument("--stale-ms", type=float, default=300.0,
                   help="link watchdog: no obstacle message for this long and the controller's estimate is treated "
                        "as missing (default %(default)s)")
    p.add_argument("--preroll-ms", type=float, default=200.0,
                   help="hold each trial's first (late-stance) pose this long first: the trials simulate only the "
                        "last 0.3 s of stance, perception's capture trigger wants 0.15 s of stance (default %(default)s)")
    p.add_argument("--wait-s", type=float, default=10.0,
                   help="before the first step, wait up to this long for perception's first message (default %(default)s)")
    p.add_argument("--offline-compare", action="store_true",
                   help="also run the same trials offline (perception on a rendered frame, no UDP) and compare")
    p.add_argument("--json", metavar="FILE", help="write the session summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no per-step lines")
    p.set_defaults(func=run)


# --------------------------------------------------------------------------------------- the link side
class TargetLink:
    """The controller's end of the UDP link: obstacle messages in, leg states out.

    Parameters
    ----------
    endpoint : perception.link.UdpEndpoint
        Bound to the listen address, with the peer (perception's listen address) set.
    stale_after_s : float
        Watchdog of the obstacle receiver (:meth:`is_stale`).
    history_s : float
        How long the toe's positions are remembered (to place estimates at their frame's capture).
    clock : callable
        The watchdog's clock, seconds (monotonic).
    """

    def __init__(self, endpoint, stale_after_s: float = 0.3, history_s: float = 3.0, clock=time.monotonic):
        from perception.link import Receiver

        self.endpoint = endpoint
        self.clock = clock
        self.receiver = Receiver("obstacle", stale_after_s=stale_after_s)
        self.seq = 0
        self.sent = 0
        self._seen_frames = deque(maxlen=256)
        self._hist_t = deque()
        self._hist_toe = deque()
        self.history_s = history_s
        self.used = 0
        self.heartbeats = 0
        self.no_data = 0

    def send_leg_state(self, state) -> None:
        from perception.link import LegMessage

        if self.endpoint.send(LegMessage.from_state(state, self.seq).pack()):
            self.sent += 1
        self.seq = (self.seq + 1) & 0xFFFFFFFF

    def remember_toe(self, t_s: float, toe_local_xz) -> None:
        """Keep the toe's position (trial frame) by controller time, to place captured estimates."""
        self._hist_t.append(t_s)
        self._hist_toe.append((float(toe_local_xz[0]), float(toe_local_xz[1])))
        while self._hist_t and self._hist_t[0] < t_s - self.history_s:
            self._hist_t.popleft()
            self._hist_toe.popleft()

    def toe_at(self, t_s: float):
        """The remembered toe position at (or just before) ``t_s``; None if it is not remembered."""
        if not self._hist_t or t_s < self._hist_t[0] - 1e-3:
            return None
        i = bisect.bisect_right(self._hist_t, t_s + 1e-6) - 1
        return self._hist_toe[max(i, 0)]

    def is_stale(self) -> bool:
        """The link's watchdog: no obstacle message accepted within ``stale_after_s`` (or none yet)."""
        return self.receiver.is_stale(self.clock())

    def poll(self, not_before_s: float = -math.inf) -> list:
        """New estimates since the last poll, as ``ObstacleEstimate`` with the toe at capture.

        Messages whose frame was captured before ``not_before_s`` (controller clock) are ignored:
        they belong to an earlier step. No-data messages are never passed on; stale-flagged ones
        (and any without the valid bit) only as invalid.
        """
        from perception.obstacle import ObstacleEstimate

        out = []
        for d in self.endpoint.drain():
            m = self.receiver.feed(d, now_s=self.clock())
            if m is None or m is not self.receiver.latest:
                continue
            if m.no_data:
                self.no_data += 1
                continue
            if m.frame_timestamp_us in self._seen_frames:
                self.heartbeats += 1
                continue
            self._seen_frames.append(m.frame_timestamp_us)
            t_frame = m.frame_timestamp_us * 1e-6
            if t_frame < not_before_s:
                continue
            toe = self.toe_at(t_frame)
            if toe is None:
                continue
            e = m.to_estimate()
            if m.stale or not (m.valid and e.valid):
                # Decided here from the flags, not left to the message's own conversion.
                e = ObstacleEstimate.invalid("stale_frame" if m.stale else e.reason, toe_xz_m=toe,
                                             timestamp_s=e.timestamp_s, mode="link")
            else:
                e = replace(e, toe_xz_m=np.array(toe, dtype=np.float64), mode="link")
            out.append(e)
            self.used += 1
        return out


class LinkController:
    """What :func:`control.trials.run_trial` drives: the swing controller fed by the link at each tick.

    While the link's watchdog fires (:meth:`TargetLink.is_stale`) the controller's estimate is
    cleared every tick: a toe-off then treats it as missing, never as fresh.
    """

    def __init__(self, inner, link: TargetLink, step_start_s: float):
        self.inner = inner
        self.link = link
        self.step_start_s = step_start_s  # session clock: frames captured before belong to earlier steps
        self.received = []
        self.watchdog_clears = 0  # times the watchdog started firing (each clears the estimate)
        self._link_stale = False

    def set_obstacle(self, estimate, received_at_s):
        self.inner.set_obstacle(estimate, received_at_s)

    def step(self, sensors):
        for est in self.link.poll(not_before_s=self.step_start_s):
            # The controller runs on trial time; frames and the link on the session clock.
            self.inner.set_obstacle(est, sensors.time_s)
            self.received.append((sensors.time_s, est))
        stale = self.link.is_stale()
        if stale:
            self.watchdog_clears += int(not self._link_stale)
            self.inner.set_obstacle(None, sensors.time_s)
        self._link_stale = stale
        return self.inner.step(sensors)

    def __getattr__(self, name):
        return getattr(self.inner, name)


# --------------------------------------------------------------------------------------- pacing
class TickClock:
    """Real-time pacing at ``rate_hz``: sleep to just before each deadline, then spin."""

    def __init__(self, rate_hz: float = 1000.0, spin_s: float = 0.0003):
        if not (isinstance(rate_hz, (int, float)) and 10 <= rate_hz <= 10000):
            raise ValueError(f"rate_hz: expected 10 to 10000 Hz, got {rate_hz!r}")
        self.period_s = 1.0 / rate_hz
        self.spin_s = spin_s
        self.t0 = time.perf_counter()
        self.n = 0
        self.late = 0
        self._last = None
        self.periods = []

    def now_s(self) -> float:
        """Controller clock: seconds since the clock started."""
        return time.perf_counter() - self.t0

    def wait_next(self) -> None:
        self.n += 1
        deadline = self.t0 + self.n * self.period_s
        left = deadline - time.perf_counter()
        if left > self.spin_s:
            time.sleep(left - self.spin_s)
        while time.perf_counter() < deadline:
            pass
        now = time.perf_counter()
        if now - deadline > self.period_s:
            self.late += 1
            # Far behind (a stall): re-anchor instead of racing through a burst of ticks.
            if now - deadline > 20 * self.period_s:
                self.t0 = now - self.n * self.period_s
        if self._last is not None and len(self.periods) < 2_000_000:
            self.periods.append(now - self._last)
        self._last = now

    def stats(self) -> dict:
        p = np.asarray(self.periods, float)
        if p.size == 0:
            return {"ticks": self.n}
        err = (p - self.period_s) * 1e6
        return {"ticks": self.n, "rate_hz": float(1.0 / p.mean()), "period_jitter_std_us": float(err.std()),
                "period_error_p99_us": float(np.percentile(np.abs(err), 99)), "late_ticks": self.late}


# --------------------------------------------------------------------------------------- the session
def _brief(e) -> dict | None:
    """An estimate's link-carried values for the per-step summary (metres, seconds)."""
    return None if e is None else {"z_m": e.z_m, "x_c": e.x_c, "valid": e.valid, "frame_timestamp_s": e.timestamp_s}


@dataclass
class TargetSummary:
    results: list = field(default_factory=list)
    origins_m: list = field(default_factory=list)
    ticks: dict = field(default_factory=dict)
    link: dict = field(default_factory=dict)
    estimates_used: int = 0
    steps_with_estimate: int = 0
    toe_off_stale: int = 0
    wall_s: float = 0.0
    end: str = ""
    offline: list = field(default_factory=list)
    per_step: list = field(default_factory=list)

    @property
    def n_success(self) -> int:
        return sum(r.success for r in self.results)

    def to_dict(self) -> dict:
        d = {"steps": len(self.results), "success": self.n_success, "ticks": self.ticks, "link": self.link,
             "estimates_used": self.estimates_used, "steps_with_estimate": self.steps_with_estimate,
             "toe_off_without_fresh_perception": self.toe_off_stale, "wall_s": self.wall_s, "end": self.end,
             "synthetic": True, "results": [dict(r.to_dict(), **extra) for r, extra in zip(self.results, self.per_step)]}
        if self.offline:
            d["offline_success"] = sum(r.success for r in self.offline)
            d["offline_results"] = [r.to_dict() for r in self.offline]
        return d

    def text(self) -> str:
        n = len(self.results)
        by_task = {}
        for r in self.results:
            ok, tot = by_task.get(r.spec.task, (0, 0))
            by_task[r.spec.task] = (ok + r.success, tot + 1)
        src = {}
        for r in self.results:
            src[r.obstacle_source] = src.get(r.obstacle_source, 0) + 1
        t = self.ticks
        lines = [f"controller: {self.end}; {n} steps in {self.wall_s:.1f} s (synthetic user, scene and camera)",
                 f"  success {self.n_success}/{n} " + " ".join(f"{k} {a}/{b}" for k, (a, b) in sorted(by_task.items())),
                 f"  estimate used at toe-off: {src}",
                 f"  estimates received {self.estimates_used}; toe-offs without fresh perception {self.toe_off_stale}"]
        if "rate_hz" in t:
            lines.append(f"  ticks {t['ticks']} at {t['rate_hz']:.1f} Hz, period jitter std {t['period_jitter_std_us']:.0f} us, "
                         f"p99 |error| {t['period_error_p99_us']:.0f} us, late ticks {t['late_ticks']}")
        lk = self.link
        if lk:
            lines.append(f"  link: received {lk['received']}, accepted {lk['accepted']}, rejected {lk['rejected_total']} "
                         f"{ {k: v for k, v in lk['rejected'].items() if v} }, gaps {lk['gaps']}, reordered {lk['reordered']}, "
                         f"duplicates {lk['duplicates']}")
        if self.offline:
            lines.append(f"  offline (same trials, perception on a rendered frame, no UDP): success "
                         f"{sum(r.success for r in self.offline)}/{len(self.offline)}")
        return "\n".join(lines)


def session_specs(preset: str, n_steps: int, seed: int) -> list:
    """The trials of a session: :func:`control.trials.make_trials` of the preset, first ``n_steps``."""
    from . import trials

    if not isinstance(n_steps, int) or not 1 <= n_steps <= 199:
        raise ValueError(f"--steps: expected 1 to 199 steps (toe x on the link is limited to +-1000 m), got {n_steps!r}")
    specs = list(trials.make_trials(preset, seed=seed))
    if not specs:
        raise ValueError(f"--preset {preset}: no trials")
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(specs))
    out = [specs[i] for i in order]
    while len(out) < n_steps:
        out += [specs[i] for i in rng.permutation(len(specs))]
    return out[:n_steps]


def course_of(specs) -> list:
    """The course (world boxes) of a session's trials, step k's toe at ``k * COURSE_SPACING_M``."""
    from perception.scene import Box
    from perception.sources import COURSE_SPACING_M, CourseStep

    steps = []
    for k, spec in enumerate(specs):
        x0 = k * COURSE_SPACING_M
        b = spec.box()
        boxes = () if b is None else (Box(b.x_min_m + x0, b.x_max_m + x0, b.y_min_m, b.y_max_m, b.z_max_m, b.z_min_m),)
        steps.append(CourseStep(k, x0, spec.task, boxes))
    return steps


class TargetSession:
    """Run a session's trials at 1 kHz in real time against the link.

    Parameters
    ----------
    link : TargetLink
    specs : list of control.trials.TrialSpec
    rate_hz : float
    out : file for per-step lines (None: quiet)
    """

    def __init__(self, link: TargetLink, specs, rate_hz: float = 1000.0, out=None, config=None, geometry=None,
                 preroll_s: float = 0.2):
        from perception.leg import LegGeometry

        from .controller import ControllerConfig

        self.link = link
        self.specs = list(specs)
        self.rate_hz = rate_hz
        self.out = out
        self.config = config or ControllerConfig(dt_s=1.0 / rate_hz)
        self.geometry = geometry or LegGeometry()
        self.summary = TargetSummary()
        self.stop_event = threading.Event()
        if not 0 <= preroll_s <= 2.0:
            raise ValueError(f"preroll_s: expected 0 to 2 s, got {preroll_s!r}")
        self.preroll_s = float(preroll_s)

    def wait_for_perception(self, timeout_s: float, clock) -> bool:
        """Send standing leg states until perception's first message arrives (or the timeout)."""
        from perception.leg import LegState

        t_end = time.perf_counter() + timeout_s
        while time.perf_counter() < t_end and not self.stop_event.is_set():
            t = clock.now_s()
            self.link.send_leg_state(LegState(t, True, 0.0, 0.0, 0.05, 0.0, 700.0, -10.0, 0.0))
            self.link.poll()
            if self.link.receiver.counters.accepted > 0:
                return True
            time.sleep(0.01)
        return self.link.receiver.counters.accepted > 0

    def run(self, wait_s: float = 10.0) -> TargetSummary:
        from perception.leg import LegState
        from perception.sources import COURSE_SPACING_M

        from .controller import SwingController
        from .kinematics import foot_points
        from .trials import run_trial

        clock = TickClock(self.rate_hz)
        s = self.summary
        t_start = time.perf_counter()
        if wait_s > 0:
            self.wait_for_perception(wait_s, clock)
        clock = TickClock(self.rate_hz)
        link = self.link
        thr = self.config.grf_threshold_n
        g = self.geometry
        s.end = "all steps done"
        try:
            for k, spec in enumerate(self.specs):
                if self.stop_event.is_set():
                    s.end = "stopped"
                    break
                x0 = k * COURSE_SPACING_M
                ctx = {"offset": None, "toe_off_checked": False}
                step_start = clock.now_s()
                ctl = LinkController(SwingController(self.config, g), link, step_start)

                def on_tick(sensors, cmd, user, ctx=ctx, x0=x0, ctl=ctl):
                    toe = foot_points(sensors.hip_angle_rad, sensors.knee_angle_rad, sensors.ankle_angle_rad,
                                      sensors.hip_x_m, sensors.hip_z_m, g)["toe"]
                    knee = min(max(sensors.knee_angle_rad, -0.2), math.radians(120))

                    def state_at(t):
                        return LegState(t, sensors.grf_n > thr, sensors.hip_angle_rad, 0.0, knee, sensors.ankle_angle_rad,
                                        sensors.grf_n, x0 + float(toe[0]), float(toe[1]))

                    if ctx["offset"] is None:
                        # The trial simulates only the end of stance: hold its first pose for the pre-roll, as
                        # the earlier part of a real stance (perception's trigger wants some stance first).
                        for _ in range(int(round(self.preroll_s * self.rate_hz))):
                            t = clock.now_s()
                            link.remember_toe(t, toe)
                            link.send_leg_state(state_at(t))
                            clock.wait_next()
                        ctx["offset"] = clock.now_s() - sensors.time_s
                    t_ctl = sensors.time_s + ctx["offset"]
                    link.remember_toe(t_ctl, toe)
                    link.send_leg_state(state_at(t_ctl))
                    if cmd.mode == "swing" and not ctx["toe_off_checked"]:
                        ctx["toe_off_checked"] = True
                        ctx["toe_off_t"] = sensors.time_s
                        if link.is_stale():
                            s.toe_off_stale += 1
                    clock.wait_next()
                    if self.stop_event.is_set():
                        raise KeyboardInterrupt  # Ctrl-C / SIGTERM: end within the step, keep the summary

                r = run_trial(spec, controller=ctl, perception="none", config=self.config, geometry=g,
                              dt_s=1.0 / self.rate_hz, on_tick=on_tick)
                s.results.append(r)
                s.origins_m.append(x0)
                s.estimates_used += len(ctl.received)
                t_off = ctx.get("toe_off_t")
                before = [(t, e) for t, e in ctl.received if t_off is None or t <= t_off]

                s.per_step.append({
                    "watchdog_clears": ctl.watchdog_clears, "estimates_before_toe_off": len(before),
                    "estimates_after_toe_off": len(ctl.received) - len(before),
                    "last_estimate_lead_ms": (t_off - before[-1][0]) * 1e3 if before and t_off is not None else None,
                    "first_estimate_s": ctl.received[0][0] if ctl.received else None, "toe_off_s": t_off,
                    "last_estimate": _brief(before[-1][1] if before else None),
                    # What the controller keeps: a later invalid estimate does not replace a valid one.
                    "last_valid_estimate": _brief(next((e for _, e in reversed(before) if e.valid), None))})
                s.steps_with_estimate += int(r.obstacle_source == "estimate")
                if self.out is not None:
                    self.out.write(f"step {k:3d} {spec.task:5s} h {spec.height_m * 100:4.1f} cm d {spec.distance_m * 100:5.1f} cm: "
                                   f"{'ok  ' if r.success else 'FAIL'} {r.cause:18s} estimate {r.obstacle_source:14s} "
                                   f"z_m {r.z_m * 100:5.1f} cm x_c {r.x_c * 100:5.1f} cm peak knee "
                                   f"{math.degrees(r.peak_knee_rad):4.1f} deg\n")
                    self.out.flush()
        except KeyboardInterrupt:
            s.end = "interrupted (Ctrl-C)"
        s.ticks = clock.stats()
        s.link = link.receiver.counters.to_dict()
        s.wall_s = time.perf_counter() - t_start
        return s


# --------------------------------------------------------------------------------------- command
def run(args) -> int:
    from perception.cli import CommandError
    from perception.link import UdpEndpoint, parse_host_port
    from perception.sources import write_course

    listen = parse_host_port(args.listen, "--listen")
    to = parse_host_port(args.to, "--to")
    if not args.stale_ms > 0:
        raise CommandError(f"--stale-ms: expected > 0, got {args.stale_ms}")
    specs = session_specs(args.preset, args.steps, args.seed)
    if args.course:
        write_course(args.course, course_of(specs))
        print(f"controller: course of {len(specs)} steps written to {args.course} (synthetic)", file=sys.stderr)
    endpoint = UdpEndpoint(listen, peer=to)
    try:
        link = TargetLink(endpoint, stale_after_s=args.stale_ms / 1e3)
        session = TargetSession(link, specs, args.rate_hz, out=None if args.quiet else sys.stdout,
                                preroll_s=args.preroll_ms / 1e3)
        # Ctrl-C and SIGTERM end the session cleanly, with its summary (a handler of our own, also
        # where the shell started us with SIGINT ignored).
        prev = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
        for sig in prev:
            signal.signal(sig, lambda *_: session.stop_event.set())
        try:
            summary = session.run(wait_s=args.wait_s)
        finally:
            for sig, h in prev.items():
                signal.signal(sig, h)
    finally:
        endpoint.close()
    if args.offline_compare:
        from .trials import run_trial

        summary.offline = [run_trial(sp, perception="camera") for sp in specs[:len(summary.results)]]
    print(summary.text())
    if args.json:
        from perception.jsonio import write_json

        write_json(args.json, summary.to_dict(), indent=2)
    return 0
