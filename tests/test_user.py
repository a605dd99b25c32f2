"""Simulated user: Winter's data carried in, toe on the ground at toe-off, intent, actuator."""

import math

import numpy as np
import pytest

from control import winter2009 as w
from control.kinematics import foot_points
from control.user import KneeActuator, SimulatedUser, UserParams, sample_params
from perception.scene import Box


def test_winter_table_matches_published_events():
    frames = [r[0] for r in w.STRIDE]
    assert w.TOE_OFF_FRAME in frames and w.HEEL_CONTACT_FRAME in frames
    to = w.STRIDE[frames.index(70)]
    assert to[2] == pytest.approx(-7.5) and to[3] == pytest.approx(47.6)  # thigh and knee at toe-off
    assert max(r[3] for r in w.STRIDE) == pytest.approx(66.6)  # Winter's peak swing knee flexion


def test_toe_on_the_ground_in_late_stance():
    u = SimulatedUser(UserParams())
    while u.time_s < -0.001:
        k, a = u.stance_joint_angles(u.time_s)
        p = foot_points(u.hip_angle_rad, k, a, u.hip_x_m, u.hip_z_m)
        assert np.allclose(p["toe"], (0.0, 0.0), atol=1e-9)
        u.advance((0.0, 0.0), (0.0, 0.0))


def test_level_hip_progresses_at_belt_speed_and_rises():
    u = SimulatedUser(UserParams())
    while u.time_s < 0.0:
        u.advance((0, 0), (0, 0))
    x0, z0 = u.hip_x_m, u.hip_z_m
    while u.time_s < 0.6:
        u.advance((0.0, 0.05), (0.0, 0.2), knee_rad=0.2)
    assert 0.6 * 0.6 < u.hip_x_m - x0 < 0.6 * 0.85  # mean hip speed about the 0.7 m/s belt
    assert u.hip_z_m > z0 - 0.05


def test_grf_falls_through_toe_off_and_rises_at_contact():
    u = SimulatedUser(UserParams())
    assert u.grf_n > 500
    while u.time_s < 0.01:
        u.advance((0, 0), (0, 0))
    assert u.grf_n == 0.0
    u.contact()
    u.advance((0, 0), (0, 0))
    assert u.grf_n > 100


def test_intent_over_progresses_more_than_on():
    rng = np.random.default_rng(3)
    box = Box.on_ground(0.4, 0.3, 0.4, 0.16)
    over, on = sample_params("over", rng, box), sample_params("on", rng, box)
    assert over.progression_gain > 1.0 > on.progression_gain
    assert over.landing_target[0] > box.x_max_m
    assert box.x_min_m < on.landing_target[0] < on.landing_target[1] < box.x_max_m
    with pytest.raises(ValueError, match="needs the obstacle box"):
        sample_params("over", rng, None)


def test_user_waits_for_the_shank_before_landing():
    p = sample_params("level", np.random.default_rng(0))
    u = SimulatedUser(p)
    while u.time_s < 0.6:
        u.advance((0.5, 0.05), (0.3, 0.2), knee_rad=1.4)  # knee still flexed far behind the thigh
    assert not u.landing
    u2 = SimulatedUser(p)
    while u2.time_s < 0.6:
        u2.advance((0.5, 0.05), (0.3, 0.2), knee_rad=0.2)
    assert u2.landing


def test_params_validation():
    with pytest.raises(ValueError, match="task"):
        UserParams(task="jump")
    with pytest.raises(ValueError, match="landing_target"):
        UserParams(landing_target=(1.0, 0.5))


def test_actuator_tracks_with_finite_bandwidth_and_stops():
    a = KneeActuator(0.0, 0.0, bandwidth_hz=5.0)
    a.update(1.0, 0.0, 0.001)
    assert 0.0 < a.angle_rad < 0.01  # a step is not followed at once
    for _ in range(2000):
        a.update(1.0, 0.0, 0.001)
    assert a.angle_rad == pytest.approx(1.0, abs=1e-3)
    for _ in range(500):
        a.update(3.0, 0.0, 0.001)
    assert a.angle_rad == pytest.approx(math.radians(85.0))  # hardware stop
