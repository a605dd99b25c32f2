"""The late-stance capture trigger on synthetic gait streams."""

import math

import numpy as np
import pytest

from perception.capture import CaptureConfig, LateStanceTrigger, select_capture_frames
from perception.leg import LegState

PERIOD_S = 1.1
STANCE_FRACTION = 0.6


def gait(duration_s=3.3, rate_hz=500.0, grf_noise_n=0.0, seed=0, flag_only=False):
    """Synthetic level-walking leg states: stance 60 % of a 1.1 s cycle, thigh most extended at toe-off.

    theta_h = 0.05 - 0.25 cos(2 pi (phase - 0.6)): -0.2 rad at toe-off, flexing through swing; GRF a
    half-sine of 700 N (+30 N) in stance, 0 in swing, plus optional noise.
    """
    rng = np.random.default_rng(seed)
    out = []
    for t in np.arange(0.0, duration_s, 1.0 / rate_hz):
        ph = (t % PERIOD_S) / PERIOD_S
        stance = ph < STANCE_FRACTION
        theta_h = 0.05 - 0.25 * math.cos(2 * math.pi * (ph - STANCE_FRACTION))
        grf = 700.0 * math.sin(math.pi * ph / STANCE_FRACTION) + 30.0 if stance else 0.0
        grf = max(0.0, grf + rng.normal(0.0, grf_noise_n)) if grf_noise_n else grf
        out.append(LegState(float(t), bool(stance), float(theta_h), 0.0, 0.1, 0.0, 0.0 if flag_only else grf, 0.0, 0.0))
    return out


def onsets(duration_s=3.3):
    return [k * PERIOD_S + STANCE_FRACTION * PERIOD_S for k in range(int(duration_s / PERIOD_S) + 1)
            if k * PERIOD_S + STANCE_FRACTION * PERIOD_S < duration_s]


@pytest.mark.parametrize("fps", [30, 60, 90])
def test_picks_the_last_late_stance_frame_within_the_latency_budget(fps):
    cfg = CaptureConfig(latency_s=0.012)
    frames = np.arange(0.0, 3.3, 1.0 / fps) + 0.003
    picks = select_capture_frames(gait(), frames, cfg)
    expected_onsets = onsets()
    assert len(picks) == len(expected_onsets)
    for p, t_so in zip(picks, expected_onsets):
        assert p.reason == "ok"
        # the swing onset is found within one leg-state sample (GRF half-sine crossing T near the end)
        assert abs(p.swing_onset_s - t_so) < 0.02
        assert p.frame_time_s <= p.swing_onset_s - cfg.latency_s
        # no later frame satisfies the budget: the next frame is too late
        nxt = frames[p.frame_index + 1]
        assert nxt > p.swing_onset_s - cfg.latency_s
        assert p.age_s < cfg.latency_s + 1.0 / fps + 1e-9


def test_frames_before_late_stance_are_not_used():
    # thigh threshold far back: late stance starts only in the last ~60 ms before toe-off
    states = gait()
    cfg = CaptureConfig(late_stance_thigh_rad=-0.19, latency_s=0.0)
    picks = select_capture_frames(states, np.arange(0.0, 3.3, 1.0 / 30), cfg)
    by_time = {s.timestamp_s: s for s in states}
    for p in picks:
        if p.frame_index is None:
            continue
        s = max((s for s in states if s.timestamp_s <= p.frame_time_s), key=lambda s: s.timestamp_s)
        assert s.thigh_pitch_rad <= -0.19
    assert by_time  # the stream is not empty


def test_a_too_large_latency_leaves_no_frame_with_a_reason():
    cfg = CaptureConfig(late_stance_thigh_rad=-0.19, latency_s=0.2, max_age_s=0.5)
    picks = select_capture_frames(gait(), np.arange(0.0, 3.3, 1.0 / 30), cfg)
    assert picks and all(p.frame_index is None and p.reason == "frames_too_late" for p in picks)
    assert all(p.age_s == 0.0 and math.isfinite(p.frame_time_s) for p in picks)


def test_no_frames_at_all():
    picks = select_capture_frames(gait(), [], CaptureConfig())
    assert [p.reason for p in picks] == ["no_late_stance_frame"] * len(onsets())


def test_stale_frames_are_not_used():
    # a camera that stopped 0.5 s before the first toe-off
    picks = select_capture_frames(gait(), np.arange(0.0, 0.16, 1 / 30), CaptureConfig(late_stance_thigh_rad=0.5,
                                                                                        min_stance_s=0.0))
    assert picks[0].reason == "frames_too_old"


def test_grf_noise_near_the_threshold_does_not_make_extra_swings():
    states = gait(grf_noise_n=15.0, seed=3)
    with_h = select_capture_frames(states, np.arange(0, 3.3, 1 / 30), CaptureConfig(grf_hysteresis_n=40.0))
    assert len(with_h) == len(onsets())
    without = select_capture_frames(states, np.arange(0, 3.3, 1 / 30), CaptureConfig(grf_hysteresis_n=0.0))
    assert len(without) > len(onsets())  # the hysteresis is what prevents the chatter


def test_stance_flag_mode_matches_the_force():
    frames = np.arange(0.0, 3.3, 1 / 60)
    a = select_capture_frames(gait(), frames, CaptureConfig())
    b = select_capture_frames(gait(flag_only=True), frames, CaptureConfig(use_stance_flag=True))
    # the force falls below T - h/2 a few milliseconds before the flag changes: at most one frame earlier
    assert len(a) == len(b)
    for pa, pb in zip(a, b):
        assert 0 <= pb.swing_onset_s - pa.swing_onset_s < 0.01
        assert pb.frame_index - pa.frame_index in (0, 1)


def test_online_trigger_agrees_with_the_offline_selection():
    states = gait(rate_hz=200.0)
    frames = np.arange(0.0, 3.3, 1 / 30)
    offline = select_capture_frames(states, frames, CaptureConfig())
    trig = LateStanceTrigger(CaptureConfig())
    j = 0
    for k, s in enumerate(states):
        late = trig.update(s)
        t_next = states[k + 1].timestamp_s if k + 1 < len(states) else math.inf
        while j < len(frames) and frames[j] < t_next:
            if late and frames[j] >= s.timestamp_s:
                trig.offer(frames[j], j)
            j += 1
    assert [p.frame_index for p in trig.picks] == [p.frame_index for p in offline]
    assert trig.last_pick == offline[-1]


def test_bad_inputs():
    trig = LateStanceTrigger()
    trig.update(LegState(1.0, True, 0.0, 0.0, 0.1, 0.0, 600.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="time-ordered"):
        trig.update(LegState(0.5, True, 0.0, 0.0, 0.1, 0.0, 600.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="frame_times_s"):
        select_capture_frames(gait(0.5), [0.2, 0.1])
    with pytest.raises(ValueError, match="latency_s"):
        CaptureConfig(latency_s=0.5, max_age_s=0.3)
