"""Labelled datasets (``datasets/README.md``): load, validate, write, generate and evaluate.

A dataset is a folder with ``dataset.json``; each sample points at a depth frame (a frame of a
RealSense recording, or a 16-bit PNG / ``.npy`` image with its intrinsics) and carries the camera
pose, the leg state, the toe and the exact label. :func:`evaluate` runs the perception pipeline on
every sample and reports detection, false obstacles, height and distance errors per task, height
and distance bin. A missing or corrupt recording makes its samples invalid (listed with the
reason); the evaluation of the others goes on.

Data made by :mod:`perception.simulator` is marked ``"synthetic": true`` and every report of it
says so.
"""

from __future__ import annotations

import json
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Intrinsics
from .leg import CameraMount, LegGeometry, LegState

FORMAT = "stepsight-dataset"
VERSION = 1
TASKS = ("level", "step_over", "step_on")
POSE_SOURCES = ("gt", "leg", "accel", "accel-raw")
#: z_m' above the toe by more than this is "an obstacle" (false obstacle on level ground, detection).
OBSTACLE_REPORT_THRESHOLD_M = 0.02
#: Height bins (metres, [lo, hi)) and distance bins of the report.
HEIGHT_BINS_M = ((0.0, 0.03), (0.03, 0.06), (0.06, 0.10), (0.10, 0.14), (0.14, 0.18), (0.18, 0.26))
DISTANCE_BINS_M = ((0.0, 0.30), (0.30, 0.50), (0.50, 0.70), (0.70, 1.00), (1.00, 1.60))
#: The accelerometer pose averages the samples in this window ending at the frame's timestamp.
ACCEL_WINDOW_S = 0.02


class DatasetError(ValueError):
    """A dataset.json that does not follow the format; the message names the file, sample and field."""


# ----------------------------------------------------------------------------- format
@dataclass(frozen=True)
class Label:
    """Ground truth of one sample (metres). See ``datasets/README.md``."""

    task: str
    obstacle: bool
    height_m: float
    front_distance_m: float
    length_m: float
    width_m: float
    in_view: bool
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Sample:
    """One labelled depth frame. Paths are absolute (resolved against the dataset folder)."""

    id: str
    label: Label
    toe_m: tuple
    foot_y_m: float = 0.0
    recording: Path | None = None
    frame: int | None = None
    depth: Path | None = None
    intrinsics: Intrinsics | None = None
    T_world_camera: np.ndarray | None = None
    leg: LegState | None = None
    leg_true: LegState | None = None
    timestamp_s: float | None = None
    raw: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Dataset:
    root: Path
    name: str
    synthetic: bool
    samples: tuple
    geometry: LegGeometry = field(default_factory=LegGeometry)
    mount: CameraMount = field(default_factory=CameraMount)
    meta: dict = field(default_factory=dict)


def _num(v, where: str, field_name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise DatasetError(f"{where}: {field_name}: expected a finite number, got {v!r}")
    return float(v)


def _matrix(v, where: str) -> np.ndarray:
    try:
        m = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: T_world_camera: expected a 4x4 list of lists of numbers, got {v!r}") from None
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise DatasetError(f"{where}: T_world_camera: expected a finite 4x4 row-major list of lists, got shape {m.shape}")
    return m


def _label(d, where: str) -> Label:
    if not isinstance(d, dict):
        raise DatasetError(f"{where}: label: expected an object, got {type(d).__name__}")
    missing = [k for k in ("task", "obstacle", "height_m", "front_distance_m", "length_m", "width_m", "in_view")
               if k not in d]
    if missing:
        raise DatasetError(f"{where}: label: missing field(s) {missing}")
    if d["task"] not in TASKS:
        raise DatasetError(f"{where}: label.task: expected one of {TASKS}, got {d['task']!r}")
    for k in ("obstacle", "in_view"):
        if not isinstance(d[k], bool):
            raise DatasetError(f"{where}: label.{k}: expected true or false, got {d[k]!r}")
    vals = {k: _num(d[k], where, f"label.{k}") for k in ("height_m", "front_distance_m", "length_m", "width_m")}
    if d["obstacle"] and d["task"] == "level":
        raise DatasetError(f"{where}: label: task 'level' with obstacle true")
    if d["obstacle"] and vals["height_m"] <= 0:
        raise DatasetError(f"{where}: label.height_m: expected > 0 for an obstacle, got {vals['height_m']}")
    extra = {k: v for k, v in d.items() if k not in ("task", "obstacle", "in_view", *vals)}
    return Label(d["task"], d["obstacle"], vals["height_m"], vals["front_distance_m"], vals["length_m"],
                 vals["width_m"], d["in_view"], extra)


def parse_sample(d: dict, root: Path, index: int) -> Sample:
    """One sample object of ``dataset.json`` (``root`` resolves relative paths)."""
    where = f"sample {index}"
    if not isinstance(d, dict):
        raise DatasetError(f"{where}: expected an object, got {type(d).__name__}")
    sid = d.get("id")
    if not isinstance(sid, (str, int)) or str(sid) == "":
        raise DatasetError(f"{where}: id: expected a non-empty string, got {sid!r}")
    where = f"sample {sid!s}"
    rec = dep = intr = None
    frame = None
    if "recording" in d:
        if "depth" in d:
            raise DatasetError(f"{where}: give either recording+frame or depth+intrinsics, not both")
        if not isinstance(d["recording"], str) or Path(d["recording"]).suffix not in (".db3", ".bag"):
            raise DatasetError(f"{where}: recording: expected a .db3 or .bag path, got {d['recording']!r}")
        frame = d.get("frame")
        if isinstance(frame, bool) or not isinstance(frame, int) or frame < 0:
            raise DatasetError(f"{where}: frame: expected a 0-based integer index, got {frame!r}")
        rec = (root / d["recording"]).resolve()
    elif "depth" in d:
        if not isinstance(d["depth"], str) or Path(d["depth"]).suffix not in (".png", ".npy"):
            raise DatasetError(f"{where}: depth: expected a 16-bit .png or .npy path, got {d.get('depth')!r}")
        dep = (root / d["depth"]).resolve()
        if "intrinsics" not in d:
            raise DatasetError(f"{where}: depth images need intrinsics (RealSense field names)")
        intr_d = dict(d["intrinsics"]) if isinstance(d["intrinsics"], dict) else d["intrinsics"]
        if isinstance(intr_d, dict) and "depth_units" in d:
            intr_d["depth_units"] = d["depth_units"]
        try:
            intr = Intrinsics.from_dict(intr_d)
        except ValueError as e:
            raise DatasetError(f"{where}: {e}") from None
    else:
        raise DatasetError(f"{where}: needs recording+frame or depth+intrinsics")
    T = _matrix(d["T_world_camera"], where) if "T_world_camera" in d else None
    leg = leg_true = None
    for key in ("leg", "leg_true"):
        if key in d:
            try:
                val = LegState.from_dict(d[key])
            except ValueError as e:
                raise DatasetError(f"{where}: {key}: {e}") from None
            if key == "leg":
                leg = val
            else:
                leg_true = val
    if T is None and leg is None and leg_true is None:
        raise DatasetError(f"{where}: needs T_world_camera or leg")
    toe = d.get("toe_m")
    if not isinstance(toe, (list, tuple)) or len(toe) != 2:
        raise DatasetError(f"{where}: toe_m: expected [x, z] in metres, got {toe!r}")
    toe = (_num(toe[0], where, "toe_m[0]"), _num(toe[1], where, "toe_m[1]"))
    foot_y = _num(d.get("foot_y_m", 0.0), where, "foot_y_m")
    ts = _num(d["timestamp_s"], where, "timestamp_s") if "timestamp_s" in d else None
    return Sample(str(sid), _label(d.get("label"), where), toe, foot_y, rec, frame, dep, intr, T, leg, leg_true, ts, d)


def load_dataset(path) -> Dataset:
    """Read and validate a dataset folder (or its ``dataset.json``).

    Raises
    ------
    FileNotFoundError
        No dataset.json.
    DatasetError
        A field does not follow the format (the message names the sample and the field).
        Missing recordings are *not* an error here: :func:`evaluate` reports them as invalid.
    """
    p = Path(path)
    f = p / "dataset.json" if p.is_dir() or p.suffix != ".json" else p
    if not f.is_file():
        raise FileNotFoundError(f"dataset: no dataset.json at {f}")
    try:
        d = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"dataset {f}: not valid JSON ({e})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise DatasetError(f"dataset {f}: format: expected {FORMAT!r}, got {d.get('format') if isinstance(d, dict) else d!r}")
    if d.get("version") != VERSION:
        raise DatasetError(f"dataset {f}: version: expected {VERSION}, got {d.get('version')!r}")
    if not isinstance(d.get("name"), str) or not isinstance(d.get("synthetic"), bool):
        raise DatasetError(f"dataset {f}: name (string) and synthetic (true/false) are required")
    if not isinstance(d.get("samples"), list):
        raise DatasetError(f"dataset {f}: samples: expected a list")
    root = f.parent.resolve()
    try:
        samples = tuple(parse_sample(s, root, i) for i, s in enumerate(d["samples"]))
    except DatasetError as e:
        raise DatasetError(f"dataset {f}: {e}") from None
    ids = [s.id for s in samples]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})[:5]
        raise DatasetError(f"dataset {f}: duplicate sample ids {dup}")
    rig = d.get("rig", {})
    try:
        geometry = LegGeometry(**rig.get("leg_geometry", {}))
        mount = CameraMount(**rig.get("camera_mount", {}))
    except (TypeError, ValueError) as e:
        raise DatasetError(f"dataset {f}: rig: {e}") from None
    meta = {k: v for k, v in d.items() if k not in ("samples",)}
    return Dataset(root, d["name"], d["synthetic"], samples, geometry, mount, meta)


def rig_dict(geometry: LegGeometry, mount: CameraMount) -> dict:
    return {"leg_geometry": dict(geometry.__dict__), "camera_mount": dict(mount.__dict__)}


# ----------------------------------------------------------------------------- generation
def _trial_samples(index: int, seed_seq, preset: str, n_frames: int, frame_picks, fmt: str, out_dir: Path,
                   intr: Intrinsics, fps: int):
    """Simulate one recording and return its sample dicts (runs in a worker)."""
    from .recording import write_recording
    from .simulator import BMI055, D435Noise, LegSensorNoise, draw_scenario, simulate_trial

    rng = np.random.default_rng(seed_seq)
    scenario = draw_scenario(preset, rng)
    if preset == "wide":
        noise, imu = D435Noise.harder(), BMI055(accel_bias_std_m_s2=0.2)
        leg_noise = LegSensorNoise(thigh_pitch_bias_std_rad=math.radians(1.0), thigh_roll_bias_std_rad=math.radians(1.0))
    else:
        noise, imu, leg_noise = D435Noise(), BMI055(), LegSensorNoise()
    n_frames = min(n_frames, int(scenario.motion.duration_s * fps) + 1)
    trial = simulate_trial(scenario, rng, n_frames=n_frames, fps=fps, intrinsics=intr, noise=noise, imu=imu,
                           leg_noise=leg_noise)
    rel = Path("recordings") / f"{index:05d}.{fmt}"
    write_recording(out_dir / rel, intr, [(f.timestamp_s, f.depth_counts) for f in trial.frames], trial.accel,
                    trial.gyro, fps=fps, accel_fps=int(imu.accel_rate_hz), gyro_fps=int(imu.gyro_rate_hz),
                    overwrite=True)
    try:
        from .sources import write_legstates

        write_legstates(out_dir / (str(rel) + ".legstates.jsonl"), [f.leg_measured for f in trial.frames])
    except ImportError:  # the sidecar is a convenience for `stepsight view`; the dataset does not need it
        pass
    picks = frame_picks(len(trial.frames))
    boxes = [[b.x_min_m, b.x_max_m, b.y_min_m, b.y_max_m, b.z_min_m, b.z_max_m] for b in scenario.scene.boxes]
    out = []
    for k in picks:
        f = trial.frames[k]
        lab = scenario.label(f.in_view)
        lab["front_face_pixels"] = f.front_face_pixels
        lab["max_elevation_in_view_m"] = round(f.max_elevation_in_view_m, 6)
        out.append({
            "id": f"{index:05d}-f{k}",
            "recording": rel.as_posix(),
            "frame": int(k),
            "timestamp_s": f.timestamp_s,
            "T_world_camera": np.round(f.world_from_camera, 12).tolist(),
            "leg": f.leg_measured.to_dict(),
            "leg_true": f.leg_true.to_dict(),
            "toe_m": [scenario.motion.toe_x_m, scenario.motion.toe_z_m],
            "foot_y_m": scenario.motion.foot_y_m,
            "label": lab,
            "scene": {"boxes": boxes},
            "imu_bias": {"accel_m_s2": trial.accel_bias.tolist(), "gyro_rad_s": trial.gyro_bias.tolist()},
        })
    return out


def make_dataset(out_dir, preset: str, n_samples: int, seed: int, *, frames_per_recording: int = 6,
                 samples_per_recording: int | None = None, fmt: str = "db3", width: int = 848, height: int = 480,
                 fps: int = 30, jobs: int = 1, force: bool = False, progress: bool = True, command: str = "") -> Path:
    """Generate a synthetic dataset of ``n_samples`` samples (``datasets/README.md``).

    Each recording holds ``frames_per_recording`` depth frames of the end of late stance (plus the
    IMU streams); ``samples_per_recording`` of them (evenly spaced, the last one included; default
    all) become samples. Recording ``i`` uses the ``i``-th child of ``numpy.random.SeedSequence(seed)``,
    so a dataset is reproducible and independent of ``jobs``.
    """
    from .simulator import D435_DEPTH_MODES

    out = Path(out_dir)
    if preset not in ("paper", "wide"):
        raise ValueError(f"preset: expected 'paper' or 'wide', got {preset!r}")
    if not isinstance(n_samples, int) or n_samples < 1:
        raise ValueError(f"n: expected a positive number of samples, got {n_samples!r}")
    if fmt not in ("db3", "bag"):
        raise ValueError(f"format: expected 'db3' or 'bag', got {fmt!r}")
    if (width, height) not in D435_DEPTH_MODES:
        raise ValueError(f"resolution: expected a D435 depth mode {D435_DEPTH_MODES}, got {(width, height)}")
    if not 1 <= frames_per_recording <= 9:
        raise ValueError(f"frames per recording: expected 1 to 9, got {frames_per_recording}")
    spr = frames_per_recording if samples_per_recording is None else samples_per_recording
    if not 1 <= spr <= frames_per_recording:
        raise ValueError(f"samples per recording: expected 1 to {frames_per_recording}, got {spr}")
    if (out / "dataset.json").exists() and not force:
        raise FileExistsError(f"make-dataset: {out / 'dataset.json'} exists (use --force to overwrite)")
    out.mkdir(parents=True, exist_ok=True)
    intr = Intrinsics.d435_default(width, height)

    def picks(n):
        k = min(spr, n)
        return sorted(set(int(round(v)) for v in np.linspace(n - 1, 0, k)))

    n_rec = -(-n_samples // spr)
    children = np.random.SeedSequence(seed).spawn(n_rec)
    samples = []
    from joblib import Parallel, delayed
    from tqdm import tqdm

    tasks = (delayed(_trial_samples)(i, children[i], preset, frames_per_recording, picks, fmt, out, intr, fps)
             for i in range(n_rec))
    results = Parallel(n_jobs=jobs, return_as="generator")(tasks) if jobs != 1 else \
        (_trial_samples(i, children[i], preset, frames_per_recording, picks, fmt, out, intr, fps) for i in range(n_rec))
    with tqdm(total=n_rec, desc="make-dataset", unit="rec", disable=not progress) as bar:
        for r in results:
            samples.extend(r)
            bar.update(1)
    samples = samples[:n_samples]
    from .simulator import BMI055, D435Noise

    doc = OrderedDict(
        format=FORMAT, version=VERSION, name=out.name or "dataset", synthetic=True,
        generator={"command": command, "preset": preset, "seed": seed, "n": n_samples,
                   "frames_per_recording": frames_per_recording, "samples_per_recording": spr, "format": fmt,
                   "width": width, "height": height, "fps": fps,
                   "note": "synthetic: stepsight's D435/D435i simulator (perception.simulator)"},
        depth_noise=dict((D435Noise.harder() if preset == "wide" else D435Noise()).__dict__),
        imu=dict(BMI055().__dict__) if preset == "paper" else dict(BMI055(accel_bias_std_m_s2=0.2).__dict__),
        rig=rig_dict(LegGeometry(), CameraMount()),
        samples=samples)
    tmp = out / "dataset.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(out / "dataset.json")
    return out / "dataset.json"


# ----------------------------------------------------------------------------- evaluation
def load_depth_image(path: Path):
    """A sample's depth image: 16-bit PNG or ``.npy`` counts, or a float ``.npy`` in metres.

    Returns
    -------
    depth : (H, W) uint16 counts or float metres, as stored
    """
    if not path.is_file():
        raise FileNotFoundError(f"depth image not found: {path}")
    if path.suffix == ".npy":
        img = np.load(path, allow_pickle=False)
    else:
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"depth image {path}: cannot be decoded")
    if img.dtype != np.uint16 and img.dtype.kind != "f":
        raise ValueError(f"depth image {path}: expected 16-bit counts or float metres, got {img.dtype}")
    return img


_POINT_RAYS: dict = {}


def ground_points(depth, intr: Intrinsics, step: int = 4) -> np.ndarray:
    """Camera-frame points of every ``step``-th pixel with depth, for the accelerometer pose's RANSAC.

    Returns
    -------
    points_camera : (N, 3) float64, metres, camera optical frame (depth 0.17 to 3 m)
    """
    from .camera import pixel_rays

    key = (intr, step)
    rays = _POINT_RAYS.get(key)
    if rays is None:
        rays = _POINT_RAYS[key] = pixel_rays(intr)[::step, ::step].reshape(-1, 3)
    raw = np.asarray(depth)
    d = raw[::step, ::step].reshape(-1).astype(np.float64)
    if raw.dtype == np.uint16:
        d = d * intr.depth_units_m
    ok = (d > 0.17) & (d < 3.0)
    return rays[ok] * d[ok, None]


def accel_at(accel, t_s: float) -> np.ndarray | None:
    """Mean accelerometer sample over ``ACCEL_WINDOW_S`` ending at ``t_s`` (the nearest if none is inside).

    ``accel`` is a list of ``(t_s, (ax, ay, az))`` in m/s^2, camera frame; None when it is empty.
    """
    if not accel:
        return None
    ts = np.array([t for t, _ in accel])
    vs = np.array([v for _, v in accel])
    m = (ts <= t_s + 1e-6) & (ts > t_s - ACCEL_WINDOW_S)
    if not m.any():
        return vs[int(np.argmin(np.abs(ts - t_s)))]
    return vs[m].mean(axis=0)


def pose_for(sample: Sample, pose: str, depth, intr, accel, ts, geometry, mount):
    """The pose a sample is evaluated with: ``(world_from_camera, toe_xz_m, foot_y_m)``.

    ``pose`` is ``"gt"`` (the label), ``"leg"`` (the recorded leg state through the stance chain),
    ``"accel"`` (tilt and height from the ground plane the toe stands on, the accelerometer picking
    candidate planes) or ``"accel-raw"`` (tilt from the accelerometer alone). The viewer uses this
    same function so that it shows what ``eval`` measured. Raises ValueError with a reason
    (``no_leg_state``, ``no_accel_samples``).
    """
    from .transform import world_from_camera_from_accel, world_from_camera_from_leg

    toe = np.array(sample.toe_m, float)
    if pose == "gt":
        if sample.T_world_camera is not None:
            return sample.T_world_camera, toe, sample.foot_y_m
        leg = sample.leg_true or sample.leg
        return world_from_camera_from_leg(leg, geometry, mount), toe, sample.foot_y_m
    if sample.leg is None:
        raise ValueError("no_leg_state")
    T_leg = world_from_camera_from_leg(sample.leg, geometry, mount)
    if pose == "leg":
        return T_leg, np.array([sample.leg.toe_x_m, sample.leg.toe_z_m]), sample.leg.foot_y_m
    a = accel_at(accel, ts)
    if a is None:
        raise ValueError("no_accel_samples")
    points = ground_points(depth, intr)
    # the toe's place relative to the camera comes from the leg (the accelerometer cannot see it)
    toe_cam = np.linalg.inv(T_leg) @ np.array([sample.leg.toe_x_m, sample.leg.foot_y_m, sample.leg.toe_z_m, 1.0])
    if pose == "accel-raw":
        T_acc = world_from_camera_from_accel(a, points)
    else:
        T_acc = _accel_ground_pose(a, points, toe_cam[:3])
    toe_w = T_acc @ toe_cam
    return T_acc, np.array([toe_w[0], toe_w[2]]), float(toe_w[1])


def _accel_ground_pose(accel_camera, points_camera, toe_camera, max_tilt_rad: float = math.radians(30.0),
                       max_toe_offset_m: float = 0.05, max_points: int = 6000) -> np.ndarray:
    """Camera pose from the accelerometer and the ground plane that the stance toe stands on.

    During late stance the thigh accelerates (knee flexing, thigh swinging forward), so one
    accelerometer sample is off the gravity direction by several degrees (10 to 20 deg in the
    simulator, which moves the camera as the late-stance leg model does; a motion acceleration of
    up to g/2 tilts it by up to 30 deg). The accelerometer is therefore used only to pick planes
    within ``max_tilt_rad`` of its up direction; of up to three
    such RANSAC planes (:func:`perception.transform.fit_ground_plane`), the one passing nearest the
    toe (placed by the leg model) is the ground, and its normal gives pitch and roll, its distance
    the height. World x is the optical axis projected on the ground (yaw is unobservable).

    Raises
    ------
    GroundPlaneError
        No plane within ``max_tilt_rad`` passes within ``max_toe_offset_m`` of the toe.
    """
    from .transform import GroundPlaneError, fit_ground_plane, rotation_from_accel

    up_a = rotation_from_accel(accel_camera)[2]
    p = np.asarray(points_camera, float)
    remaining = np.arange(len(p))
    best = None
    for k in range(3):
        if len(remaining) < 100:
            break
        try:
            n, off, inl = fit_ground_plane(p[remaining], up_a, max_tilt_rad=max_tilt_rad, seed=k,
                                           max_points=max_points)
        except GroundPlaneError:
            break
        d_toe = abs(float(n @ toe_camera + off))
        if best is None or d_toe < best[0]:
            best = (d_toe, n, off)
        if d_toe < 0.01:  # the toe stands on it: no other plane can be the ground
            break
        remaining = np.delete(remaining, inl)
    if best is None or best[0] > max_toe_offset_m:
        raise GroundPlaneError(f"ground plane: no plane within {math.degrees(max_tilt_rad):.0f} deg of the "
                               f"accelerometer's up passes within {max_toe_offset_m * 100:.0f} cm of the toe")
    _, n, off = best
    f = np.array([0.0, 0.0, 1.0]) - n[2] * n
    x = f / np.linalg.norm(f)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(n, x), n])
    T[2, 3] = off  # the camera's distance above the plane n.p + off = 0
    return T


def _eval_group(samples, pose: str, mode: str, geometry, mount) -> list:
    """Evaluate the samples of one recording (or one image each): runs in a worker."""
    from .pipeline import PipelineConfig, estimate_obstacle
    from .recording import RecordingError, read_recording

    config = PipelineConfig(mode=mode)
    out = []
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    frames = {}
    accel = []
    intr = None
    read_error = None
    rec_path = samples[0].recording
    if rec_path is not None:
        try:
            rec = read_recording(rec_path, frames=[s.frame for s in samples], imu=pose.startswith("accel"))
            intr = rec.intrinsics
            accel = rec.accel
            for s in samples:
                if s.frame >= len(rec.depth_frames):
                    frames[s.id] = ValueError(f"frame_out_of_range: frame {s.frame} of {len(rec.depth_frames)}")
                else:
                    frames[s.id] = rec.depth_frames[s.frame]
        except FileNotFoundError as e:
            read_error = f"recording_missing: {e}"
        except (RecordingError, RuntimeError, ValueError) as e:
            read_error = f"recording_unreadable: {e}"
    t_read = time.perf_counter() - t0
    for s in samples:
        rec = {"id": s.id, "read_s": t_read / len(samples)}
        try:
            if read_error:
                raise ValueError(read_error)
            if s.recording is not None:
                fr = frames[s.id]
                if isinstance(fr, Exception):
                    raise fr
                ts, depth = fr
                ts = s.timestamp_s if s.timestamp_s is not None else ts
                sintr = intr
            else:
                depth = load_depth_image(s.depth)
                sintr = s.intrinsics
                ts = s.timestamp_s or 0.0
                if depth.shape != (sintr.height, sintr.width):
                    raise ValueError(f"depth_shape: {depth.shape} does not match the intrinsics "
                                     f"{(sintr.height, sintr.width)}")
        except (FileNotFoundError, ValueError) as e:
            rec.update(status="unreadable", reason=str(e))
            out.append(rec)
            continue
        t1 = time.perf_counter()
        try:
            T, toe, foot_y = pose_for(s, pose, depth, sintr, accel, ts, geometry, mount)
        except ValueError as e:  # GroundPlaneError is a ValueError
            rec.update(status="invalid", reason=f"pose_{pose}: {e}", pose_s=time.perf_counter() - t1)
            out.append(rec)
            continue
        t2 = time.perf_counter()
        est = estimate_obstacle(depth, sintr, T, toe, config, foot_y_m=foot_y, timestamp_s=float(ts))
        t3 = time.perf_counter()
        rec.update(status="ok" if est.valid else "invalid", reason=est.reason, valid=bool(est.valid),
                   z_m_raw=est.z_m_raw, z_m=est.z_m, x_c=est.x_c, x_c_raw=est.x_c_raw, fallback=bool(est.fallback),
                   toe_z_m=float(toe[1]), pose_s=t2 - t1, pipeline_s=t3 - t2)
        out.append(rec)
    # CPU time of the whole worker process (SDK playback threads included), shared by the group
    cpu = (time.process_time() - cpu0) / max(len(out), 1)
    for r in out:
        r["cpu_s"] = cpu
    return out


def _warm_up(intrinsics_list, recording=None) -> float:
    """Import the pipeline and build its rays for these intrinsics (in a worker); returns seconds.

    ``recording``: one recording of the dataset, read once so that the SDK is loaded and its
    intrinsics (float32 as stored) are warmed up as well.
    """
    t0 = time.perf_counter()
    from .pipeline import PipelineConfig, estimate_obstacle
    from .recording import read_recording

    intrinsics_list = list(intrinsics_list)
    if recording is not None:
        try:
            intrinsics_list.append(read_recording(recording, depth=False).intrinsics)
        except (OSError, ValueError):  # a broken recording is reported by the evaluation itself
            pass
    for intr in intrinsics_list:
        T = np.eye(4)
        T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
        T[2, 3] = 0.5
        # a flat floor seen from 0.5 m: runs every stage once (K-means included)
        v = np.arange(intr.height, dtype=np.float64)[:, None] - intr.ppy
        depth = np.where(v > 1, 0.5 * intr.fy / np.maximum(v, 1), 0.0) * np.ones((1, intr.width))
        counts = np.clip(np.rint(depth / intr.depth_units_m), 0, 65535).astype(np.uint16)
        for mode in ("paper", "refined"):
            estimate_obstacle(counts, intr, T, (0.0, 0.0), PipelineConfig(mode=mode))
    return time.perf_counter() - t0


def _bin_of(value: float, bins) -> str:
    for lo, hi in bins:
        if lo <= value < hi:
            return f"{lo * 100:g}-{hi * 100:g} cm"
    return f">= {bins[-1][1] * 100:g} cm" if value >= bins[-1][1] else f"< {bins[0][0] * 100:g} cm"


def bin_key(label: Label) -> tuple:
    """(task, height bin, distance bin) of a label; level ground has "-" bins."""
    if not label.obstacle:
        return (label.task, "-", "-")
    return (label.task, _bin_of(label.height_m, HEIGHT_BINS_M), _bin_of(label.front_distance_m, DISTANCE_BINS_M))


def _bin_order(label: Label) -> tuple:
    """Sort key of a label's bin: task, then height bin, then distance bin (by value)."""
    def index(v, bins):
        return next((i for i, (lo, hi) in enumerate(bins) if lo <= v < hi), len(bins))

    if not label.obstacle:
        return (TASKS.index(label.task), -1, -1)
    return (TASKS.index(label.task), index(label.height_m, HEIGHT_BINS_M), index(label.front_distance_m, DISTANCE_BINS_M))


def _stats(rows) -> dict:
    """Metrics over (label, result) pairs. Rates are None when their denominator is empty."""
    n = len(rows)
    evaluated = [(lab, r) for lab, r in rows if r["status"] != "unreadable"]
    in_view = [(lab, r) for lab, r in evaluated if lab.obstacle and lab.in_view]
    level = [(lab, r) for lab, r in evaluated if not lab.obstacle]

    def reported(lab, r):
        return r.get("valid", False) and not r["fallback"] and r["z_m_raw"] - r["toe_z_m"] > OBSTACLE_REPORT_THRESHOLD_M

    det = [(lab, r) for lab, r in in_view if reported(lab, r)]
    false = [(lab, r) for lab, r in level if r.get("valid", False) and r["z_m_raw"] - r["toe_z_m"] > OBSTACLE_REPORT_THRESHOLD_M]
    herr = np.array([abs(r["z_m_raw"] - lab.height_m) for lab, r in det])
    derr = np.array([abs(r["x_c"] - lab.front_distance_m) for lab, r in det])
    return {
        "n_samples": n,
        "n_evaluated": len(evaluated),
        "n_obstacle_in_view": len(in_view),
        "n_obstacle_out_of_view": sum(1 for lab, _ in evaluated if lab.obstacle and not lab.in_view),
        "n_level": len(level),
        "n_detected": len(det),
        "detection_rate": len(det) / len(in_view) if in_view else None,
        "n_false_obstacles": len(false),
        "false_obstacle_rate": len(false) / len(level) if level else None,
        "height_mae_m": float(herr.mean()) if herr.size else None,
        "height_max_abs_m": float(herr.max()) if herr.size else None,
        "distance_mae_m": float(derr.mean()) if derr.size else None,
        "distance_max_abs_m": float(derr.max()) if derr.size else None,
        "n_fallbacks": sum(1 for _, r in evaluated if r.get("valid") and r.get("fallback")),
        "n_invalid": sum(1 for _, r in rows if r["status"] != "ok"),
    }


def evaluate(dataset: Dataset, *, mode: str = "refined", pose: str = "gt", jobs: int = 1,
             progress: bool = True, _group_fn=None) -> dict:
    """Run the pipeline on every sample; metrics overall and per (task, height, distance) bin.

    Detection: an obstacle whose front face is in view counts as detected when the frame is valid,
    not a fallback, and ``z_m'`` is more than :data:`OBSTACLE_REPORT_THRESHOLD_M` above the toe
    (an invalid frame counts as a miss). A false obstacle: level ground with ``z_m'`` more than
    that above the toe. Height error ``|z_m' - height_m|`` and distance error
    ``|x_c - front_distance_m|`` are over the detected obstacles. Samples whose input cannot be read
    are listed in ``invalid`` and left out of the rates.

    ``_group_fn`` replaces the per-recording worker function (tests make a worker die with it).
    """
    if mode not in ("paper", "refined"):
        raise ValueError(f"mode: expected 'paper' or 'refined', got {mode!r}")
    if pose not in POSE_SOURCES:
        raise ValueError(f"pose: expected one of {POSE_SOURCES}, got {pose!r}")
    if not isinstance(jobs, int) or jobs == 0 or jobs < -1:
        raise ValueError(f"jobs: expected a positive integer or -1 (all cores), got {jobs!r}")
    from joblib import Parallel, delayed
    from tqdm import tqdm

    group_fn = _eval_group if _group_fn is None else _group_fn
    groups: dict = OrderedDict()
    for s in dataset.samples:
        key = str(s.recording) if s.recording is not None else f"image:{s.id}"
        groups.setdefault(key, []).append(s)
    group_list = list(groups.values())
    # Warm up (imports, rays, the first K-means) before the clock starts, in every worker; the
    # throughput is that of the evaluation proper, the warm-up time is reported beside it.
    intrs = sorted({s.intrinsics for s in dataset.samples if s.intrinsics is not None}, key=repr)
    first_rec = next((s.recording for s in dataset.samples if s.recording is not None), None)
    tw = time.perf_counter()
    if jobs == 1:
        _warm_up(intrs, first_rec)
    else:
        import os

        n_workers = os.cpu_count() if jobs == -1 else jobs
        Parallel(n_jobs=jobs)(delayed(_warm_up)(intrs, first_rec) for _ in range(2 * n_workers))
    warm = time.perf_counter() - tw
    t0 = time.perf_counter()
    by_id = {}
    with tqdm(total=len(dataset.samples), desc=f"eval {mode}/{pose}", unit="sample", disable=not progress) as bar:
        if jobs == 1:
            for g in group_list:
                res = group_fn(g, pose, mode, dataset.geometry, dataset.mount)
                by_id.update((r["id"], r) for r in res)
                bar.update(len(res))
        else:
            # A worker that dies (the SDK aborting on a file) must not end the evaluation: the
            # groups not finished are submitted again; a group that is in flight at three crashes
            # is reported as invalid.
            from joblib.externals.loky.process_executor import TerminatedWorkerError

            todo, crashes = list(group_list), {}
            while todo:
                try:
                    results = Parallel(n_jobs=jobs, return_as="generator_unordered", batch_size=1)(
                        delayed(group_fn)(g, pose, mode, dataset.geometry, dataset.mount) for g in todo)
                    for res in results:
                        by_id.update((r["id"], r) for r in res)
                        bar.update(len(res))
                    todo = []
                except TerminatedWorkerError:
                    todo = [g for g in todo if g[0].id not in by_id]
                    for g in todo:
                        crashes[g[0].id] = crashes.get(g[0].id, 0) + 1
                    for g in [g for g in todo if crashes[g[0].id] >= 3]:
                        for smp in g:
                            by_id[smp.id] = {"id": smp.id, "status": "unreadable", "read_s": 0.0,
                                             "reason": "worker_crashed: the process reading this recording died"}
                        bar.update(len(g))
                    todo = [g for g in todo if crashes[g[0].id] < 3]
    wall = time.perf_counter() - t0
    rows = [(s.label, by_id[s.id]) for s in dataset.samples]
    report = {"dataset": dataset.name, "synthetic": dataset.synthetic, "mode": mode, "pose": pose, "jobs": jobs}
    report.update(_stats(rows))
    report["invalid"] = [{"id": s.id, "reason": by_id[s.id]["reason"]} for s in dataset.samples
                         if by_id[s.id]["status"] != "ok"]
    bins = OrderedDict()
    for s in sorted(dataset.samples, key=lambda s: _bin_order(s.label)):
        bins.setdefault(bin_key(s.label), []).append((s.label, by_id[s.id]))
    report["bins"] = [{"task": k[0], "height_bin": k[1], "distance_bin": k[2], **_stats(v)} for k, v in bins.items()]
    keys = ("status", "reason", "z_m_raw", "z_m", "x_c", "x_c_raw", "fallback", "toe_z_m")
    report["per_sample"] = [dict({"id": s.id}, **{k: by_id[s.id][k] for k in keys if k in by_id[s.id]})
                            for s in dataset.samples]
    pipe = np.array([r["pipeline_s"] for _, r in rows if "pipeline_s" in r]) * 1e3
    read = np.array([r["read_s"] for _, r in rows]) * 1e3
    cpu = np.array([r.get("cpu_s", 0.0) for _, r in rows]) * 1e3
    report["timing"] = {
        "wall_s": wall, "samples_per_s": len(rows) / wall if wall > 0 else None, "warm_up_s": warm,
        "pipeline_ms_median": float(np.median(pipe)) if pipe.size else None,
        "pipeline_ms_p99": float(np.percentile(pipe, 99)) if pipe.size else None,
        "read_ms_per_sample_median": float(np.median(read)) if read.size else None,
        "cpu_ms_per_sample_mean": float(cpu.mean()) if cpu.size else None,
    }
    try:
        report["timing"]["load_average_1min"] = __import__("os").getloadavg()[0]
    except OSError:
        pass
    return report


def _fmt_mm(v):
    return "-" if v is None else f"{v * 1000:.1f}"


def _fmt_rate(v):
    return "-" if v is None else f"{v * 100:.1f}%"


def format_report(report: dict) -> str:
    """The evaluation table (heights and distances in mm), then the invalid frames and throughput."""
    head = (f"{'task':<10} {'height':>10} {'distance':>11} {'n':>5} {'inview':>6} {'detect':>8} {'false':>7} "
            f"{'h mae':>6} {'h max':>6} {'d mae':>6} {'d max':>6} {'fallb':>5} {'inval':>5}")
    lines = []
    tag = "SYNTHETIC data" if report.get("synthetic") else "recorded data"
    lines.append(f"dataset {report['dataset']} ({tag}), mode {report['mode']}, pose {report['pose']}; "
                 f"errors in mm; detection over obstacles in view, false = level ground with z_m' > "
                 f"{OBSTACLE_REPORT_THRESHOLD_M * 100:g} cm")
    lines.append(head)
    lines.append("-" * len(head))

    def row(task, hb, db, s):
        return (f"{task:<10} {hb:>10} {db:>11} {s['n_samples']:>5} {s['n_obstacle_in_view']:>6} "
                f"{_fmt_rate(s['detection_rate']):>8} {_fmt_rate(s['false_obstacle_rate']):>7} "
                f"{_fmt_mm(s['height_mae_m']):>6} {_fmt_mm(s['height_max_abs_m']):>6} "
                f"{_fmt_mm(s['distance_mae_m']):>6} {_fmt_mm(s['distance_max_abs_m']):>6} "
                f"{s['n_fallbacks']:>5} {s['n_invalid']:>5}")

    for b in report["bins"]:
        lines.append(row(b["task"], b["height_bin"], b["distance_bin"], b))
    lines.append("-" * len(head))
    lines.append(row("all", "", "", report))
    if report["invalid"]:
        reasons = OrderedDict()
        for inv in report["invalid"]:
            reasons.setdefault(inv["reason"].split(":")[0], []).append(inv["id"])
        lines.append("invalid frames: " + "; ".join(f"{k} x{len(v)} (e.g. {v[0]})" for k, v in reasons.items()))
    t = report["timing"]
    if t.get("samples_per_s"):
        lines.append(f"throughput: {report['n_samples']} samples in {t['wall_s']:.2f} s = {t['samples_per_s']:.0f} "
                     f"samples/s with {report['jobs']} job(s) (after {t.get('warm_up_s', 0):.1f} s warm-up); pipeline median {t['pipeline_ms_median'] or 0:.1f} ms, "
                     f"p99 {t['pipeline_ms_p99'] or 0:.1f} ms; reading {t['read_ms_per_sample_median'] or 0:.1f} ms/sample; "
                     f"CPU {t['cpu_ms_per_sample_mean'] or 0:.1f} ms/sample (all threads); "
                     f"machine load {t.get('load_average_1min', float('nan')):.1f}")
    return "\n".join(lines)
