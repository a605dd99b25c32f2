"""The rerun debug viewer: what the camera saw, what perception made of it, what the controller did.

This is the only module of the project that imports rerun. It logs plain data (numpy arrays,
:class:`perception.obstacle.ObstacleEstimate`, :class:`perception.leg.StanceChain`, and for the
joint-space view the plain :class:`JointSpaceFrame` and :class:`SwingSeries` records that
``control.view_trial`` fills with control's modules) into one :class:`rerun.RecordingStream`
whose blueprint (:func:`blueprint`) puts four views side by side:

* **3D scene** (``world``): the depth image back-projected through the camera's pose (the raw
  cloud in the world frame), the cropped strip highlighted, the camera frustum, the stance leg's
  segments and the toe, the labelled obstacle boxes.
* **Sagittal elevation map** (``sagittal``): projected strip points, K-means key points, the
  elevation polyline, z_m' and z_m with the delta band, x_c from the toe, the label's true obstacle.
* **Joint space** (``joint``): hip angle horizontal, knee angle vertical, in degrees; M_x^t and
  M_z^t as filled regions at the current time, the trajectory P^t so far coloured by phase, the
  M_x edge at the current knee angle and the tangent of M_z's boundary used in phase two.
* **Time series** (``series``): theta_h, theta_k command and measured, phase, toe height against z_m.

Entity paths follow the transform tree: ``world/camera`` holds the camera's ``Transform3D``
(``world_from_camera``, per frame) and its ``Pinhole`` (intrinsics, static), ``world/camera/depth``
the depth image. Static data (intrinsics, axes, styles) is logged once with ``static=True``.

Display conventions: rerun's 2D views draw +y downwards, so the 2D views log the vertical value
negated (``-z`` and ``-theta_k``) and draw their own axes whose tick labels carry the true values:
metres in the sagittal map, degrees in joint space. Everything else is SI, as logged by the caller.

Timelines: ``sample`` (dataset sample index), ``frame`` (recording frame index) and ``time``
(seconds: device clock for recordings, time since swing onset for simulated trials).
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from .camera import Intrinsics
from .leg import StanceChain
from .obstacle import DELTA_M, ObstacleEstimate

APPLICATION_ID = "stepsight"

#: View names as the blueprint shows them (tests and docs refer to these).
VIEW_3D = "3D scene"
VIEW_SAGITTAL = "Sagittal elevation map"
VIEW_JOINT = "Joint space"
VIEW_ANGLES = "Time series: joint angles (deg)"
VIEW_PHASE = "Time series: phase"
VIEW_HEIGHT = "Time series: toe height vs z_m (m)"
VIEW_NAMES = (VIEW_3D, VIEW_SAGITTAL, VIEW_JOINT, VIEW_ANGLES, VIEW_PHASE, VIEW_HEIGHT)

#: Timelines.
TIMELINE_SAMPLE = "sample"
TIMELINE_FRAME = "frame"
TIMELINE_TIME = "time"

#: Phase numbering of the swing records (as control's ActuatorCommand.phase): 0 stance, 1-3 the
#: paper's phases, 4 the end of phase three where the knee mirrors the hip.
PHASE_NAMES = {0: "stance", 1: "phase 1: lift", 2: "phase 2: tangent", 3: "phase 3: land", 4: "phase 3: mirror hip"}
PHASE_COLORS = {0: (150, 150, 150), 1: (255, 150, 40), 2: (60, 200, 90), 3: (190, 110, 255), 4: (255, 90, 200)}

_C_STRIP = (255, 140, 0)
_C_KEYPOINT = (255, 50, 50)
_C_ELEVATION = (0, 220, 255)
_C_ZM_RAW = (255, 230, 0)
_C_ZM = (255, 0, 200)
_C_XC = (80, 255, 80)
_C_TRUTH = (255, 255, 255)
_C_LEG = (230, 230, 230)
_C_TOE = (255, 255, 0)
_C_AXES = (110, 110, 110)
_C_MX = (70, 130, 255, 70)
_C_MZ = (255, 70, 70, 70)
_C_TANGENT = (255, 255, 255)

#: Negative radii are UI points in rerun (constant on screen regardless of zoom).
_UI = lambda pts: -float(pts)  # noqa: E731


# ------------------------------------------------------------------------------------- records
@dataclass(frozen=True)
class JointSpaceFrame:
    """The joint-space picture at one controller instant (radians in, degrees on screen).

    Parameters
    ----------
    time_s : float
        Time on the ``time`` timeline (seconds since swing onset).
    theta_h_rad, theta_k_rad : float
        Current P^t: hip angle (flexion +) and knee angle (flexion +).
    phase : int
        0 (stance), the paper's phase 1, 2, 3, or 4 (phase three mirroring the hip), see :data:`PHASE_NAMES`.
    m_x_polygon_rad, m_z_polygon_rad : (K, 2) float64
        Closed outlines (theta_h, theta_k) of M_x^t (toe not yet at the obstacle) and M_z^t (toe
        below z_m) for the current hip position, clipped to the drawn range. (0, 2) when empty.
    m_x_edge_rad : float or None
        theta_h' where x_toe = x_obs at the current knee angle (the M_x edge); None if undefined.
    tangent_slope : float or None
        db/dtheta_h of M_z's boundary at the current hip angle (k_2, dimensionless), drawn through
        (theta_h, b(theta_h)); None outside phase two or where b does not exist.
    tangent_knee_rad : float or None
        b(theta_h), the boundary's knee angle where the tangent is drawn.
    """

    time_s: float
    theta_h_rad: float
    theta_k_rad: float
    phase: int
    m_x_polygon_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    m_z_polygon_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    m_x_edge_rad: float | None = None
    tangent_slope: float | None = None
    tangent_knee_rad: float | None = None

    def __post_init__(self):
        for name in ("time_s", "theta_h_rad", "theta_k_rad"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"JointSpaceFrame.{name}: expected a finite number, got {getattr(self, name)!r}")
        if int(self.phase) not in PHASE_NAMES:
            raise ValueError(f"JointSpaceFrame.phase: expected one of {sorted(PHASE_NAMES)}, got {self.phase!r}")
        for name in ("m_x_polygon_rad", "m_z_polygon_rad"):
            p = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1, 2)
            if not np.all(np.isfinite(p)):
                raise ValueError(f"JointSpaceFrame.{name}: expected finite (K, 2) values")
            object.__setattr__(self, name, p)


@dataclass(frozen=True)
class SwingSeries:
    """Per-tick records of one swing (or a stretch of walking), all arrays of shape (N,).

    ``time_s`` seconds; angles in radians (converted to degrees on the plot); ``phase`` 0-4;
    ``toe_z_m`` and ``z_m`` metres (world z).
    """

    time_s: np.ndarray
    theta_h_rad: np.ndarray
    theta_k_cmd_rad: np.ndarray
    theta_k_rad: np.ndarray
    phase: np.ndarray
    toe_z_m: np.ndarray
    z_m: np.ndarray

    def __post_init__(self):
        n = None
        for name in self.__dataclass_fields__:
            a = np.asarray(getattr(self, name), dtype=np.float64).ravel()
            if n is None:
                n = a.size
            if a.size != n:
                raise ValueError(f"SwingSeries.{name}: expected {n} values like time_s, got {a.size}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"SwingSeries.{name}: expected finite values")
            object.__setattr__(self, name, a)


# ------------------------------------------------------------------------------------ blueprint
def blueprint(*, sagittal_bounds_m=(-0.32, 1.45, -0.14, 0.42), joint_bounds_deg=(-37.0, 54.0, -6.0, 114.0),
              timeline: str = TIMELINE_TIME) -> rrb.Blueprint:
    """The viewer's one blueprint: 3D over the sagittal map, joint space, time series, side by side.

    Parameters
    ----------
    sagittal_bounds_m : (x_min, x_max, z_min, z_max)
        Initial visible range of the sagittal map, metres (world x, z).
    joint_bounds_deg : (hip_min, hip_max, knee_min, knee_max)
        Initial visible range of the joint-space view, degrees.
    timeline : str
        The timeline the time series plot against.

    Examples
    --------
    >>> bp = blueprint()
    >>> type(bp).__name__
    'Blueprint'
    """
    sx0, sx1, sz0, sz1 = sagittal_bounds_m
    jx0, jx1, jy0, jy1 = joint_bounds_deg
    view_3d = rrb.Spatial3DView(origin="world", name=VIEW_3D)
    view_sag = rrb.Spatial2DView(origin="sagittal", name=VIEW_SAGITTAL,
                                 visual_bounds=rrb.VisualBounds2D(x_range=[sx0, sx1], y_range=[-sz1, -sz0]))
    view_joint = rrb.Spatial2DView(origin="joint", name=VIEW_JOINT,
                                   visual_bounds=rrb.VisualBounds2D(x_range=[jx0, jx1], y_range=[-jy1, -jy0]))
    series = rrb.Vertical(
        rrb.TimeSeriesView(origin="series/angles", name=VIEW_ANGLES),
        rrb.TimeSeriesView(origin="series/phase", name=VIEW_PHASE, axis_y=rrb.ScalarAxis(range=(-0.2, 4.2))),
        rrb.TimeSeriesView(origin="series/height", name=VIEW_HEIGHT),
        name="Time series",
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(view_3d, view_sag, row_shares=[1.25, 1.0], name="Perception"),
            view_joint,
            series,
            column_shares=[1.45, 1.0, 0.9],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        # "following" keeps the cursor on the newest data, so an opened file shows the whole swing.
        rrb.TimePanel(state="collapsed", timeline=timeline, play_state="following"),
    )


# ----------------------------------------------------------------------------------- recording
def new_recording(name: str, recording_id: str | None = None) -> rr.RecordingStream:
    """A recording stream that is not the global one (so that library callers never clash)."""
    return rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or f"{name}-{os.getpid()}-{time.time_ns()}")


def set_time(rec: rr.RecordingStream, *, sample: int | None = None, frame: int | None = None,
             time_s: float | None = None) -> None:
    """Set the current time on the project's timelines (any subset)."""
    if sample is not None:
        rec.set_time(TIMELINE_SAMPLE, sequence=int(sample))
    if frame is not None:
        rec.set_time(TIMELINE_FRAME, sequence=int(frame))
    if time_s is not None:
        if not math.isfinite(time_s):
            raise ValueError(f"time_s: expected a finite number of seconds, got {time_s!r}")
        rec.set_time(TIMELINE_TIME, duration=float(time_s))


def _axes_2d(x_ticks, y_ticks, x_fmt: str, y_fmt: str, x_label: str, y_label: str):
    """Grid lines and tick labels for a y-down 2D view whose logged y is the negated value."""
    x0, x1 = float(min(x_ticks)), float(max(x_ticks))
    y0, y1 = float(min(y_ticks)), float(max(y_ticks))
    strips = [[[x, -y0], [x, -y1]] for x in x_ticks] + [[[x0, -y], [x1, -y]] for y in y_ticks]
    span = max(x1 - x0, y1 - y0)
    # Tick labels sit just outside the grid (rerun centres a label on its point).
    label_pos = [[x, -y0 + 0.035 * span] for x in x_ticks] + [[x0 - 0.04 * span, -y] for y in y_ticks]
    labels = [x_fmt.format(x) for x in x_ticks] + [y_fmt.format(y) for y in y_ticks]
    label_pos += [[x1 - 0.06 * span, -y0 + 0.085 * span], [x0 + 0.06 * span, -y1 - 0.035 * span]]
    labels += [x_label, y_label]
    return (rr.LineStrips2D(strips, colors=[_C_AXES], radii=_UI(0.5), draw_order=0.0),
            rr.Points2D(label_pos, radii=_UI(1.5), colors=[_C_AXES], labels=labels, show_labels=True,
                        draw_order=0.5))


def log_static(rec: rr.RecordingStream, intrinsics: Intrinsics | None = None, *,
               frustum_m: float = 0.25) -> None:
    """Everything that does not change: world axes, camera intrinsics, 2D axes, series styles.

    The pinhole's principal point is shifted by half a pixel: librealsense puts pixel centres at
    integer coordinates, rerun at +0.5.
    """
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if intrinsics is not None:
        rec.log("world/camera", rr.Pinhole(focal_length=[intrinsics.fx, intrinsics.fy],
                                           principal_point=[intrinsics.ppx + 0.5, intrinsics.ppy + 0.5],
                                           resolution=[intrinsics.width, intrinsics.height],
                                           camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=frustum_m),
                static=True)
    grid, ticks = _axes_2d(np.round(np.arange(-0.2, 1.41, 0.2), 2), np.round(np.arange(-0.1, 0.41, 0.1), 2),
                           "{:.1f}", "{:.1f}", "x (m)", "z (m)")
    rec.log("sagittal/axes/grid", grid, static=True)
    rec.log("sagittal/axes/ticks", ticks, static=True)
    grid, ticks = _axes_2d(np.arange(-30.0, 51.0, 10.0), np.arange(0.0, 91.0, 10.0), "{:.0f}", "{:.0f}",
                           "hip theta_h (deg)", "knee theta_k (deg)")
    rec.log("joint/axes/grid", grid, static=True)
    rec.log("joint/axes/ticks", ticks, static=True)
    legend = [PHASE_NAMES[k] for k in (1, 2, 3, 4)]
    rec.log("joint/legend", rr.Points2D([[-26.0 + 33.6 * (i % 2), -111.0 + 6.0 * (i // 2)] for i in range(4)],
                                        colors=[PHASE_COLORS[k] for k in (1, 2, 3, 4)], radii=_UI(5.0),
                                        labels=legend, show_labels=True), static=True)
    rec.log("joint/limits", rr.LineStrips2D([[[-30.0, -85.0], [50.0, -85.0]]], colors=[(255, 80, 80)],
                                            radii=_UI(1.0), labels=["knee limit 85 deg"], show_labels=True),
            static=True)
    styles = {
        "series/angles/theta_h_deg": ("theta_h", (70, 170, 255)),
        "series/angles/theta_k_cmd_deg": ("theta_k command", (255, 150, 40)),
        "series/angles/theta_k_deg": ("theta_k measured", (255, 255, 255)),
        "series/phase/phase": ("phase (4: mirror hip)", (190, 110, 255)),
        "series/height/toe_z_m": ("toe z", (255, 255, 0)),
        "series/height/z_m": ("z_m", _C_ZM),
        "series/height/true_height_m": ("label height", _C_TRUTH),
    }
    for path, (name, color) in styles.items():
        rec.log(path, rr.SeriesLines(names=[name], colors=[color], widths=[2.0]), static=True)


# ------------------------------------------------------------------------------------- 3D scene
def log_camera(rec: rr.RecordingStream, world_from_camera: np.ndarray, depth_m: np.ndarray | None = None,
               intrinsics: Intrinsics | None = None) -> None:
    """Camera pose (``world/camera``) and its depth image (``world/camera/depth``) at the current time.

    Parameters
    ----------
    world_from_camera : (4, 4) float64
        Takes camera optical-frame points to the world frame.
    depth_m : (H, W) float, metres, optional
        z-depth, 0 = no data. Logged as 16-bit counts of ``intrinsics.depth_units_m`` so the
        viewer back-projects it as the raw cloud in the world frame.
    """
    T = np.asarray(world_from_camera, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"world_from_camera: expected a finite 4x4 matrix, got shape {T.shape}")
    rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
    if depth_m is not None:
        if intrinsics is None:
            raise ValueError("log_camera: depth_m needs intrinsics (for depth_units_m)")
        d = np.asarray(depth_m, dtype=np.float64)
        if d.shape != (intrinsics.height, intrinsics.width):
            raise ValueError(f"depth_m: expected shape {(intrinsics.height, intrinsics.width)}, got {d.shape}")
        counts = np.clip(np.nan_to_num(d, nan=0.0) / intrinsics.depth_units_m, 0, 65535).round().astype(np.uint16)
        rec.log("world/camera/depth", rr.DepthImage(counts, meter=1.0 / intrinsics.depth_units_m,
                                                     colormap="turbo", point_fill_ratio=0.4))


def log_cloud(rec: rr.RecordingStream, points_world: np.ndarray, strip_mask: np.ndarray | None = None,
              *, max_points: int = 60000, seed: int = 0) -> dict:
    """The cloud in the world frame with the cropped strip highlighted.

    ``world/cloud`` gets the points outside the strip (grey, subsampled to ``max_points`` so a
    screen stays responsive), ``world/strip`` every point inside it (orange). Use this where no
    depth image exists (a fused or pre-cropped cloud); with a depth image, :func:`log_camera`
    already shows the raw cloud and only the strip is needed (``points_world[strip_mask]``).

    Returns
    -------
    counts : dict
        ``{"cloud": n_logged_outside, "strip": n_strip}``.
    """
    p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    m = np.zeros(len(p), bool) if strip_mask is None else np.asarray(strip_mask, bool).ravel()
    if m.shape[0] != p.shape[0]:
        raise ValueError(f"strip_mask: expected {p.shape[0]} flags like points_world, got {m.shape[0]}")
    rest = p[~m]
    if len(rest) > max_points:
        rest = rest[np.random.default_rng(seed).choice(len(rest), max_points, replace=False)]
    rec.log("world/cloud", rr.Points3D(rest.astype(np.float32), colors=[(120, 120, 120)], radii=_UI(1.0)))
    n_strip = log_strip(rec, p[m])
    return {"cloud": int(len(rest)), "strip": n_strip}


def log_strip(rec: rr.RecordingStream, strip_points_world: np.ndarray) -> int:
    """The cropped sagittal strip (``world/strip``), world frame, metres; returns the point count."""
    s = np.asarray(strip_points_world, dtype=np.float64).reshape(-1, 3)
    rec.log("world/strip", rr.Points3D(s.astype(np.float32), colors=[_C_STRIP], radii=_UI(1.5)))
    return int(len(s))


def log_leg(rec: rr.RecordingStream, chain: StanceChain, foot_y_m: float = 0.0, label: str = "stance leg") -> None:
    """The leg's segments (hip-knee-ankle-sole, heel-toe) and the toe at ``y = foot_y_m``."""
    def w(p):
        return [float(p[0]), float(foot_y_m), float(p[1])]

    strips = [[w(chain.hip), w(chain.knee), w(chain.ankle), w(chain.sole)], [w(chain.heel), w(chain.toe)]]
    rec.log("world/leg", rr.LineStrips3D(strips, colors=[_C_LEG], radii=_UI(3.0), labels=[label, ""]))
    rec.log("world/leg/joints", rr.Points3D([w(chain.hip), w(chain.knee), w(chain.ankle)],
                                            colors=[_C_LEG], radii=_UI(5.0)))
    rec.log("world/leg/toe", rr.Points3D([w(chain.toe)], colors=[_C_TOE], radii=_UI(7.0), labels=["toe"]))


def log_swing_leg(rec: rr.RecordingStream, hip_xz, knee_xz, ankle_xz, sole_xz, heel_xz, toe_xz, phase: int = 0,
                  foot_y_m: float = 0.0) -> None:
    """The swing leg's segments (``world/swing_leg``) in the phase's colour, sagittal points (x, z) in metres."""
    def w(p):
        return [float(p[0]), float(foot_y_m), float(p[1])]

    rec.log("world/swing_leg", rr.LineStrips3D([[w(hip_xz), w(knee_xz), w(ankle_xz), w(sole_xz)], [w(heel_xz), w(toe_xz)]],
                                               colors=[PHASE_COLORS.get(int(phase), (255, 255, 255))], radii=_UI(3.0)))


def log_boxes_3d(rec: rr.RecordingStream, boxes, path: str = "world/obstacle/true") -> int:
    """Labelled obstacle boxes (:class:`perception.scene.Box`) as wireframes; returns the count."""
    boxes = tuple(boxes)
    if not boxes:
        rec.log(path, rr.Clear(recursive=False))
        return 0
    mins = [[b.x_min_m, b.y_min_m, b.z_min_m] for b in boxes]
    sizes = [[b.x_max_m - b.x_min_m, b.y_max_m - b.y_min_m, b.z_max_m - b.z_min_m] for b in boxes]
    rec.log(path, rr.Boxes3D(mins=mins, sizes=sizes, colors=[_C_TRUTH], radii=_UI(1.0)))
    return len(boxes)


def log_estimate_3d(rec: rr.RecordingStream, estimate: ObstacleEstimate, foot_y_m: float = 0.0) -> None:
    """Key points and elevation polyline lifted into 3D at the strip's centre plane."""
    kp = np.asarray(estimate.keypoints, dtype=np.float64).reshape(-1, 2)
    el = np.asarray(estimate.elevation, dtype=np.float64).reshape(-1, 2)
    rec.log("world/keypoints", rr.Points3D(np.c_[kp[:, 0], np.full(len(kp), foot_y_m), kp[:, 1]],
                                           colors=[_C_KEYPOINT], radii=_UI(4.0)))
    rec.log("world/elevation", rr.LineStrips3D([np.c_[el[:, 0], np.full(len(el), foot_y_m), el[:, 1]]],
                                               colors=[_C_ELEVATION], radii=_UI(2.0)))


# ------------------------------------------------------------------------------ sagittal (2D)
def _y(xz: np.ndarray) -> np.ndarray:
    """(x, z) to the y-down 2D view: (x, -z)."""
    a = np.asarray(xz, dtype=np.float64).reshape(-1, 2)
    return np.c_[a[:, 0], -a[:, 1]]


def log_sagittal(rec: rr.RecordingStream, points_xz: np.ndarray, estimate: ObstacleEstimate,
                 true_front_m: float | None = None, true_height_m: float | None = None,
                 true_length_m: float = 0.3) -> dict:
    """The sagittal elevation map at the current time.

    Parameters
    ----------
    points_xz : (N, 2) float64
        Projected strip points (x, z), world frame, metres.
    estimate : ObstacleEstimate
        Key points, elevation polyline, z_m', z_m, x_c and the toe at capture.
    true_front_m, true_height_m : float, optional
        The label's obstacle (front face x and height, world frame); drawn as a white outline.

    Returns
    -------
    counts : dict
        ``{"points": N, "keypoints": K, "elevation": M}`` as logged.
    """
    pts = np.asarray(points_xz, dtype=np.float64).reshape(-1, 2)
    kp = np.asarray(estimate.keypoints, dtype=np.float64).reshape(-1, 2)
    el = np.asarray(estimate.elevation, dtype=np.float64).reshape(-1, 2)
    toe = np.asarray(estimate.toe_xz_m, dtype=np.float64)
    rec.log("sagittal/points", rr.Points2D(_y(pts).astype(np.float32), colors=[_C_STRIP], radii=_UI(1.2),
                                           draw_order=1.0))
    rec.log("sagittal/keypoints", rr.Points2D(_y(kp), colors=[_C_KEYPOINT], radii=_UI(4.0), draw_order=4.0))
    rec.log("sagittal/elevation", rr.LineStrips2D([_y(el)], colors=[_C_ELEVATION], radii=_UI(2.0),
                                                  draw_order=3.0))
    x0 = float(min(pts[:, 0].min() if len(pts) else toe[0], toe[0]) - 0.05)
    x1 = float(max(pts[:, 0].max() if len(pts) else toe[0] + 1.0, toe[0] + estimate.x_c) + 0.05)
    rec.log("sagittal/z_m_raw", rr.LineStrips2D([[[x0, -estimate.z_m_raw], [x1, -estimate.z_m_raw]]],
                                                colors=[_C_ZM_RAW], radii=_UI(1.0),
                                                labels=[f"z_m' = {estimate.z_m_raw * 100:.1f} cm"],
                                                show_labels=True, draw_order=5.0))
    # The band between z_m - delta and z_m is the paper's safety margin on top of max(z_m', z_t).
    rec.log("sagittal/z_m", rr.LineStrips2D([[[x0, -estimate.z_m], [x1, -estimate.z_m]]], colors=[_C_ZM],
                                            radii=_UI(1.5), labels=[f"z_m = {estimate.z_m * 100:.1f} cm"],
                                            show_labels=True, draw_order=5.0))
    rec.log("sagittal/z_m/delta_band", rr.Boxes2D(mins=[[x0, -estimate.z_m]], sizes=[[x1 - x0, DELTA_M]],
                                                  colors=[(*_C_ZM, 60)], radii=_UI(0.5), draw_order=2.0))
    status = "" if estimate.valid else f" (invalid: {estimate.reason})"
    fb = " fallback" if estimate.fallback else ""
    # x_c is drawn as a dimension line 5 cm below the toe, with extension lines up to the toe and
    # to the estimated obstacle front, so it never hides the ground points.
    yd = toe[1] - 0.05
    x_obs = toe[0] + estimate.x_c
    rec.log("sagittal/x_c", rr.Arrows2D(origins=[[toe[0], -yd]], vectors=[[estimate.x_c, 0.0]],
                                        colors=[_C_XC], radii=_UI(1.5),
                                        labels=[f"x_c = {estimate.x_c * 100:.1f} cm{fb}{status}"],
                                        show_labels=True, draw_order=6.0))
    rec.log("sagittal/x_c/extension", rr.LineStrips2D([[[toe[0], -toe[1]], [toe[0], -(yd - 0.01)]],
                                                      [[x_obs, -estimate.z_m], [x_obs, -(yd - 0.01)]]],
                                                     colors=[(*_C_XC, 160)], radii=_UI(0.75), draw_order=5.5))
    rec.log("sagittal/toe", rr.Points2D([[toe[0], -toe[1]]], colors=[_C_TOE], radii=_UI(6.0), labels=["toe"],
                                        draw_order=7.0))
    if true_front_m is not None and true_height_m is not None and true_height_m > 0:
        rec.log("sagittal/truth", rr.Boxes2D(mins=[[true_front_m, -true_height_m]],
                                             sizes=[[true_length_m, true_height_m]], colors=[_C_TRUTH],
                                             radii=_UI(1.0), labels=[f"true {true_height_m * 100:.1f} cm at "
                                                                      f"{(true_front_m - toe[0]) * 100:.1f} cm"],
                                             show_labels=True, draw_order=2.5))
    else:
        rec.log("sagittal/truth", rr.Clear(recursive=False))
    return {"points": int(len(pts)), "keypoints": int(len(kp)), "elevation": int(len(el))}


# ---------------------------------------------------------------------------- joint space (2D)
def _deg_y(p_rad: np.ndarray) -> np.ndarray:
    """(theta_h, theta_k) radians to the y-down view in degrees: (deg(theta_h), -deg(theta_k))."""
    a = np.degrees(np.asarray(p_rad, dtype=np.float64).reshape(-1, 2))
    return np.c_[a[:, 0], -a[:, 1]]


def hatch_polygon(polygon: np.ndarray, step: float) -> np.ndarray:
    """Vertical segments filling a closed polygon (even-odd rule): how regions are drawn filled.

    Parameters
    ----------
    polygon : (K, 2) float64
        Outline vertices (x, y), closed implicitly.
    step : float
        Spacing of the vertical segments along x.

    Returns
    -------
    segments : (S, 2, 2) float64

    Examples
    --------
    >>> seg = hatch_polygon(np.array([[0, 0], [2, 0], [2, 1], [0, 1.0]]), 0.5)
    >>> len(seg), seg[0].tolist()
    (3, [[0.5, 0.0], [0.5, 1.0]])
    """
    p = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    if len(p) < 3:
        return np.zeros((0, 2, 2))
    q = np.roll(p, -1, axis=0)
    out = []
    xs = np.arange(math.floor(p[:, 0].min() / step) * step, p[:, 0].max(), step)
    for x in xs:
        if x <= p[:, 0].min():
            continue
        cross = ((p[:, 0] <= x) & (q[:, 0] > x)) | ((q[:, 0] <= x) & (p[:, 0] > x))
        if not np.any(cross):
            continue
        a, b = p[cross], q[cross]
        ys = np.sort(a[:, 1] + (x - a[:, 0]) * (b[:, 1] - a[:, 1]) / (b[:, 0] - a[:, 0]))
        for y0, y1 in zip(ys[0::2], ys[1::2]):
            out.append([[x, y0], [x, y1]])
    return np.asarray(out, dtype=np.float64).reshape(-1, 2, 2)


def log_joint_frame(rec: rr.RecordingStream, frame: JointSpaceFrame, trajectory_rad: np.ndarray | None = None,
                    trajectory_phase: np.ndarray | None = None, *, hatch_deg: float = 0.75) -> dict:
    """Regions, current P^t, M_x edge, tangent and the trajectory so far, at ``frame.time_s``.

    Parameters
    ----------
    frame : JointSpaceFrame
    trajectory_rad : (N, 2) float64, optional
        P^t from swing onset up to now (theta_h, theta_k), radians.
    trajectory_phase : (N,) int, optional
        Phase of each trajectory sample; the polyline is split and coloured by phase.

    Returns
    -------
    counts : dict
        Vertices logged: ``{"m_x": K_x, "m_z": K_z, "trajectory": N}``.
    """
    set_time(rec, time_s=frame.time_s)
    for name, poly, color in (("m_x", frame.m_x_polygon_rad, _C_MX), ("m_z", frame.m_z_polygon_rad, _C_MZ)):
        outline = _deg_y(poly)
        if len(outline) >= 3:
            closed = np.vstack([outline, outline[:1]])
            label = "M_x (toe before obstacle)" if name == "m_x" else "M_z (toe below z_m)"
            rec.log(f"joint/{name}", rr.LineStrips2D([closed], colors=[color[:3]], radii=_UI(1.5), labels=[label],
                                                     show_labels=True, draw_order=2.0))
            rec.log(f"joint/{name}/fill", rr.LineStrips2D(hatch_polygon(outline, hatch_deg), colors=[color],
                                                          radii=_UI(2.0), draw_order=1.0))
        else:
            # One row a joint frame on both entities, so an empty region reads as "empty now", not "unchanged".
            rec.log(f"joint/{name}", rr.Clear(recursive=False))
            rec.log(f"joint/{name}/fill", rr.Clear(recursive=False))
    p = _deg_y([[frame.theta_h_rad, frame.theta_k_rad]])[0]
    rec.log("joint/p", rr.Points2D([p], colors=[PHASE_COLORS[int(frame.phase)]], radii=_UI(6.0),
                                   labels=["P^t"], show_labels=True,
                                   draw_order=8.0))
    if frame.m_x_edge_rad is not None and math.isfinite(frame.m_x_edge_rad):
        e = math.degrees(frame.m_x_edge_rad)
        rec.log("joint/m_x_edge", rr.Arrows2D(origins=[p], vectors=[[e - p[0], 0.0]], colors=[_C_MX[:3]],
                                              radii=_UI(1.5), draw_order=7.0))
    else:
        rec.log("joint/m_x_edge", rr.Clear(recursive=False))
    if frame.tangent_slope is not None and frame.tangent_knee_rad is not None and math.isfinite(frame.tangent_slope):
        h = math.degrees(frame.theta_h_rad)
        k = math.degrees(frame.tangent_knee_rad)
        d = 8.0  # half-length of the drawn tangent, degrees of hip angle
        rec.log("joint/tangent", rr.LineStrips2D([[[h - d, -(k - d * frame.tangent_slope)],
                                                   [h + d, -(k + d * frame.tangent_slope)]]],
                                                 colors=[_C_TANGENT], radii=_UI(1.5),
                                                 labels=[f"k2 = {frame.tangent_slope:.2f}"],
                                                 show_labels=True, draw_order=7.0))
    else:
        rec.log("joint/tangent", rr.Clear(recursive=False))
    n_traj = 0
    if trajectory_rad is not None:
        tr = np.asarray(trajectory_rad, dtype=np.float64).reshape(-1, 2)
        ph = (np.zeros(len(tr), int) if trajectory_phase is None else np.asarray(trajectory_phase).astype(int))
        if len(ph) != len(tr):
            raise ValueError(f"trajectory_phase: expected {len(tr)} values like trajectory_rad, got {len(ph)}")
        strips, colors = [], []
        if len(tr):
            cuts = np.flatnonzero(np.diff(ph)) + 1
            starts = np.r_[0, cuts]
            ends = np.r_[cuts, len(tr)]
            for s, e in zip(starts, ends):
                # Overlap by one sample so the coloured pieces join.
                strips.append(_deg_y(tr[max(s - 1, 0):e]))
                colors.append(PHASE_COLORS.get(int(ph[s]), (255, 255, 255)))
        rec.log("joint/trajectory", rr.LineStrips2D(strips, colors=colors, radii=_UI(2.5), draw_order=6.0))
        n_traj = int(len(tr))
    return {"m_x": int(len(frame.m_x_polygon_rad)), "m_z": int(len(frame.m_z_polygon_rad)), "trajectory": n_traj}


def log_joint_point(rec: rr.RecordingStream, theta_h_rad: float, theta_k_rad: float, label: str = "P at capture") -> None:
    """Only the leg's joint-space point (datasets and recordings, where no swing is simulated)."""
    p = _deg_y([[theta_h_rad, theta_k_rad]])[0]
    rec.log("joint/p", rr.Points2D([p], colors=[PHASE_COLORS[0]], radii=_UI(6.0), labels=[label],
                                   show_labels=True, draw_order=8.0))


# ---------------------------------------------------------------------------------- time series
def log_series(rec: rr.RecordingStream, series: SwingSeries) -> int:
    """All per-tick records at once (columnar) on the ``time`` timeline; returns the row count."""
    t = rr.TimeColumn(TIMELINE_TIME, duration=series.time_s)
    cols = {
        "series/angles/theta_h_deg": np.degrees(series.theta_h_rad),
        "series/angles/theta_k_cmd_deg": np.degrees(series.theta_k_cmd_rad),
        "series/angles/theta_k_deg": np.degrees(series.theta_k_rad),
        "series/phase/phase": series.phase,
        "series/height/toe_z_m": series.toe_z_m,
        "series/height/z_m": series.z_m,
    }
    for path, values in cols.items():
        rec.send_columns(path, indexes=[t], columns=rr.Scalars.columns(scalars=values))
    return int(series.time_s.size)


def log_scalar(rec: rr.RecordingStream, path: str, value: float) -> None:
    """One scalar at the current time (e.g. ``series/height/z_m`` per dataset sample)."""
    rec.log(path, rr.Scalars(float(value)))


def log_text(rec: rr.RecordingStream, path: str, text: str) -> None:
    """A short text (sample description, reason an estimate is invalid) as a text log entry."""
    rec.log(path, rr.TextLog(text))


# ------------------------------------------------------------------------------- sinks, files
def rerun_executable() -> list:
    """Command that runs the rerun viewer binary.

    The binary bundled with rerun-sdk (``rerun_cli/rerun``) is run directly rather than through
    the ``rerun`` console script, which runs it as a child: stopping the script would leave the
    viewer (and its ports) behind. ``RERUN_CLI_PATH`` overrides it, as for the console script.
    """
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return [override]
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        binary = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if binary.is_file():
            return [str(binary)]
    here = Path(sys.executable).parent / "rerun"
    if here.exists():
        return [str(here)]
    found = shutil.which("rerun")
    if found:
        return [found]
    return [sys.executable, "-m", "rerun"]


def save(rec: rr.RecordingStream, path, bp: rrb.Blueprint | None = None) -> Path:
    """Stream the recording (from now on) into an ``.rrd`` file with the blueprint as default."""
    path = Path(path)
    if path.suffix != ".rrd":
        raise ValueError(f"save: expected a .rrd file name, got {str(path)!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.save(str(path), default_blueprint=bp if bp is not None else blueprint())
    return path


def finish(rec: rr.RecordingStream) -> None:
    """Flush and close the file sink so the ``.rrd`` is complete on disk."""
    rec.flush()
    rec.disconnect()


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _viewer_env(extra: dict | None = None) -> dict:
    env = dict(os.environ)
    if not env.get("XDG_RUNTIME_DIR") or not Path(env["XDG_RUNTIME_DIR"]).is_dir():
        d = Path(tempfile.gettempdir()) / f"stepsight-xdg-{os.getuid()}"
        d.mkdir(mode=0o700, exist_ok=True)
        env["XDG_RUNTIME_DIR"] = str(d)
    env.update(extra or {})
    return env


def spawn_viewer(rrd_path) -> subprocess.Popen:
    """Open an ``.rrd`` in the native viewer (detached); the viewer's own server listens on loopback."""
    return subprocess.Popen(rerun_executable() + [str(rrd_path), "--bind", "127.0.0.1", "--port", "auto"],
                            env=_viewer_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def serve_command(rrd_path, bind: str = "127.0.0.1", web_port: int = 9090, grpc_port: int = 9876) -> list:
    """The command that serves an ``.rrd`` to the web viewer on ``bind`` (loopback by default)."""
    return rerun_executable() + [str(rrd_path), "--web-viewer", "--bind", bind, "--web-viewer-port",
                                 str(int(web_port)), "--port", str(int(grpc_port))]


class _Xvfb:
    """A private X server for headless screenshots; picks a free display with ``-displayfd``."""

    def __init__(self, size: str):
        self.proc = None
        self.display = None
        self.size = size

    def __enter__(self):
        exe = shutil.which("Xvfb")
        if exe is None:
            raise FileNotFoundError("screenshot: no display and no Xvfb binary (install the 'xvfb' package)")
        r, w = os.pipe()
        w_, h_ = self.size.split("x")
        # The screen is over twice the window (placed at the top left, rendered at scale 2)
        # so that the pointer, which starts at the screen's centre, lies outside the viewer and
        # no hover tooltip ends up in the picture.
        self.proc = subprocess.Popen([exe, "-displayfd", str(w), "-screen", "0", f"{4 * int(w_) + 200}x{4 * int(h_) + 200}x24",
                                      "-nolisten", "tcp"], pass_fds=(w,), stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        os.close(w)
        buf = b""
        deadline = time.monotonic() + 20
        with os.fdopen(r, "rb") as f:
            while not buf.endswith(b"\n") and time.monotonic() < deadline:
                ch = f.read(1)
                if not ch:
                    break
                buf += ch
        if not buf.strip():
            self.__exit__(None, None, None)
            raise RuntimeError("screenshot: Xvfb did not report a display number")
        self.display = f":{buf.decode().strip()}"
        return self

    def __exit__(self, *exc):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return False


def screenshot(rrd_path, png_path, *, window_size: str = "1600x900", timeout_s: float = 120.0,
               max_width_px: int | None = None) -> Path:
    """Render an ``.rrd`` with the rerun viewer to a PNG (under a private Xvfb when no display).

    Parameters
    ----------
    window_size : str
        Viewer window in logical points, ``"WIDTHxHEIGHT"``.
    max_width_px : int, optional
        Downscale the PNG to at most this width (the viewer renders at its scale factor).
    """
    rrd_path, png_path = Path(rrd_path), Path(png_path)
    if not rrd_path.is_file():
        raise FileNotFoundError(f"screenshot: recording not found: {rrd_path}")
    if png_path.suffix.lower() != ".png":
        raise ValueError(f"screenshot: expected a .png file name, got {str(png_path)!r}")
    try:
        w, h = (int(v) for v in window_size.lower().split("x"))
    except ValueError:
        raise ValueError(f"window_size: expected 'WIDTHxHEIGHT', got {window_size!r}") from None
    png_path.parent.mkdir(parents=True, exist_ok=True)
    if png_path.exists():
        png_path.unlink()
    cmd = rerun_executable() + [str(rrd_path), "--screenshot-to", str(png_path), "--window-size", f"{w}x{h}",
                                "--bind", "127.0.0.1", "--port", "auto", "--hide-welcome-screen"]

    def run(env):
        res = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=timeout_s)
        if res.returncode != 0 or not png_path.is_file():
            tail = res.stdout.decode(errors="replace").strip().splitlines()[-5:]
            raise RuntimeError(f"screenshot: rerun exited with {res.returncode} and no PNG; last output: {tail}")

    if has_display():
        run(_viewer_env())
    else:
        with _Xvfb(f"{w}x{h}") as x:
            run(_viewer_env({"DISPLAY": x.display}))
    if max_width_px is not None:
        import cv2

        img = cv2.imread(str(png_path), cv2.IMREAD_UNCHANGED)
        if img is not None and img.shape[1] > max_width_px:
            s = max_width_px / img.shape[1]
            img = cv2.resize(img, (max_width_px, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(png_path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return png_path


# ------------------------------------------------------------------------------------ read back
def verify_rrd(rrd_path) -> str:
    """Run ``rerun rrd verify`` on a file; raises ``RuntimeError`` with its output if it fails."""
    res = subprocess.run(rerun_executable() + ["rrd", "verify", str(rrd_path)], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, env=_viewer_env(), timeout=120)
    out = res.stdout.decode(errors="replace")
    if res.returncode != 0:
        raise RuntimeError(f"rerun rrd verify {rrd_path} failed ({res.returncode}): {out.strip()[-500:]}")
    return out


def read_rrd(rrd_path) -> dict:
    """What a saved ``.rrd`` holds, per entity: the data recording read back through rerun's reader.

    Returns
    -------
    summary : dict
        ``{"entities": {path: {"timelines": set, "static": bool, "rows": int,
        "components": {name: [per-row list lengths]}}}, "views": [(class, name, origin)]}``:
        for each component the number of instances in each logged row (points in a cloud,
        vertices... see ``instances``), and the blueprint's views.
    """
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd_path))
    entities: dict = {}
    for chunk in reader.stream().to_chunks():
        e = entities.setdefault(chunk.entity_path, {"timelines": set(), "static": False, "rows": 0,
                                                    "components": {}, "values": {}})
        e["timelines"].update(n for n in chunk.timeline_names if n != "log_time")
        e["static"] = e["static"] or chunk.is_static
        e["rows"] += chunk.num_rows
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.startswith("rerun.controls") or name in chunk.timeline_names:
                continue
            col = batch.column(name).to_pylist()
            e["components"].setdefault(name, []).extend(len(v) if v is not None else 0 for v in col)
            e["values"].setdefault(name, []).extend(col)
    views = []
    for bp in reader.blueprints():
        for chunk in reader.stream(store=bp).to_chunks():
            if not chunk.entity_path.startswith("/view/") or chunk.entity_path.endswith("ViewContents"):
                continue
            b = chunk.to_record_batch()
            names = b.schema.names

            def last(col):
                if col not in names:
                    return None
                vals = [v for v in b.column(col).to_pylist() if v]
                return vals[-1][0] if vals else None

            views.append((last("ViewBlueprint:class_identifier"), last("ViewBlueprint:display_name"),
                          last("ViewBlueprint:space_origin")))
    return {"entities": entities, "views": views}
