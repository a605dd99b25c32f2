"""Leg geometry, the stance leg's kinematic chain and the camera's mount on the thigh side.

Conventions (``docs/conventions.md``): world frame O has x forward, y left, z up, z = 0 on the
ground under the stance foot. Sagittal angles: hip (thigh) angle ``theta_h`` from the world vertical,
flexion positive; knee ``theta_k`` flexion positive (0 straight); shank angle from vertical
``phi = theta_h - theta_k``; ankle ``theta_a`` dorsiflexion positive, 0 = foot perpendicular to the
shank, so the sole's pitch (toe up positive) is ``psi = phi + theta_a``.

The thigh frame T has its origin at the knee, z along the thigh towards the hip, x forward and y to
the left when the thigh is vertical. The camera's calibrated extrinsic ``thigh_from_camera`` is
fixed in T.

Both perception (camera pose from the leg) and control (the two-link swing model) use
:class:`LegGeometry`; it lives here because ``perception`` never imports ``control``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Body height the default geometry is scaled for (metres).
DEFAULT_BODY_HEIGHT_M = 1.75


@dataclass(frozen=True)
class LegGeometry:
    """Sagittal prosthesis geometry (metres).

    Defaults: Winter's segment fractions of body height for a 1.75 m user (D. A. Winter,
    *Biomechanics and Motor Control of Human Movement*, 4th ed., Wiley 2009, Table 4.1): thigh
    0.245 H = 0.429, shank 0.246 H = 0.431, ankle height 0.039 H = 0.068, foot length
    0.152 H = 0.266 split 3:1 in front of and behind the ankle (toe 0.200, heel 0.066).

    Examples
    --------
    >>> g = LegGeometry()
    >>> round(g.thigh_length_m, 3), round(g.leg_length_m, 3)
    (0.429, 0.927)
    """

    thigh_length_m: float = 0.245 * DEFAULT_BODY_HEIGHT_M
    shank_length_m: float = 0.246 * DEFAULT_BODY_HEIGHT_M
    ankle_height_m: float = 0.039 * DEFAULT_BODY_HEIGHT_M
    toe_length_m: float = 0.75 * 0.152 * DEFAULT_BODY_HEIGHT_M
    heel_length_m: float = 0.25 * 0.152 * DEFAULT_BODY_HEIGHT_M

    def __post_init__(self):
        for name in ("thigh_length_m", "shank_length_m", "ankle_height_m", "toe_length_m", "heel_length_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v < 2.0):
                raise ValueError(f"LegGeometry.{name}: expected a length in [0, 2) m, got {v!r}")
        if self.thigh_length_m <= 0 or self.shank_length_m <= 0:
            raise ValueError("LegGeometry: thigh_length_m and shank_length_m must be > 0")

    @classmethod
    def for_body_height(cls, body_height_m: float) -> "LegGeometry":
        h = float(body_height_m)
        if not 1.0 <= h <= 2.3:
            raise ValueError(f"body_height_m: expected 1.0 to 2.3 m, got {body_height_m!r}")
        return cls(0.245 * h, 0.246 * h, 0.039 * h, 0.75 * 0.152 * h, 0.25 * 0.152 * h)

    @property
    def leg_length_m(self) -> float:
        """Hip to sole with a straight knee."""
        return self.thigh_length_m + self.shank_length_m + self.ankle_height_m


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


#: Camera optical axes expressed in the thigh frame before the mount's pitch: optical z forward
#: (T x), optical x right (-T y), optical y down (-T z).
_THIGH_FROM_OPTICAL0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraMount:
    """Where the camera sits on the thigh-side adapter (a calibrated extrinsic).

    Parameters
    ----------
    forward_m, left_m, up_m : float
        Camera origin in the thigh frame T (origin at the knee): forward of the thigh axis, to the
        left (negative = the lateral side of a right prosthesis), and up along the thigh.
    pitch_down_rad : float
        Optical axis pitched down from the thigh's forward axis.
    roll_rad, yaw_rad : float
        Small mounting rotations about the optical axis and the thigh axis.

    The default points the optical axis about 57 deg below the horizontal in late stance, so that
    the frame's upper edge meets the ground about 1 m ahead of the toe, as in the paper.
    """

    forward_m: float = 0.07
    left_m: float = -0.09
    up_m: float = 0.06
    pitch_down_rad: float = math.radians(45.0)
    roll_rad: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self):
        for name in ("forward_m", "left_m", "up_m", "pitch_down_rad", "roll_rad", "yaw_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"CameraMount.{name}: expected a finite number, got {v!r}")
        if not -0.5 < self.pitch_down_rad < math.pi / 2:
            raise ValueError(f"CameraMount.pitch_down_rad: expected -0.5 to pi/2 rad, got {self.pitch_down_rad}")

    def thigh_from_camera(self) -> np.ndarray:
        """4x4 taking camera optical-frame points to the thigh frame."""
        T = np.eye(4)
        T[:3, :3] = rot_z(self.yaw_rad) @ rot_y(self.pitch_down_rad) @ _THIGH_FROM_OPTICAL0 @ rot_z(self.roll_rad)
        T[:3, 3] = (self.forward_m, self.left_m, self.up_m)
        return T


@dataclass(frozen=True)
class StanceChain:
    """Sagittal joint positions of the stance leg, world frame (x, z), metres."""

    toe: np.ndarray
    heel: np.ndarray
    sole: np.ndarray
    ankle: np.ndarray
    knee: np.ndarray
    hip: np.ndarray


def stance_chain(theta_h_rad: float, theta_k_rad: float, theta_a_rad: float, toe_xz_m,
                 geometry: LegGeometry = LegGeometry()) -> StanceChain:
    """Positions of the stance leg's joints from the toe contact upwards.

    Parameters
    ----------
    theta_h_rad, theta_k_rad, theta_a_rad : float
        Thigh from vertical (flexion +), knee flexion, ankle dorsiflexion (0 = perpendicular).
    toe_xz_m : (2,) float
        Toe position in the world frame (x, z), metres.

    Examples
    --------
    Straight vertical leg, foot flat (ankle dorsiflexed by 0), toe at the origin:

    >>> c = stance_chain(0.0, 0.0, 0.0, (0.0, 0.0))
    >>> np.round(c.hip, 3)
    array([-0.199,  0.928])
    """
    g = geometry
    phi = theta_h_rad - theta_k_rad
    psi = phi + theta_a_rad
    toe = np.asarray(toe_xz_m, dtype=np.float64)
    f = np.array([math.cos(psi), math.sin(psi)])
    sole = toe - g.toe_length_m * f
    heel = sole - g.heel_length_m * f
    ankle = sole - g.ankle_height_m * np.array([math.sin(psi), -math.cos(psi)])
    knee = ankle - g.shank_length_m * np.array([math.sin(phi), -math.cos(phi)])
    hip = knee - g.thigh_length_m * np.array([math.sin(theta_h_rad), -math.cos(theta_h_rad)])
    return StanceChain(toe=toe, heel=heel, sole=sole, ankle=ankle, knee=knee, hip=hip)


def world_from_thigh_rotation(theta_h_rad: float, roll_rad: float = 0.0) -> np.ndarray:
    """Thigh orientation from the IMU's pitch (= hip angle, flexion +) and roll (about world x).

    Flexion turns the thigh's z axis (knee to hip) backwards: a rotation of ``-theta_h`` about y.
    Roll is right-handed about world x: positive lifts the thigh's left side.

    Examples
    --------
    >>> R = world_from_thigh_rotation(0.0, 0.1)
    >>> bool(R[2, 1] > 0)  # the thigh's left axis (y) points up a little
    True
    """
    return rot_x(roll_rad) @ rot_y(-theta_h_rad)


def world_from_camera_leg(theta_h_rad: float, theta_k_rad: float, theta_a_rad: float, toe_xz_m,
                          foot_y_m: float = 0.0, roll_rad: float = 0.0,
                          geometry: LegGeometry = LegGeometry(), mount: CameraMount = CameraMount(),
                          world_from_thigh_rot: np.ndarray | None = None) -> np.ndarray:
    """Camera pose from the stance leg's state: the 4x4 ``world_from_camera``.

    The joint positions follow the sagittal chain at ``y = foot_y_m``; the thigh's orientation (from
    pitch and roll, or a full rotation matrix from the IMU quaternion) carries the camera mount.

    Examples
    --------
    >>> T = world_from_camera_leg(-0.2, 0.3, 0.1, (0.0, 0.0))
    >>> T.shape, bool(T[2, 3] > 0.3)
    ((4, 4), True)
    """
    chain = stance_chain(theta_h_rad, theta_k_rad, theta_a_rad, toe_xz_m, geometry)
    R = world_from_thigh_rotation(theta_h_rad, roll_rad) if world_from_thigh_rot is None else np.asarray(world_from_thigh_rot, float)
    world_from_thigh = np.eye(4)
    world_from_thigh[:3, :3] = R
    world_from_thigh[:3, 3] = (chain.knee[0], foot_y_m, chain.knee[1])
    return world_from_thigh @ mount.thigh_from_camera()


def quat_wxyz_to_matrix(q) -> np.ndarray:
    """Rotation matrix from a unit quaternion in (w, x, y, z) order (scalar first).

    Examples
    --------
    >>> np.allclose(quat_wxyz_to_matrix([1, 0, 0, 0]), np.eye(3))
    True
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"quaternion: expected 4 finite numbers (w, x, y, z), got {q!r}")
    n = np.linalg.norm(q)
    if not 0.9 < n < 1.1:
        raise ValueError(f"quaternion: expected unit norm (w, x, y, z), got norm {n:.3f}")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def thigh_pitch_from_rotation(R: np.ndarray) -> float:
    """Hip angle (flexion +) of a thigh orientation: the sagittal tilt of its z axis."""
    z = np.asarray(R)[:, 2]
    return math.atan2(-z[0], z[2])


@dataclass(frozen=True)
class LegState:
    """The prosthesis leg's state at one instant, as the controller sends it (``SSLG`` message).

    Parameters
    ----------
    timestamp_s : float
        Controller clock, seconds.
    stance : bool
        Prosthesis foot on the ground (ground reaction force above the threshold T).
    thigh_pitch_rad : float
        Hip angle theta_h from the thigh IMU (flexion +).
    thigh_roll_rad : float
        Thigh roll: right-handed rotation about the world x axis (forward), so positive lifts the
        thigh's left side and lowers its right side.
    knee_rad : float
        Knee flexion theta_k (0 straight).
    ankle_rad : float
        Ankle dorsiflexion theta_a (0 = perpendicular to the shank).
    grf_n : float
        Prosthesis ground reaction force, newtons.
    toe_x_m, toe_z_m : float
        Prosthesis toe in the world frame.
    foot_y_m : float
        Lateral position of the foot's sagittal plane (world y).

    Examples
    --------
    >>> s = LegState(0.0, True, -0.2, 0.0, 0.3, 0.1, 600.0, 0.0, 0.0)
    >>> bool(world_from_camera_leg(s.thigh_pitch_rad, s.knee_rad, s.ankle_rad, (s.toe_x_m, s.toe_z_m))[2, 3] > 0)
    True
    """

    timestamp_s: float
    stance: bool
    thigh_pitch_rad: float
    thigh_roll_rad: float
    knee_rad: float
    ankle_rad: float
    grf_n: float
    toe_x_m: float
    toe_z_m: float
    foot_y_m: float = 0.0

    def __post_init__(self):
        for name in ("timestamp_s", "thigh_pitch_rad", "thigh_roll_rad", "knee_rad", "ankle_rad", "grf_n",
                     "toe_x_m", "toe_z_m", "foot_y_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v)):
                raise ValueError(f"LegState.{name}: expected a finite number, got {v!r}")
        if abs(self.thigh_pitch_rad) > math.pi / 2 or abs(self.thigh_roll_rad) > math.pi / 2:
            raise ValueError(f"LegState: thigh pitch/roll beyond +-90 deg: {self.thigh_pitch_rad}, {self.thigh_roll_rad}")
        if not -0.2 <= self.knee_rad <= math.radians(120):
            raise ValueError(f"LegState.knee_rad: expected -0.2 to 2.09 rad, got {self.knee_rad}")

    def world_from_camera(self, geometry: LegGeometry = LegGeometry(), mount: CameraMount = CameraMount()) -> np.ndarray:
        """Camera pose implied by this state (see :func:`world_from_camera_leg`)."""
        return world_from_camera_leg(self.thigh_pitch_rad, self.knee_rad, self.ankle_rad,
                                     (self.toe_x_m, self.toe_z_m), self.foot_y_m, self.thigh_roll_rad,
                                     geometry, mount)

    def to_dict(self) -> dict:
        return {k: (bool(v) if k == "stance" else float(v)) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict) -> "LegState":
        if not isinstance(d, dict):
            raise ValueError(f"leg state: expected a JSON object, got {type(d).__name__}")
        names = [f for f in cls.__dataclass_fields__]
        required = [n for n in names if n not in ("foot_y_m",)]
        missing = [n for n in required if n not in d]
        if missing:
            raise ValueError(f"leg state: missing field(s) {missing}")
        return cls(**{n: (bool(d[n]) if n == "stance" else float(d[n])) for n in names if n in d})
