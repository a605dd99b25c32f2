"""Joint-space regions M_z^t and M_x^t of the swing controller, in closed form.

For the current hip position (x_h, z_h) and the obstacle (height z_m, front x_obs in O), the paper
plans in the (theta_h, theta_k) plane (hip angle horizontal, knee angle vertical):

- ``M_z^t``: toe below the obstacle height, ``z_toe < z_m``. With the two-link model
  (:mod:`control.kinematics`) ``z_toe = z_h - L_t cos theta_h - R cos(theta_h - theta_k + beta)``.
  Writing ``D(theta_h) = z_h - z_m - L_t cos theta_h``, the toe is below z_m while
  ``|theta_h - theta_k + beta| < acos(D / R)``; the upper edge of that band is the boundary

      b(theta_h) = theta_h + beta + acos(D / R),
      b'(theta_h) = 1 - L_t sin theta_h / sqrt(R^2 - D^2),

  the least knee flexion that lifts the toe to z_m. b rises, peaks where ``b' = 0``, i.e. (law of
  cosines) ``cos theta_h* = (L_t^2 + c^2 - R^2) / (2 c L_t)`` with ``c = z_h - z_m``, and falls
  with a tangent that turns straight down where ``D = R`` (beyond, M_z is empty: the toe clears
  z_m even with a straight knee). Where ``D <= -R`` no knee angle lifts the toe to z_m.
- ``M_x^t``: toe not yet at the obstacle, ``x_toe < x_obs``. At knee angle theta_k the toe's
  forward reach is ``L_t sin theta_h + R sin(theta_h + g) = E sin(theta_h + eps)`` with
  ``g = beta - theta_k``, ``E = hypot(L_t + R cos g, R sin g)``, ``eps = atan2(R sin g, L_t + R cos g)``,
  so the edge is ``theta_h' = asin((x_obs - x_h) / E) - eps`` (the branch where reach grows with
  hip flexion).

All functions are scalar (``math`` only, no allocation beyond the returned tuple) because the
controller calls them every tick. Status codes replace NaN: nothing here returns a non-finite value.
"""

from __future__ import annotations

import math

from .kinematics import SwingModel

#: Status codes of :func:`mz_boundary` and :func:`mx_edge`.
OK = 0
#: M_z empty at this hip angle (the toe clears z_m at every knee angle) / M_x edge unreachable
#: (the toe cannot reach x_obs at this knee angle: M_x covers every hip angle).
EMPTY = 1
#: M_z covers every knee angle (no flexion lifts the toe to z_m) / the toe is past x_obs at every hip angle.
FULL = 2

__all__ = ["OK", "EMPTY", "FULL", "mz_boundary", "mz_peak", "mz_level_crossing", "mx_edge", "in_mz", "in_mx"]


def mz_boundary(theta_h: float, z_h: float, z_m: float, model: SwingModel) -> tuple:
    """Boundary ``b(theta_h)`` of M_z and its slope.

    Parameters
    ----------
    theta_h : float
        Hip angle, rad (flexion +).
    z_h, z_m : float
        Hip height and obstacle height in O, metres.
    model : SwingModel

    Returns
    -------
    (status, b_rad, slope)
        status OK: ``b_rad`` the knee angle on the boundary, ``slope = db/dtheta_h``.
        EMPTY: M_z is empty here (b_rad = theta_h + beta, slope = -inf is reported as -1e9).
        FULL: no knee angle lifts the toe (b_rad = theta_h + beta + pi, slope 0).

    Examples
    --------
    >>> from control.kinematics import SwingModel
    >>> m = SwingModel.from_geometry()
    >>> status, b, k = mz_boundary(0.0, 0.90, 0.10, m)
    >>> status, round(math.degrees(b), 1), round(k, 3)
    (0, 68.1, 1.0)
    >>> round(m.toe(0.0, b, 0.0, 0.90)[1], 6)
    0.1
    """
    r = model.r_toe_m
    d = z_h - z_m - model.thigh_m * math.cos(theta_h)
    if d >= r:
        return EMPTY, theta_h + model.beta_toe_rad, -1e9
    if d <= -r:
        return FULL, theta_h + model.beta_toe_rad + math.pi, 0.0
    s = math.sqrt(r * r - d * d)
    return OK, theta_h + model.beta_toe_rad + math.acos(d / r), 1.0 - model.thigh_m * math.sin(theta_h) / s


def mz_peak(z_h: float, z_m: float, model: SwingModel) -> tuple:
    """Peak of M_z (the maximum of b over the hip angle) for the current hip height.

    Returns
    -------
    (exists, theta_h_peak_rad, b_peak_rad)
        ``exists`` False when b has no interior maximum (M_z empty everywhere, or b still rising
        at theta_h = pi); then the other values are 0.

    Examples
    --------
    >>> from control.kinematics import SwingModel
    >>> m = SwingModel.from_geometry()
    >>> ok, th, b = mz_peak(0.90, 0.10, m)
    >>> ok, round(math.degrees(th), 1), round(math.degrees(b), 1)
    (True, 38.7, 90.5)
    >>> abs(mz_boundary(th, 0.90, 0.10, m)[2]) < 1e-9
    True
    """
    c = z_h - z_m
    lt, r = model.thigh_m, model.r_toe_m
    if c <= 0.0:
        return False, 0.0, 0.0
    arg = (lt * lt + c * c - r * r) / (2.0 * c * lt)
    if not -1.0 < arg < 1.0:
        return False, 0.0, 0.0
    th = math.acos(arg)
    status, b, _ = mz_boundary(th, z_h, z_m, model)
    if status != OK:
        return False, 0.0, 0.0
    return True, th, b


def mz_level_crossing(knee_rad: float, z_h: float, z_m: float, model: SwingModel) -> tuple:
    """Smallest hip angle at which the rising boundary b reaches the knee angle ``knee_rad``.

    Solves ``b(theta_h) = kappa`` in closed form: ``z_h - z_m = E cos(theta_h - eps)`` with
    ``g = kappa - beta``, ``E = hypot(L_t + R cos g, R sin g)``, ``eps = atan2(R sin g, L_t + R cos g)``,
    so ``theta_h = eps - acos((z_h - z_m) / E)``. With ``kappa`` the knee limit this is where
    M_z stops being escapable by flexing the knee: the controller's "reachable peak" of M_z.

    Returns
    -------
    (exists, theta_h_rad)

    Examples
    --------
    >>> from control.kinematics import SwingModel
    >>> m = SwingModel.from_geometry()
    >>> ok, th = mz_level_crossing(math.radians(85.0), 0.90, 0.17, m)
    >>> ok, round(math.degrees(mz_boundary(th, 0.90, 0.17, m)[1]), 6)
    (True, 85.0)
    """
    g = knee_rad - model.beta_toe_rad
    a = model.thigh_m + model.r_toe_m * math.cos(g)
    bb = model.r_toe_m * math.sin(g)
    e = math.hypot(a, bb)
    q = (z_h - z_m) / e
    if not -1.0 <= q <= 1.0:
        return False, 0.0
    th = math.atan2(bb, a) - math.acos(q)
    # Only a crossing on the boundary's valid branch (acos argument in range) counts.
    d = z_h - z_m - model.thigh_m * math.cos(th)
    if not -model.r_toe_m < d < model.r_toe_m:
        return False, 0.0
    return True, th


def mx_edge(theta_k: float, x_h: float, x_obs: float, model: SwingModel) -> tuple:
    """Hip angle theta_h' at which the toe reaches ``x_obs`` for knee angle ``theta_k``.

    Returns
    -------
    (status, theta_h_edge_rad)
        OK: the edge; EMPTY: the toe cannot reach x_obs at this knee angle (value pi/2);
        FULL: the toe is past x_obs at every hip angle (value -pi/2).

    Examples
    --------
    >>> from control.kinematics import SwingModel
    >>> m = SwingModel.from_geometry()
    >>> status, th = mx_edge(0.5, 0.0, 0.3, m)
    >>> status, round(m.toe(th, 0.5, 0.0, 0.9)[0], 6)
    (0, 0.3)
    """
    lt, r = model.thigh_m, model.r_toe_m
    g = model.beta_toe_rad - theta_k
    a = lt + r * math.cos(g)
    bb = r * math.sin(g)
    e = math.hypot(a, bb)
    q = (x_obs - x_h) / e
    if q >= 1.0:
        return EMPTY, math.pi / 2
    if q <= -1.0:
        return FULL, -math.pi / 2
    return OK, math.asin(q) - math.atan2(bb, a)


def in_mz(theta_h: float, theta_k: float, z_h: float, z_m: float, model: SwingModel) -> bool:
    """Toe below z_m (the configuration lies in M_z^t)."""
    return model.toe(theta_h, theta_k, 0.0, z_h)[1] < z_m


def in_mx(theta_h: float, theta_k: float, x_h: float, x_obs: float, model: SwingModel) -> bool:
    """Toe behind x_obs (the configuration lies in M_x^t)."""
    return model.toe(theta_h, theta_k, x_h, 0.0)[0] < x_obs
