"""``stepsight view``: look at a session in the rerun viewer (see :mod:`perception.viewer`).

Inputs (one of):

* a RealSense recording (``.db3`` / ``.bag``) with a pose source (``--pose``): the leg-state sidecar
  ``FILE.legstates.jsonl`` (``legstates``, the default), the accelerometer and the ground plane
  (``accel``), or a fixed pose file (``--pose pose.json``); every frame runs through the pipeline;
* a labelled dataset directory (``datasets/README.md``): one sample a step of the ``sample``
  timeline, with its label's true obstacle;
* ``--simulate``: a closed-loop trial, the swing playing out over the ``time`` timeline; it runs
  control's modules, so it is loaded through the ``stepsight.viewers`` entry point ``trial``
  (``control.view_trial:log_trial``) and perception never imports control;
* ``--box HEIGHT_M DISTANCE_M``: one exact ray-cast frame of a box in front of the toe (no sensor
  noise), to check the viewer itself.

Outputs: ``--save FILE.rrd``, ``--spawn`` (native viewer), ``--serve`` (web viewer on
``--bind``, loopback by default). Without any of them the viewer is spawned when a display exists;
otherwise the recording is saved (``stepsight-view.rrd``) and the command says how to open it.
``--screenshot FILE.png`` renders the saved file with the rerun viewer (under Xvfb when there is
no display).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from ..cli import CommandError

DEFAULT_RRD = "stepsight-view.rrd"


def register(subparsers) -> None:
    p = subparsers.add_parser("view", help="look at a recording, a dataset or a simulated trial in the rerun viewer",
                              description="Show what the camera saw, what perception made of it and what the "
                                          "controller did, in the rerun viewer (docs/viewer.md). Give one input: a "
                                          "recording, a dataset directory, --simulate or --box.")
    p.add_argument("source", nargs="?", help="recording (.db3/.bag) or dataset directory")
    src = p.add_argument_group("input")
    src.add_argument("--simulate", action="store_true", help="simulate one closed-loop trial and show its swing")
    src.add_argument("--task", choices=("step-over", "step-on", "level"), default="step-over",
                     help="simulated task (default step-over)")
    src.add_argument("--height-m", type=float, default=0.08, help="simulated obstacle height, metres (default 0.08)")
    src.add_argument("--distance-m", type=float, default=0.40,
                     help="simulated obstacle front ahead of the toe at swing onset, metres (default 0.40)")
    src.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    src.add_argument("--perception", choices=("camera", "gt"), default="camera",
                     help="simulated capture: a rendered D435 frame through the pipeline (default) or ground truth")
    src.add_argument("--until-s", type=float, default=None,
                     help="simulate: log only up to this time after toe-off (a snapshot of the swing)")
    src.add_argument("--box", nargs=2, type=float, metavar=("HEIGHT_M", "DISTANCE_M"),
                     help="one exact ray-cast frame of a box HEIGHT_M high, DISTANCE_M ahead of the toe")
    src.add_argument("--pose", default=None,
                     help="recordings: 'legstates' (FILE.legstates.jsonl beside the recording; the default), 'accel' "
                          "(accelerometer + ground plane) or a pose JSON file; datasets: 'gt' (the default), "
                          "'leg' or 'accel', as in `stepsight eval`")
    src.add_argument("--toe", nargs=2, type=float, metavar=("X_M", "Z_M"), default=None,
                     help="toe (x, z) in the world frame when the pose source does not give it (default 0 0)")
    src.add_argument("--foot-y-m", type=float, default=None, help="foot's sagittal plane y when not given (default 0)")
    src.add_argument("--first", type=int, default=0, help="first frame / sample index to show (default 0)")
    src.add_argument("--limit", type=int, default=60, help="at most this many frames / samples (default 60)")
    src.add_argument("--mode", choices=("paper", "refined"), default="paper", help="pipeline mode (default paper)")
    out = p.add_argument_group("output")
    out.add_argument("--save", metavar="FILE.rrd", help="write the recording to this file")
    out.add_argument("--spawn", action="store_true", help="open the native rerun viewer")
    out.add_argument("--serve", action="store_true", help="serve the web viewer (blocks until Ctrl-C)")
    out.add_argument("--bind", default="127.0.0.1", help="address --serve listens on (default loopback)")
    out.add_argument("--web-port", type=int, default=9090, help="web viewer port for --serve (default 9090)")
    out.add_argument("--grpc-port", type=int, default=9876, help="data port the web viewer connects to (default 9876)")
    out.add_argument("--screenshot", metavar="FILE.png", help="render the saved recording to a PNG")
    out.add_argument("--window-size", default="1600x900", help="screenshot window, logical points (default 1600x900)")
    out.add_argument("--screenshot-width", type=int, default=None, metavar="PX",
                     help="downscale the screenshot to at most PX pixels wide (the viewer renders at its scale factor)")
    p.set_defaults(func=run)


# --------------------------------------------------------------------------------- one frame
def frame_stages(depth, intrinsics, world_from_camera, toe_xz_m, foot_y_m: float = 0.0, config=None,
                 timestamp_s: float = 0.0):
    """Run one depth frame through the pipeline and recompute its strip for display.

    The pipeline deprojects only the image blocks near the strip and keeps no intermediate
    arrays; the viewer needs the strip, so it is recomputed here from every pixel the pipeline
    samples (every ``pixel_stride``-th row and column) with the same definition
    (:func:`perception.crop.strip_mask`, the configured depth limits). The tests check that the
    two agree point for point in count.

    Returns
    -------
    estimate : ObstacleEstimate
    strip_world : (N, 3) float64, world frame, metres
    strip_xz : (N, 2) float64, sagittal (x, z), metres
    """
    import numpy as np

    from ..camera import pixel_rays
    from ..crop import strip_mask
    from ..pipeline import PipelineConfig, estimate_obstacle
    from ..project import project_sagittal

    config = config or PipelineConfig()
    est = estimate_obstacle(depth, intrinsics, world_from_camera, toe_xz_m, config, foot_y_m=foot_y_m,
                            timestamp_s=timestamp_s)
    s = int(getattr(config, "pixel_stride", 1))
    d = np.asarray(depth)
    dm = d.astype(np.float64)[::s, ::s] * (intrinsics.depth_units_m if d.dtype == np.uint16 else 1.0)
    T = np.asarray(world_from_camera, dtype=np.float64)
    ok = (dm >= config.depth_min_m) & (dm <= config.depth_max_m)
    if not np.all(np.isfinite(T)) or not ok.any():
        return est, np.zeros((0, 3)), np.zeros((0, 2))
    pc = pixel_rays(intrinsics)[::s, ::s][ok] * dm[ok][:, None]
    pw = pc @ T[:3, :3].T + T[:3, 3]
    m = strip_mask(pw, float(toe_xz_m[0]), float(foot_y_m), config.limits())
    return est, pw[m], project_sagittal(pw[m])


def log_perception_frame(rec, depth, intrinsics, world_from_camera, toe_xz_m, *, foot_y_m: float = 0.0,
                         config=None, chain=None, leg_angles_rad=None, truth_boxes=(), true_front_m=None,
                         true_height_m=None, timestamp_s: float = 0.0) -> dict:
    """Log one frame to every perception view at the recording's current time.

    Parameters
    ----------
    chain : perception.leg.StanceChain, optional
        The stance leg at capture (drawn in 3D).
    leg_angles_rad : (theta_h, theta_k), optional
        The joint-space point at capture (radians), also plotted in degrees on the angle series.
    truth_boxes : tuple of perception.scene.Box
        Labelled obstacles, drawn in 3D; ``true_front_m``/``true_height_m`` in the sagittal map.

    Returns
    -------
    info : dict
        ``estimate`` and the counts logged (``strip``, ``points``, ``keypoints``, ``elevation``).
    """
    from .. import viewer

    est, strip_world, strip_xz = frame_stages(depth, intrinsics, world_from_camera, toe_xz_m, foot_y_m,
                                              config, timestamp_s)
    viewer.log_camera(rec, world_from_camera, depth_m=_metres(depth, intrinsics), intrinsics=intrinsics)
    n_strip = viewer.log_strip(rec, strip_world)
    viewer.log_estimate_3d(rec, est, foot_y_m)
    if chain is not None:
        viewer.log_leg(rec, chain, foot_y_m)
    viewer.log_boxes_3d(rec, truth_boxes)
    counts = viewer.log_sagittal(rec, strip_xz, est, true_front_m, true_height_m)
    if leg_angles_rad is not None:
        viewer.log_joint_point(rec, *leg_angles_rad)
        viewer.log_scalar(rec, "series/angles/theta_h_deg", math.degrees(leg_angles_rad[0]))
        viewer.log_scalar(rec, "series/angles/theta_k_deg", math.degrees(leg_angles_rad[1]))
    viewer.log_text(rec, "log/estimate", _describe(est))
    return {"estimate": est, "strip": n_strip, **counts}


def _metres(depth, intrinsics):
    import numpy as np

    d = np.asarray(depth)
    return d.astype(np.float64) * intrinsics.depth_units_m if d.dtype == np.uint16 else d.astype(np.float64)


def _describe(est) -> str:
    if not est.valid:
        return f"invalid ({est.reason}): fallback z_m {est.z_m * 100:.1f} cm, x_c {est.x_c * 100:.1f} cm"
    fb = " (fallback: nothing above the toe)" if est.fallback else ""
    return (f"z_m' {est.z_m_raw * 100:.1f} cm, z_m {est.z_m * 100:.1f} cm, x_c {est.x_c * 100:.1f} cm{fb}, "
            f"{est.n_points.get('cropped', 0)} strip points, {len(est.keypoints)} key points")


# ------------------------------------------------------------------------------------ inputs
def log_box(rec, height_m: float, distance_m: float, config=None) -> dict:
    """One exact ray-cast frame: a box ``height_m`` high whose front is ``distance_m`` ahead of the toe."""
    from .. import viewer
    from ..camera import Intrinsics
    from ..leg import stance_chain, world_from_camera_leg
    from ..scene import Box, Scene, raycast_depth

    if not (0 < height_m < 0.5):
        raise CommandError(f"--box HEIGHT_M: expected 0 to 0.5 m, got {height_m}")
    if not (0.05 <= distance_m <= 1.5):
        raise CommandError(f"--box DISTANCE_M: expected 0.05 to 1.5 m ahead of the toe, got {distance_m}")
    intr = Intrinsics.d435_default()
    # Late stance: thigh extended 20 deg, knee 5 deg, ankle dorsiflexed 10 deg, toe at the origin.
    th, tk, ta = math.radians(-20.0), math.radians(5.0), math.radians(10.0)
    T = world_from_camera_leg(th, tk, ta, (0.0, 0.0))
    box = Box.on_ground(distance_m, 0.3, 0.4, height_m)
    depth = raycast_depth(Scene((box,)), intr, T)
    viewer.log_static(rec, intr)
    viewer.set_time(rec, sample=0, time_s=0.0)
    return log_perception_frame(rec, depth, intr, T, (0.0, 0.0), config=config,
                                chain=stance_chain(th, tk, ta, (0.0, 0.0)), leg_angles_rad=(th, tk),
                                truth_boxes=(box,), true_front_m=box.x_min_m, true_height_m=height_m)


def _pose_source(args, recording):
    """``(timestamp_s, depth, intrinsics) -> (world_from_camera, toe_xz, foot_y, leg_state or None)``."""
    import numpy as np

    from ..leg import CameraMount, LegGeometry
    from ..transform import load_pose_json, world_from_camera_from_accel, world_from_camera_from_leg

    toe_default = tuple(args.toe) if args.toe is not None else (0.0, 0.0)
    foot_default = args.foot_y_m if args.foot_y_m is not None else 0.0
    if args.pose == "legstates":
        from ..sources import legstates_path, read_legstates

        states = read_legstates(legstates_path(recording.path))
        if not states:
            raise CommandError(f"{legstates_path(recording.path)}: no leg states")
        ts = np.array([s.timestamp_s for s in states])

        def pose(t, depth, intr):
            # The newest state at or before the frame; a frame older than every state uses the first.
            i = max(int(np.searchsorted(ts, t, side="right")) - 1, 0)
            s = states[i]
            return (world_from_camera_from_leg(s), (s.toe_x_m, s.toe_z_m), s.foot_y_m, s)
        return pose
    if args.pose == "accel":
        from .. import dataset as ds
        from ..sources import legstates_path, read_legstates

        if not recording.accel:
            raise CommandError(f"--pose accel: {recording.path} has no accelerometer samples (a D435, not a D435i?)")
        # As `stepsight eval --pose accel` (perception.dataset): the accelerometer averaged over a short
        # window picks the ground plane near the toe, whose normal and distance give the pose; the
        # toe's place relative to the camera comes from the leg states (the accelerometer cannot see it).
        side = legstates_path(recording.path)
        states = read_legstates(side) if side.exists() else []
        ts = np.array([s.timestamp_s for s in states])

        def pose(t, depth, intr):
            a = ds.accel_at(recording.accel, t)
            if not states:  # no leg: the accelerometer's tilt alone (off by the leg's motion in late stance)
                return world_from_camera_from_accel(a, ds.ground_points(depth, intr)), toe_default, foot_default, None
            s = states[max(int(np.searchsorted(ts, t, side="right")) - 1, 0)]
            probe = ds.Sample(id=str(t), label=ds.Label("level", False, 0.0, 0.0, 0.0, 0.0, False),
                              toe_m=(s.toe_x_m, s.toe_z_m), foot_y_m=s.foot_y_m, leg=s)
            T, toe, foot_y = ds.pose_for(probe, "accel", depth, intr, recording.accel, t, LegGeometry(), CameraMount())
            return T, (float(toe[0]), float(toe[1])), float(foot_y), None
        return pose

    path = Path(args.pose)
    if not path.exists():
        raise CommandError(f"--pose: expected 'legstates', 'accel' or a pose JSON file, got {args.pose!r} "
                           f"(no such file)")
    T = load_pose_json(path)
    return lambda t, depth, intr: (T, toe_default, foot_default, None)


def log_recording(rec, path, args, config=None) -> dict:
    """Every frame (``--first``, ``--limit``) of a recording through the pipeline, on ``frame`` and ``time``."""
    from .. import viewer
    from ..leg import stance_chain
    from ..recording import read_recording

    n = max(int(args.limit), 1)
    recording = read_recording(path, frames=range(args.first, args.first + n))
    chosen = range(args.first, min(args.first + n, len(recording.depth_frames)))
    if len(chosen) == 0:
        raise CommandError(f"{path}: no depth frames from index {args.first} "
                           f"({len(recording.depth_frames)} in the recording)")
    pose = _pose_source(args, recording)
    viewer.log_static(rec, recording.intrinsics)
    viewer.log_text(rec, "log/recording", f"{path} ({recording.device_name}), {len(recording.depth_frames)} frames, "
                                          f"pose {args.pose}")
    t0 = recording.depth_frames[0][0]
    shown, invalid = 0, 0
    for idx in chosen:
        number = recording.depth_frame_numbers[idx]
        t, depth = recording.depth_frames[idx]
        viewer.set_time(rec, frame=int(idx), time_s=float(t - t0))
        if depth is None:  # the SDK delivered the timestamp but not the image
            viewer.log_text(rec, "log/estimate", f"frame {number}: no image")
            invalid += 1
            continue
        try:
            T, toe, foot_y, state = pose(t, depth, recording.intrinsics)
        except ValueError as e:  # no ground plane, bad pose file: reported on the frame, not fatal
            viewer.log_text(rec, "log/estimate", f"frame {number}: no pose ({e})")
            invalid += 1
            continue
        chain = angles = None
        if state is not None:
            chain = stance_chain(state.thigh_pitch_rad, state.knee_rad, state.ankle_rad, toe)
            angles = (state.thigh_pitch_rad, state.knee_rad)
        info = log_perception_frame(rec, depth, recording.intrinsics, T, toe, foot_y_m=foot_y, config=config,
                                    chain=chain, leg_angles_rad=angles, timestamp_s=float(t))
        est = info["estimate"]
        viewer.log_scalar(rec, "series/height/z_m", est.z_m)
        viewer.log_scalar(rec, "series/height/toe_z_m", float(toe[1]))
        invalid += 0 if est.valid else 1
        shown += 1
    return {"frames": shown, "invalid": invalid}


def _label_box(sample):
    """The labelled obstacle as a world-frame box (None on level ground)."""
    from ..scene import Box

    lab = sample.label
    if not lab.obstacle or lab.height_m <= 0:
        return None
    front = sample.toe_m[0] + lab.front_distance_m
    yc = sample.foot_y_m + float(lab.extra.get("lateral_offset_m", 0.0))
    length = lab.length_m if lab.length_m > 0 else 0.3
    width = lab.width_m if lab.width_m > 0 else 0.4
    return Box.on_ground(front, length, width, lab.height_m, yc)


def log_dataset(rec, root, args, config=None) -> dict:
    """Dataset samples (``--first``, ``--limit``) on the ``sample`` timeline, each with its label.

    The pose source is the evaluation's (``gt``, ``leg`` or ``accel``, :func:`perception.dataset.evaluate`),
    so a sample looks here as it was scored. A sample whose depth cannot be read, or whose pose
    cannot be computed, is reported in the text log and skipped; the others are still shown.
    """
    import numpy as np

    from .. import dataset as ds
    from .. import viewer
    from ..leg import stance_chain
    from ..recording import RecordingError, read_recording

    pose = args.pose if args.pose in ds.POSE_SOURCES else None
    if pose is None:
        raise CommandError(f"--pose: datasets take one of {ds.POSE_SOURCES}, got {args.pose!r}")
    data = ds.load_dataset(root)
    chosen = list(enumerate(data.samples))[args.first:args.first + args.limit]
    if not chosen:
        raise CommandError(f"{root}: no samples from index {args.first} ({len(data.samples)} in the dataset)")
    tag = "SYNTHETIC" if data.synthetic else "recorded"
    viewer.log_text(rec, "log/dataset", f"dataset {data.name} ({tag}), {len(data.samples)} samples, pose {pose}")
    cache: dict = {}
    shown, skipped, static_done = 0, 0, False
    for i, sample in chosen:
        viewer.set_time(rec, sample=i)
        lab = sample.label
        desc = (f"sample {sample.id}: {lab.task}" + (f", {lab.height_m * 100:.1f} cm at {lab.front_distance_m * 100:.1f} cm"
                                                     f"{'' if lab.in_view else ' (out of view)'}" if lab.obstacle else ""))
        try:
            if sample.recording is not None:
                key = str(sample.recording)
                if key not in cache:
                    cache.clear()  # one recording in memory at a time
                    want = [s.frame for _, s in chosen if s.recording == sample.recording]
                    cache[key] = read_recording(sample.recording, frames=want)
                r = cache[key]
                if sample.frame >= len(r.depth_frames):
                    raise ValueError(f"frame {sample.frame} out of range ({len(r.depth_frames)} frames)")
                ts, depth = r.depth_frames[sample.frame]
                intr, accel = r.intrinsics, r.accel
            else:
                depth, intr, accel, ts = ds.load_depth_image(sample.depth), sample.intrinsics, [], 0.0
            ts = sample.timestamp_s if sample.timestamp_s is not None else ts
            T, toe, foot_y = ds.pose_for(sample, pose, depth, intr, accel, ts, data.geometry, data.mount)
        except (FileNotFoundError, RecordingError, RuntimeError, ValueError) as e:
            viewer.log_text(rec, "log/estimate", f"{desc}: skipped ({e})")
            skipped += 1
            continue
        if not static_done:
            viewer.log_static(rec, intr)
            static_done = True
        leg = sample.leg_true or sample.leg
        chain = angles = None
        if leg is not None:
            chain = stance_chain(leg.thigh_pitch_rad, leg.knee_rad, leg.ankle_rad, tuple(toe), data.geometry)
            angles = (leg.thigh_pitch_rad, leg.knee_rad)
        box = _label_box(sample)
        info = log_perception_frame(rec, depth, intr, T, np.asarray(toe, float), foot_y_m=foot_y, config=config,
                                    chain=chain, leg_angles_rad=angles, truth_boxes=() if box is None else (box,),
                                    true_front_m=None if box is None else box.x_min_m,
                                    true_height_m=None if box is None else box.z_max_m, timestamp_s=float(ts))
        viewer.log_text(rec, "log/label", desc)
        est = info["estimate"]
        viewer.log_scalar(rec, "series/height/z_m", est.z_m)
        viewer.log_scalar(rec, "series/height/toe_z_m", float(toe[1]))
        viewer.log_scalar(rec, "series/height/true_height_m", lab.height_m if lab.obstacle else 0.0)
        shown += 1
    if not static_done:
        viewer.log_static(rec)
    return {"samples": shown, "skipped": skipped, "data": tag.lower()}


def log_simulated(rec, args) -> dict:
    """A simulated trial through the ``stepsight.viewers`` entry point ``trial``."""
    from importlib.metadata import entry_points

    eps = [ep for ep in entry_points(group="stepsight.viewers") if ep.name == "trial"]
    if not eps:
        raise CommandError("--simulate needs the 'trial' entry point of group stepsight.viewers "
                           "(control.view_trial:log_trial); reinstall with `pip install -e .`")
    log_trial = eps[0].load()
    params = {"task": args.task, "height_m": args.height_m, "distance_m": args.distance_m, "seed": args.seed,
              "mode": args.mode, "perception": args.perception, "until_s": args.until_s}
    return log_trial(rec, params)


# ------------------------------------------------------------------------------------- run
def run(args) -> int:
    from .. import viewer
    from ..pipeline import PipelineConfig

    chosen = [bool(args.simulate), args.box is not None, args.source is not None]
    if sum(chosen) != 1:
        raise CommandError("give exactly one input: a recording or dataset path, --simulate, or --box HEIGHT_M DISTANCE_M")
    if args.limit < 1 or args.first < 0:
        raise CommandError(f"--first must be >= 0 and --limit >= 1, got {args.first} and {args.limit}")
    for name in ("web_port", "grpc_port"):
        if args.serve and not 0 < getattr(args, name) < 65536:
            raise CommandError(f"--{name.replace('_', '-')}: expected 1 to 65535, got {getattr(args, name)}")
    config = PipelineConfig(mode=args.mode)

    save_path = Path(args.save) if args.save else None
    display = viewer.has_display()
    want_spawn = args.spawn or (not args.save and not args.serve and not args.screenshot and display)
    if save_path is None:
        save_path = Path(DEFAULT_RRD)
    if save_path.suffix != ".rrd":
        raise CommandError(f"--save: expected a .rrd file name, got {str(save_path)!r}")

    # The input decides the timeline the viewer opens on (and the time series plot against).
    if args.simulate or args.box is not None:
        kind, timeline = ("simulate" if args.simulate else "box"), viewer.TIMELINE_TIME
    else:
        src = Path(args.source)
        if not src.exists():
            raise FileNotFoundError(f"view: no such recording or dataset: {src}")
        if src.is_dir() or src.name == "dataset.json":
            kind, timeline = "dataset", viewer.TIMELINE_SAMPLE
            args.pose = args.pose or "gt"
        elif src.suffix.lower() in (".db3", ".bag"):
            kind, timeline = "recording", viewer.TIMELINE_FRAME
            args.pose = args.pose or "legstates"
        else:
            raise CommandError(f"view: expected a .db3/.bag recording or a dataset directory, got {src}")

    rec = viewer.new_recording("view")
    viewer.save(rec, save_path, viewer.blueprint(timeline=timeline))
    try:
        if kind == "simulate":
            info = log_simulated(rec, args)
        elif kind == "box":
            info = log_box(rec, args.box[0], args.box[1], config)
            info = {k: v for k, v in info.items() if k != "estimate"} | {"estimate": _describe(info["estimate"])}
        elif kind == "dataset":
            info = log_dataset(rec, src, args, config)
        else:
            info = log_recording(rec, src, args, config)
    finally:
        viewer.finish(rec)
    print(f"stepsight view: wrote {save_path} ({save_path.stat().st_size / 1e6:.1f} MB): "
          + ", ".join(f"{k} {v}" for k, v in info.items()))

    if args.screenshot:
        if args.screenshot_width is not None and args.screenshot_width < 100:
            raise CommandError(f"--screenshot-width: expected at least 100 px, got {args.screenshot_width}")
        png = viewer.screenshot(save_path, args.screenshot, window_size=args.window_size,
                                max_width_px=args.screenshot_width)
        print(f"stepsight view: screenshot {png}")
    if want_spawn:
        if display:
            viewer.spawn_viewer(save_path)
            print(f"stepsight view: opened {save_path} in the rerun viewer")
        else:
            print(f"stepsight view: no display; open the file elsewhere with `rerun {save_path}`, "
                  f"or serve it with `stepsight view ... --serve`, or render it with --screenshot FILE.png")
    elif not args.serve and not args.screenshot and not args.save:
        print(f"stepsight view: no display; open the file with `rerun {save_path}`")
    if args.serve:
        import subprocess

        cmd = viewer.serve_command(save_path, bind=args.bind, web_port=args.web_port, grpc_port=args.grpc_port)
        host = "localhost" if args.bind in ("127.0.0.1", "::1", "localhost") else args.bind
        print(f"stepsight view: serving {save_path}: open http://{host}:{args.web_port}/?url=rerun%2Bhttp%3A%2F%2F"
              f"{host}%3A{args.grpc_port}%2Fproxy (Ctrl-C stops)")
        sys.stdout.flush()
        try:
            return subprocess.call(cmd)
        except KeyboardInterrupt:
            return 0
    return 0
