"""Camera model: RealSense intrinsics and deprojection of depth pixels.

The camera frame is the RealSense optical frame (x right, y down, z forward along the optical
axis); depth is the z coordinate, not the ray length. Field names follow pyrealsense2's
``rs.intrinsics`` (width, height, fx, fy, ppx, ppy, model, coeffs) so that a JSON file written
from a real device reads back unchanged.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

#: Distortion models understood here, named as pyrealsense2's ``rs.distortion`` members.
MODELS = ("none", "brown_conrady", "inverse_brown_conrady", "modified_brown_conrady")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth stream in RealSense terms.

    Parameters
    ----------
    width, height : int
        Image size in pixels.
    fx, fy : float
        Focal lengths in pixels.
    ppx, ppy : float
        Principal point in pixels (column, row).
    model : str
        Distortion model, one of :data:`MODELS`.
    coeffs : tuple of 5 float
        Distortion coefficients (k1, k2, p1, p2, k3) as librealsense orders them.
    depth_units_m : float
        Metres per depth count (0.001 for the D435 default).

    Examples
    --------
    >>> intr = Intrinsics.d435_default()
    >>> intr.width, intr.height, intr.depth_units_m
    (848, 480, 0.001)
    """

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: str = "brown_conrady"
    coeffs: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    depth_units_m: float = 0.001

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"Intrinsics.{name}: expected a positive integer, got {v!r}")
        for name in ("fx", "fy", "ppx", "ppy", "depth_units_m"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating)) or not math.isfinite(v):
                raise ValueError(f"Intrinsics.{name}: expected a finite number, got {v!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Intrinsics.fx, fy: expected > 0, got fx={self.fx}, fy={self.fy}")
        if not 0 < self.depth_units_m < 1:
            raise ValueError(
                f"Intrinsics.depth_units_m: expected metres per count in (0, 1), got {self.depth_units_m!r}"
            )
        if self.model not in MODELS:
            raise ValueError(f"Intrinsics.model: expected one of {MODELS}, got {self.model!r}")
        coeffs = tuple(float(c) for c in self.coeffs)
        if len(coeffs) != 5 or not all(math.isfinite(c) for c in coeffs):
            raise ValueError(f"Intrinsics.coeffs: expected 5 finite numbers, got {self.coeffs!r}")
        object.__setattr__(self, "coeffs", coeffs)

    # ----------------------------------------------------------------- constructors
    @classmethod
    def d435_default(cls, width: int = 848, height: int = 480) -> "Intrinsics":
        """One D435 unit's depth intrinsics, scaled to another D435 depth mode if asked.

        848x480: fx = fy = 426.8, ppx 421.4, ppy 240.9 (reading notes); other modes keep the
        87 x 58 deg field of view by scaling with the width.
        """
        s = width / 848.0
        return cls(width=width, height=height, fx=426.8 * s, fy=426.8 * s,
                   ppx=421.4 * s, ppy=240.9 * height / 480.0)

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        """Build from a dict with RealSense field names (``depth_units`` or ``depth_units_m``)."""
        if not isinstance(d, dict):
            raise ValueError(f"intrinsics: expected a JSON object, got {type(d).__name__}")
        missing = [k for k in ("width", "height", "fx", "fy", "ppx", "ppy") if k not in d]
        if missing:
            raise ValueError(f"intrinsics: missing field(s) {missing}")
        model = str(d.get("model", "brown_conrady")).replace("distortion.", "").lower()
        units = d.get("depth_units_m", d.get("depth_units", 0.001))
        return cls(width=int(d["width"]), height=int(d["height"]), fx=float(d["fx"]),
                   fy=float(d["fy"]), ppx=float(d["ppx"]), ppy=float(d["ppy"]), model=model,
                   coeffs=tuple(d.get("coeffs", (0.0,) * 5)), depth_units_m=float(units))

    @classmethod
    def from_json(cls, path) -> "Intrinsics":
        """Read a JSON file with RealSense field names; errors name the file."""
        from .jsonio import load_json

        path = Path(path)
        d = load_json(path, "intrinsics file")
        try:
            return cls.from_dict(d)
        except ValueError as e:
            raise ValueError(f"intrinsics file {path}: {e}") from None

    @classmethod
    def from_rs(cls, intr, depth_units_m: float = 0.001) -> "Intrinsics":
        """Build from a ``pyrealsense2.intrinsics`` (``profile.as_video_stream_profile().get_intrinsics()``)."""
        return cls(width=int(intr.width), height=int(intr.height), fx=float(intr.fx),
                   fy=float(intr.fy), ppx=float(intr.ppx), ppy=float(intr.ppy),
                   model=str(intr.model).split(".")[-1], coeffs=tuple(intr.coeffs),
                   depth_units_m=float(depth_units_m))

    @classmethod
    def from_profile(cls, profile, depth_units_m: float | None = None, sensor=None) -> "Intrinsics":
        """Build from a pyrealsense2 depth stream profile (``rs.stream_profile`` or ``rs.video_stream_profile``).

        The depth units come from ``depth_units_m``, else from ``sensor``'s depth scale (a
        ``rs.sensor`` that is a depth sensor), else 0.001.
        """
        vp = profile.as_video_stream_profile() if hasattr(profile, "as_video_stream_profile") else profile
        if depth_units_m is None:
            depth_units_m = 0.001
            if sensor is not None and sensor.is_depth_sensor():
                depth_units_m = float(sensor.as_depth_sensor().get_depth_scale())
        return cls.from_rs(vp.get_intrinsics(), depth_units_m)

    def to_rs(self):
        """The same intrinsics as a ``pyrealsense2.intrinsics``."""
        import pyrealsense2 as rs

        intr = rs.intrinsics()
        intr.width, intr.height = self.width, self.height
        intr.fx, intr.fy, intr.ppx, intr.ppy = self.fx, self.fy, self.ppx, self.ppy
        intr.model = getattr(rs.distortion, self.model)
        intr.coeffs = list(self.coeffs)
        return intr

    def to_dict(self) -> dict:
        d = asdict(self)
        d["coeffs"] = list(self.coeffs)
        d["depth_units"] = d.pop("depth_units_m")
        return d

    def scaled_to(self, width: int, height: int) -> "Intrinsics":
        """Same camera at another resolution (binning): focal lengths and principal point scale."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.fx * sx, self.fy * sy, (self.ppx + 0.5) * sx - 0.5,
                          (self.ppy + 0.5) * sy - 0.5, self.model, self.coeffs, self.depth_units_m)


def _undistort(x: np.ndarray, y: np.ndarray, intr: Intrinsics):
    """librealsense's ``rs2_deproject_pixel_to_point`` undistortion (10 fixed-point iterations)."""
    k1, k2, p1, p2, k3 = intr.coeffs
    if intr.model == "none" or not any(intr.coeffs):
        return x, y
    xo, yo = x.copy(), y.copy()
    if intr.model == "inverse_brown_conrady":
        for _ in range(10):
            r2 = x * x + y * y
            icdist = 1.0 / (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2)
            xq, yq = x / icdist, y / icdist
            dx = 2 * p1 * xq * yq + p2 * (r2 + 2 * xq * xq)
            dy = 2 * p2 * xq * yq + p1 * (r2 + 2 * yq * yq)
            x, y = (xo - dx) * icdist, (yo - dy) * icdist
    elif intr.model == "brown_conrady":
        for _ in range(10):
            r2 = x * x + y * y
            icdist = 1.0 / (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2)
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
            x, y = (xo - dx) * icdist, (yo - dy) * icdist
    else:
        raise ValueError(f"deprojection: distortion model {intr.model!r} is not supported for non-zero coeffs")
    return x, y


def deproject_pixels(intr: Intrinsics, u: np.ndarray, v: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """Deproject pixels to 3D points in the camera frame, as ``rs2_deproject_pixel_to_point``.

    Parameters
    ----------
    intr : Intrinsics
    u, v : (N,) float
        Pixel column and row (pixel centres at integers, as librealsense).
    depth_m : (N,) float
        Depth (z) in metres.

    Returns
    -------
    points_camera : (N, 3) float64, metres, camera optical frame

    Examples
    --------
    >>> intr = Intrinsics.d435_default()
    >>> deproject_pixels(intr, np.array([421.4]), np.array([240.9]), np.array([2.0]))
    array([[0., 0., 2.]])
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    d = np.asarray(depth_m, dtype=np.float64)
    x = (u - intr.ppx) / intr.fx
    y = (v - intr.ppy) / intr.fy
    x, y = _undistort(x, y, intr)
    return np.stack([x * d, y * d, d], axis=-1)


def pixel_rays(intr: Intrinsics) -> np.ndarray:
    """Per-pixel ray directions scaled to unit depth: ``points_camera = rays * depth[..., None]``.

    Returns
    -------
    rays : (height, width, 3) float64, camera optical frame, z = 1

    Examples
    --------
    >>> rays = pixel_rays(Intrinsics.d435_default())
    >>> rays.shape, float(rays[0, 0, 2])
    ((480, 848, 3), 1.0)
    """
    v, u = np.mgrid[0:intr.height, 0:intr.width].astype(np.float64)
    return deproject_pixels(intr, u.ravel(), v.ravel(), np.ones(u.size)).reshape(intr.height, intr.width, 3)


def project_points(intr: Intrinsics, points_camera: np.ndarray) -> np.ndarray:
    """Project camera-frame points to pixels (distortion ignored; used for frusta and labels).

    Returns
    -------
    pixels : (N, 2) float64, (column, row)
    """
    p = np.asarray(points_camera, dtype=np.float64)
    return np.stack([p[:, 0] / p[:, 2] * intr.fx + intr.ppx, p[:, 1] / p[:, 2] * intr.fy + intr.ppy], axis=1)


@dataclass(frozen=True, eq=False)
class BlockRays:
    """Pixel rays precomputed once per intrinsics in square blocks, for deprojecting only some pixels.

    The image is cut into ``block_px`` x ``block_px`` blocks (padded at the right/bottom edges);
    inside a block every ``stride``-th row and column is used. ``rx``, ``ry`` hold those pixels'
    ray slopes (x/z and y/z of :func:`pixel_rays`, float32, shape (rows_b, cols_b, n) with
    n = (block_px / stride)**2); ``coarse_rx``, ``coarse_ry`` the slopes of each block's centre
    pixel, shape (rows_b, cols_b). The pipeline samples the centres to find the blocks that can hold
    points of the sagittal strip, then deprojects only those blocks.

    Examples
    --------
    >>> br = BlockRays.build(Intrinsics.d435_default(), 8)
    >>> br.rx.shape, br.coarse_rx.shape
    ((60, 106, 64), (60, 106))
    >>> BlockRays.build(Intrinsics.d435_default(), 8, stride=2).rx.shape
    (60, 106, 16)
    """

    intrinsics: Intrinsics
    block_px: int
    stride: int
    rx: np.ndarray
    ry: np.ndarray
    coarse_rx: np.ndarray
    coarse_ry: np.ndarray

    @classmethod
    def build(cls, intr: Intrinsics, block_px: int = 8, rays: np.ndarray | None = None,
              stride: int = 1) -> "BlockRays":
        if not isinstance(block_px, (int, np.integer)) or not 1 <= block_px <= 64:
            raise ValueError(f"block_px: expected an integer in 1..64, got {block_px!r}")
        if not isinstance(stride, (int, np.integer)) or stride < 1 or block_px % stride:
            raise ValueError(f"stride: expected a positive integer dividing block_px={block_px}, got {stride!r}")
        b, s = int(block_px), int(stride)
        r = pixel_rays(intr) if rays is None else np.asarray(rays, dtype=np.float64)
        if r.shape != (intr.height, intr.width, 3):
            raise ValueError(f"rays: expected shape {(intr.height, intr.width, 3)}, got {r.shape}")
        hb, wb = -(-intr.height // b), -(-intr.width // b)
        pad = np.zeros((hb * b, wb * b, 2), dtype=np.float32)
        pad[:intr.height, :intr.width] = r[..., :2]
        blocks = pad.reshape(hb, b, wb, b, 2)[:, ::s, :, ::s].transpose(0, 2, 1, 3, 4).reshape(hb, wb, (b // s) ** 2, 2)
        c = b // 2
        coarse = pad[c::b, c::b]
        return cls(intr, b, s, np.ascontiguousarray(blocks[..., 0]), np.ascontiguousarray(blocks[..., 1]),
                   np.ascontiguousarray(coarse[..., 0]), np.ascontiguousarray(coarse[..., 1]))

    def depth_blocks(self, depth: np.ndarray) -> np.ndarray:
        """A (rows_b, cols_b, b/s, b/s) view (a padded copy if the size is not a multiple) of a depth image."""
        b, s = self.block_px, self.stride
        hb, wb = self.rx.shape[:2]
        h, w = depth.shape
        if (h, w) != (hb * b, wb * b):
            pad = np.zeros((hb * b, wb * b), dtype=depth.dtype)
            pad[:h, :w] = depth
            depth = pad
        return depth.reshape(hb, b, wb, b)[:, ::s, :, ::s].transpose(0, 2, 1, 3)

    def coarse_depth(self, depth: np.ndarray) -> np.ndarray:
        """Depth at each block's centre pixel (0 in the padding)."""
        b, c = self.block_px, self.block_px // 2
        hb, wb = self.rx.shape[:2]
        out = depth[c::b, c::b]
        if out.shape != (hb, wb):
            full = np.zeros((hb, wb), dtype=depth.dtype)
            full[:out.shape[0], :out.shape[1]] = out
            out = full
        return out


_BLOCK_CACHE: dict = {}


def block_rays(intr: Intrinsics, block_px: int = 8, stride: int = 1) -> BlockRays:
    """Cached :class:`BlockRays` for these intrinsics (built once, a few tens of ms)."""
    key = (intr, int(block_px), int(stride))
    br = _BLOCK_CACHE.get(key)
    if br is None:
        if len(_BLOCK_CACHE) > 8:
            _BLOCK_CACHE.clear()
        br = _BLOCK_CACHE[key] = BlockRays.build(intr, block_px, stride=stride)
    return br
