"""Obstacle extraction: z_m and x_c from the elevation map (the paper's rule and refinements).

This module holds the result type every consumer (eval, controller, UDP link, viewer) reads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: The paper's safety margin added to the obstacle height (metres).
DELTA_M = 0.01
#: The paper's x_c when no obstacle rises above the toe (metres): a satisfying level-walking lift-off.
FALLBACK_X_C_M = 0.20


@dataclass(frozen=True)
class Rise:
    """One rise of the elevation profile (a step up), world frame.

    height_m : elevation of the top after the rise (z, metres, ground = 0)
    distance_m : horizontal distance from the toe to the rise (metres)
    tread_m : length of the level part after the rise until the next change (metres)
    """

    height_m: float
    distance_m: float
    tread_m: float


@dataclass(frozen=True)
class ObstacleEstimate:
    """What the swing controller needs from one frame. Never NaN: invalid results carry safe values.

    Attributes
    ----------
    z_m : float
        Obstacle height for control, ``max(z_m_raw, z_t) + delta`` (metres, world z).
    x_c : float
        Horizontal distance from the toe to the obstacle front for control (metres).
    z_m_raw, x_c_raw : float
        The raw maximum elevation z_m' and the distance to the largest elevation change (metres).
    fallback : bool
        ``z_m_raw <= z_t`` (or below the minimum obstacle height): x_c was set to 20 cm.
    valid : bool
        False when the frame could not be used; ``reason`` says why. A consumer must then not act
        on z_m/x_c as a measurement (they hold the level-ground fallback values).
    reason : str
        "ok" or a short machine-readable cause (``"no_points_in_strip"``, ``"all_zero_depth"``...).
    keypoints : (K, 2) float64
        K-means key points (x, z) in the world frame, sorted by x (metres).
    elevation : (M, 2) float64
        The elevation map (x, z) polyline, world frame (metres).
    rises : tuple of Rise
    toe_xz_m : (2,) float64
        Toe position (x, z) at capture, world frame.
    timestamp_s : float
        Capture time of the frame (device clock, seconds); NaN is never used: 0.0 if unknown.
    n_points : dict
        Point counts per stage (``valid``, ``cropped``, ...).
    timings_ms : dict
        Per-stage wall time in milliseconds.
    mode : str
        "paper" or "refined".
    """

    z_m: float
    x_c: float
    z_m_raw: float
    x_c_raw: float
    fallback: bool
    valid: bool
    reason: str
    keypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    elevation: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    rises: tuple = ()
    toe_xz_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    timestamp_s: float = 0.0
    n_points: dict = field(default_factory=dict)
    timings_ms: dict = field(default_factory=dict)
    mode: str = "paper"

    def __post_init__(self):
        for name in ("z_m", "x_c", "z_m_raw", "x_c_raw", "timestamp_s"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"ObstacleEstimate.{name}: must be finite, got {v!r}")
        toe = np.asarray(self.toe_xz_m, dtype=np.float64)
        if toe.shape != (2,) or not np.all(np.isfinite(toe)):
            raise ValueError(f"ObstacleEstimate.toe_xz_m: expected 2 finite numbers (x, z), got {self.toe_xz_m!r}")
        object.__setattr__(self, "toe_xz_m", toe)
        if self.valid and self.reason != "ok":
            raise ValueError(f"ObstacleEstimate: valid result must have reason 'ok', got {self.reason!r}")
        if not self.valid and self.reason == "ok":
            raise ValueError("ObstacleEstimate: an invalid result needs a reason other than 'ok'")

    @classmethod
    def invalid(cls, reason: str, toe_xz_m=(0.0, 0.0), timestamp_s: float = 0.0, mode: str = "paper",
                n_points=None, timings_ms=None) -> "ObstacleEstimate":
        """A result that says the frame could not be used; z_m/x_c hold the level-walking fallback.

        A toe that is not 2 finite numbers is replaced by the ground origin (the reason says what failed).
        """
        toe = np.asarray(toe_xz_m, dtype=np.float64)
        if toe.shape != (2,) or not np.all(np.isfinite(toe)):
            toe = np.zeros(2)
        z_t = float(toe[1])
        return cls(z_m=z_t + DELTA_M, x_c=FALLBACK_X_C_M, z_m_raw=z_t, x_c_raw=FALLBACK_X_C_M, fallback=True,
                   valid=False, reason=reason, toe_xz_m=toe,
                   timestamp_s=float(timestamp_s) if math.isfinite(timestamp_s) else 0.0, mode=mode,
                   n_points=dict(n_points or {}), timings_ms=dict(timings_ms or {}))

    def to_dict(self) -> dict:
        """JSON-ready dict, metres (the ``--json`` output of ``stepsight estimate``)."""
        return {
            "z_m": self.z_m, "x_c": self.x_c, "z_m_raw": self.z_m_raw, "x_c_raw": self.x_c_raw,
            "fallback": bool(self.fallback), "valid": bool(self.valid), "reason": self.reason,
            "mode": self.mode, "timestamp_s": self.timestamp_s,
            "toe_m": [float(v) for v in self.toe_xz_m],
            "keypoints": np.asarray(self.keypoints, float).tolist(),
            "elevation": np.asarray(self.elevation, float).tolist(),
            "rises": [{"height_m": r.height_m, "distance_m": r.distance_m, "tread_m": r.tread_m} for r in self.rises],
            "n_points": dict(self.n_points), "timings_ms": dict(self.timings_ms),
        }


# ----------------------------------------------------------------------------- extraction
#
# The paper (section on perception): z_m' is the maximum elevation of the key points and x_c the
# horizontal distance from the toe to the largest elevation change; z_m = max(z_m', z_t) + delta,
# delta = 1 cm, and x_c = 20 cm when z_m' <= z_t. Readings fixed here:
#
# * "largest elevation change" is the largest *increase* between consecutive key points (a drop
#   behind an obstacle is not something the toe can hit), and its location is the x where the
#   key-point polyline crosses the middle of that increase.
# * The comparison z_m' <= z_t carries a 1 micrometre floating-point tolerance (noise-free level
#   ground computes to +-1e-16 m); it is not a threshold. The optional threshold is
#   ``min_obstacle_height_m``: z_m' <= z_t + min_obstacle_height_m is treated as level ground.
# * Refined mode (an option measured against the paper's rule in docs/perception.md) segments the
#   key-point profile into plateaus and transitions, then measures each from the raw points:
#   a rise's front is a low quantile of the x of the raw points above its mid-height near it
#   (K-means centroids smear a vertical face by centimetres), a plateau's height the median z of the
#   raw points on it; z_m' is the highest plateau (never below the highest key point) and x_c the
#   front of the rise with the largest height gain.

#: Floating-point tolerance of the comparison z_m' <= z_t (metres), not a threshold.
_Z_EPS_M = 1e-6


@dataclass(frozen=True)
class ExtractionConfig:
    """Parameters of :func:`extract_obstacle` (metres).

    mode : "paper" (the paper's rule on the key points) or "refined" (raw-point refinement)
    delta_m : safety margin added to the obstacle height (paper: 1 cm)
    fallback_x_c_m : x_c when nothing rises above the toe (paper: 20 cm)
    min_obstacle_height_m : z_m' at most this far above the toe counts as level ground (paper: 0)
    step_m : a change between consecutive key points larger than this is part of a transition
    rise_min_m : a transition lower than this is not a rise (it stays inside its plateau)
    window_m : raw points this far beyond a transition's key points are used to locate it
    face_quantile : quantile of x of the raw points above mid-height taken as a rise's front
    """

    mode: str = "paper"
    delta_m: float = DELTA_M
    fallback_x_c_m: float = FALLBACK_X_C_M
    min_obstacle_height_m: float = 0.0
    step_m: float = 0.005
    rise_min_m: float = 0.02
    window_m: float = 0.02
    face_quantile: float = 0.02

    def __post_init__(self):
        if self.mode not in ("paper", "refined"):
            raise ValueError(f"mode: expected 'paper' or 'refined', got {self.mode!r}")
        for name in ("delta_m", "fallback_x_c_m", "min_obstacle_height_m", "step_m", "rise_min_m", "window_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ExtractionConfig.{name}: expected a finite number >= 0 m, got {v!r}")
        if not 0 <= self.face_quantile < 0.5:
            raise ValueError(f"ExtractionConfig.face_quantile: expected 0 to 0.5, got {self.face_quantile!r}")


def _crossing_x(kp: np.ndarray, i0: int, i1: int, z_mid: float) -> float:
    """x where the key-point polyline between indices i0..i1 first crosses z_mid (going either way)."""
    for i in range(i0, i1):
        za, zb = kp[i, 1], kp[i + 1, 1]
        if (za - z_mid) * (zb - z_mid) <= 0 and za != zb:
            return float(kp[i, 0] + (z_mid - za) / (zb - za) * (kp[i + 1, 0] - kp[i, 0]))
    return float(0.5 * (kp[i0, 0] + kp[i1, 0]))


def _transitions(kp: np.ndarray, step_m: float, rise_min_m: float):
    """Runs of consecutive same-sign key-point changes larger than step_m, at least rise_min_m in total.

    Returns a list of (i_start, i_end, sign) with key-point indices bounding each run.
    """
    dz = np.diff(kp[:, 1])
    out = []
    i = 0
    while i < len(dz):
        if abs(dz[i]) > step_m:
            s = 1 if dz[i] > 0 else -1
            j = i
            while j + 1 < len(dz) and abs(dz[j + 1]) > step_m and (dz[j + 1] > 0) == (s > 0):
                j += 1
            if abs(kp[j + 1, 1] - kp[i, 1]) >= rise_min_m:
                out.append((i, j + 1, s))
            i = j + 1
        else:
            i += 1
    return out


def elevation_profile(keypoints: np.ndarray, points_xz: np.ndarray | None = None,
                      config: ExtractionConfig = ExtractionConfig()):
    """Plateaus and transitions of an elevation map, located on the raw points if they are given.

    Parameters
    ----------
    keypoints : (K, 2) float, (x, z) sorted by x, world frame, metres
    points_xz : (N, 2) float, optional
        The raw sagittal points; without them every figure comes from the key points.
    config : ExtractionConfig

    Returns
    -------
    plateaus : list of (x_start_m, x_end_m, height_m)
    transitions : list of (x_m, sign) between consecutive plateaus (+1 rise, -1 drop)

    Examples
    --------
    >>> kp = np.array([[0.1, 0.0], [0.3, 0.0], [0.5, 0.08], [0.7, 0.08]])
    >>> plateaus, trans = elevation_profile(kp)
    >>> [(round(a, 2), round(b, 2), round(h, 2)) for a, b, h in plateaus], trans
    ([(0.1, 0.4, 0.0), (0.4, 0.7, 0.08)], [(0.4, 1)])
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    trans = _transitions(kp, config.step_m, config.rise_min_m)
    have_pts = points_xz is not None and len(points_xz) > 0
    if not have_pts:
        xs = [_crossing_x(kp, i0, i1, 0.5 * (kp[i0, 1] + kp[i1, 1])) for i0, i1, _ in trans]
        edges = [float(kp[0, 0])] + xs + [float(kp[-1, 0])]
        bounds = [0] + [i1 for _, i1, _ in trans]
        ends = [i0 for i0, _, _ in trans] + [len(kp) - 1]
        plateaus = [(edges[k], edges[k + 1], float(kp[bounds[k]:ends[k] + 1, 1].mean())) for k in range(len(edges) - 1)]
        return plateaus, [(x, s) for x, (_, _, s) in zip(xs, trans)]

    p = np.asarray(points_xz)
    px, pz = np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])
    xs, signs = [], []
    for i0, i1, s in trans:
        lo, hi = kp[i0, 0] - config.window_m, kp[i1, 0] + config.window_m
        # a run of key points may span several steps (12 centroids over a staircase): split it at
        # the level parts the raw points show inside it
        levels = [(lo, float(kp[i0, 1]))] + _inner_flats(px, pz, lo, hi, float(kp[i0, 1]), float(kp[i1, 1]), config)
        levels.append((hi, float(kp[i1, 1])))
        for k in range(len(levels) - 1):
            (xa, za), (xb, zb) = levels[k], levels[k + 1]
            z_mid = 0.5 * (za + zb)
            w_lo = xa if k > 0 else lo
            w_hi = xb + config.window_m if k + 1 < len(levels) - 1 else hi
            # the upper side of the change: for a rise the top is after it, for a drop before it
            sel = (px >= w_lo) & (px <= w_hi) & (pz > z_mid)
            up = px[sel]
            if len(up):
                q = config.face_quantile if s > 0 else 1.0 - config.face_quantile
                x = float(np.quantile(up, q))
            else:
                x = _crossing_x(kp, i0, i1, z_mid)
            xs.append(x)
            signs.append(s)
    edges = [float(min(kp[0, 0], px.min()))] + xs + [float(max(kp[-1, 0], px.max()))]
    plateaus = []
    for k in range(len(edges) - 1):
        a, b = edges[k], edges[k + 1]
        if len(edges) == 2:
            on = pz  # one plateau: every point
        else:
            pad = 0.001 if b - a > 0.004 else 0.0
            on = pz[(px > a + pad) & (px < b - pad)]
        if len(on):
            h = float(np.median(on))
        else:
            h = float(kp[np.argmin(np.abs(kp[:, 0] - 0.5 * (a + b))), 1])
        plateaus.append((a, b, h))
    return plateaus, list(zip(xs, signs))


def _inner_flats(px, pz, lo, hi, z_lo, z_hi, config: ExtractionConfig, bin_m: float = 0.005,
                 min_length_m: float = 0.03):
    """Level parts of the raw profile between x = lo and hi at heights strictly between z_lo and z_hi.

    The profile is the mean z of the raw points in ``bin_m`` columns; a level part is a run of
    occupied columns whose consecutive means differ by at most ``step_m``, at least
    ``min_length_m`` long, and at least ``rise_min_m`` from both ends' levels.

    Returns a list of (x_start_m, height_m), sorted by x.
    """
    sel = (px >= lo) & (px <= hi)
    x, z = px[sel], pz[sel]
    if len(x) < 10:
        return []
    ix = ((x - lo) * (1.0 / bin_m)).astype(np.intp)
    n = int(ix.max()) + 1
    cnt = np.bincount(ix, minlength=n)
    occ = np.flatnonzero(cnt)
    zc = np.bincount(ix, weights=z, minlength=n)[occ] / cnt[occ]
    out = []
    start = 0
    for j in range(1, len(occ) + 1):
        if j == len(occ) or abs(zc[j] - zc[j - 1]) > config.step_m or occ[j] - occ[j - 1] > 2:
            length = (occ[j - 1] - occ[start] + 1) * bin_m
            h = float(np.average(zc[start:j], weights=cnt[occ[start:j]]))
            lo_z, hi_z = min(z_lo, z_hi), max(z_lo, z_hi)
            if length >= min_length_m and h - lo_z >= config.rise_min_m and hi_z - h >= config.rise_min_m:
                out.append((lo + occ[start] * bin_m, h))
            start = j
    return out


def rises_from_profile(plateaus, transitions, toe_x_m: float) -> tuple:
    """The rises (steps up) of a profile as :class:`Rise` items, distances from the toe.

    The tread is the plateau after the rise up to the next transition or the end of the visible
    profile (a lower bound there).
    """
    out = []
    for k, (x, s) in enumerate(transitions):
        if s > 0:
            a, b, h = plateaus[k + 1]
            out.append(Rise(height_m=float(h), distance_m=float(x - toe_x_m), tread_m=float(b - a)))
    return tuple(out)


def extract_obstacle(keypoints: np.ndarray, toe_xz_m, points_xz: np.ndarray | None = None,
                     config: ExtractionConfig = ExtractionConfig(), **fields) -> ObstacleEstimate:
    """z_m and x_c from the elevation map (the paper's rule, or refined on the raw points).

    Parameters
    ----------
    keypoints : (K, 2) float
        Key points (x, z), world frame, metres, sorted by x; K >= 1.
    toe_xz_m : (2,) float
        Toe (x, z) at capture, world frame; z_t = toe_xz_m[1].
    points_xz : (N, 2) float, optional
        Raw cropped sagittal points (refined mode uses them; paper mode only for the rises' treads).
    config : ExtractionConfig
    **fields
        Passed to :class:`ObstacleEstimate` (timestamp_s, n_points, timings_ms).

    Examples
    --------
    An 8 cm box whose front is 40 cm ahead of a toe at the origin:

    >>> kp = np.array([[0.1, 0.0], [0.3, 0.0], [0.5, 0.08], [0.7, 0.08]])
    >>> e = extract_obstacle(kp, (0.0, 0.0))
    >>> round(e.z_m, 3), round(e.x_c, 3), e.fallback, e.rises[0].height_m
    (0.09, 0.4, False, 0.08)

    Level ground takes the paper's fallback:

    >>> e = extract_obstacle(np.array([[0.1, 0.0], [0.5, 0.0]]), (0.0, 0.0))
    >>> e.fallback, e.x_c, round(e.z_m, 3)
    (True, 0.2, 0.01)
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim != 2 or kp.shape[1] != 2 or len(kp) == 0:
        raise ValueError(f"keypoints: expected shape (K, 2) with K >= 1, got {kp.shape}")
    kp = kp[np.argsort(kp[:, 0], kind="stable")]
    toe = np.asarray(toe_xz_m, dtype=np.float64)
    toe_x, z_t = float(toe[0]), float(toe[1])
    refined = config.mode == "refined"
    pts = points_xz if refined else None
    plateaus, trans = elevation_profile(kp, pts, config)
    rises = rises_from_profile(plateaus, trans, toe_x)
    gains = [plateaus[k + 1][2] - plateaus[k][2] for k, (_, s) in enumerate(trans) if s > 0]
    # The elevation map starts at the toe, whose height z_t is known. A profile that is already up
    # where the view begins (late in stance the frame's near edge sweeps past a close box's front
    # face) rose between the toe and the nearest point seen: that rise is put at the nearest point,
    # the latest the front can be, rather than letting the box's far edge or a noise step be x_c.
    near_x = float(kp[0, 0]) if pts is None or len(pts) == 0 else float(min(kp[0, 0], np.min(pts[:, 0])))
    first_gain = plateaus[0][2] - z_t
    if first_gain >= config.rise_min_m:
        rises = (Rise(height_m=float(plateaus[0][2]), distance_m=near_x - toe_x,
                      tread_m=float(plateaus[0][1] - plateaus[0][0])),) + rises
        gains = [first_gain] + gains

    # the paper's literal reading on the key points (with the toe as the map's first sample when
    # the profile starts a rise above it, as above)
    dz = np.diff(kp[:, 1]) if len(kp) >= 2 else np.zeros(0)
    toe_rise = kp[0, 1] - z_t
    if len(dz) and not (toe_rise >= config.rise_min_m and toe_rise > dz.max()):
        i = int(np.argmax(dz))
        x_change = _crossing_x(kp, i, i + 1, 0.5 * (kp[i, 1] + kp[i + 1, 1]))
    else:
        x_change = float(kp[0, 0])
    z_raw = float(kp[:, 1].max())
    x_raw = x_change - toe_x
    if refined:
        z_raw = max(z_raw, max(h for _, _, h in plateaus))
        if rises:
            x_raw = rises[int(np.argmax(gains))].distance_m
    fallback = z_raw <= z_t + config.min_obstacle_height_m + _Z_EPS_M
    z_m = max(z_raw, z_t) + config.delta_m
    x_c = config.fallback_x_c_m if fallback else x_raw
    if refined:
        elevation = np.array([[x, h] for a, b, h in plateaus for x in (a, b)])
    else:
        elevation = kp.copy()
    return ObstacleEstimate(z_m=z_m, x_c=x_c, z_m_raw=z_raw, x_c_raw=x_raw, fallback=bool(fallback), valid=True,
                            reason="ok", keypoints=kp, elevation=elevation, rises=rises, toe_xz_m=toe,
                            mode=config.mode, **fields)
