"""``stepsight bench``: speed of the perception pipeline against a reference written the obvious way.

Frames: 848x480 D435 frames of obstacle scenes, ray-cast from :mod:`perception.scene` (synthetic):
boxes of 4 to 16 cm at 15 to 90 cm, a staircase and level ground, seen from late-stance poses of
:func:`perception.leg.world_from_camera_leg`. Every frame is also run with the D435 error model of
:mod:`perception.simulator` (synthetic noise) for timing; accuracy against the reference is
compared on the noise-free frames only.

Reference, in the same run on the same frames: Open3D ``create_from_depth_image`` (every pixel),
``transform``, ``crop`` to the same strip box, then scikit-learn ``KMeans`` on all cropped points
(same cluster count and the same deterministic initialisation, so that the comparison measures the
pipeline's shortcuts, not initialisation luck), then the same obstacle extraction.

Everything is single-threaded (OpenMP and BLAS limited to one thread for both). Figures: median and
p99 per stage and in total, the speed-up (reference median / pipeline median), and the largest
|z_m| and |x_c| differences to the reference per mode.

Other packages add benchmarks to the same command through the ``stepsight.benchmarks`` entry-point
group: a callable (optionally taking ``quick``) returning a dict of figures, printed and stored in
the JSON under the entry point's name.
"""

from __future__ import annotations

import inspect
import time
from dataclasses import dataclass, replace

import numpy as np

from .camera import Intrinsics, block_rays, pixel_rays
from .leg import world_from_camera_leg
from .keypoints import quantile_init
from .obstacle import extract_obstacle
from .pipeline import PipelineConfig, estimate_obstacle
from .scene import Box, Scene, raycast_depth, staircase


@dataclass(frozen=True)
class BenchFrame:
    """One synthetic benchmark frame: uint16 depth counts, the exact pose, the toe, a label."""

    depth: np.ndarray
    world_from_camera: np.ndarray
    toe_xz_m: tuple
    label: str
    noisy: bool


def bench_frames(n_scenes: int = 24, seed: int = 1, noisy: bool = True, intrinsics: Intrinsics | None = None):
    """Synthetic 848x480 frames of obstacle scenes (noise-free, then the same scenes with D435 noise).

    Scenes cycle through box heights 4/8/12/16 cm and fronts 15 to 90 cm, with every 8th scene a
    staircase and every 12th level ground; the late-stance pose varies with the seed.
    """
    intr = intrinsics or Intrinsics.d435_default()
    rng = np.random.default_rng(seed)
    rays = pixel_rays(intr)
    heights = (0.04, 0.08, 0.12, 0.16)
    fronts = (0.15, 0.25, 0.35, 0.45, 0.55, 0.7, 0.8, 0.9)
    clean = []
    for i in range(n_scenes):
        th = float(rng.uniform(-0.22, -0.17))
        tk = float(rng.uniform(0.10, 0.18))
        ta = float(rng.uniform(0.15, 0.25))
        T = world_from_camera_leg(th, tk, ta, (0.0, 0.0))
        if i % 12 == 11:
            boxes, label = (), "level"
        elif i % 8 == 7:
            boxes, label = staircase(0.3, 3, 0.05, 0.22), "stairs"
        else:
            h, f = heights[i % 4], fronts[(i // 4 + i) % len(fronts)]
            boxes, label = (Box.on_ground(f, 0.3, 0.4, h),), f"box {h * 100:.0f} cm at {f * 100:.0f} cm"
        d = raycast_depth(Scene(boxes), intr, T, rays=rays)
        clean.append(BenchFrame(np.round(d / intr.depth_units_m).astype(np.uint16), T, (0.0, 0.0), label, False))
    frames = list(clean)
    if noisy:
        from .simulator import D435Noise, apply_d435_noise

        for f in clean:
            d = f.depth.astype(np.float64) * intr.depth_units_m
            frames.append(replace(f, depth=apply_d435_noise(d, intr, D435Noise(), rng), noisy=True))
    return intr, frames


def reference_estimate(depth: np.ndarray, intr: Intrinsics, world_from_camera: np.ndarray, toe_xz_m,
                       config: PipelineConfig = PipelineConfig(), *, foot_y_m: float = 0.0,
                       kmeans_init: str = "k-means++"):
    """The obvious implementation: Open3D cloud of every pixel, transform, crop, KMeans on all points.

    ``kmeans_init="k-means++"`` is scikit-learn's default (the timed reference);
    ``"quantile"`` starts K-means where the pipeline does, so that a comparison of results
    isolates the pipeline's shortcuts (block selection, pixel stride, pre-binning) from the local
    optimum K-means happens to reach.

    Returns (ObstacleEstimate, timings_ms dict).
    """
    import open3d as o3d
    from sklearn.cluster import KMeans

    t0 = time.perf_counter()
    img = o3d.geometry.Image(np.ascontiguousarray(depth))
    pin = o3d.camera.PinholeCameraIntrinsic(intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy)
    pcd = o3d.geometry.PointCloud.create_from_depth_image(img, pin, np.eye(4), depth_scale=1.0 / intr.depth_units_m,
                                                          depth_trunc=config.depth_max_m)
    t1 = time.perf_counter()
    pcd.transform(world_from_camera)
    t2 = time.perf_counter()
    lim = config.limits()
    toe_x = float(toe_xz_m[0])
    box = o3d.geometry.AxisAlignedBoundingBox(
        np.array([toe_x + lim.x_min_ahead_m, foot_y_m - lim.strip_width_m / 2, lim.z_min_m]),
        np.array([toe_x + lim.x_max_ahead_m, foot_y_m + lim.strip_width_m / 2, lim.z_max_m]))
    pts = np.asarray(pcd.crop(box).points)
    t3 = time.perf_counter()
    xz = pts[:, (0, 2)]
    t4 = time.perf_counter()
    if kmeans_init == "quantile":
        init = quantile_init(xz, np.ones(len(xz)), config.n_clusters)
        km = KMeans(n_clusters=len(init), init=init, n_init=1).fit(xz)
    else:  # scikit-learn's defaults (k-means++, n_init="auto"), seeded so that runs repeat
        km = KMeans(n_clusters=min(config.n_clusters, len(xz)), random_state=0).fit(xz)
    kp = km.cluster_centers_[np.argsort(km.cluster_centers_[:, 0])]
    t5 = time.perf_counter()
    est = extract_obstacle(kp, toe_xz_m, xz, config.extraction())
    t6 = time.perf_counter()
    timings = {"deproject": (t1 - t0) * 1e3, "transform": (t2 - t1) * 1e3, "crop": (t3 - t2) * 1e3,
               "project": (t4 - t3) * 1e3, "keypoints": (t5 - t4) * 1e3, "obstacle": (t6 - t5) * 1e3,
               "total": (t6 - t0) * 1e3}
    return est, timings


def _stats(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    return {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99)), "n": int(v.size)}


def _stage_table(timings: list) -> dict:
    keys = [k for k in timings[0]]
    return {k: _stats([t.get(k, 0.0) for t in timings]) for k in keys}


def run_perception_benchmark(quick: bool = False, seed: int = 1, repeats: int | None = None,
                             n_scenes: int | None = None, progress=None) -> dict:
    """Time the pipeline (paper and refined mode, scikit-learn and numpy K-means) and the reference.

    Returns a JSON-ready dict with ``pipeline_median_ms``, ``pipeline_p99_ms``,
    ``reference_median_ms``, ``speedup`` and ``stages`` (pipeline and reference per stage), plus
    accuracy against the reference on the noise-free frames.
    """
    from threadpoolctl import threadpool_limits

    n_scenes = n_scenes or (8 if quick else 24)
    repeats = repeats or (5 if quick else 20)
    intr, frames = bench_frames(n_scenes, seed)
    variants = {
        "paper": PipelineConfig(mode="paper"),
        "refined": PipelineConfig(mode="refined"),
        "paper_numpy_kmeans": PipelineConfig(mode="paper", kmeans_backend="numpy"),
        "refined_numpy_kmeans": PipelineConfig(mode="refined", kmeans_backend="numpy"),
    }
    br = block_rays(intr, PipelineConfig().block_px, PipelineConfig().pixel_stride)
    out = {"synthetic": True, "frames": len(frames), "noise_free_frames": sum(not f.noisy for f in frames),
           "repeats": repeats, "resolution": [intr.width, intr.height], "threads": 1}
    with threadpool_limits(limits=1):
        # warm-up: imports, caches
        for cfg in variants.values():
            estimate_obstacle(frames[0].depth, intr, frames[0].world_from_camera, frames[0].toe_xz_m, cfg, rays=br)
        reference_estimate(frames[0].depth, intr, frames[0].world_from_camera, frames[0].toe_xz_m)

        results = {name: [] for name in variants}
        timings = {name: [] for name in variants}
        wall = {name: [] for name in variants}
        cpu = {name: [] for name in variants}
        ref_t, ref_wall, ref_cpu, ref_est = [], [], [], []
        for i, f in enumerate(frames):
            for name, cfg in variants.items():
                for _ in range(repeats):
                    c, t = time.thread_time(), time.perf_counter()
                    e = estimate_obstacle(f.depth, intr, f.world_from_camera, f.toe_xz_m, cfg, rays=br)
                    wall[name].append((time.perf_counter() - t) * 1e3)
                    cpu[name].append((time.thread_time() - c) * 1e3)
                    timings[name].append(e.timings_ms)
                results[name].append(e)
            c, t = time.thread_time(), time.perf_counter()
            er, tr = reference_estimate(f.depth, intr, f.world_from_camera, f.toe_xz_m)
            ref_wall.append((time.perf_counter() - t) * 1e3)
            ref_cpu.append((time.thread_time() - c) * 1e3)
            ref_t.append(tr)
            eq, _ = reference_estimate(f.depth, intr, f.world_from_camera, f.toe_xz_m, kmeans_init="quantile")
            ref_est.append({"k-means++": (er, reference_extract_refined(er, f, intr)),
                            "quantile": (eq, reference_extract_refined(eq, f, intr))})
            if progress:
                progress(i + 1, len(frames))

    pipe = _stats(wall["paper"])
    ref = _stats(ref_wall)
    out.update({
        "pipeline_median_ms": pipe["median_ms"], "pipeline_p99_ms": pipe["p99_ms"],
        "reference_median_ms": ref["median_ms"], "reference_p99_ms": ref["p99_ms"],
        "speedup": ref["median_ms"] / pipe["median_ms"],
        # CPU time of the calling thread: what the work costs when other processes share the cores
        "pipeline_cpu_median_ms": float(np.median(cpu["paper"])), "pipeline_cpu_p99_ms": float(np.percentile(cpu["paper"], 99)),
        "reference_cpu_median_ms": float(np.median(ref_cpu)),
        "speedup_cpu": float(np.median(ref_cpu) / np.median(cpu["paper"])),
        "pipeline_config": "paper mode, scikit-learn KMeans (the default PipelineConfig)",
        "stages": {"pipeline": _stage_table(timings["paper"]), "reference": _stage_table(ref_t)},
        "variants": {name: {**_stats(wall[name]), "speedup": ref["median_ms"] / float(np.median(wall[name])),
                            "cpu_median_ms": float(np.median(cpu[name])),
                            "stages": _stage_table(timings[name])} for name in variants},
    })
    for key, init in (("accuracy_vs_reference_noise_free", "k-means++"),
                      ("accuracy_vs_reference_same_init_noise_free", "quantile")):
        acc = {}
        for name in variants:
            mode = variants[name].mode
            dz, dx, n = [], [], 0
            for f, e, refs in zip(frames, results[name], ref_est):
                if f.noisy:
                    continue
                er = refs[init][0] if mode == "paper" else refs[init][1]
                if e.valid and er.valid:
                    dz.append(abs(e.z_m - er.z_m))
                    dx.append(abs(e.x_c - er.x_c))
                    n += 1
            acc[name] = {"frames": n, "max_abs_dz_m_mm": 1e3 * max(dz, default=0.0),
                         "max_abs_dx_c_mm": 1e3 * max(dx, default=0.0),
                         "median_abs_dx_c_mm": 1e3 * float(np.median(dx)) if dx else 0.0}
        out[key] = acc
    return out


def reference_extract_refined(est_paper, frame: BenchFrame, intr: Intrinsics):
    """The reference's refined-mode estimate (same key points and points; only the extraction differs)."""
    import open3d as o3d

    # recompute the reference's cropped points once more (not timed): refined mode needs them
    cfg = PipelineConfig(mode="refined")
    img = o3d.geometry.Image(np.ascontiguousarray(frame.depth))
    pin = o3d.camera.PinholeCameraIntrinsic(intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy)
    pcd = o3d.geometry.PointCloud.create_from_depth_image(img, pin, np.eye(4), depth_scale=1.0 / intr.depth_units_m,
                                                          depth_trunc=cfg.depth_max_m)
    pcd.transform(frame.world_from_camera)
    lim = cfg.limits()
    box = o3d.geometry.AxisAlignedBoundingBox(np.array([lim.x_min_ahead_m, -lim.strip_width_m / 2, lim.z_min_m]),
                                              np.array([lim.x_max_ahead_m, lim.strip_width_m / 2, lim.z_max_m]))
    xz = np.asarray(pcd.crop(box).points)[:, (0, 2)]
    return extract_obstacle(est_paper.keypoints, frame.toe_xz_m, xz, cfg.extraction())


def run_registered_benchmarks(quick: bool = False) -> dict:
    """Every callable of the ``stepsight.benchmarks`` entry-point group; a failing one is reported, not fatal."""
    from importlib.metadata import entry_points

    out = {}
    for ep in entry_points(group="stepsight.benchmarks"):
        try:
            fn = ep.load()
            kwargs = {"quick": quick} if "quick" in inspect.signature(fn).parameters else {}
            res = fn(**kwargs)
            out[ep.name] = dict(res) if isinstance(res, dict) else {"result": res}
        except Exception as e:  # another package's benchmark must not stop this one's report
            out[ep.name] = {"error": f"{type(e).__name__}: {e}"}
    return out


def format_report(perception: dict, others: dict | None = None) -> str:
    """A readable report of :func:`run_perception_benchmark` (and registered benchmarks)."""
    p = perception
    lines = [f"perception benchmark (synthetic frames: {p['frames']} at {p['resolution'][0]}x{p['resolution'][1]}, "
             f"{p['noise_free_frames']} noise-free + the same with D435 noise; {p['repeats']} repeats; single thread)",
             f"  pipeline  median {p['pipeline_median_ms']:.3f} ms  p99 {p['pipeline_p99_ms']:.3f} ms  ({p['pipeline_config']})",
             f"  reference median {p['reference_median_ms']:.2f} ms  p99 {p['reference_p99_ms']:.2f} ms  "
             f"(Open3D create_from_depth_image + transform + crop, scikit-learn's default KMeans on all points)",
             f"  speed-up  {p['speedup']:.1f}x",
             f"  thread CPU time: pipeline median {p['pipeline_cpu_median_ms']:.3f} ms  p99 {p['pipeline_cpu_p99_ms']:.3f} ms, "
             f"reference median {p['reference_cpu_median_ms']:.2f} ms, ratio {p['speedup_cpu']:.1f}x", "", "  stage         pipeline median / p99 ms   reference median / p99 ms"]
    ps, rs = p["stages"]["pipeline"], p["stages"]["reference"]
    for k in list(ps) + [k for k in rs if k not in ps]:
        a = f"{ps[k]['median_ms']:8.3f} / {ps[k]['p99_ms']:7.3f}" if k in ps else " " * 18
        b = f"{rs[k]['median_ms']:8.3f} / {rs[k]['p99_ms']:7.3f}" if k in rs else ""
        lines.append(f"  {k:<12}  {a}          {b}")
    lines += ["", "  max |difference| from the reference on noise-free frames, mm: z_m / x_c against the timed reference"
                  " (k-means++), and against the same reference started where the pipeline starts K-means",
              "  variant                 median ms   p99 ms   cpu ms   speed-up   k-means++ z / x_c    same init z / x_c"]
    for name, v in p["variants"].items():
        a = p["accuracy_vs_reference_noise_free"][name]
        b = p["accuracy_vs_reference_same_init_noise_free"][name]
        lines.append(f"  {name:<22}  {v['median_ms']:8.3f}  {v['p99_ms']:7.3f}  {v['cpu_median_ms']:7.3f}   {v['speedup']:7.1f}x   "
                     f"{a['max_abs_dz_m_mm']:7.2f} / {a['max_abs_dx_c_mm']:6.2f}    {b['max_abs_dz_m_mm']:7.2f} / {b['max_abs_dx_c_mm']:6.2f}")
    for name, figs in (others or {}).items():
        lines += ["", f"{name} benchmark"]
        for k, v in figs.items():
            lines.append(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
    return "\n".join(lines)
