"""Scenes of ground and boxes, and exact (noise-free) ray casting of z-depth images.

A scene is the ground plane z = 0 (treadmill belt or floor) plus axis-aligned boxes in the world
frame; a step is a long box, a staircase a sequence of boxes. The D435 error model lives in
:mod:`perception.simulator`; this module is the exact geometry both it and the tests use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics, pixel_rays


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in the world frame (metres): ``x_min_m..x_max_m`` etc., from ``z_min_m`` up to ``z_max_m``.

    Examples
    --------
    >>> b = Box.on_ground(front_m=0.4, length_m=0.3, width_m=0.4, height_m=0.08)
    >>> b.x_min_m, b.z_max_m
    (0.4, 0.08)
    """

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    z_max_m: float
    z_min_m: float = 0.0

    def __post_init__(self):
        vals = (self.x_min_m, self.x_max_m, self.y_min_m, self.y_max_m, self.z_min_m, self.z_max_m)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
            raise ValueError(f"Box: expected finite coordinates, got {vals}")
        if not (self.x_min_m < self.x_max_m and self.y_min_m < self.y_max_m and self.z_min_m < self.z_max_m):
            raise ValueError(f"Box: expected min < max on every axis, got {vals}")

    @classmethod
    def on_ground(cls, front_m: float, length_m: float, width_m: float, height_m: float,
                  y_center_m: float = 0.0) -> "Box":
        """A box standing on the ground with its front face at ``x = front_m``."""
        return cls(front_m, front_m + length_m, y_center_m - width_m / 2, y_center_m + width_m / 2, height_m)

    @property
    def height_m(self) -> float:
        return self.z_max_m


@dataclass(frozen=True)
class Scene:
    """Ground plane z = 0 plus boxes. ``ground`` False leaves only the boxes (for tests)."""

    boxes: tuple = ()
    ground: bool = True

    def __post_init__(self):
        object.__setattr__(self, "boxes", tuple(self.boxes))
        for b in self.boxes:
            if not isinstance(b, Box):
                raise ValueError(f"Scene.boxes: expected Box items, got {type(b).__name__}")

    def height_at(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """Top surface height at world (x, y), metres (0 on the ground)."""
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        h = np.zeros(np.broadcast(x, y).shape)
        for b in self.boxes:
            inside = (x >= b.x_min_m) & (x <= b.x_max_m) & (y >= b.y_min_m) & (y <= b.y_max_m)
            h = np.where(inside, np.maximum(h, b.z_max_m), h)
        return h


def staircase(first_riser_m: float, n_steps: int, rise_m: float, tread_m: float, width_m: float = 1.0,
              y_center_m: float = 0.0, top_length_m: float = 1.0) -> tuple:
    """Boxes of a straight staircase: step ``i`` has its riser at ``first_riser_m + i * tread_m``.

    Examples
    --------
    >>> [round(b.z_max_m, 2) for b in staircase(0.5, 3, 0.17, 0.28)]
    [0.17, 0.34, 0.51]
    """
    if n_steps < 1:
        raise ValueError(f"n_steps: expected >= 1, got {n_steps}")
    end = first_riser_m + n_steps * tread_m + top_length_m
    return tuple(Box(first_riser_m + i * tread_m, end, y_center_m - width_m / 2, y_center_m + width_m / 2,
                     (i + 1) * rise_m) for i in range(n_steps))


def raycast_depth(scene: Scene, intrinsics: Intrinsics, world_from_camera: np.ndarray,
                  rays: np.ndarray | None = None, max_range_m: float = 20.0) -> np.ndarray:
    """Exact z-depth of a scene seen by a camera.

    Parameters
    ----------
    scene : Scene
    intrinsics : Intrinsics
    world_from_camera : (4, 4) float64
        Camera pose: takes camera optical-frame points to the world frame.
    rays : (H, W, 3) float64, optional
        Precomputed :func:`perception.camera.pixel_rays` (unit z); saves time in loops.
    max_range_m : float
        Rays that hit nothing nearer than this get depth 0 (no data, as the D435 reports).

    Returns
    -------
    depth_m : (H, W) float64, metres, z in the camera optical frame; 0 where nothing was hit.

    Examples
    --------
    A camera 1 m above the ground looking straight down sees depth 1 everywhere:

    >>> T = np.eye(4); T[:3, :3] = [[0, -1, 0], [-1, 0, 0], [0, 0, -1]]; T[2, 3] = 1.0
    >>> d = raycast_depth(Scene(), Intrinsics.d435_default(), T)
    >>> float(d.min()), float(d.max())
    (1.0, 1.0)
    """
    T = np.asarray(world_from_camera, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"world_from_camera: expected a finite 4x4 matrix, got shape {T.shape}")
    if rays is None:
        rays = pixel_rays(intrinsics)
    R, o = T[:3, :3], T[:3, 3]
    d = rays.reshape(-1, 3) @ R.T  # world direction per pixel; parameter t along it equals z-depth
    t_best = np.full(d.shape[0], np.inf)
    if scene.ground and o[2] > 0:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / d[:, 2]
        t_best = np.where((t > 0) & np.isfinite(t), t, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
    for b in scene.boxes:
        lo = np.array([b.x_min_m, b.y_min_m, b.z_min_m])
        hi = np.array([b.x_max_m, b.y_max_m, b.z_max_m])
        with np.errstate(invalid="ignore"):
            t1 = (lo - o) * inv
            t2 = (hi - o) * inv
        tnear = np.nanmax(np.minimum(t1, t2), axis=1)
        tfar = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tnear <= tfar) & (tfar > 0)
        t_hit = np.where(tnear > 0, tnear, np.inf)  # camera inside a box sees nothing of it
        t_best = np.where(hit & (t_hit < t_best), t_hit, t_best)
    depth = np.where(t_best <= max_range_m, t_best, 0.0)
    return depth.reshape(intrinsics.height, intrinsics.width)
