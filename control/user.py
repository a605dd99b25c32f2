"""Simulated user: the hip trajectory and prosthesis load over a late stance and swing, with intent.

The hip follows Winter's measured stride (:mod:`control.winter2009`), slowed to the paper's
treadmill speed (0.7 m/s) by stretching time so that a level swing lasts about 0.61 s (the
paper's mean), with trial-to-trial variability. Frames: the treadmill belt is the world O
(obstacles still, the user advancing at belt speed); the prosthesis toe is at x = 0 on the ground
at toe-off.

Intent shapes the step as in the paper (section "Results"): the first 300 ms of swing are alike
for every task; then the user progresses less on the contralateral leg to step *onto* an
obstacle, more (and lands later) to step *over* it, and lowers and extends the hip to land once
the foot is over the intended landing spot. For obstacles the user also flexes the hip more and
hikes it a little, as people do when crossing obstacles (amounts in :class:`UserParams`). The user
watches the foot (vision) but never sees the controller's phase.

The user does not drive the knee: the knee follows the controller through :class:`KneeActuator`
(a position loop with finite bandwidth). During late stance the knee and ankle follow Winter's
stance motion (the stance controller's job, outside this project).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from perception.leg import LegGeometry, stance_chain

from . import winter2009 as w

__all__ = ["UserParams", "SimulatedUser", "KneeActuator", "sample_params", "TASKS"]

TASKS = ("level", "over", "on")

_STRIDE = np.array([row[1:] for row in w.STRIDE], dtype=np.float64)
_FRAMES = np.array([row[0] for row in w.STRIDE])
_I_TO = int(np.nonzero(_FRAMES == w.TOE_OFF_FRAME)[0][0])
_I_HC = int(np.nonzero(_FRAMES == w.HEEL_CONTACT_FRAME)[0][0])
_T = _STRIDE[:, 0] - _STRIDE[_I_TO, 0]          # time from toe-off, s (Winter)
_THIGH = np.radians(_STRIDE[:, 1])
_KNEE = np.radians(_STRIDE[:, 2])
_ANKLE = np.radians(_STRIDE[:, 3])
_HIPX = _STRIDE[:, 4]
_HIPY = _STRIDE[:, 5]
WINTER_SWING_S = float(_T[_I_HC])
#: Paper's mean level-walking swing time at 0.7 m/s (Fig. 5).
PAPER_LEVEL_SWING_S = 0.61
_HIP_SPEED = np.gradient(_HIPX, _STRIDE[:, 0])
_MEAN_HIP_SPEED = float((_HIPX[_I_HC] - _HIPX[_I_TO]) / WINTER_SWING_S)


@dataclass(frozen=True)
class UserParams:
    """One trial's user: task, intent and variability (SI units).

    Parameters
    ----------
    task : str
        "level", "over" (step over the obstacle) or "on" (step onto it).
    swing_time_scale : float
        Winter's time stretched by this factor (1.58 gives the paper's 0.61 s level swing).
    belt_speed_m_s : float
        Treadmill speed; the mean hip progression during a nominal swing.
    thigh_scale : float
        Scale of Winter's thigh excursion.
    hip_height_offset_m : float
        Offset of the hip height (trial to trial).
    progression_gain : float
        Hip forward speed factor after the first 300 ms (< 1 onto, > 1 over).
    extra_flexion_rad : float
        Extra thigh flexion added after the first 300 ms (obstacle crossing).
    hip_hike_m : float
        Hip raised from ``hike_onset_s`` on (over 0.2 s; obstacle crossing, "hip hiking").
    thigh_hold_rad : float
        If > 0: after the first 300 ms the thigh flexes no further than this until the heel passes
        ``hold_release_x_m`` (the user carries the flexed leg over the obstacle with the hip).
    landing_target : tuple (x_min_m, x_max_m)
        Where the user wants the heel (x_min) and toe (x_max) when lowering the hip.
    lower_speed_m_s : float
        Hip lowering speed when landing.
    extend_speed_rad_s : float
        Thigh extension speed when landing.
    max_swing_s : float
        The user lands by then whatever the foot's position.
    """

    task: str = "level"
    swing_time_scale: float = PAPER_LEVEL_SWING_S / WINTER_SWING_S
    belt_speed_m_s: float = 0.7
    thigh_scale: float = 1.0
    hip_height_offset_m: float = 0.0
    progression_gain: float = 1.0
    extra_flexion_rad: float = 0.0
    hip_hike_m: float = 0.0
    landing_target: tuple = (-math.inf, math.inf)
    lower_speed_m_s: float = 0.25
    extend_speed_rad_s: float = 0.4
    max_swing_s: float = 1.3
    intent_onset_s: float = 0.3
    hike_onset_s: float = 0.05
    thigh_hold_rad: float = 0.0
    hold_release_x_m: float = -math.inf

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"UserParams.task: expected one of {TASKS}, got {self.task!r}")
        for name in ("swing_time_scale", "belt_speed_m_s", "thigh_scale", "progression_gain", "lower_speed_m_s",
                     "max_swing_s", "intent_onset_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"UserParams.{name}: expected a finite number > 0, got {v!r}")
        for name in ("hip_height_offset_m", "extra_flexion_rad", "hip_hike_m", "extend_speed_rad_s"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"UserParams.{name}: expected a finite number, got {getattr(self, name)!r}")
        lo, hi = self.landing_target
        if not lo < hi:
            raise ValueError(f"UserParams.landing_target: expected (x_min, x_max) with x_min < x_max, got {self.landing_target}")


def sample_params(task: str, rng: np.random.Generator, box=None) -> UserParams:
    """Draw a user for one trial: variability around the task's intent.

    ``box`` is the obstacle (``perception.scene.Box``) for "over" and "on": the landing target
    is beyond its back face (over) or on its top (on).

    Examples
    --------
    >>> p = sample_params("level", np.random.default_rng(0))
    >>> p.task, 1.4 < p.swing_time_scale < 1.8
    ('level', True)
    """
    if task not in TASKS:
        raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
    base = UserParams()
    p = replace(base,
                task=task,
                swing_time_scale=base.swing_time_scale * float(np.clip(rng.normal(1.0, 0.04), 0.9, 1.1)),
                thigh_scale=float(np.clip(rng.normal(1.0, 0.05), 0.85, 1.15)),
                hip_height_offset_m=float(np.clip(rng.normal(0.0, 0.008), -0.02, 0.02)),
                lower_speed_m_s=float(np.clip(rng.normal(0.25, 0.03), 0.18, 0.32)),
                extend_speed_rad_s=float(np.clip(rng.normal(0.4, 0.05), 0.25, 0.55)))
    if task == "level":
        return p
    if box is None:
        raise ValueError(f"sample_params: task {task!r} needs the obstacle box")
    h = box.z_max_m
    hike = float(rng.uniform(0.6, 1.0)) * 0.04 * min(1.0, h / 0.16)
    hold = 0.0
    if task == "over":
        margin = float(rng.uniform(0.04, 0.10))
        return replace(p, progression_gain=float(rng.uniform(1.15, 1.35)),
                       extra_flexion_rad=math.radians(float(rng.uniform(0.0, 5.0))),
                       hip_hike_m=hike, thigh_hold_rad=hold, hold_release_x_m=box.x_max_m,
                       landing_target=(box.x_max_m + margin, math.inf), max_swing_s=1.4)
    margin = float(rng.uniform(0.03, 0.06))
    return replace(p, progression_gain=float(rng.uniform(0.80, 0.90)),
                   extra_flexion_rad=math.radians(float(rng.uniform(0.0, 5.0))),
                   hip_hike_m=hike, thigh_hold_rad=hold, hold_release_x_m=box.x_min_m + margin,
                   landing_target=(box.x_min_m + margin, box.x_max_m - 0.02), max_swing_s=1.2)


def _smoothstep(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


class SimulatedUser:
    """The user's hip (angle, velocity, position) and the prosthesis load over one trial.

    Time 0 is toe-off; negative times are late stance (from Winter's frame 55 on). Call
    :meth:`advance` once per simulation tick with the foot's current points so that the user can
    decide to land; :meth:`contact` tells it the foot touched down.

    Parameters
    ----------
    params : UserParams
    geometry : LegGeometry
    dt_s : float
        Simulation tick.

    Examples
    --------
    >>> u = SimulatedUser(UserParams())
    >>> u.time_s < 0, round(u.hip_angle_rad, 2) < 0
    (True, True)
    >>> u.start_swing_time_s
    0.0
    """

    def __init__(self, params: UserParams = UserParams(), geometry: LegGeometry = LegGeometry(), dt_s: float = 0.001,
                 stance_s: float = 0.15):
        self.p = params
        self.g = geometry
        self.dt_s = float(dt_s)
        self.start_swing_time_s = 0.0
        s = params.swing_time_scale
        self._t_knots = _T * s
        th0 = _THIGH[_I_TO]
        self._thigh = th0 + (_THIGH - th0) * params.thigh_scale
        # Hip height: put the prosthesis toe on the ground at toe-off (Winter's toe-off joint angles).
        chain = stance_chain(float(self._thigh[_I_TO]), float(_KNEE[_I_TO]), float(_ANKLE[_I_TO]), (0.0, 0.0), geometry)
        self.toe_off_hip_xz = (float(chain.hip[0]), float(chain.hip[1]))
        # Winter's hip height changes, scaled by leg length (Winter's subject: about 0.86 m hip height).
        self._hipz = self.toe_off_hip_xz[1] + (_HIPY - _HIPY[_I_TO]) * (geometry.leg_length_m / 0.86)
        self._speed = _HIP_SPEED / _MEAN_HIP_SPEED * params.belt_speed_m_s
        self.time_s = -min(stance_s, float(-self._t_knots[0]))
        self.hip_angle_rad = float(np.interp(self.time_s, self._t_knots, self._thigh))
        self.hip_velocity_rad_s = 0.0
        self.hip_x_m, self.hip_z_m = self._stance_hip(self.time_s)
        self.landing = False
        self.landing_start_s = None
        self.contact_s = None
        self._z_drop = 0.0
        self._th_drop = 0.0
        self._th_prev = self.hip_angle_rad
        self._hike = 0.0
        self._released = False
        self._th_at_onset = -math.inf

    def _stance_hip(self, t: float) -> tuple:
        # Late stance: the toe pivots on the ground at the origin; the hip sits on the stance chain.
        th = float(np.interp(t, self._t_knots, self._thigh))
        k, a = self.stance_joint_angles(t)
        c = stance_chain(th, k, a, (0.0, 0.0), self.g)
        return float(c.hip[0]), float(c.hip[1])

    def stance_joint_angles(self, t: float) -> tuple:
        """Winter's knee and ankle (rad) at time t (late stance, t <= 0)."""
        return float(np.interp(t, self._t_knots, _KNEE)), float(np.interp(t, self._t_knots, _ANKLE))

    @property
    def grf_n(self) -> float:
        """Prosthesis load: body weight share falling to 0 at toe-off; after contact rising in 30 ms."""
        bw = 700.0
        if self.contact_s is not None:
            return bw * min(1.0, (self.time_s - self.contact_s) / 0.03 + 0.2)
        if self.time_s < 0.0:
            return bw * min(1.0, -self.time_s / 0.12)
        return 0.0

    def advance(self, toe_xz, heel_xz) -> None:
        """Move one tick. ``toe_xz``, ``heel_xz``: the prosthesis foot now (the user sees it)."""
        p = self.p
        t = self.time_s + self.dt_s
        self.time_s = t
        if t <= 0.0:
            th = float(np.interp(t, self._t_knots, self._thigh))
            self.hip_x_m, self.hip_z_m = self._stance_hip(t)
        else:
            ramp = _smoothstep((t - p.intent_onset_s) / 0.15)
            t_w = min(t, self._t_knots[-1])
            # Past Winter's heel contact the user holds the end-of-swing posture until landing.
            th = float(np.interp(t_w, self._t_knots, self._thigh)) + p.extra_flexion_rad * ramp
            if p.thigh_hold_rad > 0.0:
                if not self._released and heel_xz[0] > p.hold_release_x_m:
                    self._released = True
                cap = max(p.thigh_hold_rad, self._th_at_onset) if t >= p.intent_onset_s else math.inf
                if not self._released:
                    th = min(th, cap)
                elif th > self.hip_angle_rad:
                    # Resume the nominal flexion at a limited rate once released.
                    th = min(th, self.hip_angle_rad + 1.5 * self.dt_s)
            if t < p.intent_onset_s:
                self._th_at_onset = th
            speed = float(np.interp(t_w, self._t_knots, self._speed)) * (1.0 + (p.progression_gain - 1.0) * ramp)
            self.hip_x_m += speed * self.dt_s
            if not self.landing:
                lo, hi = p.landing_target
                over_target = heel_xz[0] >= lo and toe_xz[0] <= hi
                # Winter's hip starts to descend at about 60 % of swing; the user lands once the foot is
                # where they want it (and not before that point of the swing), or at the latest by max_swing_s.
                ready = t >= 0.6 * self._t_knots[_I_HC]
                if (ready and over_target) or t >= p.max_swing_s:
                    self.landing = True
                    self.landing_start_s = t
                    self._z_ref = self._hip_z_nominal(t) + p.hip_hike_m * self._hike_ramp(t)
                    self._th_ref = th
            if self.landing:
                dtl = t - self.landing_start_s
                self.hip_z_m = self._z_ref - p.lower_speed_m_s * dtl
                th = self._th_ref - p.extend_speed_rad_s * dtl
            else:
                # Hold the peak hip height while waiting to land (no descent before the landing decision).
                self.hip_z_m = self._hip_z_nominal(t) + p.hip_hike_m * self._hike_ramp(t)
        self.hip_velocity_rad_s = (th - self.hip_angle_rad) / self.dt_s
        self.hip_angle_rad = th

    def _hike_ramp(self, t: float) -> float:
        return _smoothstep((t - self.p.hike_onset_s) / 0.2)

    def _hip_z_nominal(self, t: float) -> float:
        i_peak = int(np.argmax(self._hipz[_I_TO:_I_HC + 1])) + _I_TO
        off = self.p.hip_height_offset_m * _smoothstep(t / 0.2)
        if t >= self._t_knots[i_peak]:
            return float(self._hipz[i_peak]) + off
        return float(np.interp(t, self._t_knots, self._hipz)) + off

    def contact(self) -> None:
        """The foot touched down now: the load rises from here."""
        if self.contact_s is None:
            self.contact_s = self.time_s


class KneeActuator:
    """Knee position loop with finite bandwidth: a critically damped second-order follower with hard stops.

    ``theta_ddot = wn^2 (cmd - theta) + 2 zeta wn (cmd_vel - theta_dot)``, semi-implicit Euler.

    Examples
    --------
    >>> a = KneeActuator(0.5, 0.0, bandwidth_hz=10.0)
    >>> for _ in range(300): a.update(1.0, 0.0, 0.001)
    >>> round(a.angle_rad, 2)
    1.0
    """

    def __init__(self, angle_rad: float, velocity_rad_s: float = 0.0, bandwidth_hz: float = 12.0, damping: float = 1.0,
                 min_rad: float = 0.0, max_rad: float = math.radians(85.0)):
        if not bandwidth_hz > 0:
            raise ValueError(f"bandwidth_hz: expected > 0, got {bandwidth_hz!r}")
        self.angle_rad = float(angle_rad)
        self.velocity_rad_s = float(velocity_rad_s)
        self.acceleration_rad_s2 = 0.0
        self.wn = 2.0 * math.pi * bandwidth_hz
        self.zeta = damping
        self.min_rad, self.max_rad = min_rad, max_rad

    def update(self, cmd_rad: float, cmd_vel_rad_s: float, dt_s: float) -> None:
        acc = self.wn * self.wn * (cmd_rad - self.angle_rad) + 2.0 * self.zeta * self.wn * (cmd_vel_rad_s - self.velocity_rad_s)
        self.acceleration_rad_s2 = acc
        self.velocity_rad_s += acc * dt_s
        self.angle_rad += self.velocity_rad_s * dt_s
        # Hardware stops.
        if self.angle_rad > self.max_rad:
            self.angle_rad, self.velocity_rad_s = self.max_rad, min(self.velocity_rad_s, 0.0)
        elif self.angle_rad < self.min_rad:
            self.angle_rad, self.velocity_rad_s = self.min_rad, max(self.velocity_rad_s, 0.0)
