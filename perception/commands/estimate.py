"""``stepsight estimate``: the obstacle (z_m, x_c) from one depth frame and a camera pose.

Input: a 16-bit PNG or ``.npy`` depth image (uint16 counts, or float metres in a ``.npy``) with
``--intrinsics FILE.json`` (default: the D435 848x480 intrinsics) and ``--depth-units``, or a
``.bag``/``.db3`` recording with ``--frame N`` (intrinsics and units from the recording).

Pose (camera optical frame to world), exactly one of:
``--pose FILE.json`` (a list of 4 rows, or an object with ``T_world_camera``);
``--leg FILE.json`` (a leg state: ``perception.leg.LegState`` fields, or an object with ``state`` and
optional ``geometry``, ``mount`` and ``thigh_quat_wxyz``);
``--accel AX,AY,AZ`` (m/s^2, camera frame; the camera height comes from a RANSAC ground plane).
``--refine-ground`` then corrects the pose with the ground plane near the foot.

Toe (``--toe X,Z``, world frame): by default the leg state's toe with ``--leg``, otherwise the
camera's ground projection (x = 0 there for ``--accel``). Write a value that starts with a minus
sign as ``--accel=-0.3,-9.7,1.2``. Exit status: 0 for a valid estimate,
1 for an invalid one (the summary and JSON say why), 2 for a usage or input error.
"""

from __future__ import annotations

import math
from pathlib import Path

#: Named depth units (metres per count) accepted by --depth-units besides a number.
NAMED_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "100um": 1e-4, "0.1mm": 1e-4, "um": 1e-6}


def register(subparsers) -> None:
    p = subparsers.add_parser("estimate", help="obstacle height and distance from one depth frame",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("input", metavar="DEPTH", help="16-bit PNG, .npy, or a .bag/.db3 recording")
    p.add_argument("--intrinsics", metavar="FILE.json", help="intrinsics (RealSense field names); default D435 848x480")
    p.add_argument("--depth-units", metavar="U",
                   help="metres per depth count (a number, or m, cm, mm, 100um, um); default from the "
                        "intrinsics file or 0.001; for a float .npy the unit of its values (default m)")
    p.add_argument("--frame", type=int, default=None, metavar="N", help="frame index in a recording (default 0)")
    pose = p.add_mutually_exclusive_group(required=True)
    pose.add_argument("--pose", metavar="FILE.json", help="world_from_camera: list of 4 rows or {T_world_camera}")
    pose.add_argument("--leg", metavar="FILE.json", help="leg state (and optional geometry, mount)")
    pose.add_argument("--accel", metavar="AX,AY,AZ", help="accelerometer sample, m/s^2, camera frame (write --accel=-0.3,-9.7,1.2 "
                           "when it starts with a minus)")
    p.add_argument("--refine-ground", action="store_true", help="refine the pose with the ground plane near the foot")
    p.add_argument("--toe", metavar="X,Z", help="toe in the world frame, metres")
    p.add_argument("--foot-y", type=float, default=None, metavar="Y", help="foot's sagittal plane, world y (m)")
    p.add_argument("--mode", choices=("paper", "refined"), default="paper", help="obstacle rule (default paper)")
    p.add_argument("--json", metavar="OUT", help="write the estimate as JSON")
    p.set_defaults(func=run)


def _floats(text: str, n: int, name: str):
    from ..cli import CommandError

    parts = text.split(",")
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise CommandError(f"{name}: expected {n} comma-separated finite numbers, got {text!r}")
    return vals


def parse_units(text):
    """Metres per count from ``--depth-units`` (a number or a name in :data:`NAMED_UNITS`); None passes through."""
    from ..cli import CommandError

    if text is None:
        return None
    key = str(text).strip().lower()
    if key in NAMED_UNITS:
        return NAMED_UNITS[key]
    try:
        u = float(key)
    except ValueError:
        raise CommandError(f"--depth-units: unknown unit {text!r} (expected metres per count, e.g. 0.001, "
                           f"or one of {', '.join(NAMED_UNITS)})") from None
    if not (math.isfinite(u) and 0 < u <= 1):
        raise CommandError(f"--depth-units: expected metres per count in (0, 1], got {text!r}")
    return u


def load_depth(path: Path, units_m, intrinsics_path, frame):
    """(depth, intrinsics, timestamp_s) from an image or a recording; depth is uint16 counts or float metres."""
    import numpy as np

    from ..camera import Intrinsics
    from ..cli import CommandError

    if not path.is_file():
        raise FileNotFoundError(f"depth input not found: {path}")
    suffix = path.suffix.lower()
    if suffix in (".bag", ".db3"):
        from ..recording import read_depth_frame

        if intrinsics_path:
            raise CommandError("--intrinsics: a recording carries its own intrinsics; leave it out")
        t, depth, intr = read_depth_frame(path, 0 if frame is None else int(frame))
        return np.asarray(depth), intr, float(t)
    if frame is not None:
        raise CommandError(f"--frame: only for a .bag/.db3 recording, got {path.name}")
    if intrinsics_path:
        intr = Intrinsics.from_json(intrinsics_path)
    else:
        intr = Intrinsics.d435_default()
    if suffix == ".png":
        import cv2

        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if depth is None:
            raise ValueError(f"depth image {path}: not a readable PNG")
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise ValueError(f"depth image {path}: expected a single-channel 16-bit PNG, got {depth.dtype} "
                             f"with shape {depth.shape}")
    elif suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except ValueError as e:
            raise ValueError(f"depth array {path}: cannot be read ({e})") from None
        if depth.ndim != 2 or not (depth.dtype == np.uint16 or depth.dtype.kind == "f"):
            raise ValueError(f"depth array {path}: expected a 2-D uint16 or float array, got {depth.dtype} "
                             f"with shape {depth.shape}")
    else:
        raise CommandError(f"depth input {path}: expected .png, .npy, .bag or .db3, got {suffix or 'no suffix'!r}")
    if depth.shape != (intr.height, intr.width):
        raise ValueError(f"depth image {path}: expected {intr.width}x{intr.height} pixels (from the "
                         f"{'intrinsics file' if intrinsics_path else 'D435 default intrinsics'}), got "
                         f"{depth.shape[1]}x{depth.shape[0]}")
    if depth.dtype == np.uint16:
        if units_m is not None:
            if units_m == 1.0:
                raise CommandError("--depth-units: m is for float arrays; uint16 counts need metres per count")
            from dataclasses import replace

            intr = replace(intr, depth_units_m=units_m)
    else:
        depth = depth.astype(np.float64) * (units_m if units_m is not None else 1.0)
        if not np.all(np.isfinite(depth)):
            depth = np.where(np.isfinite(depth), depth, 0.0)  # NaN/inf pixels are "no data"
    return depth, intr, 0.0


def load_leg(path: Path):
    """(LegState, LegGeometry, CameraMount, thigh_quat or None) from a leg JSON file."""
    from ..leg import CameraMount, LegGeometry, LegState

    from ..jsonio import load_json

    d = load_json(path, "leg file")
    if not isinstance(d, dict):
        raise ValueError(f"leg file {path}: expected a JSON object")
    state_d = d.get("state", d)
    try:
        state = LegState.from_dict(state_d)
        geometry = LegGeometry(**d["geometry"]) if "geometry" in d else LegGeometry()
        mount = CameraMount(**d["mount"]) if "mount" in d else CameraMount()
    except (TypeError, ValueError) as e:
        raise ValueError(f"leg file {path}: {e}") from None
    return state, geometry, mount, d.get("thigh_quat_wxyz")


def _camera_points(depth, intr, stride: int = 4):
    """Camera-frame points of every ``stride``-th pixel with depth (for the ground-plane fits)."""
    import numpy as np

    from ..camera import pixel_rays

    d = depth.astype(np.float64) * (intr.depth_units_m if depth.dtype == np.uint16 else 1.0)
    rays = pixel_rays(intr)[::stride, ::stride]
    d = d[::stride, ::stride]
    m = d > 0
    return rays[m] * d[m][:, None]


def run(args) -> int:
    import numpy as np

    from ..cli import CommandError
    from ..pipeline import PipelineConfig, estimate_obstacle
    from ..transform import (load_pose_json, refine_with_ground, world_from_camera_from_accel,
                             world_from_camera_from_leg)

    units = parse_units(args.depth_units)
    depth, intr, ts = load_depth(Path(args.input), units, args.intrinsics, args.frame)
    if not np.any(depth):
        raise CommandError(f"depth input {args.input}: every pixel is 0 (no depth data)")

    foot_y = 0.0
    toe = None
    if args.pose:
        T = load_pose_json(args.pose)
    elif args.leg:
        state, geometry, mount, quat = load_leg(Path(args.leg))
        T = world_from_camera_from_leg(state, geometry, mount, thigh_quat_wxyz=quat)
        toe = (state.toe_x_m, state.toe_z_m)
        foot_y = state.foot_y_m
    else:
        accel = _floats(args.accel, 3, "--accel")
        T = world_from_camera_from_accel(np.array(accel), _camera_points(depth, intr))
    if args.toe:
        toe = tuple(_floats(args.toe, 2, "--toe"))
    if toe is None:
        toe = (float(T[0, 3]), 0.0)  # the camera's ground projection
    if args.foot_y is not None:
        if not math.isfinite(args.foot_y):
            raise CommandError(f"--foot-y: expected a finite number, got {args.foot_y}")
        foot_y = float(args.foot_y)
    elif args.accel:
        foot_y = float(T[1, 3])
    correction = None
    if args.refine_ground:
        T, correction = refine_with_ground(T, _camera_points(depth, intr), toe, foot_y)

    import sklearn.cluster  # noqa: F401  (imported here so the stage timings below are the pipeline's, not the import's)

    est = estimate_obstacle(depth, intr, T, toe, PipelineConfig(mode=args.mode), foot_y_m=foot_y, timestamp_s=ts)
    print(format_summary(est, args.input, correction))
    if args.json:
        from ..jsonio import write_json

        d = est.to_dict()
        d["input"] = str(args.input)
        d["world_from_camera"] = np.asarray(T).tolist()
        d["foot_y_m"] = foot_y
        if correction is not None:
            d["ground_correction_deg"] = math.degrees(correction)
        write_json(args.json, d)
    return 0 if est.valid else 1


def format_summary(est, source: str = "", correction=None) -> str:
    """A readable summary of an estimate (centimetres for people; the JSON stays in metres)."""
    lines = [f"stepsight estimate {source} (mode {est.mode})"]
    if not est.valid:
        lines.append(f"  INVALID: {est.reason} (the controller gets the level-walking fallback)")
    lines.append(f"  obstacle height z_m = {est.z_m * 100:.1f} cm   (raw z_m' = {est.z_m_raw * 100:.1f} cm, "
                 f"toe z_t = {est.toe_xz_m[1] * 100:.1f} cm)")
    lines.append(f"  distance x_c       = {est.x_c * 100:.1f} cm   (raw {est.x_c_raw * 100:.1f} cm)"
                 + ("   fallback: nothing rises above the toe" if est.fallback and est.valid else ""))
    for i, r in enumerate(est.rises):
        lines.append(f"  rise {i + 1}: height {r.height_m * 100:.1f} cm at {r.distance_m * 100:.1f} cm, "
                     f"tread {r.tread_m * 100:.1f} cm")
    if correction is not None:
        lines.append(f"  ground-plane pose correction {math.degrees(correction):.2f} deg")
    if est.n_points:
        lines.append("  points: " + ", ".join(f"{k} {v}" for k, v in est.n_points.items()))
    if est.timings_ms:
        lines.append(f"  time: {est.timings_ms.get('total', 0.0):.2f} ms (this one cold call; `stepsight bench` times the steady state)")
    return "\n".join(lines)
