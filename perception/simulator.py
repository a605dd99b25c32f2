"""Synthetic D435/D435i: late-stance leg motion, depth error model, BMI055 IMU, scenario presets.

Everything here is *synthetic* and says so in what it writes. The exact geometry comes from
:mod:`perception.scene` (ray-cast z-depth); this module adds what a real D435i adds:

Depth (numbers from the public D435 datasheet and SDK issues, carried from the reading notes):

- Disparity noise. The D435 measures disparity ``d = f B / Z`` (f in pixels, baseline B = 50 mm)
  with a subpixel RMS error of about 0.08 px, so the depth RMS error is ``Z^2 * 0.08 / (f B)``
  (0.9 mm at 0.5 m, 3.8 mm at 1 m with f = 426.8). Half the disparity variance is independent per
  pixel, half is spatially correlated (a coarse grid bilinearly upsampled), because stereo matching
  errors are correlated over the matching window: averaging many pixels does not remove it.
- Stereo occlusion. Depth is registered to the left imager; the right imager sits B to the right.
  A pixel whose point the right imager cannot see gets 0: the band at the left image edge (width
  ``f B / Z`` px, about 42 px at 0.5 m) and shadows on the left of near edges.
- Range: no depth nearer than the minimum Z (about 0.17 m at 848x480, scaling with f) or farther
  than the maximum range.
- Dropouts (isolated pixels with no depth) and, at depth discontinuities, flying pixels (a depth
  between the near and the far surface) or missing pixels.
- Quantisation to the depth units (1 mm by default), written as uint16 counts.

IMU (Bosch BMI055 in the D435i; datasheet figures): accelerometer noise density 150 ug/sqrt(Hz),
gyro 0.014 deg/s/sqrt(Hz); a constant bias drawn per recording. The accelerometer reads the
specific force ``R^T (a - g)`` in the camera optical frame (so about (0, -9.8, 0) m/s^2 when the
camera looks horizontally and is still); the IMU is taken at the depth origin (identity extrinsic).

The camera pose comes from a late-stance leg model (:class:`LateStanceMotion`): the toe pivots at a
fixed contact point while the thigh extends, the knee flexes and the heel rises, so frames and IMU
samples come from one continuous motion with an exact pose, toe position and leg state at any time.

Every random draw goes through one ``numpy.random.Generator``: the same seed gives the same bytes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .camera import Intrinsics, pixel_rays
from .leg import CameraMount, LegGeometry, LegState, stance_chain, world_from_camera_leg
from .scene import Box, Scene, raycast_depth, staircase

#: Standard gravity (m/s^2).
GRAVITY_M_S2 = 9.80665
#: D435 stereo baseline (metres).
D435_BASELINE_M = 0.050
#: D435 depth modes (width, height) that keep the 87 x 58 deg field of view.
D435_DEPTH_MODES = ((1280, 720), (848, 480), (640, 480), (640, 360), (480, 270), (424, 240))


# ----------------------------------------------------------------------------- depth error model
@dataclass(frozen=True)
class D435Noise:
    """Parameters of the D435 depth error model (see the module docstring).

    Parameters
    ----------
    subpixel_px : float
        RMS disparity error in pixels (0.08 typical; 0 disables the noise).
    correlated_fraction : float
        Fraction of the disparity variance that is spatially correlated (0..1).
    correlation_px : int
        Size of the correlated noise cells in pixels.
    baseline_m : float
        Stereo baseline (0.050 m for the D435).
    min_range_848_m : float
        Minimum depth at 848x480; scales with the focal length for other modes.
    max_range_m : float
        No depth beyond this (metres).
    dropout_rate : float
        Probability that a valid pixel has no depth.
    edge_threshold_rel : float
        A relative depth jump between neighbours above this marks a depth edge.
    edge_flying_prob, edge_dropout_prob : float
        At an edge pixel, probability of a flying pixel (depth mixed between the two surfaces) and
        of a missing pixel.
    occlusion : bool
        Apply the left band and the occlusion shadows.

    Examples
    --------
    >>> n = D435Noise()
    >>> round(float(n.depth_rms_m(1.0, 426.8)) * 1000, 2)  # mm at 1 m, 848x480
    3.75
    """

    subpixel_px: float = 0.08
    correlated_fraction: float = 0.5
    correlation_px: int = 12
    baseline_m: float = D435_BASELINE_M
    min_range_848_m: float = 0.17
    max_range_m: float = 10.0
    dropout_rate: float = 0.002
    edge_threshold_rel: float = 0.03
    edge_flying_prob: float = 0.3
    edge_dropout_prob: float = 0.3
    occlusion: bool = True

    def __post_init__(self):
        for name in ("subpixel_px", "correlated_fraction", "baseline_m", "min_range_848_m", "max_range_m",
                     "dropout_rate", "edge_threshold_rel", "edge_flying_prob", "edge_dropout_prob"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"D435Noise.{name}: expected a finite number >= 0, got {v!r}")
        for name in ("correlated_fraction", "dropout_rate", "edge_flying_prob", "edge_dropout_prob"):
            if getattr(self, name) > 1:
                raise ValueError(f"D435Noise.{name}: expected a probability/fraction in [0, 1], got {getattr(self, name)}")
        if self.edge_flying_prob + self.edge_dropout_prob > 1:
            raise ValueError("D435Noise: edge_flying_prob + edge_dropout_prob must be <= 1")
        if not isinstance(self.correlation_px, int) or self.correlation_px < 1:
            raise ValueError(f"D435Noise.correlation_px: expected an integer >= 1, got {self.correlation_px!r}")
        if self.baseline_m <= 0 or self.max_range_m <= self.min_range_848_m:
            raise ValueError("D435Noise: baseline_m must be > 0 and max_range_m > min_range_848_m")

    @classmethod
    def exact(cls) -> "D435Noise":
        """No error at all except quantisation (and no occlusion): for tests of the geometry."""
        return cls(subpixel_px=0.0, dropout_rate=0.0, edge_flying_prob=0.0, edge_dropout_prob=0.0,
                   occlusion=False, min_range_848_m=0.0, max_range_m=20.0)

    @classmethod
    def harder(cls) -> "D435Noise":
        """A worse unit or worse texture: twice the disparity error, more dropouts and flying pixels."""
        return cls(subpixel_px=0.16, dropout_rate=0.01, edge_flying_prob=0.5, edge_dropout_prob=0.3)

    def depth_rms_m(self, z_m, fx_px: float):
        """RMS depth error at depth ``z_m`` (metres) for focal length ``fx_px``: ``Z^2 s / (f B)``."""
        return np.asarray(z_m, float) ** 2 * self.subpixel_px / (fx_px * self.baseline_m)


def _coarse_noise(rng: np.random.Generator, height: int, width: int, cell_px: int) -> np.ndarray:
    """Unit-variance noise correlated over about ``cell_px`` pixels (bilinear upsampling of a grid)."""
    import cv2

    gh, gw = height // cell_px + 2, width // cell_px + 2
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    up = cv2.resize(grid, (gw * cell_px, gh * cell_px), interpolation=cv2.INTER_LINEAR)
    oy, ox = cell_px // 2, cell_px // 2
    up = up[oy:oy + height, ox:ox + width].astype(np.float64)
    # Bilinear interpolation lowers the variance; restore unit variance (measured on this grid).
    return up / max(float(up.std()), 1e-9)


def occlusion_mask(depth_m: np.ndarray, fx_px: float, baseline_m: float = D435_BASELINE_M) -> np.ndarray:
    """Pixels of a left-imager depth image that the right imager cannot see (True = occluded).

    A pixel at column u with disparity ``d = f B / Z`` appears at ``u - d`` in the right image. It is
    hidden when a pixel to its right lands at or left of it there (a nearer surface in front of it),
    or when ``u - d < 0`` (outside the right image: the band at the left edge).

    Examples
    --------
    >>> d = np.full((1, 200), 1.0); d[0, 100:] = 0.5   # a near surface from column 100 on
    >>> m = occlusion_mask(d, 426.8)
    >>> int(m[0, :22].sum()), int(m[0, 60:100].sum()) > 15   # left band 21 px at 1 m; shadow left of the edge
    (21, True)
    """
    z = np.asarray(depth_m, dtype=np.float64)
    h, w = z.shape
    with np.errstate(divide="ignore"):
        disp = np.where(z > 0, fx_px * baseline_m / np.where(z > 0, z, 1.0), 0.0)
    u = np.arange(w, dtype=np.float64)[None, :]
    x_right = u - disp
    # running minimum of x_right over the pixels to the right (exclusive)
    rev_min = np.minimum.accumulate(x_right[:, ::-1], axis=1)[:, ::-1]
    right_min = np.concatenate([rev_min[:, 1:], np.full((h, 1), np.inf)], axis=1)
    hidden = x_right > right_min + 0.5
    return (hidden | (x_right < -0.5)) & (z > 0)


def apply_d435_noise(depth_m: np.ndarray, intrinsics: Intrinsics, noise: D435Noise,
                     rng: np.random.Generator) -> np.ndarray:
    """Turn an exact z-depth image into what a D435 would report.

    Parameters
    ----------
    depth_m : (H, W) float64
        Exact z-depth in metres (0 = nothing hit), camera optical frame.
    intrinsics : Intrinsics
        The depth stream's intrinsics (``fx`` sets the error scale, ``depth_units_m`` the counts).
    noise : D435Noise
    rng : numpy.random.Generator
        The only source of randomness.

    Returns
    -------
    depth_counts : (H, W) uint16
        Depth in ``intrinsics.depth_units_m`` counts; 0 = no data.

    Examples
    --------
    >>> intr = Intrinsics.d435_default(424, 240)
    >>> z = np.full((240, 424), 1.0)
    >>> a = apply_d435_noise(z, intr, D435Noise(), np.random.default_rng(1))
    >>> b = apply_d435_noise(z, intr, D435Noise(), np.random.default_rng(1))
    >>> a.dtype, bool((a == b).all()), 990 < int(np.median(a[a > 0])) < 1010
    (dtype('uint16'), True, True)
    """
    z = np.asarray(depth_m, dtype=np.float64)
    if z.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth_m: expected shape {(intrinsics.height, intrinsics.width)}, got {z.shape}")
    if not np.all(np.isfinite(z)) or np.any(z < 0):
        raise ValueError("depth_m: expected finite depths >= 0 (0 = no hit)")
    h, w = z.shape
    f = float(intrinsics.fx)
    fb = f * noise.baseline_m
    valid = z > 0
    out = z.copy()

    # depth edges, from the exact image (flying pixels appear where the matching window straddles them)
    if noise.edge_flying_prob > 0 or noise.edge_dropout_prob > 0:
        zr = np.where(valid, z, 0.0)
        edge = np.zeros_like(valid)
        neigh = np.zeros_like(z)
        for axis in (0, 1):
            a = np.take(zr, range(0, zr.shape[axis] - 1), axis=axis)
            b = np.take(zr, range(1, zr.shape[axis]), axis=axis)
            jump = np.abs(a - b) > noise.edge_threshold_rel * np.maximum(a, b)
            jump &= (a > 0) & (b > 0)
            sl_a = [slice(None)] * 2
            sl_b = [slice(None)] * 2
            sl_a[axis] = slice(0, -1)
            sl_b[axis] = slice(1, None)
            # the farther side of the jump is the one a real matcher smears
            far_a = jump & (a > b)
            far_b = jump & (b > a)
            edge[tuple(sl_a)] |= far_a
            neigh[tuple(sl_a)] = np.where(far_a, b, neigh[tuple(sl_a)])
            edge[tuple(sl_b)] |= far_b
            neigh[tuple(sl_b)] = np.where(far_b, a, neigh[tuple(sl_b)])
        r = rng.random((h, w))
        fly = edge & (r < noise.edge_flying_prob)
        drop_edge = edge & (r >= noise.edge_flying_prob) & (r < noise.edge_flying_prob + noise.edge_dropout_prob)
        mix = rng.random((h, w))
        out = np.where(fly, mix * out + (1 - mix) * neigh, out)
        out = np.where(drop_edge, 0.0, out)

    # disparity noise
    if noise.subpixel_px > 0:
        n = math.sqrt(1 - noise.correlated_fraction) * rng.standard_normal((h, w))
        if noise.correlated_fraction > 0:
            n += math.sqrt(noise.correlated_fraction) * _coarse_noise(rng, h, w, noise.correlation_px)
        ok = out > 0
        disp = np.where(ok, fb / np.where(ok, out, 1.0), 0.0) + noise.subpixel_px * n
        out = np.where(ok & (disp > 0), fb / np.where(disp > 0, disp, 1.0), 0.0)

    if noise.occlusion:
        out = np.where(occlusion_mask(z, f, noise.baseline_m), 0.0, out)
    if noise.dropout_rate > 0:
        out = np.where(rng.random((h, w)) < noise.dropout_rate, 0.0, out)
    min_range = noise.min_range_848_m * f / 426.8
    out = np.where((out < min_range) | (out > noise.max_range_m), 0.0, out)
    counts = np.rint(out / intrinsics.depth_units_m)
    return np.clip(counts, 0, 65535).astype(np.uint16)


# ----------------------------------------------------------------------------- late-stance motion
def _blend(s, accel_share: float = 0.3):
    """Blend 0..1 over late stance: mostly steady progression, speeding up towards toe-off.

    The leg is already moving when the stretch begins (a rest-to-rest profile would give the camera
    unrealistic accelerations of well over 10 m/s^2), so the blend is ``(1 - k) s + k s^2``.
    """
    s = np.asarray(s, float)  # not clipped: the IMU's finite differences reach just past the ends
    return (1.0 - accel_share) * s + accel_share * s * s


@dataclass(frozen=True)
class LateStanceMotion:
    """The last ``duration_s`` of stance before toe-off, with the toe pivoting at a fixed point.

    Joint angles blend from the start to the end values (steady, speeding up slightly): the thigh
    extends (``theta_h`` more negative), the knee flexes and the heel rises (the sole pitch
    ``psi = phi + theta_a`` goes negative, toe down). Time ``t_s`` runs from 0 to ``duration_s``
    (toe-off).

    Examples
    --------
    >>> m = LateStanceMotion()
    >>> s = m.leg_state(m.duration_s)
    >>> round(s.thigh_pitch_rad, 3), round(s.knee_rad, 3), s.stance
    (-0.22, 0.3, True)
    >>> float(m.world_from_camera(0.1)[2, 3]) > 0.3
    True
    """

    duration_s: float = 0.25
    theta_h_start_rad: float = -0.10
    theta_h_end_rad: float = -0.22
    theta_k_start_rad: float = 0.05
    theta_k_end_rad: float = 0.30
    sole_pitch_start_rad: float = -0.05
    sole_pitch_end_rad: float = -0.35
    toe_x_m: float = 0.0
    toe_z_m: float = 0.0
    foot_y_m: float = 0.0
    thigh_roll_rad: float = 0.0
    geometry: LegGeometry = field(default_factory=LegGeometry)
    mount: CameraMount = field(default_factory=CameraMount)

    def __post_init__(self):
        for name in ("duration_s", "theta_h_start_rad", "theta_h_end_rad", "theta_k_start_rad", "theta_k_end_rad",
                     "sole_pitch_start_rad", "sole_pitch_end_rad", "toe_x_m", "toe_z_m", "foot_y_m", "thigh_roll_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"LateStanceMotion.{name}: expected a finite number, got {v!r}")
        if not 0.02 <= self.duration_s <= 1.0:
            raise ValueError(f"LateStanceMotion.duration_s: expected 0.02 to 1.0 s, got {self.duration_s}")
        for name in ("theta_k_start_rad", "theta_k_end_rad"):
            if not 0.0 <= getattr(self, name) <= math.radians(85):
                raise ValueError(f"LateStanceMotion.{name}: expected a knee angle in [0, 85] deg, got {getattr(self, name)}")

    def angles(self, t_s):
        """(theta_h, theta_k, theta_a) in radians at time ``t_s`` (scalar or array)."""
        b = _blend(np.asarray(t_s, float) / self.duration_s)
        th = self.theta_h_start_rad + b * (self.theta_h_end_rad - self.theta_h_start_rad)
        tk = self.theta_k_start_rad + b * (self.theta_k_end_rad - self.theta_k_start_rad)
        psi = self.sole_pitch_start_rad + b * (self.sole_pitch_end_rad - self.sole_pitch_start_rad)
        return th, tk, psi - (th - tk)

    def leg_state(self, t_s: float, timestamp_s: float | None = None) -> LegState:
        """The exact leg state at ``t_s`` (stance, ground reaction force falling towards toe-off)."""
        th, tk, ta = (float(v) for v in self.angles(t_s))
        grf = 700.0 * (1.0 - 0.8 * float(_blend(t_s / self.duration_s)))
        return LegState(timestamp_s=float(t_s if timestamp_s is None else timestamp_s), stance=True,
                        thigh_pitch_rad=th, thigh_roll_rad=self.thigh_roll_rad, knee_rad=tk, ankle_rad=ta,
                        grf_n=grf, toe_x_m=self.toe_x_m, toe_z_m=self.toe_z_m, foot_y_m=self.foot_y_m)

    def world_from_camera(self, t_s: float) -> np.ndarray:
        """Exact camera pose (4x4 ``world_from_camera``) at ``t_s``."""
        th, tk, ta = (float(v) for v in self.angles(t_s))
        return world_from_camera_leg(th, tk, ta, (self.toe_x_m, self.toe_z_m), self.foot_y_m,
                                     self.thigh_roll_rad, self.geometry, self.mount)

    def heel_xz(self, t_s: float) -> np.ndarray:
        th, tk, ta = (float(v) for v in self.angles(t_s))
        return stance_chain(th, tk, ta, (self.toe_x_m, self.toe_z_m), self.geometry).heel


# ----------------------------------------------------------------------------- IMU
@dataclass(frozen=True)
class BMI055:
    """D435i IMU (Bosch BMI055) sample rates and errors.

    Noise densities from the BMI055 datasheet: accelerometer 150 ug/sqrt(Hz), gyro
    0.014 deg/s/sqrt(Hz); the per-sample standard deviation is density * sqrt(rate / 2). Biases are
    constant over a recording, drawn per recording with the given standard deviations (a unit after
    the SDK's IMU calibration; an uncalibrated one can be several times worse).
    """

    accel_rate_hz: float = 250.0
    gyro_rate_hz: float = 400.0
    accel_noise_density: float = 150e-6 * GRAVITY_M_S2  # m/s^2/sqrt(Hz)
    gyro_noise_density: float = math.radians(0.014)  # rad/s/sqrt(Hz)
    accel_bias_std_m_s2: float = 0.10
    gyro_bias_std_rad_s: float = math.radians(0.3)

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"BMI055.{name}: expected a finite number >= 0, got {v!r}")
        if self.accel_rate_hz <= 0 or self.gyro_rate_hz <= 0:
            raise ValueError("BMI055: sample rates must be > 0")

    @property
    def accel_noise_std_m_s2(self) -> float:
        return self.accel_noise_density * math.sqrt(self.accel_rate_hz / 2)

    @property
    def gyro_noise_std_rad_s(self) -> float:
        return self.gyro_noise_density * math.sqrt(self.gyro_rate_hz / 2)

    @classmethod
    def ideal(cls) -> "BMI055":
        return cls(accel_noise_density=0.0, gyro_noise_density=0.0, accel_bias_std_m_s2=0.0, gyro_bias_std_rad_s=0.0)


def _rot_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (small and moderate angles)."""
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    a = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if a < 1e-9:
        return v / 2
    return v * a / (2 * math.sin(a))


def imu_truth(motion: LateStanceMotion, t_s: np.ndarray, h_s: float = 1e-4):
    """Exact specific force and angular rate in the camera optical frame at times ``t_s``.

    Returns
    -------
    accel : (N, 3) float64, m/s^2, camera frame (``R^T (a_world - g_world)``)
    gyro : (N, 3) float64, rad/s, camera frame
    """
    t_s = np.atleast_1d(np.asarray(t_s, float))
    g_world = np.array([0.0, 0.0, -GRAVITY_M_S2])
    acc, gyr = [], []
    for t in t_s:
        T0, Tm, Tp = motion.world_from_camera(t), motion.world_from_camera(t - h_s), motion.world_from_camera(t + h_s)
        a_world = (Tp[:3, 3] - 2 * T0[:3, 3] + Tm[:3, 3]) / h_s**2
        R = T0[:3, :3]
        acc.append(R.T @ (a_world - g_world))
        # body rate: R(t-h)^T R(t+h) = exp([w]x 2h) in the camera frame
        gyr.append(_rot_log(Tm[:3, :3].T @ Tp[:3, :3]) / (2 * h_s))
    return np.array(acc), np.array(gyr)


def simulate_imu(motion: LateStanceMotion, t0_s: float, t1_s: float, imu: BMI055, rng: np.random.Generator):
    """Accelerometer and gyro samples over motion time ``[t0_s, t1_s]``.

    Returns
    -------
    accel, gyro : list of (t_s, (3,) float64)
        Motion time in seconds and the sample in the camera optical frame (m/s^2, rad/s), noise and
        the recording's constant bias included.
    accel_bias, gyro_bias : (3,) float64
        The biases drawn for this recording (ground truth).
    """
    accel_bias = rng.normal(0.0, imu.accel_bias_std_m_s2, 3) if imu.accel_bias_std_m_s2 > 0 else np.zeros(3)
    gyro_bias = rng.normal(0.0, imu.gyro_bias_std_rad_s, 3) if imu.gyro_bias_std_rad_s > 0 else np.zeros(3)
    out = []
    for rate, bias, std, pick in ((imu.accel_rate_hz, accel_bias, imu.accel_noise_std_m_s2, 0),
                                  (imu.gyro_rate_hz, gyro_bias, imu.gyro_noise_std_rad_s, 1)):
        n = int(math.floor((t1_s - t0_s) * rate + 1e-9)) + 1
        ts = t0_s + np.arange(n) / rate
        truth = imu_truth(motion, ts)[pick]
        vals = truth + bias + (rng.normal(0.0, std, truth.shape) if std > 0 else 0.0)
        out.append([(float(t), v) for t, v in zip(ts, vals)])
    return out[0], out[1], accel_bias, gyro_bias


# ----------------------------------------------------------------------------- labels
def front_face_pixels(scene: Scene, box: Box, intrinsics: Intrinsics, world_from_camera: np.ndarray,
                      foot_y_m: float = 0.0, strip_half_width_m: float = 0.075,
                      depth_m: np.ndarray | None = None, rays: np.ndarray | None = None) -> int:
    """Pixels of the exact image that land on ``box``'s front face within the foot's strip.

    The label ``in_view`` is ``front_face_pixels(...) >= 20``: the face must be visible, not merely
    inside the frustum.
    """
    if rays is None:
        rays = pixel_rays(intrinsics)
    if depth_m is None:
        depth_m = raycast_depth(scene, intrinsics, world_from_camera, rays=rays)
    T = np.asarray(world_from_camera, float)
    ok = depth_m > 0
    p = (rays[ok] * depth_m[ok, None]) @ T[:3, :3].T + T[:3, 3]
    on = (np.abs(p[:, 0] - box.x_min_m) < 1e-6) & (p[:, 2] > box.z_min_m) & (p[:, 2] < box.z_max_m)
    on &= np.abs(p[:, 1] - foot_y_m) <= strip_half_width_m
    return int(on.sum())


#: Minimum number of front-face pixels in the strip for ``in_view``.
IN_VIEW_MIN_PIXELS = 20


@dataclass(frozen=True)
class Scenario:
    """One synthetic trial: a scene, the late-stance motion that views it, and the exact label.

    ``label`` follows ``datasets/README.md`` (task, obstacle, height_m, front_distance_m, length_m,
    width_m; in_view is computed per frame). ``target`` is the box the label describes (None on
    level ground); other boxes are distractors (beside the walking line, beyond the view).
    """

    scene: Scene
    motion: LateStanceMotion
    task: str
    target: Box | None = None
    kind: str = "box"  # "box", "step", "staircase", "level"
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.task not in ("level", "step_over", "step_on"):
            raise ValueError(f"Scenario.task: expected level, step_over or step_on, got {self.task!r}")
        if (self.task == "level") != (self.target is None):
            raise ValueError("Scenario: a level task has no target box; an obstacle task needs one")

    def label(self, in_view: bool) -> dict:
        toe_x = self.motion.toe_x_m
        if self.target is None:
            d = {"task": "level", "obstacle": False, "height_m": 0.0, "front_distance_m": 0.0,
                 "length_m": 0.0, "width_m": 0.0, "in_view": False}
        else:
            b = self.target
            d = {"task": self.task, "obstacle": True, "height_m": round(b.z_max_m, 6),
                 "front_distance_m": round(b.x_min_m - toe_x, 6), "length_m": round(b.x_max_m - b.x_min_m, 6),
                 "width_m": round(b.y_max_m - b.y_min_m, 6), "in_view": bool(in_view)}
        d["kind"] = self.kind
        d["lateral_offset_m"] = round(0.0 if self.target is None else (self.target.y_min_m + self.target.y_max_m) / 2
                                      - self.motion.foot_y_m, 6)
        d.update({k: v for k, v in self.extra.items()})
        return d


def _draw_motion(rng: np.random.Generator, foot_y_m: float = 0.0, harder: bool = False) -> LateStanceMotion:
    """A late-stance motion with person-to-person and step-to-step variation."""
    j = 2.0 if harder else 1.0
    return LateStanceMotion(
        duration_s=float(rng.uniform(0.2, 0.3)),
        theta_h_start_rad=float(rng.normal(-0.10, 0.02 * j)),
        theta_h_end_rad=float(rng.normal(-0.22, 0.03 * j)),
        theta_k_start_rad=float(np.clip(rng.normal(0.05, 0.02 * j), 0.0, 0.2)),
        theta_k_end_rad=float(np.clip(rng.normal(0.30, 0.05 * j), 0.1, 0.6)),
        sole_pitch_start_rad=float(rng.normal(-0.05, 0.02 * j)),
        sole_pitch_end_rad=float(rng.normal(-0.35, 0.04 * j)),
        foot_y_m=float(foot_y_m),
        thigh_roll_rad=float(rng.normal(0.0, 0.02 * j)),
    )


def draw_scenario(preset: str, rng: np.random.Generator) -> Scenario:
    """Draw one scenario of a preset.

    ``paper``: the paper's experiment: level ground, step-overs of 4, 8 and 16 cm boxes and step-ons
    of a 16 cm box, the front face 15 to 70 cm ahead of the toe (probabilities 0.35 / 0.45 / 0.20).
    ``wide``: obstacles of 1 to 25 cm at 10 to 150 cm, lateral offsets, distractor boxes beside the
    walking line and beyond the view, steps and staircases.

    Examples
    --------
    >>> s = draw_scenario("paper", np.random.default_rng(3))
    >>> s.task in ("level", "step_over", "step_on")
    True
    """
    if preset == "paper":
        motion = _draw_motion(rng)
        r = rng.random()
        if r < 0.35:
            return Scenario(Scene(), motion, "level", None, "level")
        d = float(rng.uniform(0.15, 0.70))
        if r < 0.80:
            h = float(rng.choice([0.04, 0.08, 0.16]))
            box = Box.on_ground(front_m=motion.toe_x_m + d, length_m=float(rng.uniform(0.10, 0.20)),
                                width_m=float(rng.uniform(0.40, 0.60)), height_m=h,
                                y_center_m=float(rng.normal(0.0, 0.03)))
            return Scenario(Scene((box,)), motion, "step_over", box, "box")
        box = Box.on_ground(front_m=motion.toe_x_m + d, length_m=float(rng.uniform(0.40, 0.60)),
                            width_m=float(rng.uniform(0.50, 0.70)), height_m=0.16,
                            y_center_m=float(rng.normal(0.0, 0.03)))
        return Scenario(Scene((box,)), motion, "step_on", box, "box")
    if preset == "wide":
        foot_y = float(rng.normal(0.0, 0.03))
        motion = _draw_motion(rng, foot_y, harder=True)
        distractors = []
        for _ in range(int(rng.integers(0, 3))):
            side = 1 if rng.random() < 0.5 else -1
            if rng.random() < 0.5:  # beside the walking line, outside the foot's strip
                yc = foot_y + side * float(rng.uniform(0.30, 0.60))
                fx = float(rng.uniform(0.1, 1.2))
            else:  # beyond the view
                yc = foot_y + float(rng.normal(0.0, 0.3))
                fx = float(rng.uniform(1.8, 3.0))
            distractors.append(Box.on_ground(fx, float(rng.uniform(0.1, 0.4)), float(rng.uniform(0.1, 0.3)),
                                             float(rng.uniform(0.01, 0.25)), yc))
        nd = len(distractors)
        r = rng.random()
        if r < 0.25:
            return Scenario(Scene(tuple(distractors)), motion, "level", None, "level", {"n_distractors": nd})
        d = float(rng.uniform(0.10, 1.50))
        h = float(rng.uniform(0.01, 0.25))
        if r < 0.80:
            length = float(rng.uniform(0.05, 0.40))
            width = float(rng.uniform(0.20, 0.80))
            # lateral offset: partly across the line, the foot's strip always meets the box
            yc = foot_y + float(rng.uniform(-1, 1)) * max(0.0, width / 2 - 0.08)
            box = Box.on_ground(motion.toe_x_m + d, length, width, h, yc)
            task = "step_over" if length < 0.30 else "step_on"
            return Scenario(Scene((box, *distractors)), motion, task, box, "box", {"n_distractors": nd})
        if r < 0.90:
            box = Box.on_ground(motion.toe_x_m + d, 2.0, 1.0, min(h, 0.20), foot_y)
            return Scenario(Scene((box, *distractors)), motion, "step_on", box, "step", {"n_distractors": nd})
        n = int(rng.integers(2, 5))
        rise = float(rng.uniform(0.12, 0.19))
        tread = float(rng.uniform(0.25, 0.32))
        steps = staircase(motion.toe_x_m + d, n, rise, tread, width_m=1.0, y_center_m=foot_y)
        first = Box(steps[0].x_min_m, steps[0].x_min_m + tread, steps[0].y_min_m, steps[0].y_max_m, rise)
        return Scenario(Scene((*steps, *distractors)), motion, "step_on", first, "staircase",
                        {"n_steps": n, "rise_m": round(rise, 6), "tread_m": round(tread, 6), "n_distractors": nd})
    raise ValueError(f"preset: expected 'paper' or 'wide', got {preset!r}")


# ----------------------------------------------------------------------------- rendering a trial
@dataclass(frozen=True)
class SimFrame:
    """One simulated depth frame and its exact ground truth."""

    timestamp_s: float
    depth_counts: np.ndarray
    world_from_camera: np.ndarray
    leg_true: LegState
    leg_measured: LegState
    in_view: bool
    front_face_pixels: int
    max_elevation_in_view_m: float = 0.0


def max_elevation_in_view(depth_m: np.ndarray, rays: np.ndarray, world_from_camera: np.ndarray, toe_x_m: float,
                          foot_y_m: float, strip_half_width_m: float = 0.075, reach_m: float = 1.5) -> float:
    """Highest exact surface point in the foot's strip within ``reach_m`` ahead of the toe (metres).

    For a staircase this is the top of the highest step in view, which is what the paper's maximum
    elevation ``z_m'`` measures; the label's ``height_m`` stays the first step's height.
    """
    ok = depth_m > 0
    T = np.asarray(world_from_camera, float)
    p = (rays[ok] * depth_m[ok, None]) @ T[:3, :3].T + T[:3, 3]
    m = (np.abs(p[:, 1] - foot_y_m) <= strip_half_width_m) & (p[:, 0] >= toe_x_m) & (p[:, 0] <= toe_x_m + reach_m)
    return float(p[m, 2].max()) if m.any() else 0.0


@dataclass(frozen=True)
class SimTrial:
    """A stretch of late stance as a D435i records it, with ground truth. All data synthetic."""

    scenario: Scenario
    intrinsics: Intrinsics
    fps: int
    frames: tuple
    accel: list
    gyro: list
    accel_bias: np.ndarray
    gyro_bias: np.ndarray
    imu: BMI055
    device_t0_s: float


@dataclass(frozen=True)
class LegSensorNoise:
    """Errors of the prosthesis's own state estimate (thigh IMU, joint encoders) for the ``leg`` pose.

    Biases are constant over a trial (IMU mounting and drift); the noise is per sample.
    """

    thigh_pitch_bias_std_rad: float = math.radians(0.5)
    thigh_roll_bias_std_rad: float = math.radians(0.5)
    thigh_noise_std_rad: float = math.radians(0.1)
    knee_noise_std_rad: float = math.radians(0.1)
    ankle_noise_std_rad: float = math.radians(0.2)


def simulate_trial(scenario: Scenario, rng: np.random.Generator, *, n_frames: int = 6, fps: int = 30,
                   intrinsics: Intrinsics | None = None, noise: D435Noise = D435Noise(),
                   imu: BMI055 = BMI055(), leg_noise: LegSensorNoise = LegSensorNoise(),
                   rays: np.ndarray | None = None) -> SimTrial:
    """Render the last ``n_frames`` depth frames before toe-off plus the IMU samples over them.

    Frames are spaced ``1/fps`` apart and end at toe-off; the IMU covers the same stretch. The
    device clock starts at a random offset (as a real device's does).
    """
    intr = intrinsics or Intrinsics.d435_default()
    if not isinstance(n_frames, int) or n_frames < 1:
        raise ValueError(f"n_frames: expected an integer >= 1, got {n_frames!r}")
    if fps not in (6, 15, 30, 60, 90):
        raise ValueError(f"fps: expected a D435 depth rate (6, 15, 30, 60, 90), got {fps!r}")
    m = scenario.motion
    span = (n_frames - 1) / fps
    if span > m.duration_s:
        raise ValueError(f"n_frames: {n_frames} frames at {fps} fps span {span:.3f} s, longer than the "
                         f"late-stance stretch ({m.duration_s:.3f} s)")
    if rays is None:
        rays = pixel_rays(intr)
    device_t0 = float(rng.uniform(10.0, 1000.0))
    t_first = m.duration_s - span
    pb = rng.normal(0, leg_noise.thigh_pitch_bias_std_rad)
    rb = rng.normal(0, leg_noise.thigh_roll_bias_std_rad)
    frames = []
    for i in range(n_frames):
        t = t_first + i / fps
        T = m.world_from_camera(t)
        exact = raycast_depth(scenario.scene, intr, T, rays=rays)
        counts = apply_d435_noise(exact, intr, noise, rng)
        truth = m.leg_state(t, timestamp_s=device_t0 + t)
        meas = replace(truth,
                       thigh_pitch_rad=truth.thigh_pitch_rad + pb + rng.normal(0, leg_noise.thigh_noise_std_rad),
                       thigh_roll_rad=truth.thigh_roll_rad + rb + rng.normal(0, leg_noise.thigh_noise_std_rad),
                       knee_rad=truth.knee_rad + rng.normal(0, leg_noise.knee_noise_std_rad),
                       ankle_rad=truth.ankle_rad + rng.normal(0, leg_noise.ankle_noise_std_rad))
        npx, zmax = 0, 0.0
        if scenario.target is not None:
            npx = front_face_pixels(scenario.scene, scenario.target, intr, T, m.foot_y_m, depth_m=exact, rays=rays)
            zmax = max_elevation_in_view(exact, rays, T, m.toe_x_m, m.foot_y_m)
        frames.append(SimFrame(device_t0 + t, counts, T, truth, meas, npx >= IN_VIEW_MIN_PIXELS, npx, zmax))
    accel, gyro, ab, gb = simulate_imu(m, t_first, m.duration_s, imu, rng)
    accel = [(device_t0 + t, v) for t, v in accel]
    gyro = [(device_t0 + t, v) for t, v in gyro]
    return SimTrial(scenario, intr, fps, tuple(frames), accel, gyro, ab, gb, imu, device_t0)
