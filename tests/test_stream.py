"""`stepsight stream`: recordings with their leg-state sidecar, messages over real loopback UDP, the
no-pose and stale paths, heartbeats, and the command's argument errors. All data synthetic."""

import argparse
import io
import math
import time

import numpy as np
import pytest

pytest.importorskip("pyrealsense2")

from perception.camera import Intrinsics
from perception.commands import stream as stream_cmd
from perception.commands.stream import RecordedLegStates, StreamConfig, StreamSession, UdpLegStates
from perception.leg import LegState
from perception.link import FLAG_NO_DATA, LegMessage, ObstacleMessage, Receiver, UdpEndpoint
from perception.sources import PlaybackSource, legstates_path, read_legstates, write_synthetic_recording

INTR = Intrinsics.d435_default(212, 120)


@pytest.fixture(scope="module")
def session_rec(tmp_path_factory):
    """Two synthetic late-stance stretches at 30 fps, 212x120, with their sidecar."""
    return write_synthetic_recording(tmp_path_factory.mktemp("stream") / "s.db3", "paper", seed=3, n_steps=2,
                                     fps=30, intrinsics=INTR, gap_s=0.2)


def _collect(rx_ep, rx):
    out = []
    for d in rx_ep.drain():
        m = rx.feed(d)
        if m is not None:
            out.append(m)
    return out


def _session(source, legs, every_frame=True, trigger=None, **cfg):
    rx_ep = UdpEndpoint(("127.0.0.1", 0), rcvbuf_bytes=4 << 20)
    tx = UdpEndpoint(("127.0.0.1", 0), peer=rx_ep.address)
    conf = dict(every_frame=every_frame, status_s=0, read_timeout_s=0.5)
    conf.update(cfg)
    s = StreamSession(source, legs, tx, trigger, None, StreamConfig(**conf), out=io.StringIO())
    return s, rx_ep, tx


def test_fast_playback_estimates_every_frame_and_sends_valid_messages(session_rec):
    states = read_legstates(legstates_path(session_rec))
    assert sum(s.stance for s in states) >= 10 and sum(not s.stance for s in states) == 2
    s, rx_ep, tx = _session(PlaybackSource(session_rec, real_time=False), RecordedLegStates(states))
    summary = s.run()
    rx = Receiver("obstacle")
    msgs = _collect(rx_ep, rx)
    rx_ep.close()
    tx.close()
    assert summary.end == "end of source" and summary.source["eof"]
    n = summary.source["frames_in"]
    assert n == summary.frames == summary.estimated >= 10
    assert summary.source["dropped"] == 0                       # as fast as possible: nothing dropped
    assert len(summary.latency_ms) == n and all(v > 0 for v in summary.latency_ms)
    est_msgs = [m for m in msgs if not m.no_data]
    assert rx.counters.rejected_total == 0 and rx.counters.gaps == 0
    frame_ts = sorted({m.frame_timestamp_us for m in est_msgs})
    assert len(frame_ts) == n                                   # one message per frame (plus heartbeats)
    assert all(math.isfinite(m.z_m) and math.isfinite(m.x_c) for m in msgs)
    stance_ts = {round(st.timestamp_s * 1e6) for st in states if st.stance}
    assert set(frame_ts) <= stance_ts                           # device-clock timestamps carried through
    assert summary.valid >= n - 1
    assert "frame arrival to message sent: median" in summary.text()


def test_real_time_playback_keeps_only_the_newest_frame(session_rec):
    states = read_legstates(legstates_path(session_rec))
    src = PlaybackSource(session_rec, real_time=True, speed=4.0)   # 120 fps of device time

    class SlowTrigger:
        def update(self, state):
            return True

        def window_at(self, state):
            time.sleep(0.03)                                      # slower than the frames come
            return True

    s, rx_ep, tx = _session(src, RecordedLegStates(states), every_frame=False, trigger=SlowTrigger())
    summary = s.run()
    rx_ep.close()
    tx.close()
    src_stats = summary.source
    assert src_stats["dropped"] > 0
    assert summary.frames + src_stats["dropped"] == src_stats["frames_in"]


def test_frames_without_leg_states_are_not_used_and_no_data_is_sent(session_rec):
    s, rx_ep, tx = _session(PlaybackSource(session_rec, real_time=False), RecordedLegStates([]), heartbeat_s=0.001)
    summary = s.run()
    rx = Receiver("obstacle")
    msgs = _collect(rx_ep, rx)
    rx_ep.close()
    tx.close()
    assert summary.estimated == 0 and summary.no_leg_state == summary.frames > 0
    assert msgs and all(m.flags & FLAG_NO_DATA and not m.valid for m in msgs)


def test_old_frames_are_sent_stale_never_valid(session_rec):
    states = read_legstates(legstates_path(session_rec))
    s, rx_ep, tx = _session(PlaybackSource(session_rec, real_time=False), RecordedLegStates(states),
                            max_frame_age_s=1e-6)
    summary = s.run()
    msgs = _collect(rx_ep, Receiver("obstacle"))
    rx_ep.close()
    tx.close()
    est = [m for m in msgs if not m.no_data]
    assert summary.estimated > 0 and est
    assert all(m.stale and not m.valid for m in est)


def test_recorded_leg_state_lookup():
    states = [LegState(1.0 + 0.01 * i, True, -0.2, 0.0, 0.2, 0.1, 600.0, 0.0, 0.0) for i in range(5)]
    legs = RecordedLegStates(states, max_gap_s=0.05)

    class F:
        def __init__(self, t):
            self.timestamp_s = t

    assert legs.state_for(F(1.025)).timestamp_s == pytest.approx(1.02)
    assert legs.state_for(F(0.99)) is None                  # before the first state
    assert legs.state_for(F(1.2)) is None                   # too long after the last


def test_udp_leg_states_use_the_newest_and_time_out():
    ep = UdpEndpoint(("127.0.0.1", 0))
    tx = UdpEndpoint(("127.0.0.1", 0), peer=ep.address)
    legs = UdpLegStates(ep, timeout_s=0.05)
    assert legs.latest() is None
    for i in range(3):
        tx.send(LegMessage.from_state(LegState(2.0 + i * 0.001, True, -0.2, 0.0, 0.1 * i, 0.0, 500.0, 1.0, 0.0), i).pack())
    tx.send(b"garbage")
    deadline = time.monotonic() + 2
    while legs.receiver.counters.received < 4 and time.monotonic() < deadline:
        ep.wait(0.1)
        legs.poll()
    assert legs.latest().knee_rad == pytest.approx(0.2, abs=1e-6)
    assert legs.receiver.counters.rejected["size"] == 1
    time.sleep(0.08)
    assert legs.latest() is None                            # watchdog: older than the timeout
    ep.close()
    tx.close()


def _args(argv):
    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    stream_cmd.register(sub)
    return p.parse_args(["stream", *argv])


def test_command_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="recording not found"):
        stream_cmd.run(_args(["--bag", str(tmp_path / "none.db3"), "--status-s", "0"]))
    rec = tmp_path / "x.db3"
    rec.write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="leg-state sidecar not found"):
        stream_cmd.run(_args(["--bag", str(rec)]))
    with pytest.raises(ValueError, match="--to: expected HOST:PORT"):
        stream_cmd.run(_args(["--bag", str(rec), "--to", "nowhere"]))
    from perception.cli import CommandError
    from perception.sources import SourceError

    with pytest.raises(CommandError, match="--fps: expected 30, 60 or 90"):
        stream_cmd.run(_args(["--serial", "1", "--fps", "45"]))
    import pyrealsense2 as rs

    if len(rs.context().query_devices()) == 0:
        with pytest.raises((CommandError, SourceError), match="no RealSense device connected"):
            stream_cmd.run(_args(["--serial", "123", "--listen", "127.0.0.1:0", "--status-s", "0"]))
    with pytest.raises(SystemExit):
        _args(["--bag", "a.db3", "--serial", "1"])           # one source only


def test_command_runs_a_recording_and_writes_the_summary(session_rec, tmp_path, capsys):
    out = tmp_path / "summary.json"
    rx = UdpEndpoint(("127.0.0.1", 0), rcvbuf_bytes=4 << 20)
    host, port = rx.address
    rc = stream_cmd.run(_args(["--bag", str(session_rec), "--fast", "--every-frame", "--to", f"{host}:{port}",
                               "--status-s", "0", "--json", str(out)]))
    msgs = _collect(rx, Receiver("obstacle"))
    rx.close()
    assert rc == 0
    import json

    d = json.loads(out.read_text())
    assert d["estimated"] == d["source"]["frames_in"] > 0 and d["latency"]["n"] == d["estimated"]
    assert len([m for m in msgs if not m.no_data]) >= d["estimated"]
    assert "frame arrival to message sent" in capsys.readouterr().out


def test_the_streams_leg_state_receiver_survives_100k_malformed_datagrams():
    """The receiver `stepsight stream` listens with (UdpLegStates), fed over real loopback UDP."""
    from perception.link import malformed_datagrams

    ep = UdpEndpoint(("127.0.0.1", 0), rcvbuf_bytes=4 << 20)
    tx = UdpEndpoint(("127.0.0.1", 0), peer=ep.address)
    legs = UdpLegStates(ep, timeout_s=10.0)
    bad = malformed_datagrams("leg", 100_000, seed=11)
    sent = n_valid = 0
    seen = []
    for start in range(0, len(bad), 64):
        for d in bad[start:start + 64]:
            tx.send(d)
            sent += 1
        st = LegState(float(n_valid), True, -0.2, 0.0, 0.3, 0.1, 600.0, float(n_valid % 500), 0.0)
        tx.send(LegMessage.from_state(st, n_valid).pack())
        n_valid += 1
        sent += 1
        deadline = time.monotonic() + 5
        while legs.receiver.counters.received < sent and time.monotonic() < deadline:
            ep.wait(0.2)
            legs.poll()
        seen.append(legs.latest().timestamp_s)
    ep.close()
    tx.close()
    c = legs.receiver.counters
    assert c.received == sent and c.rejected_total == 100_000 and c.accepted == n_valid
    assert seen == [float(i) for i in range(n_valid)]        # every valid state delivered, in order


def test_make_recording_then_stream_it(tmp_path, capsys):
    rec = tmp_path / "mk.db3"
    assert stream_cmd.run(_args(["--make-recording", str(rec), "--steps", "1", "--fps", "30",
                                 "--resolution", "212x120"])) == 0
    assert "synthetic" in capsys.readouterr().out
    states = read_legstates(legstates_path(rec))
    with PlaybackSource(rec, real_time=False) as src:
        n = 0
        while src.read(2.0) is not None:
            n += 1
    assert n == sum(s.stance for s in states) - 1 > 0       # one mid-stance state before the frames


def test_default_trigger_uses_late_stance_frames_only(session_rec):
    """The late-stance window (perception.capture's trigger plus the rebound) over a recording."""
    from perception.commands.stream import LateStanceWindow

    states = read_legstates(legstates_path(session_rec))
    s, rx_ep, tx = _session(PlaybackSource(session_rec, real_time=False), RecordedLegStates(states),
                            every_frame=False, trigger=LateStanceWindow())
    summary = s.run()
    rx_ep.close()
    tx.close()
    assert summary.frames == summary.estimated + summary.not_triggered
    assert summary.estimated > 0 and summary.not_triggered > 0   # the first 0.15 s of stance is not late
    # The frames used are those at least min_stance_s after stance onset, with the thigh extended.
    onset = {}
    t_on = None
    for st in states:
        if st.stance and t_on is None:
            t_on = st.timestamp_s
        if not st.stance:
            t_on = None
        onset[st.timestamp_s] = t_on
    late = [st for st in states if st.stance and st.timestamp_s - onset[st.timestamp_s] >= 0.15
            and st.thigh_pitch_rad <= -0.05]
    assert summary.estimated == len(late)


class _CorruptingSource:
    """A real playback source whose third frame arrives truncated (a corrupt frame)."""

    def __init__(self, inner):
        self.inner, self.n = inner, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def read(self, timeout_s=None):
        from dataclasses import replace

        f = self.inner.read(timeout_s)
        if f is not None:
            self.n += 1
            if self.n == 3:
                f = replace(f, depth=f.depth[:-7])
        return f


def test_a_corrupt_frame_is_reported_and_skipped_and_the_stream_goes_on(session_rec):
    states = read_legstates(legstates_path(session_rec))
    src = _CorruptingSource(PlaybackSource(session_rec, real_time=False))
    s, rx_ep, tx = _session(src, RecordedLegStates(states))
    summary = s.run()
    rx_ep.close()
    tx.close()
    assert summary.end == "end of source"
    assert len(summary.frame_errors) == 1 and "ValueError" in summary.frame_errors[0]
    assert summary.estimated == summary.source["frames_in"] - 1 >= 9   # every other frame was estimated
    assert "frames skipped after an error: 1" in summary.text()
