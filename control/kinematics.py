"""Two-link sagittal swing model of the prosthesis (foot kept perpendicular to the shank).

The paper (Xing, Ma, Zhang, Geyer) plans the swing in joint space with the prosthesis reduced to
hip and knee: the foot stays perpendicular to the shank during swing. World frame O, sagittal
(x forward, z up); hip angle ``theta_h`` from the world vertical (flexion +), knee ``theta_k``
(flexion +), shank angle from vertical ``phi = theta_h - theta_k``; see ``docs/conventions.md``.

With thigh length L_t, shank length L_s, ankle height h_a, toe length l_t and heel length l_h
(:class:`perception.leg.LegGeometry`, Winter's anthropometry for a 1.75 m user)::

    knee  = hip + L_t (sin theta_h, -cos theta_h)
    ankle = knee + L_s (sin phi, -cos phi)
    sole  = ankle + h_a (sin phi, -cos phi),  f = (cos phi, sin phi) forward along the sole
    toe   = sole + l_t f,   heel = sole - l_h f

so ``z_toe = z_h - L_t cos theta_h - R cos(phi + beta)`` and
``x_toe = x_h + L_t sin theta_h + R sin(phi + beta)`` with ``A = L_s + h_a``, ``R = hypot(A, l_t)``,
``beta = atan2(l_t, A)``; the heel uses ``beta_l = atan2(-l_h, A)`` and ``R_l = hypot(A, l_h)``.

The swing foot's real pose differs from the model while the ankle returns from its toe-off
plantarflexion (``theta_a`` != 0); :func:`foot_points` takes the ankle angle for the simulation's
collision checks, the controller uses the perpendicular model as in the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.leg import LegGeometry

__all__ = ["LegGeometry", "SwingModel", "forward_kinematics", "foot_points"]


@dataclass(frozen=True)
class SwingModel:
    """Constants of the two-link model derived once from a :class:`LegGeometry` (metres, radians).

    Examples
    --------
    >>> m = SwingModel.from_geometry(LegGeometry())
    >>> round(m.r_toe_m, 3), round(math.degrees(m.beta_toe_rad), 1)
    (0.537, 21.8)
    """

    thigh_m: float
    a_m: float
    r_toe_m: float
    beta_toe_rad: float
    r_heel_m: float
    beta_heel_rad: float
    geometry: LegGeometry

    @classmethod
    def from_geometry(cls, geometry: LegGeometry = LegGeometry()) -> "SwingModel":
        if not isinstance(geometry, LegGeometry):
            raise ValueError(f"geometry: expected a LegGeometry, got {type(geometry).__name__}")
        a = geometry.shank_length_m + geometry.ankle_height_m
        return cls(
            thigh_m=geometry.thigh_length_m,
            a_m=a,
            r_toe_m=math.hypot(a, geometry.toe_length_m),
            beta_toe_rad=math.atan2(geometry.toe_length_m, a),
            r_heel_m=math.hypot(a, geometry.heel_length_m),
            beta_heel_rad=math.atan2(-geometry.heel_length_m, a),
            geometry=geometry,
        )

    def toe(self, theta_h: float, theta_k: float, x_h: float, z_h: float) -> tuple:
        """Toe (x, z) in O, metres, of the perpendicular-foot model (scalar, no allocation but the tuple)."""
        p = theta_h - theta_k + self.beta_toe_rad
        return (x_h + self.thigh_m * math.sin(theta_h) + self.r_toe_m * math.sin(p),
                z_h - self.thigh_m * math.cos(theta_h) - self.r_toe_m * math.cos(p))

    def heel(self, theta_h: float, theta_k: float, x_h: float, z_h: float) -> tuple:
        """Heel (x, z) in O, metres, of the perpendicular-foot model."""
        p = theta_h - theta_k + self.beta_heel_rad
        return (x_h + self.thigh_m * math.sin(theta_h) + self.r_heel_m * math.sin(p),
                z_h - self.thigh_m * math.cos(theta_h) - self.r_heel_m * math.cos(p))


def forward_kinematics(theta_h_rad, theta_k_rad, x_h_m, z_h_m, geometry: LegGeometry = LegGeometry()) -> dict:
    """Knee, ankle, toe and heel of the perpendicular-foot model, element-wise over arrays.

    Parameters
    ----------
    theta_h_rad, theta_k_rad : float or array
        Hip angle from vertical (flexion +) and knee flexion, radians.
    x_h_m, z_h_m : float or array
        Hip position in O, metres.

    Returns
    -------
    dict of str -> (..., 2) float64
        ``knee``, ankle, ``sole``, ``toe``, ``heel``: (x, z) in O, metres.

    Examples
    --------
    Straight vertical leg, hip at 0.928 m: the sole is 1 mm above the ground, the toe 0.2 m ahead.

    >>> p = forward_kinematics(0.0, 0.0, 0.0, 0.928)
    >>> np.round(p["toe"], 3)
    array([0.199, 0.001])
    """
    g = geometry
    th = np.asarray(theta_h_rad, dtype=np.float64)
    tk = np.asarray(theta_k_rad, dtype=np.float64)
    xh = np.asarray(x_h_m, dtype=np.float64)
    zh = np.asarray(z_h_m, dtype=np.float64)
    phi = th - tk
    sp, cp = np.sin(phi), np.cos(phi)
    knee = np.stack(np.broadcast_arrays(xh + g.thigh_length_m * np.sin(th), zh - g.thigh_length_m * np.cos(th)), -1)
    ankle = knee + g.shank_length_m * np.stack([sp, -cp], -1)
    sole = ankle + g.ankle_height_m * np.stack([sp, -cp], -1)
    f = np.stack([cp, sp], -1)
    return {"knee": knee, "ankle": ankle, "sole": sole,
            "toe": sole + g.toe_length_m * f, "heel": sole - g.heel_length_m * f}


def foot_points(theta_h_rad: float, theta_k_rad: float, theta_a_rad: float, x_h_m: float, z_h_m: float,
                geometry: LegGeometry = LegGeometry()) -> dict:
    """Knee, ankle, toe and heel with the real ankle angle (dorsiflexion +, 0 = perpendicular).

    Used by the simulation to check collisions while the ankle returns from toe-off plantarflexion.

    Examples
    --------
    >>> p = foot_points(0.0, 0.0, 0.0, 0.0, 0.928)
    >>> np.allclose(p["toe"], forward_kinematics(0.0, 0.0, 0.0, 0.928)["toe"])
    True
    """
    g = geometry
    phi = theta_h_rad - theta_k_rad
    psi = phi + theta_a_rad
    knee = np.array([x_h_m + g.thigh_length_m * math.sin(theta_h_rad), z_h_m - g.thigh_length_m * math.cos(theta_h_rad)])
    ankle = knee + g.shank_length_m * np.array([math.sin(phi), -math.cos(phi)])
    # The sole hangs h_a below the ankle perpendicular to the foot, which pitches with psi.
    sole = ankle + g.ankle_height_m * np.array([math.sin(psi), -math.cos(psi)])
    f = np.array([math.cos(psi), math.sin(psi)])
    return {"knee": knee, "ankle": ankle, "sole": sole, "toe": sole + g.toe_length_m * f,
            "heel": sole - g.heel_length_m * f}
