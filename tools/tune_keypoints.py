"""Measure the key-point parameters (clusters, pre-binning, pixel stride) on synthetic scenes.

The defaults of ``perception.keypoints`` / ``perception.pipeline`` (n_clusters, bin_m, pixel_stride,
the refined mode's minimum obstacle height) are chosen from this script's output. It uses its own
seed (101 by default) and random scenes, none of which the tests use; the tests use fixed poses and
boxes. All frames are synthetic: ray-cast from perception.scene, optionally with the D435 error
model of perception.simulator.

For every setting it reports, over random box scenes (4 to 16 cm high, fronts 15 to 90 cm) and
level-ground scenes:

* paper mode: median and 95th percentile of |z_m' - h| and |x_c - front| against the exact label;
* refined mode: the same, plus the share of boxes detected;
* agreement with the reference (all pixels, no pre-binning) in paper mode (|dx_c| median, p95);
* level ground with D435 noise: the share of frames that are *not* a fallback (false obstacles),
  and the largest z_m' seen there (what a minimum obstacle height has to exceed);
* the median time of the key-point stage and of the whole pipeline.

Usage::

    .venv/bin/python tools/tune_keypoints.py [--seed 101] [--scenes 40] [--quick] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from perception.camera import Intrinsics, pixel_rays
from perception.leg import world_from_camera_leg
from perception.pipeline import PipelineConfig, estimate_obstacle
from perception.scene import Box, Scene, raycast_depth


def scenes(seed: int, n: int, noisy: bool):
    """(depth uint16, T, height_m or 0, front_m or None) for random box scenes and level ground."""
    from perception.simulator import D435Noise, apply_d435_noise

    intr = Intrinsics.d435_default()
    rays = pixel_rays(intr)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        T = world_from_camera_leg(float(rng.uniform(-0.24, -0.16)), float(rng.uniform(0.08, 0.2)),
                                  float(rng.uniform(0.12, 0.28)), (0.0, 0.0))
        if i % 5 == 4:
            h, front, boxes = 0.0, None, ()
        else:
            h = float(rng.uniform(0.04, 0.16))
            front = float(rng.uniform(0.15, 0.85))
            boxes = (Box.on_ground(front, float(rng.uniform(0.2, 0.4)), 0.4, h, float(rng.uniform(-0.03, 0.03))),)
        d = raycast_depth(Scene(boxes), intr, T, rays=rays)
        counts = (apply_d435_noise(d, intr, D435Noise(), rng) if noisy
                  else np.round(d / intr.depth_units_m).astype(np.uint16))
        out.append((counts, T, h, front))
    return intr, out


def evaluate(intr, frames, cfg: PipelineConfig, reference=None):
    paper_z, paper_x, ref_z, ref_x, det, level_false, level_z, t_kp, t_all = [], [], [], [], [], [], [], [], []
    ests = []
    for counts, T, h, front in frames:
        e = estimate_obstacle(counts, intr, T, (0.0, 0.0), cfg)
        ests.append(e)
        t_kp.append(e.timings_ms.get("keypoints", 0.0))
        t_all.append(e.timings_ms.get("total", 0.0))
        if front is None:
            level_false.append(not e.fallback)
            level_z.append(e.z_m_raw)
            continue
        paper_z.append(abs(e.z_m_raw - h))
        paper_x.append(abs(e.x_c - front) if not e.fallback else np.inf)
        det.append(not e.fallback)
    if reference is not None:
        for e, r, (_, _, h, front) in zip(ests, reference, frames):
            if front is not None and not e.fallback and not r.fallback:
                ref_x.append(abs(e.x_c - r.x_c))
                ref_z.append(abs(e.z_m - r.z_m))

    def q(v, p):
        v = np.asarray(v, float)
        return float(np.percentile(v, p)) * 1e3 if v.size else float("nan")

    return {"z_err_mm_median": q(paper_z, 50), "z_err_mm_p95": q(paper_z, 95),
            "x_err_mm_median": q(paper_x, 50), "x_err_mm_p95": q(paper_x, 95),
            "detected": float(np.mean(det)) if det else float("nan"),
            "vs_reference_dx_mm_median": q(ref_x, 50), "vs_reference_dx_mm_p95": q(ref_x, 95),
            "vs_reference_dz_mm_p95": q(ref_z, 95),
            "level_false_obstacle": float(np.mean(level_false)) if level_false else float("nan"),
            "level_max_z_raw_mm": 1e3 * max(level_z, default=0.0),
            "keypoints_ms_median": float(np.median(t_kp)), "total_ms_median": float(np.median(t_all))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from threadpoolctl import threadpool_limits

    n = 10 if args.quick else args.scenes
    clusters = (8, 12, 16) if args.quick else (8, 10, 12, 16, 20, 24)
    bins = (0.0, 0.005) if args.quick else (0.0, 0.0025, 0.005, 0.01, 0.02)
    strides = (1, 2) if args.quick else (1, 2, 4)
    results = []
    with threadpool_limits(1):
        for noisy in (False, True):
            intr, frames = scenes(args.seed + int(noisy), n, noisy)
            for mode in ("paper", "refined"):
                ref_by_k = {}
                for k in clusters:
                    # the reference of this cluster count: every pixel, no pre-binning
                    ref_cfg = PipelineConfig(mode=mode, n_clusters=k, bin_m=0.0, pixel_stride=1)
                    ref_by_k[k] = [estimate_obstacle(c, intr, T, (0.0, 0.0), ref_cfg) for c, T, _, _ in frames]
                    for b in bins:
                        for s in strides:
                            cfg = PipelineConfig(mode=mode, n_clusters=k, bin_m=b, pixel_stride=s,
                                                 min_obstacle_height_m=0.0)
                            t = time.perf_counter()
                            r = evaluate(intr, frames, cfg, ref_by_k[k])
                            r.update(noisy=noisy, mode=mode, n_clusters=k, bin_m=b, pixel_stride=s,
                                     seconds=time.perf_counter() - t)
                            results.append(r)
                            print(f"{'noisy' if noisy else 'clean'} {mode:7s} k={k:2d} bin={b * 1e3:4.1f}mm stride={s} "
                                  f"z {r['z_err_mm_median']:5.1f}/{r['z_err_mm_p95']:5.1f} x {r['x_err_mm_median']:5.1f}/"
                                  f"{r['x_err_mm_p95']:6.1f} det {r['detected']:.2f} ref dx {r['vs_reference_dx_mm_median']:5.1f}/"
                                  f"{r['vs_reference_dx_mm_p95']:5.1f} level false {r['level_false_obstacle']:.2f} "
                                  f"(max z' {r['level_max_z_raw_mm']:4.1f} mm) kp {r['keypoints_ms_median']:.2f} ms "
                                  f"total {r['total_ms_median']:.2f} ms", flush=True)
        level = level_ground_with_pose_error(args.seed + 7, 6 if args.quick else 20)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"synthetic": True, "seed": args.seed, "scenes": n, "results": results,
                       "level_ground_pose_error": level}, fh, indent=1)


def level_ground_with_pose_error(seed: int, n: int):
    """Level ground (D435 noise) seen with a camera pitch error: the largest z_m' the rule then sees.

    A real IMU mount is off by a degree or two (the issue); the minimum obstacle height of refined
    mode has to exceed what that tilt makes of level ground, or the ground-plane refinement has to
    remove it first.
    """
    from perception.leg import rot_x
    from perception.simulator import D435Noise, apply_d435_noise

    intr = Intrinsics.d435_default()
    rays = pixel_rays(intr)
    rng = np.random.default_rng(seed)
    out = {}
    frames = []
    for _ in range(n):
        T = world_from_camera_leg(float(rng.uniform(-0.24, -0.16)), float(rng.uniform(0.08, 0.2)),
                                  float(rng.uniform(0.12, 0.28)), (0.0, 0.0))
        d = raycast_depth(Scene(), intr, T, rays=rays)
        frames.append((apply_d435_noise(d, intr, D435Noise(), rng), T))
    cfg = PipelineConfig(mode="refined", min_obstacle_height_m=0.0)
    for err_deg in (0.0, 0.5, 1.0, 2.0):
        zs = []
        for counts, T in frames:
            for sign in (-1, 1):
                # the pose the pipeline is given is pitched by err about the camera's lateral axis
                E = np.eye(4)
                E[:3, :3] = T[:3, :3] @ rot_x(sign * np.radians(err_deg)) @ T[:3, :3].T
                Tp = E @ T
                Tp[:3, 3] = T[:3, 3]
                zs.append(estimate_obstacle(counts, intr, Tp, (0.0, 0.0), cfg).z_m_raw)
        out[f"{err_deg:.1f}"] = {"max_z_raw_mm": 1e3 * max(zs), "median_z_raw_mm": 1e3 * float(np.median(zs))}
        print(f"level ground, pitch error +-{err_deg:.1f} deg: z_m' median {out[f'{err_deg:.1f}']['median_z_raw_mm']:.1f} mm, "
              f"max {out[f'{err_deg:.1f}']['max_z_raw_mm']:.1f} mm", flush=True)
    return out


if __name__ == "__main__":
    main()
