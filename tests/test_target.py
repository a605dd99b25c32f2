"""`stepsight controller`: the target's link semantics, its 1 kHz clock, and the whole loop over real
loopback UDP (controller target here, `stepsight stream --synthetic` in a subprocess). All synthetic."""

import json
import math
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from control.target import TargetLink, TickClock, course_of, session_specs
from perception.leg import LegState
from perception.link import FLAG_FALLBACK, FLAG_NO_DATA, FLAG_STALE, FLAG_VALID, LegMessage, ObstacleMessage, UdpEndpoint
from perception.sources import COURSE_SPACING_M, load_course, write_course


def _pair():
    a = UdpEndpoint(("127.0.0.1", 0))
    b = UdpEndpoint(("127.0.0.1", 0), peer=a.address)
    a.peer = b.address
    return a, b


def _wait(ep, n=1, timeout=2.0):
    t = time.monotonic() + timeout
    while time.monotonic() < t:
        if ep.wait(0.05):
            return True
    return False


def _msg(seq, t_us, flags=FLAG_VALID, z=0.09, x=0.4):
    return ObstacleMessage(flags, seq, t_us, 0, z, x, z - 0.01, x).pack()


def test_link_uses_each_frame_once_with_the_toe_at_capture():
    ctl_ep, perc_ep = _pair()
    link = TargetLink(ctl_ep, stale_after_s=0.5)
    for i in range(100):
        link.remember_toe(1.0 + i * 0.001, (0.0 if i < 50 else 0.3, 0.0))
    perc_ep.send(_msg(0, 0, FLAG_NO_DATA | FLAG_FALLBACK, z=0.01, x=0.2))   # no data yet: ignored
    perc_ep.send(_msg(1, 1_020_000))                                          # frame at t = 1.02 s
    perc_ep.send(_msg(2, 1_020_000))                                          # heartbeat copy: not news
    perc_ep.send(_msg(3, 1_080_000, FLAG_STALE))                              # stale: passed on as invalid
    perc_ep.send(_msg(4, 500_000))                                            # before this step: ignored
    perc_ep.send(b"\x00" * 48)
    _wait(ctl_ep)
    time.sleep(0.05)
    got = link.poll(not_before_s=0.9)
    assert [e.valid for e in got] == [True, False]
    assert got[0].z_m == pytest.approx(0.09, abs=1e-6) and tuple(got[0].toe_xz_m) == (0.0, 0.0)
    assert got[1].reason == "stale_frame" and tuple(got[1].toe_xz_m) == pytest.approx((0.3, 0.0))
    assert link.no_data == 1 and link.heartbeats == 1
    c = link.receiver.counters
    assert c.accepted == 5 and c.rejected["magic"] == 1
    # Leg states go out as SSLG.
    link.send_leg_state(LegState(1.5, True, -0.2, 0.0, 0.2, 0.1, 600.0, 5.0, 0.0))
    _wait(perc_ep)
    m = LegMessage.unpack(perc_ep.recv())
    assert m.stance and m.toe_x_m == pytest.approx(5.0) and m.sequence == 0
    ctl_ep.close()
    perc_ep.close()


class FakeClock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


def _sensors(t, grf):
    from control.controller import SensorReading
    return SensorReading(t, -0.13, 2.0, 0.42, 0.88, 0.83, 3.0, -0.35, grf)


@pytest.mark.parametrize("silence_s,source,clears", [(0.2, "estimate", 0), (0.4, "missing", 1)])
def test_watchdog_stale_link_means_no_estimate_at_toe_off(silence_s, source, clears):
    """A valid estimate, then the link goes quiet: past --stale-ms the controller must not use it."""
    from control.controller import SwingController
    from control.target import LinkController

    clock = FakeClock()
    ctl_ep, perc_ep = _pair()
    link = TargetLink(ctl_ep, stale_after_s=0.3, clock=clock)
    link.remember_toe(1.0, (0.0, 0.0))
    ctl = LinkController(SwingController(), link, step_start_s=0.0)
    assert link.is_stale()  # nothing received yet
    ctl.step(_sensors(0.0, 600.0))
    perc_ep.send(_msg(1, 1_010_000, z=0.17))
    _wait(ctl_ep)
    ctl.step(_sensors(0.001, 600.0))
    assert len(ctl.received) == 1 and ctl.received[0][1].valid and not link.is_stale()
    assert ctl.watchdog_clears == 1  # the first tick, before any message
    clock.t += silence_s
    ctl.step(_sensors(0.1, 600.0))
    cmd = ctl.step(_sensors(0.101, 0.0))   # toe-off
    assert cmd.mode == "swing" and ctl.obstacle_source == source and ctl.watchdog_clears == 1 + clears
    assert ctl.z_m == pytest.approx(0.17 if source == "estimate" else 0.01 + ctl.toe_capture[1], abs=1e-6)
    ctl_ep.close()
    perc_ep.close()


def test_stale_flagged_frame_is_never_valid_at_toe_off():
    from control.controller import SwingController
    from control.target import LinkController

    ctl_ep, perc_ep = _pair()
    link = TargetLink(ctl_ep, stale_after_s=5.0)
    link.remember_toe(1.0, (0.0, 0.0))
    ctl = LinkController(SwingController(), link, step_start_s=0.0)
    ctl.step(_sensors(0.0, 600.0))
    perc_ep.send(_msg(1, 1_010_000, FLAG_STALE, z=0.17))
    _wait(ctl_ep)
    ctl.step(_sensors(0.001, 600.0))
    (_, e), = ctl.received
    assert not e.valid and e.reason == "stale_frame" and e.mode == "link"
    ctl.step(_sensors(0.1, 0.0))
    assert ctl.obstacle_source == "invalid:stale_frame" and ctl.z_m == pytest.approx(ctl.toe_capture[1] + 0.01)
    ctl_ep.close()
    perc_ep.close()


def test_toe_lookup_outside_the_history():
    ep = UdpEndpoint(("127.0.0.1", 0))
    link = TargetLink(ep, history_s=1.0)
    assert link.toe_at(1.0) is None
    for i in range(3000):
        link.remember_toe(i * 0.001, (i * 0.001, 0.0))
    assert link.toe_at(0.5) is None                      # forgotten (older than the history)
    assert link.toe_at(2.5)[0] == pytest.approx(2.5)
    ep.close()


def test_tick_clock_paces_and_reports():
    clock = TickClock(1000.0)
    t0 = time.perf_counter()
    for _ in range(200):
        clock.wait_next()
    elapsed = time.perf_counter() - t0
    st = clock.stats()
    assert st["ticks"] == 200 and elapsed >= 0.199
    assert {"rate_hz", "period_jitter_std_us", "period_error_p99_us", "late_ticks"} <= set(st)
    with pytest.raises(ValueError, match="rate_hz: expected 10 to 10000 Hz"):
        TickClock(5)


def test_session_specs_and_course_agree(tmp_path):
    specs = session_specs("paper", 12, 3)
    assert len(specs) == 12 and specs == session_specs("paper", 12, 3)
    course = course_of(specs)
    p = write_course(tmp_path / "c.json", course)
    back = load_course(p)
    for k, (spec, step) in enumerate(zip(specs, back)):
        assert step.origin_x_m == k * COURSE_SPACING_M and step.task == spec.task
        if spec.task == "level":
            assert step.boxes == ()
        else:
            b = step.boxes[0]
            assert b.x_min_m - step.origin_x_m == pytest.approx(spec.distance_m) and b.z_max_m == spec.height_m
    with pytest.raises(ValueError, match="--steps: expected 1 to 199"):
        session_specs("paper", 500, 0)


def _free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_whole_loop_over_loopback(tmp_path):
    """Target (here, 1 kHz) and `stepsight stream --synthetic` (subprocess) on loopback, a short session.

    Small exact frames (256x144, a D435 mode, no sensor noise) keep the test about the loop, and
    quick enough that frames are ready within late stance on a busy machine."""
    from control.target import TargetSession

    specs = [s for s in session_specs("paper", 40, 5) if s.task == "over"][:2] + \
            [s for s in session_specs("paper", 40, 5) if s.task == "level"][:1]
    course = tmp_path / "course.json"
    write_course(course, course_of(specs))
    p_stream, p_ctl = _free_port(), _free_port()
    summary_json = tmp_path / "stream.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "perception", "stream", "--synthetic", str(course), "--listen", f"127.0.0.1:{p_stream}",
         "--to", f"127.0.0.1:{p_ctl}", "--resolution", "256x144", "--noise", "exact", "--status-s", "0",
         "--json", str(summary_json),
         "--duration-s", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ep = UdpEndpoint(("127.0.0.1", p_ctl), peer=("127.0.0.1", p_stream))
    try:
        session = TargetSession(TargetLink(ep, stale_after_s=0.3), specs)
        summary = session.run(wait_s=30.0)
    finally:
        ep.close()
        proc.terminate()
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert len(summary.results) == 3 and summary.end == "all steps done"
    assert summary.link["accepted"] > 0 and summary.link["rejected_total"] == 0
    assert summary.ticks["ticks"] > 600
    used = [(spec, r, st) for spec, r, st in zip(specs, summary.results, summary.per_step)
            if r.obstacle_source == "estimate"]
    assert used, (summary.text(), out)
    for spec, r, st in used:
        # The controller planned with exactly what came over the link (f32) from the last valid frame
        # before toe-off (a later invalid one does not replace it).
        last = st["last_valid_estimate"]
        assert last["valid"] and r.z_m == last["z_m"] and r.x_c == last["x_c"]
        if spec.task == "over":
            # ... which is the obstacle the synthetic camera saw (a frame or sign error would be far off).
            assert r.z_m == pytest.approx(spec.height_m + 0.01, abs=0.03)
            assert r.x_c == pytest.approx(spec.distance_m, abs=0.15)
        assert math.isfinite(r.z_m) and math.isfinite(r.x_c)
    s = json.loads(summary_json.read_text())
    assert s["estimated"] > 0 and s["latency"]["n"] == s["estimated"]
    assert s["legs"]["accepted"] > 500 and s["legs"]["rejected_total"] == 0


def test_the_targets_obstacle_receiver_survives_100k_malformed_datagrams():
    """The receiver `stepsight controller` listens with (TargetLink), fed over real loopback UDP."""
    from perception.link import malformed_datagrams

    ep = UdpEndpoint(("127.0.0.1", 0), rcvbuf_bytes=4 << 20)
    tx = UdpEndpoint(("127.0.0.1", 0), peer=ep.address)
    link = TargetLink(ep)
    link.remember_toe(0.0, (0.0, 0.0))
    bad = malformed_datagrams("obstacle", 100_000, seed=12)
    sent = n_valid = 0
    used = []
    for start in range(0, len(bad), 64):
        for d in bad[start:start + 64]:
            tx.send(d)
            sent += 1
        tx.send(_msg(n_valid, 1000 * (n_valid + 1)))
        n_valid += 1
        sent += 1
        deadline = time.monotonic() + 5
        while link.receiver.counters.received < sent and time.monotonic() < deadline:
            ep.wait(0.2)
            used += link.poll()
    ep.close()
    tx.close()
    c = link.receiver.counters
    assert c.received == sent and c.rejected_total == 100_000 and c.accepted == n_valid
    assert len(used) == n_valid and all(e.valid and math.isfinite(e.z_m) for e in used)
