"""Swing controller: safety (never NaN, limits, saturation), fallbacks, state machine, phases."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from control.controller import (KNEE_MAX_RAD, STANCE, SWING, ControllerConfig, SensorReading, StateMachine,
                                SwingController)
from perception.obstacle import ObstacleEstimate


def reading(t, th=-0.13, thd=2.0, xh=0.42, zh=0.88, tk=0.83, tkd=3.0, ta=-0.35, grf=0.0):
    return SensorReading(t, th, thd, xh, zh, tk, tkd, ta, grf)


def estimate(z_m=0.09, x_c=0.4, valid=True, toe=(0.0, 0.0)):
    if not valid:
        return ObstacleEstimate.invalid("all_zero_depth", toe_xz_m=toe)
    return ObstacleEstimate(z_m=z_m, x_c=x_c, z_m_raw=z_m - 0.01, x_c_raw=x_c, fallback=False, valid=True,
                            reason="ok", toe_xz_m=np.asarray(toe, float))


def start_swing(c, t_est=0.05, est="default"):
    c.step(reading(0.0, grf=600.0))
    if est == "default":
        est = estimate()
    if est is not None:
        c.set_obstacle(est, t_est)
    return c.step(reading(0.1, grf=0.0))


def test_estimate_used_when_fresh():
    c = SwingController()
    cmd = start_swing(c)
    assert cmd.mode == SWING and c.obstacle_source == "estimate"
    assert c.z_m == pytest.approx(0.09) and c.x_obs == pytest.approx(0.4)


@pytest.mark.parametrize("case,source", [("missing", "missing"), ("invalid", "invalid:all_zero_depth"),
                                         ("stale", "stale"), ("previous", "previous_stance"),
                                         ("range", "out_of_range")])
def test_fallback_is_level_walking_lift_off(case, source):
    c = SwingController(ControllerConfig(obstacle_max_age_s=0.5))
    if case == "previous":
        # An estimate from before the current stance began (it was for the previous step).
        c.set_obstacle(estimate(), -1.0)
        c.step(reading(-0.9, grf=0.0))
        c.step(reading(-0.5, grf=600.0))  # heel strike: the current stance starts
        cmd = c.step(reading(0.1, grf=0.0))
    else:
        est = {"missing": None, "invalid": estimate(valid=False), "stale": estimate(),
               "range": estimate(z_m=3.0)}[case]
        t_est = -0.9 if case == "stale" else 0.05
        c.step(reading(-1.0, grf=600.0))
        if est is not None:
            c.set_obstacle(est, t_est)
        cmd = c.step(reading(0.1, grf=0.0))
    assert cmd.mode == SWING
    assert c.obstacle_source == source
    # z_m = z_t + delta, x_c = 20 cm from the toe where it leaves the ground.
    assert c.x_c == pytest.approx(0.20)
    assert c.z_m == pytest.approx(c.toe_capture[1] + 0.01)
    assert c.x_obs == pytest.approx(c.toe_capture[0] + 0.20)


def test_later_invalid_estimate_in_the_same_stance_keeps_the_valid_one():
    # The last frames before toe-off lose the obstacle as the camera tilts: they must not erase it.
    c = SwingController()
    c.step(reading(0.0, grf=600.0))
    c.set_obstacle(estimate(z_m=0.17, x_c=0.4), 0.05)
    c.set_obstacle(estimate(valid=False), 0.08)
    c.set_obstacle(corrupt_toe(estimate(z_m=0.05), np.array([np.nan, 0.0])), 0.09)  # out of range: also ignored
    c.step(reading(0.1, grf=0.0))
    assert c.obstacle_source == "estimate" and c.z_m == pytest.approx(0.17) and c.ignored_estimates == 2


def test_newer_valid_estimate_replaces_and_none_clears():
    c = SwingController()
    c.step(reading(0.0, grf=600.0))
    c.set_obstacle(estimate(z_m=0.17, x_c=0.4), 0.05)
    c.set_obstacle(estimate(z_m=0.05, x_c=0.3), 0.08)
    c.step(reading(0.1, grf=0.0))
    assert c.obstacle_source == "estimate" and c.z_m == pytest.approx(0.05) and c.ignored_estimates == 0
    c2 = SwingController()
    c2.step(reading(0.0, grf=600.0))
    c2.set_obstacle(estimate(), 0.05)
    c2.set_obstacle(None, 0.08)
    c2.step(reading(0.1, grf=0.0))
    assert c2.obstacle_source == "missing"


def test_invalid_estimate_replaces_one_from_another_stance_or_during_swing():
    c = SwingController()
    c.step(reading(0.0, grf=600.0))
    c.step(reading(0.1, grf=0.0))                      # toe-off
    c.set_obstacle(estimate(z_m=0.17), 0.2)            # during the swing: kept for the next step
    c.set_obstacle(estimate(valid=False), 0.3)         # also during the swing: replaces it
    c.step(reading(0.5, grf=600.0))                    # heel strike
    c.step(reading(0.9, grf=0.0))
    assert c.obstacle_source == "invalid:all_zero_depth" and c.ignored_estimates == 0
    c.step(reading(1.4, grf=600.0))                    # next stance
    c.set_obstacle(estimate(z_m=0.17), 1.3)            # received before this stance began
    c.set_obstacle(estimate(valid=False), 1.5)         # this stance's estimate replaces it
    c.step(reading(1.6, grf=0.0))
    assert c.obstacle_source == "invalid:all_zero_depth" and c.ignored_estimates == 0


def test_non_finite_sensor_holds_last_command():
    c = SwingController()
    cmd = start_swing(c)
    bad = c.step(reading(0.101, th=float("nan")))
    assert bad.fault and bad.knee_position_rad == cmd.knee_position_rad and bad.knee_velocity_rad_s == 0.0
    assert c.fault_count == 1
    ok = c.step(reading(0.102))
    assert not ok.fault and ok.mode == SWING


finite = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-1.2, 1.2), st.floats(-8, 8), st.floats(-1, 2), st.floats(0.5, 1.1),
                          st.floats(-0.1, 2.0), st.floats(-20, 20), st.floats(-0.6, 0.6),
                          st.sampled_from([0.0, 10.0, 600.0]),
                          st.one_of(st.just(None), st.floats(-0.5, 1.6))), min_size=5, max_size=80),
       st.floats(0.0, 0.5), st.floats(-0.5, 2.0))
def test_commands_always_finite_and_within_limits(rows, zm, xc):
    cfg = ControllerConfig()
    c = SwingController(cfg)
    c.set_obstacle(estimate(z_m=zm, x_c=xc), 0.0)
    t = 0.0
    prev = None
    for th, thd, xh, zh, tk, tkd, ta, grf, nan in rows:
        t += 0.001
        s = SensorReading(t, th, thd, xh, zh, tk, tkd, ta, grf if nan is None else float("inf"))
        cmd = c.step(s)
        for v in (cmd.knee_position_rad, cmd.knee_velocity_rad_s, cmd.ankle_position_rad, cmd.time_s):
            assert math.isfinite(v)
        assert 0.0 <= cmd.knee_position_rad <= KNEE_MAX_RAD
        assert abs(cmd.knee_velocity_rad_s) <= cfg.knee_velocity_max_rad_s
        if cmd.mode == SWING and prev is not None and prev.mode == SWING and not cmd.fault and not prev.fault:
            # The position command is the integrated (saturated) velocity command.
            assert abs(cmd.knee_position_rad - prev.knee_position_rad) <= cfg.knee_velocity_max_rad_s * cfg.dt_s + 1e-12
        prev = cmd


def corrupt_toe(est, toe):
    """The estimate with ``toe_xz_m`` replaced after construction (whatever the constructor checks)."""
    object.__setattr__(est, "toe_xz_m", toe)
    return est


BAD_TOES = [np.array([np.nan, 0.0]), np.array([0.0, np.inf]), np.array([-np.inf, np.nan]), np.zeros(3),
            np.zeros((1, 2)), np.array(0.0), np.array(["a", "b"]), (0.1, float("nan")), None]


@pytest.mark.parametrize("toe", BAD_TOES, ids=[repr(t) for t in BAD_TOES])
def test_non_finite_or_misshapen_toe_is_out_of_range(toe):
    cfg = ControllerConfig()
    c = SwingController(cfg)
    cmd = start_swing(c, est=corrupt_toe(estimate(z_m=0.17, x_c=0.4), toe))
    assert c.obstacle_source == "out_of_range"
    # The level-walking lift-off from the toe at toe-off: every planned quantity is finite.
    assert c.x_c == pytest.approx(0.20) and c.z_m == pytest.approx(c.toe_capture[1] + 0.01)
    assert all(math.isfinite(v) for v in (c.z_m, c.x_c, c.x_obs, *c.toe_capture))
    cmds = [cmd] + [c.step(reading(0.1 + 0.001 * i, th=-0.13 + 0.002 * i, tk=0.83 + 0.001 * i)) for i in range(1, 300)]
    for k in cmds:
        assert math.isfinite(k.knee_position_rad) and math.isfinite(k.knee_velocity_rad_s)
        assert 0.0 <= k.knee_position_rad <= KNEE_MAX_RAD and not k.fault


def test_a_valid_toe_given_as_a_tuple_is_used():
    c = SwingController()
    start_swing(c, est=corrupt_toe(estimate(z_m=0.09, x_c=0.3), (0.05, 0.0)))
    assert c.obstacle_source == "estimate" and c.x_obs == pytest.approx(0.35)


def test_non_finite_command_takes_the_fault_path():
    # Last line of defence: a plan that went non-finite (what a NaN toe used to make of x_obs)
    # must not reach the knee; the command holds the last finite one.
    c = SwingController()
    start_swing(c)
    good = c.step(reading(0.101))
    assert not good.fault
    c.x_obs = float("nan")
    for i in range(2, 50):
        bad = c.step(reading(0.1 + 0.001 * i))
        assert bad.fault and bad.mode == SWING and bad.knee_velocity_rad_s == 0.0
        assert bad.knee_position_rad == good.knee_position_rad and math.isfinite(bad.ankle_position_rad)
    assert c.fault_count == 48


any_float = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=150, deadline=None)
@given(st.tuples(any_float, any_float),
       st.lists(st.tuples(st.floats(-1.2, 1.2), st.floats(-8, 8), st.floats(-1, 2), st.floats(0.5, 1.1),
                          st.floats(-0.1, 2.0), st.floats(-20, 20), st.floats(-0.6, 0.6),
                          st.sampled_from([0.0, 10.0, 600.0])), min_size=5, max_size=60),
       st.floats(0.0, 0.5), st.floats(-0.5, 2.0))
def test_commands_finite_and_within_limits_whatever_the_toe(toe, rows, zm, xc):
    cfg = ControllerConfig()
    c = SwingController(cfg)
    c.step(reading(0.0, grf=600.0))
    c.set_obstacle(corrupt_toe(estimate(z_m=zm, x_c=xc), np.array(toe, float)), 0.0)
    t = 0.0
    swung = False
    for th, thd, xh, zh, tk, tkd, ta, grf in rows:
        t += 0.001
        cmd = c.step(SensorReading(t, th, thd, xh, zh, tk, tkd, ta, grf))
        for v in (cmd.knee_position_rad, cmd.knee_velocity_rad_s, cmd.ankle_position_rad, cmd.time_s):
            assert math.isfinite(v)
        assert 0.0 <= cmd.knee_position_rad <= KNEE_MAX_RAD
        assert abs(cmd.knee_velocity_rad_s) <= cfg.knee_velocity_max_rad_s
        if cmd.mode == SWING and not swung:
            swung = True
            assert c.obstacle_source == ("estimate" if all(map(math.isfinite, toe)) else "out_of_range")
        assert all(math.isfinite(v) for v in (c.z_m, c.x_c, c.x_obs))


def test_phase_one_flexes_with_the_hip_and_blends_from_measured_velocity():
    c = SwingController()
    cmd = start_swing(c, est=estimate(z_m=0.17, x_c=0.4))
    # First tick of phase one: gamma_1 = 1, the command is the measured knee velocity (+ g2 * acc * dt).
    assert c.phase == 1
    assert cmd.knee_velocity_rad_s == pytest.approx(3.0, abs=0.2)
    later = None
    for i in range(1, 40):
        later = c.step(reading(0.1 + 0.001 * i, th=-0.13 + 0.002 * i, tk=0.83 + 0.001 * i))
    assert later.knee_velocity_rad_s > 1.0 and c.phase == 1  # still flexing towards the 17 cm boundary
    for i in range(40, 400):
        later = c.step(reading(0.1 + 0.001 * i, th=-0.13 + 0.002 * i, tk=later.knee_position_rad))
    # A 17 cm obstacle 40 cm ahead needs more than the knee has: flexion stops at the 85 deg limit.
    assert later.knee_position_rad == pytest.approx(KNEE_MAX_RAD) and later.knee_velocity_rad_s == 0.0


def test_phase_three_converges_to_theta_0_lean_then_mirrors_hip():
    cfg = ControllerConfig()
    c = SwingController(cfg)
    start_swing(c, est=estimate(z_m=0.01, x_c=0.2))
    th, tk = 0.5, 0.6
    t = 0.1
    cmd = None
    for i in range(1500):
        t += 0.001
        th = min(th + 0.001, 0.6)
        cmd = c.step(reading(t, th=th, thd=1.0 if th < 0.6 else 0.0, xh=0.6 + 0.001 * i, zh=0.93, tk=tk,
                             tkd=0.0, ta=0.0))
        tk = cmd.knee_position_rad  # an ideal knee
    assert c.phase == 4
    assert tk == pytest.approx(th - cfg.theta_0_rad, abs=math.radians(1.5))
    assert 3 in c.phase_times_s and "saturated" in c.phase_times_s


def test_state_machine_transitions_and_never_swallows():
    events = []
    sm = StateMachine(50.0, on_swing=lambda t: events.append(("swing", t)), on_stance=lambda t: events.append(("stance", t)))
    assert sm.update(600.0, 0.0) == STANCE
    assert sm.update(40.0, 0.1) == SWING
    assert sm.update(45.0, 0.2) == SWING
    assert sm.update(60.0, 0.3) == SWING   # within the 20 N band above T: still swing
    assert sm.update(75.0, 0.4) == STANCE
    assert events == [("swing", 0.1), ("stance", 0.4)]
    sm0 = StateMachine(50.0, hysteresis_n=0.0)
    assert [sm0.update(f, 0.0) for f in (600.0, 40.0, 55.0)] == [STANCE, SWING, STANCE]
    with pytest.raises(ValueError, match="hysteresis_n: expected a finite force >= 0 N"):
        StateMachine(50.0, hysteresis_n=-1.0)

    def boom(t):
        raise RuntimeError("transition failed")
    sm2 = StateMachine(50.0, on_swing=boom)
    with pytest.raises(RuntimeError, match="transition failed"):
        sm2.update(0.0, 0.0)
    assert sm2.state == STANCE


def bounce_at_toe_off(c, grfs):
    """Stance, the estimate, then the load-cell ticks ``grfs`` from t = 0.1 s (1 ms apart)."""
    c.step(reading(0.0, grf=600.0))
    c.set_obstacle(estimate(z_m=0.17, x_c=0.4), 0.05)
    return [c.step(reading(0.1 + 0.001 * i, grf=f)) for i, f in enumerate(grfs)]


def test_grf_bounce_at_toe_off_keeps_the_swing_and_its_estimate():
    c = SwingController()
    cmds = bounce_at_toe_off(c, (40.0, 55.0, 40.0, 65.0, 30.0))
    assert [k.mode for k in cmds] == [SWING] * 5
    assert c.obstacle_source == "estimate" and c.z_m == pytest.approx(0.17)
    assert c.state_machine.last_transition_s == pytest.approx(0.1)  # toe-off at the first force below T
    assert "contact" not in c.phase_times_s


def test_grf_bounce_without_hysteresis_loses_the_estimate():
    # What the band prevents: with none, the bounce is a "heel strike" and the re-plan drops the estimate.
    c = SwingController(ControllerConfig(grf_hysteresis_n=0.0))
    cmds = bounce_at_toe_off(c, (40.0, 55.0, 40.0))
    assert [k.mode for k in cmds] == [SWING, STANCE, SWING]
    assert c.obstacle_source == "previous_stance" and c.z_m == pytest.approx(c.toe_capture[1] + 0.01)


def test_heel_strike_enters_stance():
    c = SwingController()
    cmds = bounce_at_toe_off(c, [0.0] * 300 + [60.0, 71.0, 300.0, 600.0])
    assert cmds[0].mode == SWING and cmds[299].mode == SWING and cmds[300].mode == SWING
    assert cmds[301].mode == STANCE and cmds[301].phase == 0  # above T + 20 N: contact
    assert c.phase_times_s["contact"] == pytest.approx(0.301)
    # The next step's toe-off: the estimate was for the previous stance.
    assert c.step(reading(0.5, grf=10.0)).mode == SWING and c.obstacle_source == "previous_stance"


def test_controller_transition_errors_propagate():
    c = SwingController()
    c.step(reading(0.0, grf=600.0))
    c._plan_from_estimate = lambda *a: (_ for _ in ()).throw(RuntimeError("plan failed"))
    with pytest.raises(RuntimeError, match="plan failed"):
        c.step(reading(0.1, grf=0.0))


@pytest.mark.parametrize("kw,msg", [({"dt_s": 0.0}, "dt_s"), ({"knee_max_rad": 2.0}, "knee_max_rad"),
                                    ({"k_max": float("nan")}, "k_max"), ({"grf_threshold_n": -1.0}, "grf_threshold_n"),
                                    ({"grf_hysteresis_n": -5.0}, "grf_hysteresis_n: expected 0 <= h"),
                                    ({"grf_hysteresis_n": 100.0}, "grf_hysteresis_n: expected 0 <= h < 2")])
def test_config_validation(kw, msg):
    with pytest.raises(ValueError, match=msg):
        ControllerConfig(**kw)


def test_set_obstacle_validation():
    c = SwingController()
    with pytest.raises(ValueError, match="estimate: expected an ObstacleEstimate"):
        c.set_obstacle({"z_m": 0.1}, 0.0)
    with pytest.raises(ValueError, match="received_at_s"):
        c.set_obstacle(None, float("nan"))


def test_ankle_returns_to_perpendicular_by_minimum_jerk():
    cfg = ControllerConfig()
    c = SwingController(cfg)
    start_swing(c)
    a = []
    for i in range(1, 400):
        a.append(c.step(reading(0.1 + 0.001 * i)).ankle_position_rad)
    a = np.array(a)
    assert a[0] == pytest.approx(-0.35, abs=0.01)
    assert np.all(np.diff(a) >= -1e-12)  # monotonic towards 0 (from plantarflexion)
    assert a[int(cfg.ankle_return_s * 1000)] == pytest.approx(0.0, abs=1e-9) and a[-1] == 0.0
    # Minimum jerk: half-way at half the time, zero velocity at both ends.
    i_half = int(cfg.ankle_return_s * 500) - 1
    assert a[i_half] == pytest.approx(-0.175, abs=0.01)
    assert abs(a[1] - a[0]) < 1e-4
