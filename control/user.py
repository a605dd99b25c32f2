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
THIGH_SCALE = 1.2
#: The user lands once the shank leans back from vertical by at most this (felt through the socket).
SHANK_BACK_MAX_RAD = math.radians(8.0)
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
        Winter's time stretched by this factor (about 1.58 gives the paper's 0.61 s level swing).
    belt_speed_m_s : float
        Treadmill speed: the mean hip progression during a nominal swing.
    thigh_scale : float
        Scale of Winter's thigh excursion from its toe-off value (see ``THIGH_SCALE``).
    hip_height_offset_m : float
        Offset of the hip height (trial to trial), blended in over the first 0.2 s of swing.
    hip_hike_m, hike_onset_s : float
        Hip raised by this much from ``hike_onset_s`` on, over 0.2 s (obstacle crossing).
    hold_angle_rad : float
        Obstacles: once the thigh reaches this angle the user slows its flexion to ``hold_creep_rad_s``
        and carries the flexed leg forward with the pelvis (``crossing_gain``) until the toe passes
        ``hold_release_x_m``; inf: no hold.
    flex_peak_rad, flex_rate_rad_s : float
        After the release the thigh flexes towards this angle at up to this rate.
    progression_gain : float
        Hip forward speed factor from the hold (or 0.3 s) on: < 1 to step onto, > 1 to step over.
    landing_target : tuple (x_min_m, x_max_m)
        The user lowers the hip once the heel is beyond x_min and the toe before x_max.
    lower_speed_m_s, extend_speed_rad_s : float
        Hip lowering and thigh extension speeds when landing.
    max_swing_s : float
        The user lands by then whatever the foot's position.
    """

    task: str = "level"
    swing_time_scale: float = PAPER_LEVEL_SWING_S / WINTER_SWING_S
    belt_speed_m_s: float = 0.7
    thigh_scale: float = THIGH_SCALE
    hip_height_offset_m: float = 0.0
    hip_hike_m: float = 0.0
    hike_onset_s: float = 0.0
    hold_angle_rad: float = math.inf
    hold_creep_rad_s: float = 0.15
    hold_release_x_m: float = -math.inf
    flex_peak_rad: float = math.radians(40.0)
    flex_rate_rad_s: float = 2.0
    progression_gain: float = 1.0
    landing_target: tuple = (-math.inf, math.inf)
    lower_speed_m_s: float = 0.25
    extend_speed_rad_s: float = 0.4
    max_swing_s: float = 1.3

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"UserParams.task: expected one of {TASKS}, got {self.task!r}")
        for name in ("swing_time_scale", "belt_speed_m_s", "thigh_scale", "progression_gain", "lower_speed_m_s",
                     "max_swing_s", "flex_rate_rad_s", "hold_angle_rad"):
            v = getattr(self, name)
            if not (v > 0 and (math.isfinite(v) or name == "hold_angle_rad")):
                raise ValueError(f"UserParams.{name}: expected a number > 0, got {v!r}")
        for name in ("hip_height_offset_m", "hip_hike_m", "extend_speed_rad_s", "hike_onset_s", "hold_creep_rad_s",
                     "flex_peak_rad"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"UserParams.{name}: expected a finite number, got {getattr(self, name)!r}")
        lo, hi = self.landing_target
        if not lo < hi:
            raise ValueError(f"UserParams.landing_target: expected (x_min, x_max) with x_min < x_max, got {self.landing_target}")


def sample_params(task: str, rng: np.random.Generator, box=None) -> UserParams:
    """Draw a user for one trial: variability around the task's intent.

    ``box`` is the obstacle (``perception.scene.Box``) for "over" and "on": the landing target
    is beyond its back face (over) or on its top (on). The higher the obstacle, the lower the
    thigh angle at which the user slows the flexion while the foot crosses (the toe of a foot
    perpendicular to a flexed shank points down, so it is highest at small hip angles), the more
    the hip is hiked, and the more the thigh flexes once the foot is across.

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
                thigh_scale=float(np.clip(rng.normal(THIGH_SCALE, 0.05), THIGH_SCALE - 0.15, THIGH_SCALE + 0.15)),
                hip_height_offset_m=float(np.clip(rng.normal(0.0, 0.008), -0.02, 0.02)),
                lower_speed_m_s=float(np.clip(rng.normal(0.25, 0.03), 0.18, 0.32)),
                extend_speed_rad_s=float(np.clip(rng.normal(0.4, 0.05), 0.25, 0.55)))
    if task == "level":
        return p
    if box is None:
        raise ValueError(f"sample_params: task {task!r} needs the obstacle box")
    h = min(box.z_max_m, 0.16)
    frac = h / 0.16
    hold = math.radians(30.0 - 20.0 * frac + float(rng.uniform(-2.0, 2.0)))
    # After a high step the user brings the thigh back faster while lowering the hip to land.
    common = dict(extend_speed_rad_s=float(rng.uniform(0.8, 1.2)),
                  hip_hike_m=float(rng.uniform(0.6, 1.0)) * 0.04 * frac, hold_angle_rad=hold,
                  hold_creep_rad_s=float(rng.uniform(0.0, 0.08)),
                  flex_peak_rad=math.radians(36.0 + 16.0 * frac + float(rng.uniform(0.0, 4.0))),
                  flex_rate_rad_s=float(rng.uniform(1.8, 2.5)))
    if task == "over":
        margin = float(rng.uniform(0.04, 0.10))
        return replace(p, progression_gain=float(rng.uniform(1.05, 1.2)), hold_release_x_m=box.x_max_m + 0.02,
                       landing_target=(box.x_max_m + margin, math.inf), max_swing_s=1.5, **common)
    margin = float(rng.uniform(0.03, 0.06))
    return replace(p, progression_gain=float(rng.uniform(0.80, 0.90)), hold_release_x_m=box.x_min_m + margin + 0.10,
                   landing_target=(box.x_min_m + margin, box.x_max_m - 0.02), max_swing_s=1.3, **common)


def _smoothstep(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


class SimulatedUser:
    """The user's hip (angle, velocity, position) and the prosthesis load over one trial.

    Time 0 is toe-off; negative times are late stance (Winter's stance motion with the toe pivoting
    on the ground). Call :meth:`advance` once per simulation tick with the foot's current points
    (the user sees the foot); :meth:`contact` tells it the foot touched down.

    The swing is a small state machine: "nominal" (Winter's thigh), for obstacles "hold" (slow
    flexion while the foot crosses, carried by the pelvis) and "flex" (flexion towards
    ``flex_peak_rad``), then "land" (thigh extends, hip lowers) until contact.

    Examples
    --------
    >>> u = SimulatedUser(UserParams())
    >>> u.time_s < 0, round(u.hip_angle_rad, 2) < 0
    (True, True)
    >>> while u.time_s < 0.2: u.advance((0.0, 0.05), (0.0, 0.2))
    >>> u.state, bool(u.hip_velocity_rad_s > 0)
    ('nominal', True)
    """

    def __init__(self, params: UserParams = UserParams(), geometry: LegGeometry = LegGeometry(), dt_s: float = 0.001,
                 stance_s: float = 0.15):
        self.p = params
        self.g = geometry
        self.dt_s = float(dt_s)
        s = params.swing_time_scale
        self._t_knots = _T * s
        th0 = _THIGH[_I_TO]
        self._thigh = th0 + (_THIGH - th0) * params.thigh_scale
        # Hip height at toe-off: the prosthesis toe on the ground with Winter's toe-off joint angles.
        chain = stance_chain(float(self._thigh[_I_TO]), float(_KNEE[_I_TO]), float(_ANKLE[_I_TO]), (0.0, 0.0), geometry)
        self.toe_off_hip_xz = (float(chain.hip[0]), float(chain.hip[1]))
        # Winter's hip height changes in swing, scaled by leg length (Winter's subject: about 0.86 m).
        self._hipz = self.toe_off_hip_xz[1] + (_HIPY - _HIPY[_I_TO]) * (geometry.leg_length_m / 0.86)
        self._thigh_peak = float(np.max(self._thigh))
        self._i_zpeak = int(np.argmax(self._hipz[_I_TO:_I_HC + 1])) + _I_TO
        self._speed = _HIP_SPEED / _MEAN_HIP_SPEED * params.belt_speed_m_s
        self.time_s = -min(stance_s, float(-self._t_knots[0]))
        self.hip_angle_rad = float(np.interp(self.time_s, self._t_knots, self._thigh))
        self.hip_velocity_rad_s = 0.0
        self.hip_x_m, self.hip_z_m = self._stance_hip(self.time_s)
        self.state = "stance"
        self.landing = False
        self.landing_start_s = None
        self.contact_s = None
        self.hold_start_s = None
        self._z_ref = 0.0
        self._th_ref = 0.0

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
        """Prosthesis load (N): body weight share falling to 0 at toe-off; after contact rising within 30 ms."""
        bw = 700.0
        if self.contact_s is not None:
            return bw * min(1.0, (self.time_s - self.contact_s) / 0.03 + 0.2)
        if self.time_s < 0.0:
            return bw * min(1.0, -self.time_s / 0.12)
        return 0.0

    def _hip_z(self, t: float) -> float:
        # Winter's rise, held at its peak until the user decides to land; offset and hike blended in.
        tt = min(t, float(self._t_knots[self._i_zpeak]))
        z = float(np.interp(tt, self._t_knots, self._hipz))
        z += self.p.hip_height_offset_m * _smoothstep(t / 0.2)
        return z + self.p.hip_hike_m * _smoothstep((t - self.p.hike_onset_s) / 0.2)

    def advance(self, toe_xz, heel_xz, knee_rad: float | None = None) -> None:
        """Move one tick.

        ``toe_xz``, ``heel_xz``: the prosthesis foot now, (x, z) in O (the user sees it);
        ``knee_rad``: the prosthesis knee (the user feels whether the shank has swung forward;
        None: not felt, the user then goes by the foot only).
        """
        p = self.p
        dt = self.dt_s
        t = self.time_s + dt
        self.time_s = t
        if t <= 0.0:
            th = float(np.interp(t, self._t_knots, self._thigh))
            self.hip_x_m, self.hip_z_m = self._stance_hip(t)
            self.hip_velocity_rad_s = (th - self.hip_angle_rad) / dt
            self.hip_angle_rad = th
            return
        if self.state == "stance":
            self.state = "nominal"
        t_w = min(t, float(self._t_knots[-1]))
        th_nominal = float(np.interp(t_w, self._t_knots, self._thigh))
        th_prev = self.hip_angle_rad
        gain = 1.0
        if self.state == "nominal":
            th = th_nominal
            # A prosthesis knee still flexed behind the thigh late in swing: the user flexes the hip on
            # (up to 15 deg past the nominal peak) to swing the shank forward, as amputees do.
            if (p.task == "level" and knee_rad is not None and t >= 0.5 * self._t_knots[_I_HC]
                    and th_prev - knee_rad < -SHANK_BACK_MAX_RAD and th_prev < self._thigh_peak + math.radians(15.0)):
                th = max(th, th_prev + 0.8 * dt)
            if th >= p.hold_angle_rad:
                self.state, self.hold_start_s = "hold", t
                th = p.hold_angle_rad
            if p.task != "level" or t >= 0.3:
                gain = p.progression_gain if self.state == "hold" or p.task == "on" and t >= 0.3 else 1.0
        elif self.state == "hold":
            th = th_prev + p.hold_creep_rad_s * dt
            gain = p.progression_gain
            if toe_xz[0] > p.hold_release_x_m:
                self.state = "flex"
        elif self.state == "flex":
            room = p.flex_peak_rad - th_prev
            # Towards the peak, then on slowly (up to 10 deg more) while the shank has not swung forward.
            th = th_prev + max(min(p.flex_rate_rad_s * dt, room * 20.0 * dt),
                               0.3 * dt if th_prev < p.flex_peak_rad + math.radians(10.0) else 0.0)
            gain = p.progression_gain
        else:  # land
            th = self._th_ref - p.extend_speed_rad_s * (t - self.landing_start_s)
            gain = p.progression_gain if p.task != "level" else 1.0
        speed = float(np.interp(t_w, self._t_knots, self._speed)) * gain
        self.hip_x_m += speed * dt
        if not self.landing:
            lo, hi = p.landing_target
            over_target = heel_xz[0] >= lo and toe_xz[0] <= hi
            if p.task == "level":
                ready = t >= 0.6 * self._t_knots[_I_HC]
            else:
                ready = self.state == "flex" and th >= p.flex_peak_rad - math.radians(3.0)
            # Land only once the shank points down or forward (knee no longer flexed behind the thigh).
            if knee_rad is not None and th - knee_rad < -SHANK_BACK_MAX_RAD:
                ready = False
            if (ready and over_target) or t >= p.max_swing_s:
                self.landing, self.state = True, "land"
                self.landing_start_s = t
                self._z_ref = self._hip_z(t)
                self._th_ref = th
        if self.landing:
            self.hip_z_m = self._z_ref - p.lower_speed_m_s * (t - self.landing_start_s)
        else:
            self.hip_z_m = self._hip_z(t)
        self.hip_velocity_rad_s = (th - th_prev) / dt
        self.hip_angle_rad = th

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
