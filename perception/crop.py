"""Crop: the strip around the foot's sagittal plane, with range limits.

The paper keeps a 15 cm wide strip around the foot's sagittal plane (world y = ``foot_y_m``) so
that obstacles beside the walking path are ignored. Range limits drop what is behind or just in
front of the toe (the own foot), beyond the camera's useful range, and implausible heights.

Two functions: :func:`strip_mask` on world points (the definition), and :func:`candidate_blocks`,
a conservative pre-selection of the image blocks that can hold strip points, computed from each
block's centre pixel, so that the pipeline deprojects only those blocks
(:class:`perception.camera.BlockRays`). The pipeline applies :func:`strip_mask` to the points of
the selected blocks, so the pre-selection changes the speed, not the definition; the tests check
that it keeps every strip point of the test scenes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StripLimits:
    """The sagittal strip and range limits, world frame (metres).

    strip_width_m : full width of the strip centred on the foot's plane y = foot_y_m (paper: 0.15)
    x_min_ahead_m, x_max_ahead_m : kept x range relative to the toe
    z_min_m, z_max_m : kept heights (ground z = 0)

    Examples
    --------
    >>> StripLimits().strip_width_m
    0.15
    """

    strip_width_m: float = 0.15
    x_min_ahead_m: float = 0.02
    x_max_ahead_m: float = 1.5
    z_min_m: float = -0.15
    z_max_m: float = 1.0

    def __post_init__(self):
        for name in ("strip_width_m", "x_min_ahead_m", "x_max_ahead_m", "z_min_m", "z_max_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"StripLimits.{name}: expected a finite number (metres), got {v!r}")
        if self.strip_width_m <= 0:
            raise ValueError(f"StripLimits.strip_width_m: expected > 0 m, got {self.strip_width_m}")
        if self.x_min_ahead_m >= self.x_max_ahead_m:
            raise ValueError(f"StripLimits: x_min_ahead_m ({self.x_min_ahead_m}) must be < x_max_ahead_m ({self.x_max_ahead_m})")
        if self.z_min_m >= self.z_max_m:
            raise ValueError(f"StripLimits: z_min_m ({self.z_min_m}) must be < z_max_m ({self.z_max_m})")


def strip_mask(points_world: np.ndarray, toe_x_m: float, foot_y_m: float = 0.0,
               limits: StripLimits = StripLimits()) -> np.ndarray:
    """Which world points lie in the sagittal strip and range limits.

    Parameters
    ----------
    points_world : (N, 3) float, world frame, metres
    toe_x_m : float
        Toe x (the range limits are relative to it).
    foot_y_m : float
        The foot's sagittal plane (world y).

    Returns
    -------
    mask : (N,) bool

    Examples
    --------
    >>> p = np.array([[0.5, 0.0, 0.0], [0.5, 0.1, 0.0], [-0.1, 0.0, 0.0], [0.5, 0.07, 0.05]])
    >>> strip_mask(p, 0.0).tolist()
    [True, False, False, True]
    """
    p = np.asarray(points_world)
    half = 0.5 * limits.strip_width_m
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    return ((np.abs(y - foot_y_m) <= half) & (x >= toe_x_m + limits.x_min_ahead_m)
            & (x <= toe_x_m + limits.x_max_ahead_m) & (z >= limits.z_min_m) & (z <= limits.z_max_m))


def candidate_blocks(coarse_depth_m: np.ndarray, coarse_rx: np.ndarray, coarse_ry: np.ndarray,
                     world_from_camera: np.ndarray, toe_x_m: float, foot_y_m: float, limits: StripLimits,
                     block_px: int, fx: float, margin_m: float = 0.03) -> np.ndarray:
    """Image blocks that may hold strip points, from the depth at each block's centre.

    A block is kept when its centre's world point is within the strip and range limits widened by
    the block's own extent at that depth plus ``margin_m``; the result is then dilated by one block
    so that blocks whose centre has no depth, or sees another surface, are kept next to kept ones.

    Parameters
    ----------
    coarse_depth_m : (Hb, Wb) float, depth at the block centres (0 = none), metres
    coarse_rx, coarse_ry : (Hb, Wb) float, ray slopes of the block centres
    world_from_camera : (4, 4) float

    Returns
    -------
    mask : (Hb, Wb) bool
    """
    # python floats keep the float32 arrays float32 (a numpy float64 scalar would upcast them)
    (r00, r01, r02, tx), (r10, r11, r12, ty), (r20, r21, r22, tz) = np.asarray(world_from_camera)[:3].tolist()
    toe_x_m, foot_y_m = float(toe_x_m), float(foot_y_m)
    d = coarse_depth_m
    # block half-diagonal at depth d (metres) plus a fixed margin
    grow = d * float(0.75 * block_px / fx) + float(margin_m)
    wy = d * (coarse_rx * r10 + coarse_ry * r11 + r12) + ty
    wx = d * (coarse_rx * r00 + coarse_ry * r01 + r02) + tx
    wz = d * (coarse_rx * r20 + coarse_ry * r21 + r22) + tz
    m = ((d > 0) & (np.abs(wy - foot_y_m) <= grow + 0.5 * limits.strip_width_m)
         & (wx + grow >= toe_x_m + limits.x_min_ahead_m) & (wx - grow <= toe_x_m + limits.x_max_ahead_m)
         & (wz + grow >= limits.z_min_m) & (wz - grow <= limits.z_max_m))
    out = m.copy()
    out[1:] |= m[:-1]
    out[:-1] |= m[1:]
    row = out.copy()
    out[:, 1:] |= row[:, :-1]
    out[:, :-1] |= row[:, 1:]
    return out
