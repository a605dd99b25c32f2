"""Transform to the world frame O: where the camera is, from one of several pose sources.

World frame O (``docs/conventions.md``): x forward, y left, z up, z = 0 the ground under the stance
foot. Every source returns ``world_from_camera``, the 4x4 matrix taking camera optical-frame points
to O.

Sources:

(a) :func:`world_from_camera_explicit`: a given 4x4 matrix (checked) or a JSON pose file
    (:func:`load_pose_json`).
(b) :func:`world_from_camera_from_leg`: the leg's state (thigh IMU pitch/roll or quaternion,
    knee and ankle angles, the stance toe's contact point) through the prosthesis geometry and the
    camera's calibrated mount on the thigh (thin over :mod:`perception.leg`).
(c) :func:`world_from_camera_from_accel`: a D435i accelerometer sample gives pitch and roll (it
    reads the reaction to gravity, about (0, -9.8, 0) m/s^2 when the camera looks horizontally);
    the camera height comes from a RANSAC ground-plane fit (Open3D ``segment_plane``); world x is
    the optical axis projected on the ground, and the origin is the camera's ground projection.
(d) :func:`refine_with_ground`: corrects (b) or (c) with the ground plane near the foot, since a
    real IMU mount is off by a degree or two.

What happens when an input is missing: (b) without a quaternion uses pitch and roll; (c) and (d)
raise :class:`GroundPlaneError` when no ground plane is found, and the caller keeps its previous
pose source (the pipeline itself never guesses a pose).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .jsonio import load_json
from .leg import CameraMount, LegGeometry, LegState, quat_wxyz_to_matrix, thigh_pitch_from_rotation, world_from_camera_leg

#: Standard gravity (m/s^2).
G_MPS2 = 9.80665


class GroundPlaneError(ValueError):
    """No plausible ground plane in the points (too few points, or no plane near horizontal)."""


# ----------------------------------------------------------------------------- (a) explicit
def pose_problem(world_from_camera: np.ndarray, rigid_tol: float = 1e-3) -> str | None:
    """Why a pose cannot be used at run time, or None if it can.

    Raises ValueError for a wrong shape (a programming error); returns ``"nan_pose"`` for
    non-finite entries, ``"pose_not_rigid"`` when the rotation is not orthonormal with det +1 or the
    last row is not (0, 0, 0, 1), ``"camera_below_floor"`` when the camera is not above z = 0.

    Examples
    --------
    >>> T = np.eye(4); T[2, 3] = 0.5
    >>> pose_problem(T) is None, pose_problem(np.full((4, 4), np.nan))
    (True, 'nan_pose')
    """
    T = np.asarray(world_from_camera, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"world_from_camera: expected shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        return "nan_pose"
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > rigid_tol or np.linalg.det(R) < 0
            or np.abs(T[3] - (0, 0, 0, 1)).max() > 1e-9):
        return "pose_not_rigid"
    if T[2, 3] <= 0:
        return "camera_below_floor"
    return None


def world_from_camera_explicit(matrix) -> np.ndarray:
    """Check and return an explicit 4x4 camera-to-world matrix (float64 copy).

    Raises
    ------
    ValueError
        Naming what is wrong: shape, non-finite entries, not a rigid transform, camera below the floor.

    Examples
    --------
    >>> T = world_from_camera_explicit([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.6], [0, 0, 0, 1]])
    >>> float(T[2, 3])
    0.6
    """
    T = np.array(matrix, dtype=np.float64)
    problem = pose_problem(T)
    if problem is not None:
        raise ValueError(f"world_from_camera: {problem.replace('_', ' ')} (got {T.tolist()})")
    return T


def load_pose_json(path) -> np.ndarray:
    """Read a pose file: a JSON list of 4 rows, or an object with ``T_world_camera`` (same layout).

    Errors name the file and the problem.
    """
    path = Path(path)
    d = load_json(path, "pose file")
    if isinstance(d, dict):
        if "T_world_camera" not in d:
            raise ValueError(f"pose file {path}: expected a list of 4 rows or an object with 'T_world_camera', "
                             f"got keys {sorted(d)}")
        d = d["T_world_camera"]
    try:
        return world_from_camera_explicit(d)
    except (ValueError, TypeError) as e:
        raise ValueError(f"pose file {path}: {e}") from None


# ----------------------------------------------------------------------------- (b) the leg
def world_from_camera_from_leg(leg_state: LegState, geometry: LegGeometry = LegGeometry(),
                               mount: CameraMount = CameraMount(), *, thigh_quat_wxyz=None) -> np.ndarray:
    """Camera pose from the stance leg: thigh orientation, knee and ankle, toe contact, camera mount.

    Parameters
    ----------
    leg_state : LegState
        Thigh pitch (hip angle) and roll, knee and ankle angles, the stance toe's contact point
        (``toe_x_m``, ``toe_z_m``) and the foot's sagittal plane ``foot_y_m``.
    geometry : LegGeometry
    mount : CameraMount
        The calibrated extrinsic ``thigh_from_camera``.
    thigh_quat_wxyz : (4,) float, optional
        The thigh IMU's full orientation (w, x, y, z), world from thigh; when given it replaces pitch
        and roll for the camera's orientation, and its sagittal tilt replaces the pitch in the chain.

    Returns
    -------
    world_from_camera : (4, 4) float64

    Examples
    --------
    >>> s = LegState(0.0, True, -0.2, 0.0, 0.15, 0.2, 600.0, 0.0, 0.0)
    >>> T = world_from_camera_from_leg(s)
    >>> T.shape, bool(0.3 < T[2, 3] < 1.0)
    ((4, 4), True)
    """
    theta_h = leg_state.thigh_pitch_rad
    R = None
    if thigh_quat_wxyz is not None:
        R = quat_wxyz_to_matrix(thigh_quat_wxyz)
        theta_h = thigh_pitch_from_rotation(R)
    return world_from_camera_leg(theta_h, leg_state.knee_rad, leg_state.ankle_rad,
                                 (leg_state.toe_x_m, leg_state.toe_z_m), leg_state.foot_y_m,
                                 leg_state.thigh_roll_rad, geometry, mount, world_from_thigh_rot=R)


def thigh_quat_from_pitch_roll(pitch_rad: float, roll_rad: float = 0.0) -> np.ndarray:
    """The (w, x, y, z) quaternion of the thigh orientation that :mod:`perception.leg` builds from pitch and roll."""
    # world_from_thigh = rot_x(roll) @ rot_y(-pitch)
    qy = np.array([math.cos(-pitch_rad / 2), 0.0, math.sin(-pitch_rad / 2), 0.0])
    qx = np.array([math.cos(roll_rad / 2), math.sin(roll_rad / 2), 0.0, 0.0])
    w1, x1, y1, z1 = qx
    w2, x2, y2, z2 = qy
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


# ----------------------------------------------------------------------------- (c) accelerometer
def rotation_from_accel(accel_camera_mps2) -> np.ndarray:
    """World-from-camera rotation from one accelerometer sample (camera frame, m/s^2).

    The accelerometer at rest reads the reaction to gravity, i.e. world up expressed in the camera
    frame; world x is the optical axis projected on the ground (yaw is unobservable from gravity).

    Examples
    --------
    Camera looking horizontally (D435i convention):

    >>> np.round(rotation_from_accel([0.0, -9.8, 0.0]), 6).tolist()
    [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    """
    a = np.asarray(accel_camera_mps2, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"accel_camera_mps2: expected 3 finite numbers (m/s^2, camera frame), got {a!r}")
    n = np.linalg.norm(a)
    if not 0.5 * G_MPS2 <= n <= 1.5 * G_MPS2:
        raise ValueError(f"accel_camera_mps2: expected a magnitude near g = 9.81 m/s^2 (camera at rest), got {n:.2f}")
    up = a / n
    f = np.array([0.0, 0.0, 1.0]) - up[2] * up
    if np.linalg.norm(f) < 0.05:
        raise ValueError("accel_camera_mps2: the optical axis is within 3 deg of vertical, so world x "
                         "(the optical axis projected on the ground) is undefined")
    x = f / np.linalg.norm(f)
    y = np.cross(up, x)
    return np.stack([x, y, up])


def fit_ground_plane(points: np.ndarray, up: np.ndarray, distance_threshold_m: float = 0.01,
                     max_tilt_rad: float = math.radians(20.0), num_iterations: int = 500,
                     max_points: int = 20000, max_planes: int = 3, seed: int = 0):
    """RANSAC ground plane (Open3D ``segment_plane``) whose normal is within ``max_tilt_rad`` of ``up``.

    The largest plane is tried first; if it is not near horizontal (a wall, a box's front), its
    inliers are removed and the next plane is tried, up to ``max_planes``.

    Parameters
    ----------
    points : (N, 3) float, metres, any frame
    up : (3,) float, the expected up direction in the same frame

    Returns
    -------
    normal : (3,) float64, unit, pointing along ``up``
    offset : float, the plane is ``normal . p + offset = 0``
    inliers : (M,) int, indices into ``points``

    Raises
    ------
    GroundPlaneError
    """
    import open3d as o3d

    p = np.asarray(points, dtype=np.float64)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < 100:
        raise GroundPlaneError(f"ground plane: expected at least 100 points, got {len(p)}")
    idx = np.arange(len(p))
    if len(p) > max_points:
        idx = np.random.default_rng(seed).choice(len(p), max_points, replace=False)
    o3d.utility.random.seed(seed)
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    remaining = idx
    for _ in range(max_planes):
        if len(remaining) < 100:
            break
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p[remaining]))
        model, inl = pcd.segment_plane(distance_threshold=distance_threshold_m, ransac_n=3,
                                       num_iterations=num_iterations)
        n = np.asarray(model[:3], dtype=np.float64)
        off = float(model[3])
        norm = np.linalg.norm(n)
        n, off = n / norm, off / norm
        if n @ up < 0:
            n, off = -n, -off
        inl = np.asarray(inl, dtype=np.int64)
        if math.acos(min(1.0, float(n @ up))) <= max_tilt_rad and len(inl) >= 50:
            # all points of the full cloud on that plane, not only the sampled ones
            d = p @ n + off
            return n, off, np.flatnonzero(np.abs(d) <= distance_threshold_m)
        remaining = np.delete(remaining, inl)
    raise GroundPlaneError(f"ground plane: no plane within {math.degrees(max_tilt_rad):.0f} deg of horizontal "
                           f"among the {max_planes} largest")


def world_from_camera_from_accel(accel_camera_mps2, points_camera: np.ndarray, *, distance_threshold_m: float = 0.01,
                                 max_tilt_rad: float = math.radians(20.0), seed: int = 0) -> np.ndarray:
    """Camera pose from an accelerometer sample (pitch, roll) and the ground plane (height).

    Parameters
    ----------
    accel_camera_mps2 : (3,) float
        Accelerometer in the camera optical frame, m/s^2 (D435i: about (0, -9.8, 0) looking horizontally).
    points_camera : (N, 3) float
        Camera-frame points that include the ground (metres).

    Returns
    -------
    world_from_camera : (4, 4) float64
        Rotation from the accelerometer; translation (0, 0, h): the origin is the camera's ground
        projection, h the camera height above the fitted ground (median over the plane's inliers of
        the distance along the accelerometer's up).

    Raises
    ------
    ValueError, GroundPlaneError
    """
    R = rotation_from_accel(accel_camera_mps2)
    p = np.asarray(points_camera, dtype=np.float64)
    _, _, inl = fit_ground_plane(p, R[2], distance_threshold_m, max_tilt_rad, seed=seed)
    h = -float(np.median(p[inl] @ R[2]))
    if not h > 0:
        raise GroundPlaneError(f"ground plane: the camera is not above the fitted ground (height {h:.3f} m)")
    T = np.eye(4)
    T[:3, :3] = R
    T[2, 3] = h
    return T


# ----------------------------------------------------------------------------- (d) refinement
def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector a to unit vector b (Rodrigues)."""
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(a @ b)
    if s < 1e-12:
        return np.eye(3)
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K


def refine_with_ground(world_from_camera: np.ndarray, points_camera: np.ndarray, toe_xz_m=(0.0, 0.0),
                       foot_y_m: float = 0.0, *, x_range_ahead_m=(0.05, 0.6), half_width_m: float = 0.25,
                       z_window_m: float = 0.05, distance_threshold_m: float = 0.005,
                       max_correction_rad: float = math.radians(6.0), seed: int = 0):
    """Correct a pose with the ground plane near the foot.

    The points within ``x_range_ahead_m`` ahead of the toe, ``half_width_m`` of the foot's plane and
    ``z_window_m`` of z = 0 (by the given pose) are fitted with a RANSAC plane; the correction is
    the smallest rotation that makes that plane horizontal, about the plane's point under the toe,
    followed by the shift that puts the plane at z = 0. The toe's (x, y) is unchanged.

    Parameters
    ----------
    world_from_camera : (4, 4) float
        The pose to refine (from the leg or the accelerometer).
    points_camera : (N, 3) float, camera frame, metres

    Returns
    -------
    world_from_camera : (4, 4) float64, refined
    correction_rad : float, the angle of the correction

    Raises
    ------
    GroundPlaneError
        Too few ground points near the foot, or a correction larger than ``max_correction_rad``
        (then the plane is probably not the ground; keep the unrefined pose).
    """
    T = np.asarray(world_from_camera, dtype=np.float64)
    problem = pose_problem(T)
    if problem is not None:
        raise ValueError(f"world_from_camera: {problem.replace('_', ' ')}")
    toe_x = float(toe_xz_m[0])
    pc = np.asarray(points_camera, dtype=np.float64)
    pw = pc @ T[:3, :3].T + T[:3, 3]
    m = ((pw[:, 0] >= toe_x + x_range_ahead_m[0]) & (pw[:, 0] <= toe_x + x_range_ahead_m[1])
         & (np.abs(pw[:, 1] - foot_y_m) <= half_width_m) & (np.abs(pw[:, 2]) <= z_window_m))
    n, off, _ = fit_ground_plane(pw[m], np.array([0.0, 0.0, 1.0]), distance_threshold_m,
                                 max_tilt_rad=max_correction_rad, seed=seed)
    C = _rotation_between(n, np.array([0.0, 0.0, 1.0]))
    # the plane's point under the toe: (toe_x, foot_y, z) with n . p + off = 0
    pivot = np.array([toe_x, foot_y_m, 0.0])
    pivot[2] = -(off + n[0] * pivot[0] + n[1] * pivot[1]) / n[2]
    corr = np.eye(4)
    corr[:3, :3] = C
    corr[:3, 3] = np.array([pivot[0], pivot[1], 0.0]) - C @ pivot
    angle = math.acos(min(1.0, float(n[2])))
    return corr @ T, angle
