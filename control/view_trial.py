"""A simulated trial in the rerun viewer: ``stepsight view --simulate`` (entry point ``stepsight.viewers:trial``).

Runs one closed-loop trial (:func:`control.trials.run_trial`) with the cooperative controller and
logs it through :mod:`perception.viewer` (perception never imports control; this module computes
the joint-space picture with control's modules and hands plain arrays to the viewer):

* the late-stance capture: the synthetic D435 frame (exact ray cast plus the D435 error model)
  through the real pipeline, or the ground-truth estimate, at the capture time;
* during the swing, every ``frame_every_s``: M_x^t and M_z^t for the current hip position (M_z
  with the hip height the controller freezes once the boundary's slope turns negative), P^t and
  the trajectory so far coloured by phase, the M_x edge at the current knee angle, the tangent of
  M_z's boundary in phase two, and the swing leg in 3D;
* every tick: theta_h, theta_k command and measured, phase, toe height against z_m.

Everything here is synthetic (simulated user, scene and camera) and the viewer's text log says so.
Time is seconds from the nominal toe-off of the simulated user (negative during late stance).
"""

from __future__ import annotations

import math

import numpy as np

from perception.leg import LegGeometry, stance_chain, world_from_camera_leg

from .controller import KNEE_MAX_RAD, SwingController
from .kinematics import SwingModel, foot_points
from .regions import EMPTY, FULL, OK, mx_edge, mz_boundary
from .trials import CAPTURE_BEFORE_TOE_OFF_S, TrialSpec, ground_truth_estimate, run_trial

#: The hip range the regions are drawn over (the joint-space view's range), radians.
HIP_RANGE_RAD = (math.radians(-30.0), math.radians(50.0))
KNEE_RANGE_RAD = (0.0, KNEE_MAX_RAD)
_TASKS = {"step-over": "over", "step-on": "on", "level": "level", "over": "over", "on": "on"}


def _longest_run(valid: np.ndarray) -> slice | None:
    best, start, best_len = None, None, 0
    for i, v in enumerate(np.r_[valid, False]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if i - start > best_len:
                best, best_len = slice(start, i), i - start
            start = None
    return best


def mz_polygon(z_h_m: float, z_m: float, model: SwingModel, hip_range_rad=HIP_RANGE_RAD,
               knee_range_rad=KNEE_RANGE_RAD, step_rad: float = math.radians(0.5)) -> np.ndarray:
    """Outline of M_z^t (toe below z_m) clipped to the drawn hip and knee ranges.

    At each hip angle the toe is below z_m for knee angles in the band
    ``(2 (theta_h + beta) - b, b)`` around ``theta_h + beta`` (``b`` = :func:`control.regions.mz_boundary`);
    FULL columns cover the whole knee range, EMPTY ones nothing. The longest contiguous run of
    hip angles is outlined (upper edge forwards, lower edge back).

    Returns
    -------
    polygon : (K, 2) float64, (theta_h, theta_k) radians; (0, 2) if M_z is empty in the range.

    Examples
    --------
    >>> m = SwingModel.from_geometry()
    >>> p = mz_polygon(0.88, 0.09, m)
    >>> p.shape[1], bool(np.all(p[:, 1] <= KNEE_MAX_RAD + 1e-12))
    (2, True)
    """
    k0, k1 = knee_range_rad
    hs = np.arange(hip_range_rad[0], hip_range_rad[1] + 1e-9, step_rad)
    up, lo = np.empty(len(hs)), np.empty(len(hs))
    for i, th in enumerate(hs):
        status, b, _ = mz_boundary(float(th), z_h_m, z_m, model)
        if status == OK:
            up[i], lo[i] = min(b, k1), max(2.0 * (th + model.beta_toe_rad) - b, k0)
        elif status == FULL:
            up[i], lo[i] = k1, k0
        else:
            up[i], lo[i] = k0, k0
    run = _longest_run(up > lo + 1e-9)
    if run is None:
        return np.zeros((0, 2))
    h = hs[run]
    return np.vstack([np.c_[h, up[run]], np.c_[h[::-1], lo[run][::-1]]])


def mx_polygon(x_h_m: float, x_obs_m: float, model: SwingModel, hip_range_rad=HIP_RANGE_RAD,
               knee_range_rad=KNEE_RANGE_RAD, step_rad: float = math.radians(1.0)) -> np.ndarray:
    """Outline of M_x^t (toe behind x_obs): hip angles below the edge theta_h'(theta_k), clipped.

    Returns
    -------
    polygon : (K, 2) float64, (theta_h, theta_k) radians; (0, 2) if M_x is empty in the range.

    Examples
    --------
    >>> m = SwingModel.from_geometry()
    >>> p = mx_polygon(-0.2, 0.4, m)
    >>> bool(len(p) > 4 and p[:, 0].min() == HIP_RANGE_RAD[0])
    True
    """
    h0, h1 = hip_range_rad
    ks = np.arange(knee_range_rad[0], knee_range_rad[1] + 1e-9, step_rad)
    right = np.empty(len(ks))
    for i, tk in enumerate(ks):
        status, th_e = mx_edge(float(tk), x_h_m, x_obs_m, model)
        right[i] = min(max(th_e, h0), h1) if status == OK else (h1 if status == EMPTY else h0)
    run = _longest_run(right > h0 + 1e-9)
    if run is None:
        return np.zeros((0, 2))
    k = ks[run]
    return np.vstack([np.c_[np.full(len(k), h0), k], np.c_[right[run][::-1], k[::-1]]])


def record_trial(spec: TrialSpec, estimate=None, perception: str = "camera", seed: int = 0,
                 geometry: LegGeometry = LegGeometry(), frame_every_s: float = 0.01, mode: str = "paper") -> dict:
    """Run one trial with the cooperative controller and collect what the viewer shows.

    The capture pose is found with a first run without perception (the user is the same in
    both runs: it is drawn from the spec's seed); the frame is then rendered and estimated, and
    the trial runs again with that estimate.

    Returns
    -------
    dict with ``result`` (TrialResult), ``estimate``, ``capture`` (time_s, theta_h, theta_k,
    theta_a, world_from_camera, depth_m or None), ``ticks`` (dict of (N,) arrays) and
    ``frames`` (list of (JointSpaceFrame kwargs, swing leg points, hip (x, z)) every
    ``frame_every_s``). ``mode`` is the pipeline's (``"paper"`` or ``"refined"``) in camera mode.
    """
    t_cap = -CAPTURE_BEFORE_TOE_OFF_S
    cap = {}

    def grab(s, cmd, user):
        if not cap and s.time_s >= t_cap:
            cap.update(time_s=s.time_s, theta_h=s.hip_angle_rad, theta_k=s.knee_angle_rad, theta_a=s.ankle_angle_rad)

    run_trial(spec, "cooperative", "none", geometry=geometry, on_tick=grab)
    T = world_from_camera_leg(cap["theta_h"], cap["theta_k"], cap["theta_a"], (0.0, 0.0), 0.0, 0.0, geometry)
    cap["world_from_camera"] = T
    cap["depth_m"] = None
    if estimate is None:
        if perception == "camera":
            from perception.camera import Intrinsics
            from perception.pipeline import PipelineConfig, estimate_obstacle
            from perception.scene import raycast_depth
            from perception.simulator import D435Noise, apply_d435_noise

            intr = Intrinsics.d435_default()
            exact = raycast_depth(spec.scene(), intr, T)
            counts = apply_d435_noise(exact, intr, D435Noise(), np.random.default_rng(seed))
            cap["depth_m"], cap["intrinsics"] = counts, intr
            estimate = estimate_obstacle(counts, intr, T, (0.0, 0.0), PipelineConfig(mode=mode), timestamp_s=cap["time_s"])
        elif perception == "gt":
            estimate = ground_truth_estimate(spec, (0.0, 0.0), spec.task != "level", cap["time_s"])
        else:
            raise ValueError(f"perception: expected 'camera' or 'gt', got {perception!r}")

    ctl = SwingController(geometry=geometry)
    model = ctl.model
    names = ("time_s", "theta_h_rad", "theta_k_cmd_rad", "theta_k_rad", "phase", "toe_z_m", "z_m")
    ticks = {n: [] for n in names}
    frames = []
    last = [-math.inf]

    def tick(s, cmd, user):
        swing = cmd.mode == "swing"
        pts = foot_points(s.hip_angle_rad, s.knee_angle_rad, s.ankle_angle_rad, s.hip_x_m, s.hip_z_m, geometry)
        z_m = ctl.z_m if ctl.phase_times_s else estimate.z_m
        for n, v in zip(names, (s.time_s, s.hip_angle_rad, cmd.knee_position_rad, s.knee_angle_rad,
                                cmd.phase if swing else 0, float(pts["toe"][1]), z_m)):
            ticks[n].append(float(v))
        if not swing or s.time_s - last[0] < frame_every_s - 1e-9:
            return
        last[0] = s.time_s
        # The controller freezes the hip height used for M_z once b' < 0 (paper, phase two).
        z_h_mz = ctl.mz_hip_z_m if ctl.mz_hip_z_m is not None else s.hip_z_m
        st, b, slope = mz_boundary(s.hip_angle_rad, z_h_mz, ctl.z_m, model)
        edge_st, edge = mx_edge(s.knee_angle_rad, s.hip_x_m, ctl.x_obs, model)
        frames.append((dict(time_s=s.time_s, theta_h_rad=s.hip_angle_rad, theta_k_rad=s.knee_angle_rad,
                            phase=int(cmd.phase),
                            m_x_polygon_rad=mx_polygon(s.hip_x_m, ctl.x_obs, model),
                            m_z_polygon_rad=mz_polygon(z_h_mz, ctl.z_m, model),
                            m_x_edge_rad=edge if edge_st == OK else None,
                            tangent_slope=slope if (st == OK and cmd.phase == 2) else None,
                            tangent_knee_rad=b if (st == OK and cmd.phase == 2) else None),
                       {k: np.asarray(v, float) for k, v in pts.items()}, (s.hip_x_m, s.hip_z_m)))

    result = run_trial(spec, ctl, estimate=estimate, geometry=geometry, on_tick=tick)
    return {"result": result, "estimate": estimate, "capture": cap, "model": model,
            "ticks": {n: np.asarray(v) for n, v in ticks.items()}, "frames": frames, "controller": ctl}


def log_trial(rec, params: dict) -> dict:
    """Entry point ``stepsight.viewers:trial``: simulate one trial and log it to ``rec``.

    Parameters
    ----------
    rec : rerun.RecordingStream
        From :func:`perception.viewer.new_recording`, with its sink already set.
    params : dict
        ``task`` ("step-over", "step-on", "level"), ``height_m``, ``distance_m`` (obstacle front
        ahead of the stance toe), ``seed``, optional ``perception`` ("camera", the default, or "gt")
        and ``until_s`` (log only up to this time: a snapshot of the swing at that instant, e.g.
        for a screenshot; the trial itself always runs to the end).

    Returns
    -------
    summary : dict
        Outcome figures for the command's one-line report.
    """
    from perception import viewer

    task = _TASKS.get(str(params.get("task", "step-over")))
    if task is None:
        raise ValueError(f"task: expected step-over, step-on or level, got {params.get('task')!r}")
    spec = TrialSpec(task, float(params.get("height_m", 0.08)) if task != "level" else 0.0,
                     float(params.get("distance_m", 0.4)) if task != "level" else 0.0, int(params.get("seed", 0)))
    perception = str(params.get("perception", "camera"))
    mode = str(params.get("mode", "paper"))
    data = record_trial(spec, perception=perception, seed=spec.seed, mode=mode)
    r, est, cap = data["result"], data["estimate"], data["capture"]
    geometry = LegGeometry()

    intr = cap.get("intrinsics")
    viewer.log_static(rec, intr)
    viewer.log_text(rec, "log/trial", f"SYNTHETIC trial: {task}, {spec.height_m * 100:.0f} cm at "
                                      f"{spec.distance_m * 100:.0f} cm, seed {spec.seed}, perception {perception}")
    # The capture frame at its time.
    viewer.set_time(rec, time_s=cap["time_s"])
    chain = stance_chain(cap["theta_h"], cap["theta_k"], cap["theta_a"], (0.0, 0.0), geometry)
    box = spec.box()
    viewer.log_boxes_3d(rec, () if box is None else (box,))
    viewer.log_camera(rec, cap["world_from_camera"], cap["depth_m"] * intr.depth_units_m
                      if cap["depth_m"] is not None else None, intr)
    if cap["depth_m"] is not None:
        from perception.commands.view import frame_stages

        from perception.pipeline import PipelineConfig

        _, strip_world, strip_xz = frame_stages(cap["depth_m"], intr, cap["world_from_camera"], (0.0, 0.0),
                                                config=PipelineConfig(mode=mode))
        viewer.log_strip(rec, strip_world)
    else:
        strip_xz = np.zeros((0, 2))
    viewer.log_estimate_3d(rec, est)
    viewer.log_leg(rec, chain, 0.0)
    viewer.log_sagittal(rec, strip_xz, est, None if box is None else box.x_min_m, None if box is None else box.z_max_m,
                        0.3 if box is None else box.x_max_m - box.x_min_m)
    viewer.log_joint_point(rec, cap["theta_h"], cap["theta_k"])
    viewer.log_text(rec, "log/estimate", f"capture: z_m {est.z_m * 100:.1f} cm, x_c {est.x_c * 100:.1f} cm, "
                                         f"valid {est.valid} ({est.reason})")
    # The swing.
    t = data["ticks"]
    until = params.get("until_s")
    frames = data["frames"]
    if until is not None:
        until = float(until)
        if not math.isfinite(until) or until < t["time_s"][0]:
            raise ValueError(f"until_s: expected a time after the trial's start ({t['time_s'][0]:.3f} s), got {until!r}")
        keep = t["time_s"] <= until
        t = {k: v[keep] for k, v in t.items()}
        frames = [f for f in frames if f[0]["time_s"] <= until]
    traj = np.c_[t["theta_h_rad"], t["theta_k_rad"]]
    swing = t["phase"] > 0
    i0 = int(np.argmax(swing)) if swing.any() else len(traj)
    n = 0
    for kw, pts, hip in frames:
        f = viewer.JointSpaceFrame(**kw)
        upto = int(np.searchsorted(t["time_s"], f.time_s, side="right"))
        viewer.log_joint_frame(rec, f, traj[i0:upto], t["phase"][i0:upto].astype(int))
        viewer.log_swing_leg(rec, hip, pts["knee"], pts["ankle"], pts["sole"], pts["heel"], pts["toe"], f.phase)
        n += 1
    viewer.log_series(rec, viewer.SwingSeries(t["time_s"], t["theta_h_rad"], t["theta_k_cmd_rad"], t["theta_k_rad"],
                                              t["phase"], t["toe_z_m"], t["z_m"]))
    return {"data": "synthetic", "task": task, "success": r.success, "cause": r.cause,
            "peak_knee_deg": round(math.degrees(r.peak_knee_rad), 1), "swing_s": round(r.swing_time_s, 3),
            "z_m_cm": round(r.z_m * 100, 1), "x_c_cm": round(r.x_c * 100, 1), "source": r.obstacle_source,
            "joint_frames": n, "ticks": int(len(t["time_s"]))}
