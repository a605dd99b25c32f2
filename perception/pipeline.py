"""The perception chain: one depth frame and the camera's pose in, the obstacle for the swing controller out.

Stages (one module each): deproject (:mod:`perception.camera`), transform to the world frame
(:mod:`perception.transform`), crop to the sagittal strip (:mod:`perception.crop`), project to (x, z)
(:mod:`perception.project`), K-means key points (:mod:`perception.keypoints`), obstacle
(:mod:`perception.obstacle`).

Speed: only the image blocks that can hold strip points are deprojected. Each 8x8 block's centre
pixel is put into the world frame first (6.4k pixels of 407k at 848x480), the blocks near the strip
are kept (:func:`perception.crop.candidate_blocks`), and only their pixels are deprojected,
transformed and cropped with the exact strip test. The rays are precomputed once per intrinsics.
The projection is then pre-binned before K-means (:func:`perception.keypoints.prebin`).

What happens when an input is missing or bad at run time (the controller must never see NaN):
all-zero depth, no points in the strip, a NaN pose, a non-rigid pose, a camera below the floor or a
non-finite toe give ``ObstacleEstimate.invalid(reason)`` with the level-walking fallback values.
Wrong shapes or dtypes are programming errors and raise ValueError.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from .camera import BlockRays, Intrinsics, block_rays
from .crop import StripLimits, candidate_blocks
from .keypoints import BIN_M, N_CLUSTERS, keypoints_from_samples, prebin_columns
from .obstacle import DELTA_M, FALLBACK_X_C_M, ExtractionConfig, ObstacleEstimate, extract_obstacle
from .transform import pose_problem

#: D435 minimum depth at 848x480 (metres; reading notes) and the farthest depth used.
DEPTH_MIN_M = 0.17
DEPTH_MAX_M = 3.0

#: Minimum obstacle height of refined mode (metres); see docs/perception.md for the measurement.
REFINED_MIN_OBSTACLE_HEIGHT_M = 0.02


@dataclass(frozen=True)
class PipelineConfig:
    """All parameters of the chain (metres, seconds).

    Parameters
    ----------
    mode : {"paper", "refined"}
        "paper": the paper's rule on the key points (default). "refined": x_c and z_m' measured on
        the raw points near the key points' transitions, and a minimum obstacle height.
    strip_width_m : float
        Width of the sagittal strip around the foot's plane (paper: 15 cm).
    x_min_ahead_m, x_max_ahead_m : float
        Kept x range relative to the toe.
    z_min_m, z_max_m : float
        Kept heights (world z).
    depth_min_m, depth_max_m : float
        Kept depths (camera z).
    n_clusters : int
        Number of K-means key points.
    bin_m : float
        Pre-binning cell in x and z before K-means (0: cluster every point).
    kmeans_method : {"kmeans", "global"}
    kmeans_backend : {"sklearn", "numpy"}
    delta_m : float
        Safety margin on z_m (paper: 1 cm).
    fallback_x_c_m : float
        x_c when nothing rises above the toe (paper: 20 cm).
    min_obstacle_height_m : float or None
        z_m' at most this far above the toe is level ground; None: 0 in paper mode,
        :data:`REFINED_MIN_OBSTACLE_HEIGHT_M` in refined mode.
    min_points : int
        Fewer strip points than this make the frame invalid.
    block_px : int
        Block size of the pixel pre-selection (1 disables it in effect: every pixel is a block).
    pixel_stride : int
        Use every n-th row and column of the image (must divide ``block_px``); see docs/perception.md
        for the accuracy it costs.
    preselect : bool
        Deproject only the blocks near the strip (True) or every pixel (False, for checking).

    Examples
    --------
    >>> PipelineConfig(mode="refined").extraction().min_obstacle_height_m
    0.02
    """

    mode: str = "paper"
    strip_width_m: float = 0.15
    x_min_ahead_m: float = 0.02
    x_max_ahead_m: float = 1.5
    z_min_m: float = -0.15
    z_max_m: float = 1.0
    depth_min_m: float = DEPTH_MIN_M
    depth_max_m: float = DEPTH_MAX_M
    n_clusters: int = N_CLUSTERS
    bin_m: float = BIN_M
    kmeans_method: str = "kmeans"
    kmeans_backend: str = "sklearn"
    delta_m: float = DELTA_M
    fallback_x_c_m: float = FALLBACK_X_C_M
    min_obstacle_height_m: float | None = None
    rise_min_m: float = 0.02
    min_points: int = 30
    block_px: int = 8
    pixel_stride: int = 2
    preselect: bool = True

    def __post_init__(self):
        if self.mode not in ("paper", "refined"):
            raise ValueError(f"PipelineConfig.mode: expected 'paper' or 'refined', got {self.mode!r}")
        if self.kmeans_method not in ("kmeans", "global"):
            raise ValueError(f"PipelineConfig.kmeans_method: expected 'kmeans' or 'global', got {self.kmeans_method!r}")
        if self.kmeans_backend not in ("sklearn", "numpy"):
            raise ValueError(f"PipelineConfig.kmeans_backend: expected 'sklearn' or 'numpy', got {self.kmeans_backend!r}")
        if not isinstance(self.n_clusters, int) or not 1 <= self.n_clusters <= 200:
            raise ValueError(f"PipelineConfig.n_clusters: expected an integer 1..200, got {self.n_clusters!r}")
        if not (0 < self.depth_min_m < self.depth_max_m):
            raise ValueError(f"PipelineConfig: expected 0 < depth_min_m < depth_max_m, got {self.depth_min_m}, {self.depth_max_m}")
        if not (math.isfinite(self.bin_m) and 0 <= self.bin_m < 0.2):
            raise ValueError(f"PipelineConfig.bin_m: expected 0 to 0.2 m, got {self.bin_m!r}")
        if not isinstance(self.block_px, int) or not 1 <= self.block_px <= 64:
            raise ValueError(f"PipelineConfig.block_px: expected an integer 1..64, got {self.block_px!r}")
        if not isinstance(self.pixel_stride, int) or self.pixel_stride < 1 or self.block_px % self.pixel_stride:
            raise ValueError(f"PipelineConfig.pixel_stride: expected a positive integer dividing block_px={self.block_px}, "
                             f"got {self.pixel_stride!r}")
        if not isinstance(self.min_points, int) or self.min_points < 1:
            raise ValueError(f"PipelineConfig.min_points: expected a positive integer, got {self.min_points!r}")
        if self.min_obstacle_height_m is None:
            object.__setattr__(self, "min_obstacle_height_m",
                               0.0 if self.mode == "paper" else REFINED_MIN_OBSTACLE_HEIGHT_M)
        # the dependent configs check their own fields
        self.limits()
        self.extraction()

    # cached: the configs are frozen, and building them per frame costs tens of microseconds
    @functools.cached_property
    def _limits(self) -> StripLimits:
        return StripLimits(self.strip_width_m, self.x_min_ahead_m, self.x_max_ahead_m, self.z_min_m, self.z_max_m)

    @functools.cached_property
    def _extraction(self) -> ExtractionConfig:
        return ExtractionConfig(mode=self.mode, delta_m=self.delta_m, fallback_x_c_m=self.fallback_x_c_m,
                                min_obstacle_height_m=self.min_obstacle_height_m, rise_min_m=self.rise_min_m)

    def limits(self) -> StripLimits:
        """The strip and range limits as :class:`perception.crop.StripLimits`."""
        return self._limits

    def extraction(self) -> ExtractionConfig:
        """The obstacle-rule parameters as :class:`perception.obstacle.ExtractionConfig`."""
        return self._extraction


_RAYS_BY_ID: dict = {}


def _rays_for(intrinsics: Intrinsics, rays, block_px: int, stride: int) -> BlockRays:
    if rays is None:
        return block_rays(intrinsics, block_px, stride)
    if isinstance(rays, BlockRays):
        if rays.intrinsics != intrinsics or rays.block_px != block_px or rays.stride != stride:
            raise ValueError(f"rays: BlockRays built for other intrinsics, block size or stride than "
                             f"({intrinsics}, block_px={block_px}, pixel_stride={stride})")
        return rays
    # a (H, W, 3) array from pixel_rays: convert once and remember it while the caller keeps it
    key = (id(rays), intrinsics, block_px, stride)
    hit = _RAYS_BY_ID.get(key)
    if hit is None or hit[0] is not rays:
        if len(_RAYS_BY_ID) > 8:
            _RAYS_BY_ID.clear()
        hit = _RAYS_BY_ID[key] = (rays, BlockRays.build(intrinsics, block_px, rays, stride=stride))
    return hit[1]


def _check_depth(depth, intrinsics: Intrinsics) -> np.ndarray:
    d = np.asarray(depth)
    expected = (intrinsics.height, intrinsics.width)
    if d.shape != expected:
        raise ValueError(f"depth: expected shape {expected} (height, width) from the intrinsics, got {d.shape}")
    if d.dtype != np.uint16 and d.dtype.kind != "f":
        raise ValueError(f"depth: expected uint16 counts or float metres, got dtype {d.dtype}")
    return d


def estimate_obstacle(depth, intrinsics: Intrinsics, world_from_camera, toe_xz_m,
                      config: PipelineConfig = PipelineConfig(), *, foot_y_m: float = 0.0,
                      timestamp_s: float = 0.0, rays=None) -> ObstacleEstimate:
    """Obstacle height and distance from one depth frame.

    Parameters
    ----------
    depth : (H, W) uint16 or float
        Depth image: uint16 counts (times ``intrinsics.depth_units_m``) or float metres; 0 = no data.
    intrinsics : Intrinsics
        Must match the image size.
    world_from_camera : (4, 4) float
        Camera optical frame to world frame O.
    toe_xz_m : (2,) float
        Toe (x, z) in the world frame at capture; z_t = toe_xz_m[1].
    config : PipelineConfig
    foot_y_m : float
        The foot's sagittal plane (world y), the strip's centre.
    timestamp_s : float
        Capture time, carried into the result.
    rays : BlockRays or (H, W, 3) array, optional
        Precomputed rays (:func:`perception.camera.block_rays` or :func:`perception.camera.pixel_rays`);
        by default built once per intrinsics and cached.

    Returns
    -------
    ObstacleEstimate
        Valid, or invalid with a reason (``all_zero_depth``, ``too_few_points_in_strip``,
        ``nan_pose``, ``pose_not_rigid``, ``camera_below_floor``, ``nan_toe``, ``nan_foot_y``).

    Raises
    ------
    ValueError
        Wrong depth shape (naming expected and actual) or dtype, pose not 4x4, toe not 2 numbers.

    Examples
    --------
    >>> from perception.scene import Box, Scene, raycast_depth
    >>> from perception.leg import world_from_camera_leg
    >>> intr = Intrinsics.d435_default()
    >>> T = world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0))
    >>> depth = raycast_depth(Scene((Box.on_ground(0.4, 0.3, 0.4, 0.08),)), intr, T)
    >>> e = estimate_obstacle(depth, intr, T, (0.0, 0.0), PipelineConfig(mode="refined"))
    >>> e.valid, round(e.z_m_raw, 3), round(e.x_c, 3)
    (True, 0.08, 0.4)
    """
    t_start = time.perf_counter()
    d = _check_depth(depth, intrinsics)
    if d.dtype.kind == "f" and not np.isfinite(d).all():
        d = np.where(np.isfinite(d), d, 0.0)  # NaN/inf pixels are "no data" (float images only)
    T = np.asarray(world_from_camera, dtype=np.float64)
    toe = np.asarray(toe_xz_m, dtype=np.float64)
    if toe.shape != (2,):
        raise ValueError(f"toe_xz_m: expected 2 numbers (x, z) in metres, got shape {toe.shape}")
    ts = float(timestamp_s) if math.isfinite(timestamp_s) else 0.0

    def invalid(reason, n_points=None, timings=None):
        return ObstacleEstimate.invalid(reason, toe_xz_m=toe, timestamp_s=ts, mode=config.mode,
                                        n_points=n_points, timings_ms=timings)

    problem = pose_problem(T)  # raises on a wrong shape
    if problem is not None:
        return invalid(problem)
    if not np.all(np.isfinite(toe)):
        return invalid("nan_toe")
    if not math.isfinite(foot_y_m):
        return invalid("nan_foot_y")
    foot_y_m = float(foot_y_m)  # a numpy float64 scalar would upcast the float32 arrays
    br = _rays_for(intrinsics, rays, config.block_px, config.pixel_stride)
    timings = {}
    t0 = time.perf_counter()
    timings["validate"] = (t0 - t_start) * 1e3

    # select: the image blocks near the strip, from their centre pixels
    scale = np.float32(intrinsics.depth_units_m if d.dtype == np.uint16 else 1.0)
    lim = config.limits()
    toe_x = float(toe[0])
    if config.preselect:
        coarse = br.coarse_depth(d).astype(np.float32) * scale
        sel = candidate_blocks(coarse, br.coarse_rx, br.coarse_ry, T, toe_x, float(foot_y_m), lim,
                               br.block_px, intrinsics.fx)
        raw, rx, ry = br.depth_blocks(d)[sel].reshape(-1), br.rx[sel].reshape(-1), br.ry[sel].reshape(-1)
    else:
        raw, rx, ry = br.depth_blocks(d).reshape(-1), br.rx.reshape(-1), br.ry.reshape(-1)
    t1 = time.perf_counter()
    timings["select"] = (t1 - t0) * 1e3

    # deproject: depth in metres (camera z); x = rx z, y = ry z are folded into the transform
    dm = raw.astype(np.float32)
    if scale != 1:
        dm *= scale
    t2 = time.perf_counter()
    timings["deproject"] = (t2 - t1) * 1e3
    counts = {"candidates": int(raw.size)}

    # transform and crop, lateral first: world y of every candidate, x and z only of those in the strip
    (r00, r01, r02, tx), (r10, r11, r12, ty), (r20, r21, r22, tz) = T[:3].tolist()
    yw = dm * (rx * r10 + ry * r11 + r12) + ty
    t3 = time.perf_counter()
    half = 0.5 * lim.strip_width_m
    keep = np.flatnonzero((np.abs(yw - foot_y_m) <= half) & (dm >= config.depth_min_m) & (dm <= config.depth_max_m))
    dm, rx, ry = dm[keep], rx[keep], ry[keep]
    t4 = time.perf_counter()
    xw = dm * (rx * r00 + ry * r01 + r02) + tx
    zw = dm * (rx * r20 + ry * r21 + r22) + tz
    t5 = time.perf_counter()
    m = (xw >= toe_x + lim.x_min_ahead_m) & (xw <= toe_x + lim.x_max_ahead_m) & (zw >= lim.z_min_m) & (zw <= lim.z_max_m)
    xw, zw = xw[m], zw[m]
    t6 = time.perf_counter()
    timings["transform"] = (t3 - t2 + t5 - t4) * 1e3
    timings["crop"] = (t4 - t3 + t6 - t5) * 1e3
    counts["in_strip_width"] = int(len(keep))
    counts["cropped"] = int(len(xw))
    if len(xw) < config.min_points:
        if not np.any(d):
            return invalid("all_zero_depth", counts, timings)
        return invalid("no_points_in_strip" if len(xw) == 0 else "too_few_points_in_strip", counts, timings)
    t3 = time.perf_counter()

    # project: the sagittal (x, z) of the strip points (y is dropped)
    xz = np.stack((xw, zw), axis=1)
    t4 = time.perf_counter()
    timings["project"] = (t4 - t3) * 1e3

    samples, weights = prebin_columns(xw, zw, config.bin_m)
    t45 = time.perf_counter()
    kp = keypoints_from_samples(samples, weights, config.n_clusters, config.kmeans_method, config.kmeans_backend)
    t5 = time.perf_counter()
    timings["prebin"] = (t45 - t4) * 1e3
    timings["kmeans"] = (t5 - t45) * 1e3
    timings["keypoints"] = (t5 - t4) * 1e3
    counts["keypoints"] = int(len(kp))

    est = extract_obstacle(kp, toe, xz, config.extraction(), timestamp_s=ts)
    t6 = time.perf_counter()
    timings["obstacle"] = (t6 - t5) * 1e3
    timings["total"] = (t6 - t_start) * 1e3
    return replace(est, n_points=counts, timings_ms=timings)
