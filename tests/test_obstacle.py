"""Obstacle extraction: the paper's rule, its fallback, the refined options, the result type."""

import math

import numpy as np
import pytest

from perception.obstacle import (DELTA_M, FALLBACK_X_C_M, ExtractionConfig, ObstacleEstimate, Rise,
                                 elevation_profile, extract_obstacle)

REFINED = ExtractionConfig(mode="refined")


def box_points(front=0.4, height=0.08, back=0.7, x0=0.05, x1=1.0, step=0.002):
    """Raw sagittal points of ground, a box's front face and top, and ground behind (exact)."""
    g1 = np.stack([np.arange(x0, front, step), np.zeros(len(np.arange(x0, front, step)))], 1)
    face = np.stack([np.full(40, front), np.linspace(0, height, 40)], 1)
    top = np.stack([np.arange(front, back, step), np.full(len(np.arange(front, back, step)), height)], 1)
    g2 = np.stack([np.arange(back + 0.1, x1, step), np.zeros(len(np.arange(back + 0.1, x1, step)))], 1)
    return np.vstack([g1, face, top, g2])


def smeared_keypoints():
    # K-means-like centroids: one straddles the front face (the smear the notes describe)
    return np.array([[0.10, 0.0], [0.25, 0.0], [0.375, 0.02], [0.45, 0.078], [0.6, 0.08], [0.85, 0.0]])


def test_paper_rule():
    e = extract_obstacle(smeared_keypoints(), (0.0, 0.0))
    assert e.valid and e.reason == "ok" and not e.fallback
    assert e.z_m_raw == 0.08 and e.z_m == pytest.approx(0.08 + DELTA_M)
    # the largest increase is between the 3rd and 4th key point; x_c where the polyline crosses its middle
    z_mid = (0.02 + 0.078) / 2
    x_mid = 0.375 + (z_mid - 0.02) / (0.078 - 0.02) * (0.45 - 0.375)
    assert e.x_c == pytest.approx(x_mid)
    np.testing.assert_array_equal(e.elevation, e.keypoints)


def test_x_c_is_measured_from_the_toe():
    a = extract_obstacle(smeared_keypoints(), (0.0, 0.0))
    b = extract_obstacle(smeared_keypoints() + [0.3, 0.0], (0.3, 0.0))
    assert b.x_c == pytest.approx(a.x_c)


def test_toe_above_the_maximum_takes_the_fallback():
    e = extract_obstacle(smeared_keypoints(), (0.0, 0.1))
    assert e.fallback and e.x_c == FALLBACK_X_C_M
    assert e.z_m == pytest.approx(0.1 + DELTA_M)  # max(z_m', z_t) + delta
    assert e.x_c_raw != FALLBACK_X_C_M  # the raw distance is still reported


def test_level_noise_and_the_minimum_height_option():
    rng = np.random.default_rng(5)
    kp = np.stack([np.linspace(0.1, 1.0, 12), rng.normal(0, 0.002, 12)], 1)
    paper = extract_obstacle(kp, (0.0, 0.0))
    assert not paper.fallback  # noise above z_t: the paper's rule picks a random x_c
    thr = extract_obstacle(kp, (0.0, 0.0), config=ExtractionConfig(min_obstacle_height_m=0.02))
    assert thr.fallback and thr.x_c == FALLBACK_X_C_M


def test_refined_mode_measures_the_face_and_top_on_raw_points():
    pts = box_points()
    e = extract_obstacle(smeared_keypoints(), (0.0, 0.0), pts, REFINED)
    assert e.x_c == pytest.approx(0.4, abs=1e-9)
    assert e.z_m_raw == pytest.approx(0.08)
    assert [(round(r.height_m, 3), round(r.distance_m, 3)) for r in e.rises] == [(0.08, 0.4)]
    # the refined elevation map is the step profile: (x, height) at each plateau's ends
    assert e.elevation.shape[1] == 2 and 0.08 in e.elevation[:, 1]


def test_profile_plateaus_and_drops():
    plateaus, trans = elevation_profile(smeared_keypoints(), box_points(), REFINED)
    assert [s for _, s in trans] == [1, -1]
    # a rise's front is exact (the face points share one x); a drop's far edge is a quantile of the top's x
    assert trans[0][0] == pytest.approx(0.4) and trans[1][0] == pytest.approx(0.7, abs=0.005)
    assert [round(h, 3) for _, _, h in plateaus] == [0.0, 0.08, 0.0]


def test_rise_min_keeps_small_steps_inside_a_plateau():
    kp = np.array([[0.1, 0.0], [0.3, 0.0], [0.5, 0.012], [0.7, 0.012]])
    assert extract_obstacle(kp, (0.0, 0.0)).rises == ()
    assert len(extract_obstacle(kp, (0.0, 0.0), config=ExtractionConfig(rise_min_m=0.01)).rises) == 1


def test_invalid_result_is_safe():
    e = ObstacleEstimate.invalid("all_zero_depth", toe_xz_m=(0.1, 0.02), timestamp_s=3.0)
    assert not e.valid and e.fallback and e.x_c == FALLBACK_X_C_M
    assert e.z_m == pytest.approx(0.02 + DELTA_M) and e.timestamp_s == 3.0
    e = ObstacleEstimate.invalid("nan_toe", toe_xz_m=(np.nan, 0.02), timestamp_s=np.nan)
    assert all(math.isfinite(v) for v in (e.z_m, e.x_c, e.z_m_raw, e.x_c_raw, e.timestamp_s, *e.toe_xz_m))
    d = e.to_dict()
    assert d["valid"] is False and d["reason"] == "nan_toe"


def test_result_type_rejects_nan_and_inconsistent_validity():
    with pytest.raises(ValueError, match="z_m: must be finite"):
        ObstacleEstimate(np.nan, 0.2, 0.0, 0.2, True, True, "ok")
    with pytest.raises(ValueError, match="reason 'ok'"):
        ObstacleEstimate(0.01, 0.2, 0.0, 0.2, True, True, "weird")
    with pytest.raises(ValueError, match="needs a reason"):
        ObstacleEstimate(0.01, 0.2, 0.0, 0.2, True, False, "ok")
    e = extract_obstacle(smeared_keypoints(), (0.0, 0.0))
    with pytest.raises(AttributeError):
        e.z_m = 0.5  # frozen


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"keypoints: expected shape \(K, 2\)"):
        extract_obstacle(np.zeros((0, 2)), (0.0, 0.0))
    with pytest.raises(ValueError, match="mode"):
        ExtractionConfig(mode="magic")
    with pytest.raises(ValueError, match="delta_m"):
        ExtractionConfig(delta_m=-0.01)
    assert Rise(0.1, 0.4, 0.3).tread_m == 0.3


def test_estimate_rejects_a_non_finite_or_misshapen_toe():
    for toe in ([np.nan, 0.0], [0.0, np.inf], [0.0, 0.0, 0.0]):
        with pytest.raises(ValueError, match="toe_xz_m: expected 2 finite numbers"):
            ObstacleEstimate(z_m=0.09, x_c=0.4, z_m_raw=0.08, x_c_raw=0.4, fallback=False, valid=True,
                             reason="ok", toe_xz_m=np.array(toe))
    e = ObstacleEstimate.invalid("nan_toe", toe_xz_m=[np.nan, 0.1])
    assert not e.valid and np.all(np.isfinite(e.toe_xz_m)) and np.isfinite(e.z_m)


@pytest.mark.parametrize("mode", ["paper", "refined"])
def test_a_box_whose_front_left_the_view_is_put_at_the_nearest_point_seen(mode):
    """Late in stance the frame's near edge sweeps past a close box's front face: the profile starts
    on the box top and drops at its far edge. x_c must not be the far edge (the foot would hit the box)."""
    kp = np.array([[0.22, 0.04], [0.26, 0.04], [0.30, 0.04], [0.34, 0.0], [0.40, 0.0], [0.46, 0.001]])
    pts = np.array([[x, z] for x in np.arange(0.219, 0.333, 0.002) for z in (0.04,)]
                   + [[x, 0.0] for x in np.arange(0.334, 0.48, 0.002)])
    cfg = ExtractionConfig(mode=mode, min_obstacle_height_m=0.02 if mode == "refined" else 0.0)
    e = extract_obstacle(kp, (0.0, 0.0), pts, cfg)
    assert not e.fallback and abs(e.z_m_raw - 0.04) < 1e-9
    assert abs(e.x_c - 0.219) < 0.002  # the nearest point seen, not the far edge at 0.333
    if mode == "refined":
        assert abs(e.rises[0].distance_m - 0.219) < 0.002 and abs(e.rises[0].height_m - 0.04) < 1e-3


def test_a_profile_starting_on_the_ground_is_unchanged_by_the_toe_sample():
    kp = np.array([[0.1, 0.0], [0.3, 0.0], [0.5, 0.08], [0.7, 0.08]])
    for mode in ("paper", "refined"):
        e = extract_obstacle(kp, (0.0, 0.0), None, ExtractionConfig(mode=mode))
        assert abs(e.x_c - 0.4) < 1e-9 and len(e.rises) == 1
