"""The perception chain on exact ray-cast scenes (synthetic, noise-free) with known poses."""

import math

import numpy as np
import pytest

from perception.camera import Intrinsics, pixel_rays
from perception.leg import CameraMount, world_from_camera_leg
from perception.obstacle import ObstacleEstimate
from perception.pipeline import PipelineConfig, estimate_obstacle
from perception.scene import Box, Scene, raycast_depth, staircase

INTR = Intrinsics.d435_default()
RAYS = pixel_rays(INTR)
#: Late stance (the issue's pose): sees the ground from about 8 cm to 1.1 m ahead of the toe.
T_LATE = world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0))
#: The same leg with the camera pitched 38 deg down on the thigh: sees 15 cm to 1.5 m.
T_FAR = world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0), mount=CameraMount(pitch_down_rad=math.radians(38.0)))
REFINED = PipelineConfig(mode="refined")


def depth_of(boxes=(), T=T_LATE, units=None):
    d = raycast_depth(Scene(tuple(boxes)), INTR, T, rays=RAYS)
    if units:
        return np.round(d / units).astype(np.uint16)
    return d


CASES = [(h, front, T_LATE) for h in (0.04, 0.08, 0.12, 0.16) for front in (0.15, 0.3, 0.5, 0.7)]
CASES += [(h, front, T_FAR) for h in (0.04, 0.16) for front in (0.85, 1.0)]


@pytest.mark.parametrize("height, front, T", CASES)
def test_refined_box_within_3mm_height_and_5mm_distance(height, front, T):
    depth = depth_of([Box.on_ground(front, 0.3, 0.4, height)], T)
    e = estimate_obstacle(depth, INTR, T, (0.0, 0.0), REFINED)
    assert e.valid and e.reason == "ok" and not e.fallback
    assert abs(e.z_m_raw - height) <= 0.003
    assert e.z_m == pytest.approx(max(e.z_m_raw, 0.0) + 0.01)
    assert abs(e.x_c - front) <= 0.005
    assert e.rises and abs(e.rises[0].distance_m - front) <= 0.005


@pytest.mark.parametrize("height, front", [(0.04, 0.3), (0.08, 0.5), (0.16, 0.7)])
def test_paper_mode_box(height, front):
    # the paper's rule on K-means key points: the maximum centroid and the middle of the largest
    # centroid step; the smear of a vertical face by the centroids bounds the accuracy
    e = estimate_obstacle(depth_of([Box.on_ground(front, 0.3, 0.4, height)]), INTR, T_LATE, (0.0, 0.0))
    assert e.valid and not e.fallback and e.mode == "paper"
    assert height - 0.01 <= e.z_m_raw <= height + 1e-6
    assert abs(e.x_c - front) <= 0.03
    assert np.all(np.diff(e.keypoints[:, 0]) >= 0)
    assert len(e.keypoints) == PipelineConfig().n_clusters


@pytest.mark.parametrize("mode", ["paper", "refined"])
def test_level_ground_gives_the_fallback(mode):
    e = estimate_obstacle(depth_of(), INTR, T_LATE, (0.0, 0.0), PipelineConfig(mode=mode))
    assert e.valid and e.fallback
    assert e.x_c == 0.20
    assert e.z_m == pytest.approx(0.01, abs=1e-6)
    assert e.rises == ()


def test_toe_above_obstacle_takes_the_fallback_with_the_toe_height():
    # z_m' <= z_t: x_c = 20 cm and z_m = z_t + delta
    e = estimate_obstacle(depth_of([Box.on_ground(0.4, 0.3, 0.4, 0.04)]), INTR, T_LATE, (0.0, 0.05), REFINED)
    assert e.fallback and e.x_c == 0.20 and e.z_m == pytest.approx(0.06)


@pytest.mark.parametrize("y_center, width", [(0.3, 0.3), (-0.25, 0.2), (0.1, 0.04)])
def test_lateral_obstacle_outside_the_strip_is_ignored(y_center, width):
    box = Box.on_ground(0.4, 0.3, width, 0.16, y_center_m=y_center)
    depth = depth_of([box])
    # the box is in view (the full image sees it) ...
    full = estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0), PipelineConfig(mode="refined", strip_width_m=1.0))
    assert full.z_m_raw > 0.1
    # ... but not in the 15 cm strip
    for mode in ("paper", "refined"):
        e = estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0), PipelineConfig(mode=mode))
        assert e.valid and e.fallback and e.z_m_raw < 0.001


def test_strip_follows_the_foot_plane():
    box = Box.on_ground(0.4, 0.3, 0.1, 0.08, y_center_m=0.3)
    depth = depth_of([box])
    assert estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0), REFINED).fallback
    e = estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0), REFINED, foot_y_m=0.3)
    assert not e.fallback and abs(e.x_c - 0.4) <= 0.005


def test_staircase_reads_as_steps():
    boxes = staircase(0.3, 3, 0.05, 0.2, width_m=1.0)
    e = estimate_obstacle(depth_of(boxes), INTR, T_LATE, (0.0, 0.0), REFINED)
    assert [round(r.height_m, 3) for r in e.rises] == [0.05, 0.10, 0.15]
    assert np.allclose([r.distance_m for r in e.rises], [0.3, 0.5, 0.7], atol=0.005)
    assert np.allclose([r.tread_m for r in e.rises[:2]], [0.2, 0.2], atol=0.01)
    assert abs(e.z_m_raw - 0.15) <= 0.003


def test_minimum_obstacle_height_option():
    depth = depth_of([Box.on_ground(0.4, 0.3, 0.4, 0.012)])
    paper = estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0))
    assert not paper.fallback  # the paper's rule reacts to anything above the toe
    assert estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0), PipelineConfig(min_obstacle_height_m=0.02)).fallback
    assert estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0), REFINED).fallback


def test_uint16_counts_and_float_metres_agree():
    boxes = [Box.on_ground(0.5, 0.3, 0.4, 0.08)]
    a = estimate_obstacle(depth_of(boxes), INTR, T_LATE, (0.0, 0.0), REFINED)
    b = estimate_obstacle(depth_of(boxes, units=0.001), INTR, T_LATE, (0.0, 0.0), REFINED)
    assert abs(a.z_m - b.z_m) < 0.002 and abs(a.x_c - b.x_c) < 0.002


@pytest.mark.parametrize("boxes", [[], [Box.on_ground(0.3, 0.3, 0.4, 0.16)], list(staircase(0.4, 2, 0.1, 0.25))])
def test_block_preselection_keeps_every_strip_point(boxes):
    depth = depth_of(boxes)
    for stride in (1, 2):
        fast = estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0), PipelineConfig(pixel_stride=stride))
        full = estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0), PipelineConfig(pixel_stride=stride, preselect=False))
        assert fast.n_points["cropped"] == full.n_points["cropped"] > 1000
        assert fast.n_points["candidates"] < 0.3 * full.n_points["candidates"]
        np.testing.assert_allclose(fast.keypoints, full.keypoints, atol=1e-9)


def test_full_resolution_and_precomputed_rays():
    depth = depth_of([Box.on_ground(0.5, 0.3, 0.4, 0.08)])
    e = estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0), PipelineConfig(mode="refined", pixel_stride=1), rays=RAYS)
    assert abs(e.x_c - 0.5) <= 0.005 and abs(e.z_m_raw - 0.08) <= 0.003


@pytest.mark.parametrize("method, backend", [("kmeans", "numpy"), ("global", "sklearn"), ("global", "numpy")])
def test_other_clustering_options(method, backend):
    depth = depth_of([Box.on_ground(0.5, 0.3, 0.4, 0.08)])
    cfg = PipelineConfig(mode="refined", kmeans_method=method, kmeans_backend=backend)
    e = estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0), cfg)
    assert abs(e.x_c - 0.5) <= 0.005 and abs(e.z_m_raw - 0.08) <= 0.003


def test_result_carries_counts_timings_and_timestamp():
    e = estimate_obstacle(depth_of([Box.on_ground(0.5, 0.3, 0.4, 0.08)]), INTR, T_LATE, (0.0, 0.0), timestamp_s=12.5)
    assert e.timestamp_s == 12.5
    assert {"candidates", "cropped", "keypoints"} <= set(e.n_points)
    assert {"select", "deproject", "transform", "crop", "project", "keypoints", "obstacle", "total"} <= set(e.timings_ms)
    assert all(v >= 0 and math.isfinite(v) for v in e.timings_ms.values())
    d = e.to_dict()
    assert {"z_m", "x_c", "z_m_raw", "x_c_raw", "fallback", "valid", "reason", "keypoints", "rises"} <= set(d)


# ----------------------------------------------------------------------------- bad inputs
def assert_safe_invalid(e: ObstacleEstimate, reason: str):
    assert not e.valid and e.reason == reason
    values = [e.z_m, e.x_c, e.z_m_raw, e.x_c_raw, e.timestamp_s, *e.toe_xz_m]
    assert all(math.isfinite(v) for v in values)
    assert e.x_c == 0.20 and e.fallback


def test_all_zero_depth_is_invalid():
    assert_safe_invalid(estimate_obstacle(np.zeros((480, 848), np.uint16), INTR, T_LATE, (0.0, 0.0)), "all_zero_depth")


def test_nan_pose_is_invalid():
    T = T_LATE.copy()
    T[0, 1] = np.nan
    assert_safe_invalid(estimate_obstacle(depth_of(), INTR, T, (0.0, 0.0)), "nan_pose")


def test_camera_below_the_floor_is_invalid():
    T = T_LATE.copy()
    T[2, 3] = -0.1
    assert_safe_invalid(estimate_obstacle(depth_of(), INTR, T, (0.0, 0.0)), "camera_below_floor")


def test_non_rigid_pose_is_invalid():
    T = T_LATE.copy()
    T[:3, :3] *= 1.1
    assert_safe_invalid(estimate_obstacle(depth_of(), INTR, T, (0.0, 0.0)), "pose_not_rigid")


def test_nan_toe_is_invalid_with_finite_values():
    assert_safe_invalid(estimate_obstacle(depth_of(), INTR, T_LATE, (np.nan, 0.0)), "nan_toe")


def test_nothing_in_the_strip_is_invalid():
    # a camera looking at the sky sees nothing; depth has data only far to the side
    depth = np.zeros((480, 848), np.uint16)
    depth[:, :50] = 1000
    assert_safe_invalid(estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0)), "no_points_in_strip")


def test_wrong_image_size_raises():
    with pytest.raises(ValueError, match=r"depth: expected shape \(480, 848\).*got \(240, 424\)"):
        estimate_obstacle(np.ones((240, 424), np.uint16), INTR, T_LATE, (0.0, 0.0))


def test_wrong_dtype_and_pose_shape_raise():
    with pytest.raises(ValueError, match="expected uint16 counts or float metres, got dtype int32"):
        estimate_obstacle(np.ones((480, 848), np.int32), INTR, T_LATE, (0.0, 0.0))
    with pytest.raises(ValueError, match=r"world_from_camera: expected shape \(4, 4\), got \(3, 4\)"):
        estimate_obstacle(depth_of(), INTR, T_LATE[:3], (0.0, 0.0))
    with pytest.raises(ValueError, match="toe_xz_m: expected 2 numbers"):
        estimate_obstacle(depth_of(), INTR, T_LATE, (0.0, 0.0, 0.0))


def test_config_checks():
    with pytest.raises(ValueError, match="mode"):
        PipelineConfig(mode="fast")
    with pytest.raises(ValueError, match="pixel_stride"):
        PipelineConfig(pixel_stride=3)
    assert PipelineConfig().min_obstacle_height_m == 0.0


def test_nan_and_inf_pixels_in_a_float_image_are_no_data():
    depth = depth_of([Box.on_ground(0.5, 0.3, 0.4, 0.08)])
    bad = depth.copy()
    bad[::7, ::5] = np.nan
    bad[3::11, ::3] = np.inf
    bad[5::13, ::2] = -1.0
    a = estimate_obstacle(depth, INTR, T_LATE, (0.0, 0.0), REFINED)
    b = estimate_obstacle(bad, INTR, T_LATE, (0.0, 0.0), REFINED)
    assert b.valid and b.n_points["cropped"] < a.n_points["cropped"]
    assert abs(b.x_c - a.x_c) < 0.002 and abs(b.z_m - a.z_m) < 0.002
