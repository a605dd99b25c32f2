"""Crop to the sagittal strip (and the block pre-selection) and the sagittal projection."""

import numpy as np
import pytest

from perception.camera import Intrinsics, block_rays, pixel_rays
from perception.crop import StripLimits, candidate_blocks, strip_mask
from perception.leg import world_from_camera_leg
from perception.project import project_sagittal
from perception.scene import Box, Scene, raycast_depth


def test_strip_width_and_range_limits():
    lim = StripLimits(strip_width_m=0.15, x_min_ahead_m=0.02, x_max_ahead_m=1.0, z_min_m=-0.1, z_max_m=0.5)
    p = np.array([
        [0.5, 0.075, 0.0],    # on the strip's edge: kept
        [0.5, -0.0751, 0.0],  # just outside
        [0.01, 0.0, 0.0],     # behind the range start (toe + 2 cm)
        [1.01, 0.0, 0.0],     # beyond the range
        [0.5, 0.0, 0.6],      # too high
        [0.5, 0.0, -0.2],     # too low
        [0.9, 0.3, 0.1],      # lateral
    ])
    assert strip_mask(p, 0.0, 0.0, lim).tolist() == [True, False, False, False, False, False, False]
    # relative to the toe and the foot's plane
    q = np.array([[0.8, 0.37, 0.0], [0.8, 0.2249, 0.0], [0.31, 0.3, 0.0], [0.33, 0.3, 0.0]])
    assert strip_mask(q, 0.3, 0.3, lim).tolist() == [True, False, False, True]


def test_limits_are_checked():
    with pytest.raises(ValueError, match="strip_width_m"):
        StripLimits(strip_width_m=0.0)
    with pytest.raises(ValueError, match="x_min_ahead_m"):
        StripLimits(x_min_ahead_m=1.0, x_max_ahead_m=0.5)
    with pytest.raises(ValueError, match="finite"):
        StripLimits(z_max_m=float("nan"))


def test_candidate_blocks_cover_every_strip_pixel():
    intr = Intrinsics.d435_default()
    rays = pixel_rays(intr)
    T = world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0))
    scene = Scene((Box.on_ground(0.3, 0.2, 0.1, 0.16, y_center_m=0.05), Box.on_ground(0.7, 0.3, 0.4, 0.08)))
    depth = raycast_depth(scene, intr, T, rays=rays)
    pw = (rays * depth[..., None]).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    lim = StripLimits()
    inside = (strip_mask(pw, 0.0, 0.0, lim) & (depth.reshape(-1) > 0)).reshape(depth.shape)
    br = block_rays(intr, 8)
    sel = candidate_blocks(br.coarse_depth(depth), br.coarse_rx, br.coarse_ry, T, 0.0, 0.0, lim, 8, intr.fx)
    covered = np.repeat(np.repeat(sel, 8, 0), 8, 1)[:480, :848]
    assert inside.sum() > 10000
    assert not np.any(inside & ~covered)
    assert covered.mean() < 0.3  # and it is a pre-selection: most of the image is skipped


def test_project_sagittal():
    p = np.array([[0.5, 0.07, 0.08], [0.6, -0.02, 0.0]])
    np.testing.assert_array_equal(project_sagittal(p), [[0.5, 0.08], [0.6, 0.0]])
    assert project_sagittal(p).dtype == np.float64
    with pytest.raises(ValueError, match=r"expected shape \(N, 3\)"):
        project_sagittal(np.zeros((3, 2)))
