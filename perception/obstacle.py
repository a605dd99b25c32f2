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
        if self.valid and self.reason != "ok":
            raise ValueError(f"ObstacleEstimate: valid result must have reason 'ok', got {self.reason!r}")
        if not self.valid and self.reason == "ok":
            raise ValueError("ObstacleEstimate: an invalid result needs a reason other than 'ok'")

    @classmethod
    def invalid(cls, reason: str, toe_xz_m=(0.0, 0.0), timestamp_s: float = 0.0, mode: str = "paper",
                n_points=None, timings_ms=None) -> "ObstacleEstimate":
        """A result that says the frame could not be used; z_m/x_c hold the level-walking fallback."""
        toe = np.asarray(toe_xz_m, dtype=np.float64)
        z_t = float(toe[1]) if np.all(np.isfinite(toe)) else 0.0
        return cls(z_m=z_t + DELTA_M, x_c=FALLBACK_X_C_M, z_m_raw=z_t, x_c_raw=FALLBACK_X_C_M, fallback=True,
                   valid=False, reason=reason, toe_xz_m=np.where(np.isfinite(toe), toe, 0.0),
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
