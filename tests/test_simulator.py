"""Synthetic D435/D435i simulator: noise statistics, occlusion, determinism, IMU, late-stance motion."""

import math

import numpy as np
import pytest

from perception.camera import Intrinsics, pixel_rays
from perception.leg import stance_chain
from perception.scene import Box, Scene, raycast_depth
from perception.simulator import (BMI055, GRAVITY_M_S2, D435Noise, LateStanceMotion, apply_d435_noise,
                                  draw_scenario, front_face_pixels, imu_truth, occlusion_mask,
                                  simulate_imu, simulate_trial)

SMALL = Intrinsics.d435_default(424, 240)


def _looking_down(height_m=1.0):
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [-1, 0, 0], [0, 0, -1]]
    T[2, 3] = height_m
    return T


@pytest.mark.parametrize("z_m", [0.5, 1.0])
def test_depth_rms_grows_with_z_squared(z_m):
    intr = Intrinsics.d435_default()
    noise = D435Noise(dropout_rate=0.0, occlusion=False)
    counts = apply_d435_noise(np.full((480, 848), z_m), intr, noise, np.random.default_rng(0))
    err = counts[counts > 0] * intr.depth_units_m - z_m
    expected = z_m**2 * 0.08 / (intr.fx * 0.050)  # 0.94 mm at 0.5 m, 3.75 mm at 1 m
    rms = float(np.sqrt(np.mean(err**2)))
    # quantisation (1 mm steps) adds 1/12 mm^2 of variance
    assert rms == pytest.approx(math.sqrt(expected**2 + 1e-6 / 12), rel=0.1)


def test_same_seed_same_bytes_other_seed_differs():
    z = raycast_depth(Scene((Box.on_ground(0.4, 0.2, 0.5, 0.08),)), SMALL, LateStanceMotion().world_from_camera(0.2))
    a = apply_d435_noise(z, SMALL, D435Noise(), np.random.default_rng(7))
    b = apply_d435_noise(z, SMALL, D435Noise(), np.random.default_rng(7))
    c = apply_d435_noise(z, SMALL, D435Noise(), np.random.default_rng(8))
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()


def test_left_band_width_matches_baseline_times_focal_over_z():
    intr = Intrinsics.d435_default()
    counts = apply_d435_noise(np.full((480, 848), 0.5), intr, D435Noise(subpixel_px=0.0, dropout_rate=0.0),
                              np.random.default_rng(0))
    band = int((counts[240] == 0).sum())
    assert band == pytest.approx(0.050 * intr.fx / 0.5, abs=1.5)  # about 42 px
    assert (counts[240, :band] == 0).all() and (counts[240, band + 1:] > 0).all()


def test_occlusion_shadow_is_left_of_a_near_edge():
    z = np.full((1, 400), 1.0)
    z[0, 200:260] = 0.5
    m = occlusion_mask(z, 426.8)
    shadow = np.flatnonzero(m[0, 100:200]) + 100
    width = 426.8 * 0.05 * (1 / 0.5 - 1 / 1.0)  # disparity difference, 21 px
    assert shadow.size == pytest.approx(width, abs=1.5)
    assert shadow.max() == 199  # adjacent to the near surface, on its left
    assert not m[0, 260:].any()  # nothing hidden on the right of the near surface


def test_range_limits_and_no_hit_are_zero():
    intr = Intrinsics.d435_default()
    z = np.full((480, 848), 0.15)  # nearer than the 0.17 m minimum at 848x480
    z[:, 400:] = 30.0  # beyond the maximum range
    z[:10] = 0.0
    noise = D435Noise(edge_flying_prob=0.0, edge_dropout_prob=0.0)
    assert (apply_d435_noise(z, intr, noise, np.random.default_rng(1)) == 0).all()
    # the minimum range scales with the focal length: 0.15 m is seen at 424x240
    z_small = np.full((240, 424), 0.15)
    assert (apply_d435_noise(z_small, SMALL, noise, np.random.default_rng(1))[:, 100:] > 0).mean() > 0.95


def test_flying_pixels_and_dropouts_at_a_box_edge():
    scene = Scene((Box.on_ground(0.5, 0.3, 0.6, 0.16),))
    intr = Intrinsics.d435_default()
    T = LateStanceMotion().world_from_camera(0.15)
    z = raycast_depth(scene, intr, T)
    noisy = apply_d435_noise(z, intr, D435Noise(subpixel_px=0.0, dropout_rate=0.0, occlusion=False),
                             np.random.default_rng(3)) * intr.depth_units_m
    changed = (np.abs(noisy - z) > 0.005) & (z > 0)
    # only at edges, and both kinds occur: missing pixels and depths between the surfaces
    assert 50 < changed.sum() < 0.02 * z.size
    assert ((noisy == 0) & changed).any() and ((noisy > 0) & changed).any()


def test_exact_noise_is_quantisation_only():
    z = np.full((240, 424), 0.8004)
    counts = apply_d435_noise(z, SMALL, D435Noise.exact(), np.random.default_rng(0))
    assert (counts == 800).all()


def test_bad_depth_input_is_named():
    with pytest.raises(ValueError, match="depth_m: expected shape"):
        apply_d435_noise(np.zeros((10, 10)), SMALL, D435Noise(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="subpixel_px"):
        D435Noise(subpixel_px=-1.0)


def test_late_stance_toe_stays_put_and_heel_rises():
    m = LateStanceMotion()
    for t in np.linspace(0, m.duration_s, 6):
        th, tk, ta = m.angles(t)
        c = stance_chain(float(th), float(tk), float(ta), (m.toe_x_m, m.toe_z_m), m.geometry)
        assert np.allclose(c.toe, (0.0, 0.0))
    assert m.heel_xz(m.duration_s)[1] > m.heel_xz(0.0)[1] + 0.05
    s0, s1 = m.leg_state(0.0), m.leg_state(m.duration_s)
    assert s1.thigh_pitch_rad < s0.thigh_pitch_rad and s1.knee_rad > s0.knee_rad


def test_late_stance_camera_sees_about_a_metre_ahead():
    intr = Intrinsics.d435_default()
    rays = pixel_rays(intr)
    m = LateStanceMotion()
    T = m.world_from_camera(0.15)
    d = raycast_depth(Scene(), intr, T, rays=rays)
    p = (rays[d > 0] * d[d > 0, None]) @ T[:3, :3].T + T[:3, 3]
    strip = np.abs(p[:, 1]) < 0.075
    assert 0.05 < p[strip, 0].min() < 0.2 and 1.0 < p[strip, 0].max() < 1.5


def test_imu_at_rest_reads_gravity_in_the_camera_frame():
    # frozen motion: start = end
    m = LateStanceMotion(theta_h_end_rad=-0.10, theta_k_end_rad=0.05, sole_pitch_end_rad=-0.05)
    acc, gyr = imu_truth(m, [0.1])
    R = m.world_from_camera(0.1)[:3, :3]
    assert np.allclose(acc[0], R.T @ [0, 0, GRAVITY_M_S2], atol=1e-4)
    assert np.allclose(gyr[0], 0, atol=1e-6)


def test_imu_gyro_integrates_to_the_rotation_of_the_motion():
    m = LateStanceMotion()
    imu = BMI055.ideal()
    _, gyro, _, _ = simulate_imu(m, 0.0, m.duration_s, imu, np.random.default_rng(0))
    R = np.eye(3)
    for (t0, w0), (t1, w1) in zip(gyro[:-1], gyro[1:]):
        w = (w0 + w1) / 2 * (t1 - t0)
        a = np.linalg.norm(w)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / max(a, 1e-12)
        R = R @ (np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K)
    R_true = m.world_from_camera(0.0)[:3, :3].T @ m.world_from_camera(gyro[-1][0])[:3, :3]
    assert np.allclose(R, R_true, atol=2e-4)


def test_imu_rates_noise_and_constant_bias():
    m = LateStanceMotion()
    imu = BMI055()
    acc, gyr, ab, gb = simulate_imu(m, 0.0, 0.2, imu, np.random.default_rng(4))
    assert len(acc) == 51 and len(gyr) == 81  # 250 Hz and 400 Hz over 0.2 s
    ts = np.array([t for t, _ in acc])
    truth = imu_truth(m, ts)[0]
    err = np.array([v for _, v in acc]) - truth
    assert np.allclose(err.mean(axis=0), ab, atol=4 * imu.accel_noise_std_m_s2 / math.sqrt(len(acc)))
    assert np.std(err - ab) == pytest.approx(imu.accel_noise_std_m_s2, rel=0.3)


def test_scenarios_and_labels():
    rng = np.random.default_rng(11)
    tasks = {}
    for _ in range(60):
        s = draw_scenario("paper", rng)
        tasks[s.task] = tasks.get(s.task, 0) + 1
        lab = s.label(True)
        if s.task == "step_over":
            assert lab["height_m"] in (0.04, 0.08, 0.16) and 0.15 <= lab["front_distance_m"] <= 0.70
        elif s.task == "step_on":
            assert lab["height_m"] == 0.16
        else:
            assert lab["obstacle"] is False
    assert set(tasks) == {"level", "step_over", "step_on"}
    kinds = {draw_scenario("wide", rng).kind for _ in range(80)}
    assert {"box", "staircase", "level"} <= kinds
    with pytest.raises(ValueError, match="preset"):
        draw_scenario("nope", rng)


def test_in_view_front_face_and_out_of_view():
    intr = SMALL
    m = LateStanceMotion()
    T = m.world_from_camera(0.2)
    near = Box.on_ground(0.4, 0.2, 0.5, 0.08)
    far = Box.on_ground(2.5, 0.2, 0.5, 0.08)
    beside = Box.on_ground(0.4, 0.2, 0.2, 0.08, y_center_m=0.5)
    assert front_face_pixels(Scene((near,)), near, intr, T) > 20
    assert front_face_pixels(Scene((far,)), far, intr, T) == 0
    assert front_face_pixels(Scene((beside,)), beside, intr, T) == 0


def test_trial_frames_span_late_stance_and_are_reproducible():
    sc = draw_scenario("paper", np.random.default_rng(2))
    a = simulate_trial(sc, np.random.default_rng(5), n_frames=3, intrinsics=SMALL)
    b = simulate_trial(sc, np.random.default_rng(5), n_frames=3, intrinsics=SMALL)
    assert [f.depth_counts.tobytes() for f in a.frames] == [f.depth_counts.tobytes() for f in b.frames]
    ts = [f.timestamp_s for f in a.frames]
    assert np.allclose(np.diff(ts), 1 / 30)
    assert a.accel[0][0] == pytest.approx(ts[0]) and a.accel[-1][0] <= ts[-1] + 1e-9
    assert all(abs(f.leg_measured.knee_rad - f.leg_true.knee_rad) < 0.02 for f in a.frames)
    with pytest.raises(ValueError, match="n_frames"):
        simulate_trial(sc, np.random.default_rng(5), n_frames=30, intrinsics=SMALL)


def test_max_elevation_in_view_sees_the_steps_of_a_staircase():
    from perception.scene import staircase
    from perception.simulator import max_elevation_in_view

    intr = SMALL
    rays = pixel_rays(intr)
    T = LateStanceMotion().world_from_camera(0.1)
    steps = staircase(0.4, 3, 0.15, 0.28)
    z = raycast_depth(Scene(steps), intr, T, rays=rays)
    top = max_elevation_in_view(z, rays, T, 0.0, 0.0)
    # above the first step (part of the second riser is in view), never above the last step
    assert 0.16 < top <= 0.45
    assert max_elevation_in_view(raycast_depth(Scene(), intr, T, rays=rays), rays, T, 0.0, 0.0) == pytest.approx(0.0, abs=1e-9)
