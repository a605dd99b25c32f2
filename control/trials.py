"""Closed-loop trials of the swing controller with a simulated user, and ``stepsight simulate``.

One trial (:func:`run_trial`) runs tick by tick (1 ms): late stance (the knee and ankle follow
Winter's stance motion), the late-stance capture of the obstacle (ground truth or the real
pipeline on a rendered D435 frame), toe-off on the ground reaction force, the swing (the knee
follows the controller's command through :class:`control.user.KneeActuator`), and the landing.
Everything here is synthetic: the user, the scene and (in camera mode) the depth images.

A trial succeeds when toe, heel, sole and shank never intersect the obstacle, the foot lands
beyond it (step-over), on its top (step-on) or on the ground (level), and no limit is violated
(knee command within 0 to 85 deg, velocity command within the saturation, never NaN).

Controllers compared on the same trials (same seeds, same users):

- ``cooperative``: :class:`control.controller.SwingController` (the paper's).
- ``blind``: the level-walking knee trajectory (Winter's, slowed to the nominal swing), no
  environment.
- ``planner``: re-plans at toe-off from (z_m, x_c) like the earlier works the paper discusses:
  a time-indexed knee trajectory computed for a *nominal* hip motion that clears z_m where the
  nominal toe passes the obstacle and lands at a predefined point at the nominal swing end; it
  ignores the user's hip during swing.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from perception.leg import LegGeometry, world_from_camera_leg
from perception.obstacle import DELTA_M, FALLBACK_X_C_M, ObstacleEstimate
from perception.scene import Box, Scene

from .controller import (KNEE_MAX_RAD, KNEE_MIN_RAD, STANCE, SWING, ActuatorCommand, ControllerConfig,
                         SensorReading, StateMachine, SwingController, _min_jerk, estimate_source)
from .kinematics import SwingModel, foot_points
from .regions import OK, mz_boundary
from .user import _I_HC, _I_TO, _KNEE, KneeActuator, SimulatedUser, UserParams, sample_params

__all__ = ["TrialSpec", "TrialResult", "run_trial", "make_trials", "run_preset", "BlindController",
           "PlannerController", "ground_truth_estimate", "camera_estimate", "register_cli", "CONTROLLERS"]

CONTROLLERS = ("cooperative", "blind", "planner")
#: Box depths along x (metres): the paper does not give them; a step-on box must hold the foot.
OVER_BOX_LENGTH_M = 0.12
ON_BOX_LENGTH_M = 0.45
BOX_WIDTH_M = 0.40
#: Capture time before toe-off (late stance, camera looking down) and the pipeline's latency.
CAPTURE_BEFORE_TOE_OFF_S = 0.25
PERCEPTION_LATENCY_S = 0.04
#: A landing on the ground with the knee flexed more than this would buckle under load: a failure.
#: Stepping up onto a 16 cm box lands with the knee flexed (stair ascent; here the toe of the
#: perpendicular foot touches the top first), so step-ons are only held to the knee limit; the
#: knee angle at contact is reported for every trial.
LANDING_KNEE_MAX_RAD = {"level": math.radians(35.0), "over": math.radians(35.0), "on": KNEE_MAX_RAD}


@dataclass(frozen=True)
class TrialSpec:
    """One trial: task, obstacle and the seed that draws the user (metres).

    Examples
    --------
    >>> TrialSpec("over", 0.08, 0.40, 7).box().x_min_m
    0.4
    """

    task: str
    height_m: float
    distance_m: float
    seed: int
    index: int = 0

    def __post_init__(self):
        if self.task not in ("level", "over", "on"):
            raise ValueError(f"TrialSpec.task: expected 'level', 'over' or 'on', got {self.task!r}")
        if self.task != "level" and not (0.005 <= self.height_m <= 0.5 and 0.0 <= self.distance_m <= 3.0):
            raise ValueError(f"TrialSpec: expected height 0.005..0.5 m and distance 0..3 m, got "
                             f"{self.height_m}, {self.distance_m}")

    def box(self) -> Box | None:
        if self.task == "level":
            return None
        length = ON_BOX_LENGTH_M if self.task == "on" else OVER_BOX_LENGTH_M
        return Box.on_ground(self.distance_m, length, BOX_WIDTH_M, self.height_m)

    def scene(self) -> Scene:
        b = self.box()
        return Scene(() if b is None else (b,))


@dataclass(frozen=True)
class TrialResult:
    """Outcome and measurements of one trial (SI)."""

    spec: TrialSpec
    controller: str
    success: bool
    cause: str
    min_clearance_m: float
    peak_knee_rad: float
    swing_time_s: float
    phase_times_s: dict
    obstacle_source: str
    z_m: float
    x_c: float
    perception_ms: float = 0.0
    knee_at_contact_rad: float = 0.0

    def to_dict(self) -> dict:
        d = {"task": self.spec.task, "height_m": self.spec.height_m, "distance_m": self.spec.distance_m,
             "seed": self.spec.seed, "index": self.spec.index, "controller": self.controller,
             "success": self.success, "cause": self.cause, "min_clearance_m": self.min_clearance_m,
             "peak_knee_deg": math.degrees(self.peak_knee_rad), "swing_time_s": self.swing_time_s,
             "phase_times_s": {str(k): v for k, v in self.phase_times_s.items()},
             "obstacle_source": self.obstacle_source, "z_m": self.z_m, "x_c": self.x_c,
             "perception_ms": self.perception_ms, "knee_at_contact_deg": math.degrees(self.knee_at_contact_rad)}
        return d


# ----------------------------------------------------------------------------- baselines
class _TimedSwing:
    """Shared stance/swing logic of the baselines: a time-indexed knee plan from toe-off."""

    def __init__(self, config: ControllerConfig = ControllerConfig(), geometry: LegGeometry = LegGeometry()):
        self.config = config
        self.geometry = geometry
        self.model = SwingModel.from_geometry(geometry)
        self.state_machine = StateMachine(config.grf_threshold_n, on_swing=self._on_swing, on_stance=self._on_stance,
                                          hysteresis_n=config.grf_hysteresis_n)
        self._estimate = None
        self._received = -math.inf
        self._stance_start = -math.inf
        self._t0 = 0.0
        self._k0 = 0.0
        self._a0 = 0.0
        self._k = 0.0
        self._pending = None
        self.phase_times_s = {}
        self.obstacle_source = "none"
        self.z_m = 0.0
        self.x_c = 0.0
        self.phase = 0

    def set_obstacle(self, estimate, received_at_s: float) -> None:
        self._estimate = estimate
        self._received = float(received_at_s)

    def _on_swing(self, t):
        s = self._pending
        self._t0, self._k0, self._a0, self._k = t, s.knee_angle_rad, s.ankle_angle_rad, s.knee_angle_rad
        self.phase_times_s = {1: 0.0}
        self.phase = 1
        self._plan(s)

    def _on_stance(self, t):
        self._stance_start = t
        self.phase_times_s["contact"] = t - self._t0
        self.phase = 0

    def _plan(self, s):
        pass

    def _target(self, tau: float) -> float:
        raise NotImplementedError

    def step(self, s: SensorReading) -> ActuatorCommand:
        c = self.config
        self._pending = s
        if self.state_machine.update(s.grf_n, s.time_s) == STANCE:
            return ActuatorCommand(s.time_s, min(max(s.knee_angle_rad, 0.0), c.knee_max_rad), 0.0, s.ankle_angle_rad,
                                   STANCE, 0, False)
        tau = s.time_s - self._t0
        target = min(max(self._target(tau), c.knee_min_rad), c.knee_max_rad)
        v = (target - self._k) / c.dt_s
        v = max(-c.knee_velocity_max_rad_s, min(c.knee_velocity_max_rad_s, v))
        self._k = min(max(self._k + v * c.dt_s, c.knee_min_rad), c.knee_max_rad)
        a = self._a0 * (1.0 - _min_jerk(tau / c.ankle_return_s))
        return ActuatorCommand(s.time_s, self._k, v, a, SWING, self.phase, False)


class BlindController(_TimedSwing):
    """Level-walking knee trajectory (Winter's swing, slowed to ``swing_s``), no environment."""

    def __init__(self, config: ControllerConfig = ControllerConfig(), geometry: LegGeometry = LegGeometry(),
                 swing_s: float = 0.61):
        super().__init__(config, geometry)
        from .user import _T
        self._tk = _T[_I_TO:_I_HC + 1] * (swing_s / _T[_I_HC])
        self._kn = _KNEE[_I_TO:_I_HC + 1]
        self.obstacle_source = "ignored"

    def _plan(self, s):
        self.obstacle_source = "ignored"
        # Start from the measured knee: shift Winter's profile so that it begins there.
        self._offset = s.knee_angle_rad - float(self._kn[0])

    def _target(self, tau):
        fade = max(0.0, 1.0 - tau / 0.15)
        return float(np.interp(tau, self._tk, self._kn)) + self._offset * fade


class PlannerController(_TimedSwing):
    """Predefined-landing planner: a knee plan made at toe-off for the nominal hip motion (see module docstring)."""

    def __init__(self, config: ControllerConfig = ControllerConfig(), geometry: LegGeometry = LegGeometry(),
                 swing_s: float = 0.61, margin_rad: float = math.radians(4.0)):
        super().__init__(config, geometry)
        self.swing_s = swing_s
        self.margin_rad = margin_rad
        from .user import _T
        self._tk = _T[_I_TO:_I_HC + 1] * (swing_s / _T[_I_HC])
        self._kn = _KNEE[_I_TO:_I_HC + 1]

    def _plan(self, s):
        c = self.config
        est = self._estimate
        # The cooperative controller's acceptance rule (its reasons as obstacle_source).
        self.obstacle_source = estimate_source(est, self._received, self._stance_start, s.time_s, c.obstacle_max_age_s)
        usable = self.obstacle_source == "estimate"
        if usable:
            z_m, x_obs = float(est.z_m), float(est.toe_xz_m[0]) + float(est.x_c)
        else:
            z_m, x_obs = DELTA_M, FALLBACK_X_C_M
        self.z_m, self.x_c = z_m, x_obs
        raise_for_obstacle = usable and not est.fallback
        # Nominal hip motion: a default user (no intent) from the measured toe-off state.
        nominal = SimulatedUser(UserParams(), self.geometry, dt_s=0.005)
        while nominal.time_s < 0.0:
            nominal.advance((0.0, 0.0), (0.0, 0.0))
        dx, dz = s.hip_x_m - nominal.hip_x_m, s.hip_z_m - nominal.hip_z_m
        ts, plan = [], []
        while nominal.time_s < self.swing_s:
            nominal.advance((0.0, 0.0), (0.0, 0.0))
            tau = nominal.time_s
            th, xh, zh = nominal.hip_angle_rad, nominal.hip_x_m + dx, nominal.hip_z_m + dz
            k = float(np.interp(tau, self._tk, self._kn))
            toe_x = self.model.toe(th, k, xh, zh)[0]
            if raise_for_obstacle and toe_x >= x_obs - 0.10 and tau < 0.8 * self.swing_s:
                st, b, _ = mz_boundary(th, zh, z_m, self.model)
                if st == OK:
                    k = max(k, b + self.margin_rad)
                elif st != 1:
                    k = c.knee_max_rad
            ts.append(tau)
            plan.append(min(k, c.knee_max_rad))
        plan = np.array(plan)
        # Smooth the raised part (a planner's spline) and land at the predefined time with the nominal lean.
        kernel = np.ones(9) / 9.0
        plan = np.maximum(plan, np.convolve(np.pad(plan, 4, mode="edge"), kernel, mode="valid"))
        self._ts = np.array(ts)
        self._plan_k = plan
        self._plan_k[0] = s.knee_angle_rad

    def _target(self, tau):
        return float(np.interp(tau, self._ts, self._plan_k))


def make_controller(kind: str, config: ControllerConfig = ControllerConfig(), geometry: LegGeometry = LegGeometry()):
    if kind == "cooperative":
        return SwingController(config, geometry)
    if kind == "blind":
        return BlindController(config, geometry)
    if kind == "planner":
        return PlannerController(config, geometry)
    raise ValueError(f"controller: expected one of {CONTROLLERS}, got {kind!r}")


# ----------------------------------------------------------------------------- perception
def _capture_state(user: SimulatedUser):
    t = -CAPTURE_BEFORE_TOE_OFF_S
    th = float(np.interp(t, user._t_knots, user._thigh))
    k, a = user.stance_joint_angles(t)
    return th, k, a


def ground_truth_estimate(spec: TrialSpec, toe_xz=(0.0, 0.0), visible: bool = True, timestamp_s: float = 0.0) -> ObstacleEstimate:
    """The estimate a perfect pipeline would give: the paper's rule on the true geometry.

    ``visible`` False (the obstacle is outside the frame) gives the level-ground result.

    Examples
    --------
    >>> e = ground_truth_estimate(TrialSpec("over", 0.08, 0.4, 0))
    >>> round(e.z_m, 3), e.x_c, e.valid
    (0.09, 0.4, True)
    """
    z_t = float(toe_xz[1])
    if spec.task == "level" or not visible or spec.height_m <= z_t:
        return ObstacleEstimate(z_m=z_t + DELTA_M, x_c=FALLBACK_X_C_M, z_m_raw=z_t, x_c_raw=FALLBACK_X_C_M,
                                fallback=True, valid=True, reason="ok", toe_xz_m=np.asarray(toe_xz, float),
                                timestamp_s=timestamp_s, mode="ground_truth")
    return ObstacleEstimate(z_m=spec.height_m + DELTA_M, x_c=spec.distance_m - float(toe_xz[0]), z_m_raw=spec.height_m,
                            x_c_raw=spec.distance_m - float(toe_xz[0]), fallback=False, valid=True, reason="ok",
                            toe_xz_m=np.asarray(toe_xz, float), timestamp_s=timestamp_s, mode="ground_truth")


_RAYS_CACHE = {}


def _visible(spec: TrialSpec, world_from_camera: np.ndarray) -> bool:
    """Does the camera see the obstacle's top or front face (low-resolution exact ray cast)?"""
    from perception.camera import Intrinsics
    from perception.scene import raycast_depth
    box = spec.box()
    if box is None:
        return False
    intr = Intrinsics.d435_default().scaled_to(212, 120)
    key = ("vis", intr.width)
    if key not in _RAYS_CACHE:
        from perception.camera import pixel_rays
        _RAYS_CACHE[key] = pixel_rays(intr)
    d_all = raycast_depth(spec.scene(), intr, world_from_camera, rays=_RAYS_CACHE[key])
    d_gnd = raycast_depth(Scene(), intr, world_from_camera, rays=_RAYS_CACHE[key])
    return bool(np.any(np.abs(d_all - d_gnd) > 1e-6))


def camera_estimate(spec: TrialSpec, world_from_camera: np.ndarray, toe_xz, rng: np.random.Generator,
                    timestamp_s: float = 0.0, noise=True, pipeline_mode: str = "refined") -> ObstacleEstimate:
    """Render the late-stance D435 frame (exact ray cast plus the D435 error model) and run the real pipeline.

    ``pipeline_mode`` "paper" applies the paper's rule literally (on level ground the depth noise
    then makes z_m' exceed z_t and x_c lands on a noise step); "refined" adds the pipeline's
    2 cm minimum obstacle height and raw-point x_c (``perception.pipeline.PipelineConfig``).
    """
    from perception.camera import Intrinsics, pixel_rays
    from perception.pipeline import PipelineConfig, estimate_obstacle
    from perception.scene import raycast_depth
    intr = Intrinsics.d435_default()
    key = ("full", intr.width)
    if key not in _RAYS_CACHE:
        _RAYS_CACHE[key] = pixel_rays(intr)
    depth = raycast_depth(spec.scene(), intr, world_from_camera, rays=_RAYS_CACHE[key])
    if noise:
        from perception.simulator import D435Noise, apply_d435_noise
        depth = apply_d435_noise(depth, intr, D435Noise(), rng)
    return estimate_obstacle(depth, intr, world_from_camera, toe_xz, PipelineConfig(mode=pipeline_mode), foot_y_m=0.0,
                             timestamp_s=timestamp_s)


def capture_pose(spec: TrialSpec, geometry: LegGeometry = LegGeometry()) -> np.ndarray:
    """``world_from_camera`` of the trial's late-stance capture (the user's stance leg at that time)."""
    rng = np.random.default_rng([spec.seed, spec.index])
    user = SimulatedUser(sample_params(spec.task, rng, spec.box()), geometry, stance_s=0.3)
    th_c, k_c, a_c = _capture_state(user)
    return world_from_camera_leg(th_c, k_c, a_c, (0.0, 0.0), 0.0, 0.0, geometry)


def trial_estimate(spec: TrialSpec, perception: str, geometry: LegGeometry = LegGeometry(),
                   pipeline_mode: str = "refined") -> ObstacleEstimate | None:
    """The late-stance estimate of a trial (what :func:`run_trial` computes), reusable across controllers."""
    T = capture_pose(spec, geometry)
    t = -CAPTURE_BEFORE_TOE_OFF_S
    if perception == "gt":
        return ground_truth_estimate(spec, (0.0, 0.0), _visible(spec, T) if spec.box() is not None else False, t)
    if perception == "camera":
        return camera_estimate(spec, T, (0.0, 0.0), np.random.default_rng([spec.seed, spec.index, 1]), t,
                               pipeline_mode=pipeline_mode)
    if perception == "none":
        return None
    raise ValueError(f"perception: expected 'gt', 'camera' or 'none', got {perception!r}")


# ----------------------------------------------------------------------------- geometry checks
def _seg_hits_box(p, q, x0, x1, h, tol=1e-3) -> bool:
    """Segment p-q meets the box's open interior [x0, x1] x (0, h) shrunk by tol (Liang-Barsky)."""
    xa, za = p[0], p[1]
    dx, dz = q[0] - xa, q[1] - za
    t0, t1 = 0.0, 1.0
    for pp, qq in ((-dx, xa - (x0 + tol)), (dx, (x1 - tol) - xa), (-dz, za - tol), (dz, (h - tol) - za)):
        if pp == 0.0:
            if qq < 0.0:
                return False
        else:
            r = qq / pp
            if pp < 0.0:
                if r > t1:
                    return False
                if r > t0:
                    t0 = r
            else:
                if r < t0:
                    return False
                if r < t1:
                    t1 = r
    return t0 < t1


def _min_z_over(p, q, x0, x1):
    """Lowest z of segment p-q over x in [x0, x1], or None if it does not overlap."""
    lo, hi = (p, q) if p[0] <= q[0] else (q, p)
    if hi[0] < x0 or lo[0] > x1:
        return None
    def z_at(x):
        if hi[0] == lo[0]:
            return min(lo[1], hi[1])
        return lo[1] + (hi[1] - lo[1]) * (x - lo[0]) / (hi[0] - lo[0])
    xa, xb = max(lo[0], x0), min(hi[0], x1)
    return min(z_at(xa), z_at(xb))


# ----------------------------------------------------------------------------- one trial
def run_trial(spec: TrialSpec, controller="cooperative", perception: str = "gt",
              config: ControllerConfig = ControllerConfig(), geometry: LegGeometry = LegGeometry(),
              dt_s: float = 0.001, estimate: ObstacleEstimate | None = None, on_tick=None,
              bandwidth_hz: float = 12.0, max_time_s: float = 2.0, pipeline_mode: str = "refined") -> TrialResult:
    """Run one closed-loop trial tick by tick.

    Parameters
    ----------
    spec : TrialSpec
    controller : str or object
        "cooperative", "blind", "planner", or any object with ``step(SensorReading) -> ActuatorCommand``
        and ``set_obstacle(estimate, received_at_s)`` (the UDP target passes a proxy).
    perception : {"gt", "camera", "none"}
        How the late-stance estimate is made: ground truth within the camera's view, the real
        pipeline on a rendered D435 frame, or no estimate at all (the controller's fallback).
    estimate : ObstacleEstimate, optional
        Use this estimate instead (perception is then ignored).
    on_tick : callable, optional
        ``on_tick(sensors, command, user)`` after every tick (logging, the UDP target).

    Returns
    -------
    TrialResult

    Examples
    --------
    >>> r = run_trial(TrialSpec("over", 0.08, 0.35, 3))
    >>> r.success, r.cause, r.peak_knee_rad < math.radians(85.0) + 1e-9
    (True, 'ok', True)
    """
    if perception not in ("gt", "camera", "none"):
        raise ValueError(f"perception: expected 'gt', 'camera' or 'none', got {perception!r}")
    rng = np.random.default_rng([spec.seed, spec.index])
    box = spec.box()
    user = SimulatedUser(sample_params(spec.task, rng, box), geometry, dt_s=dt_s, stance_s=0.3)
    name = controller if isinstance(controller, str) else type(controller).__name__
    ctl = make_controller(controller, config, geometry) if isinstance(controller, str) else controller
    k0, a0 = user.stance_joint_angles(user.time_s)
    knee = KneeActuator(k0, 0.0, bandwidth_hz=bandwidth_hz)
    ankle = a0
    x0, x1, h = (box.x_min_m, box.x_max_m, box.z_max_m) if box is not None else (math.inf, math.inf, 0.0)

    t_cap = -CAPTURE_BEFORE_TOE_OFF_S
    captured = False
    delivered = False
    pending_estimate = None
    perception_ms = 0.0
    swing = False
    lifted = False
    t_toe_off = None
    contact = None  # ("ground"|"top", time)
    cause = None
    min_clear = math.inf
    peak_knee = 0.0
    prev_pts = None
    knee_at_contact = 0.0
    t = user.time_s
    while t < max_time_s:
        t = user.time_s
        if not captured and t >= t_cap:
            captured = True
            t_p = time.perf_counter()
            if estimate is not None:
                pending_estimate = estimate
            else:
                pending_estimate = trial_estimate(spec, perception, geometry, pipeline_mode)
            perception_ms = (time.perf_counter() - t_p) * 1e3
        if captured and not delivered and t >= t_cap + PERCEPTION_LATENCY_S:
            delivered = True
            if pending_estimate is not None:
                ctl.set_obstacle(pending_estimate, t)
        if not swing:
            # Late stance: the stance controller (outside this project) moves the knee and ankle as Winter's.
            k_s, a_s = user.stance_joint_angles(t)
            kv = (k_s - knee.angle_rad) / dt_s if t > -0.14 else 0.0
            knee.angle_rad, knee.velocity_rad_s = k_s, kv
            ankle = a_s
        s = SensorReading(t, user.hip_angle_rad, user.hip_velocity_rad_s, user.hip_x_m, user.hip_z_m,
                          knee.angle_rad, knee.velocity_rad_s, ankle, user.grf_n)
        cmd = ctl.step(s)
        if on_tick is not None:
            on_tick(s, cmd, user)
        if not all(math.isfinite(v) for v in (cmd.knee_position_rad, cmd.knee_velocity_rad_s, cmd.ankle_position_rad)):
            cause = "nan_command"
            break
        if not (KNEE_MIN_RAD - 1e-9 <= cmd.knee_position_rad <= KNEE_MAX_RAD + 1e-9) or \
                abs(cmd.knee_velocity_rad_s) > config.knee_velocity_max_rad_s + 1e-9:
            cause = "limit_violation"
            break
        if contact is not None:
            if cmd.mode == STANCE or t - contact[1] > 0.1:
                break
            user.advance(*_foot(user, knee, ankle, geometry)[:2], knee.angle_rad)
            continue
        if not swing and cmd.mode == SWING:
            swing = True
            t_toe_off = t
        if swing:
            knee.update(cmd.knee_position_rad, cmd.knee_velocity_rad_s, dt_s)
            ankle += (cmd.ankle_position_rad - ankle) * min(1.0, dt_s / 0.015)
            if knee.angle_rad > peak_knee:
                peak_knee = knee.angle_rad
        toe, heel, pts = _foot(user, knee, ankle, geometry)
        if swing and t_toe_off is not None:
            # Collisions with the obstacle (any of sole, ankle-sole, shank).
            if box is not None:
                segs = ((pts["heel"], pts["toe"]), (pts["ankle"], pts["sole"]), (pts["knee"], pts["ankle"]))
                hit = [i for i, (p, q) in enumerate(segs) if _seg_hits_box(p, q, x0, x1, h)]
                if hit:
                    from_above = prev_pts is not None and min(prev_pts["toe"][1], prev_pts["heel"][1]) >= h - 2e-3 \
                        and hit == [0]
                    if from_above and lifted:
                        contact = ("top", t)
                        knee_at_contact = knee.angle_rad
                        user.contact()
                    else:
                        cause = ("foot" if hit[0] == 0 else "shank") + "_hit_obstacle"
                        break
                gap = _min_z_over(pts["heel"], pts["toe"], x0, x1)
                if gap is not None and contact is None:
                    min_clear = min(min_clear, gap - h)
            if not lifted and min(toe[1], heel[1]) > 0.01:
                lifted = True
            low = min(toe[1], heel[1])
            if contact is None:
                low_x = toe[0] if toe[1] <= heel[1] else heel[0]
                if low <= 0.0 and not (x0 <= low_x <= x1):
                    if lifted:
                        contact = ("ground", t)
                        knee_at_contact = knee.angle_rad
                        user.contact()
                    elif low < -0.005:
                        cause = "toe_scuff"
                        break
            if box is None and lifted and not user.landing and contact is None:
                min_clear = min(min_clear, toe[1])
        prev_pts = pts
        user.advance(toe, heel, knee.angle_rad)
    if cause is None and contact is not None and knee_at_contact > LANDING_KNEE_MAX_RAD[spec.task] + 1e-9:
        cause = "flexed_knee_landing"
    swing_time = (contact[1] - t_toe_off) if (contact is not None and t_toe_off is not None) else 0.0
    if cause is None:
        if contact is None:
            cause = "no_contact"
        else:
            kind = contact[0]
            if spec.task == "level":
                cause = "ok" if kind == "ground" else "landed_on_obstacle"
            elif spec.task == "over":
                if kind == "top":
                    cause = "landed_on_obstacle"
                elif toe[0] < x0 or heel[0] < x0:
                    cause = "landed_short"
                else:
                    cause = "ok" if heel[0] > x1 else "landed_on_obstacle"
            else:
                if kind == "top":
                    cause = "ok" if heel[0] >= x0 - 1e-3 else "missed_top"
                else:
                    cause = "landed_short" if toe[0] < x0 else "missed_top"
    if not math.isfinite(min_clear):
        min_clear = 0.0 if spec.task != "level" else min_clear
        if not math.isfinite(min_clear):
            min_clear = 0.0
    return TrialResult(spec=spec, controller=name, success=cause == "ok", cause=cause, min_clearance_m=float(min_clear),
                       peak_knee_rad=float(peak_knee), swing_time_s=float(swing_time),
                       phase_times_s=dict(getattr(ctl, "phase_times_s", {})),
                       obstacle_source=str(getattr(ctl, "obstacle_source", "")), z_m=float(getattr(ctl, "z_m", 0.0)),
                       x_c=float(getattr(ctl, "x_c", 0.0)), perception_ms=perception_ms,
                       knee_at_contact_rad=float(knee_at_contact))


def _foot(user, knee, ankle, geometry):
    pts = foot_points(user.hip_angle_rad, knee.angle_rad, ankle, user.hip_x_m, user.hip_z_m, geometry)
    return pts["toe"], pts["heel"], pts


# ----------------------------------------------------------------------------- presets and the CLI
#: Trial counts per preset: (task, height_m, n_trials, distance range m).
PRESETS = {
    "paper": (("over", 0.04, 51, (0.15, 0.70)), ("over", 0.08, 51, (0.15, 0.70)), ("over", 0.16, 51, (0.15, 0.70)),
              ("on", 0.16, 30, (0.15, 0.70)), ("level", 0.0, 100, (0.0, 0.0))),
    "far": (("over", 0.04, 20, (0.70, 1.50)), ("over", 0.08, 20, (0.70, 1.50)), ("over", 0.16, 20, (0.70, 1.50)),
            ("on", 0.16, 10, (0.70, 1.50))),
    # The hardest corner of the paper's range: 16 cm boxes 15 to 22 cm ahead (a stress test).
    "near": (("over", 0.16, 40, (0.15, 0.22)), ("on", 0.16, 20, (0.15, 0.22))),
    "quick": (("over", 0.08, 3, (0.15, 0.70)), ("on", 0.16, 2, (0.15, 0.70)), ("level", 0.0, 2, (0.0, 0.0))),
}


def make_trials(preset: str, seed: int) -> list:
    """The trials of a preset: obstacle distances drawn uniformly from the preset's range (seeded).

    Examples
    --------
    >>> ts = make_trials("quick", 1)
    >>> len(ts), ts[0].task, 0.15 <= ts[0].distance_m <= 0.70
    (7, 'over', True)
    """
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    rng = np.random.default_rng(seed)
    out = []
    for task, h, n, (lo, hi) in PRESETS[preset]:
        for _ in range(n):
            d = float(rng.uniform(lo, hi)) if task != "level" else 0.0
            out.append(TrialSpec(task, h, d, seed, len(out)))
    return out


def _run_one(args):
    spec, ctl, perception, est, mode, config = args
    return run_trial(spec, ctl, perception, config=config, estimate=est, pipeline_mode=mode)


def run_preset(preset: str, seed: int = 0, perception: str = "gt", controllers=CONTROLLERS, jobs: int = 1,
               progress: bool = False, pipeline_mode: str = "refined",
               config: ControllerConfig = ControllerConfig()) -> dict:
    """Run every trial of a preset with every controller; returns the JSON-ready summary.

    Every controller sees the same trials (same obstacle, same user draw, same seed) and the same
    late-stance estimate: in camera mode each trial's frame is rendered and run through the real
    pipeline once, and that estimate goes to every controller.
    """
    for c in controllers:
        if c not in CONTROLLERS:
            raise ValueError(f"controllers: expected names from {CONTROLLERS}, got {c!r}")
    trials = make_trials(preset, seed)
    t0 = time.perf_counter()
    estimates, perception_ms = {}, {}
    for t in trials:
        tp = time.perf_counter()
        estimates[t.index] = trial_estimate(t, perception, pipeline_mode=pipeline_mode)
        perception_ms[t.index] = (time.perf_counter() - tp) * 1e3
    work = [(t, c, perception, estimates[t.index], pipeline_mode, config) for c in controllers for t in trials]
    if jobs > 1:
        from joblib import Parallel, delayed
        results = Parallel(n_jobs=jobs)(delayed(_run_one)(w) for w in work)
    else:
        it = work
        if progress:
            import sys
            from tqdm import tqdm
            it = tqdm(work, desc=f"simulate {preset}", unit="trial", disable=not sys.stderr.isatty())
        results = [_run_one(w) for w in it]
    results = [replace(r, perception_ms=perception_ms[r.spec.index]) for r in results]
    out = summarize(results, preset, seed, perception, time.perf_counter() - t0)
    out["pipeline_mode"] = pipeline_mode if perception == "camera" else None
    if perception != "none":
        srcs = [estimates[t.index] for t in trials]
        out["perception"] = perception
        out["estimates_invalid"] = sum(1 for e in srcs if e is not None and not e.valid)
        out["perception_ms_median"] = float(np.median(list(perception_ms.values())))
    return out


def summarize(results, preset: str, seed: int, perception: str, wall_s: float = 0.0) -> dict:
    groups = {}
    for r in results:
        groups.setdefault((r.controller, r.spec.task, r.spec.height_m), []).append(r)
    rows = []
    for (ctl, task, h), rs in sorted(groups.items(), key=lambda kv: (CONTROLLERS.index(kv[0][0]) if kv[0][0] in CONTROLLERS else 9,
                                                                     ("over", "on", "level").index(kv[0][1]), kv[0][2])):
        ok = [r for r in rs if r.success]
        landed = [r for r in rs if r.swing_time_s > 0]
        # The obstacle registered at toe-off (z_m above the level-ground fallback of 1 cm).
        seen = [r for r in rs if r.z_m > DELTA_M + 0.005]
        rows.append({
            "controller": ctl, "task": task, "height_m": h, "trials": len(rs), "successes": len(ok),
            "seen": len(seen), "successes_when_seen": sum(r.success for r in seen),
            "success_rate": len(ok) / len(rs),
            "min_clearance_m": float(min(r.min_clearance_m for r in rs)),
            "mean_min_clearance_m": float(np.mean([r.min_clearance_m for r in rs])),
            "peak_knee_deg_mean": float(np.mean([math.degrees(r.peak_knee_rad) for r in rs])),
            "peak_knee_deg_max": float(max(math.degrees(r.peak_knee_rad) for r in rs)),
            "swing_time_s_mean": float(np.mean([r.swing_time_s for r in landed])) if landed else 0.0,
            "knee_at_contact_deg_mean": float(np.mean([math.degrees(r.knee_at_contact_rad) for r in landed])) if landed else 0.0,
            # Mean onset of each phase after toe-off, over the trials that reached it (seconds).
            "phase_onset_s_mean": {str(ph): float(np.mean(v)) for ph in (2, 3, 4, "saturated")
                                   if (v := [r.phase_times_s[ph] for r in rs if ph in r.phase_times_s])},
        })
    per_ctl = {}
    for ctl in sorted({r.controller for r in results}):
        rs = [r for r in results if r.controller == ctl]
        per_task = {}
        for task in ("over", "on", "level"):
            tr = [r for r in rs if r.spec.task == task]
            if tr:
                per_task[task] = sum(r.success for r in tr) / len(tr)
        per_ctl[ctl] = {"success_rate": sum(r.success for r in rs) / len(rs), "n_trials": len(rs),
                        "success_rate_per_task": per_task}
    main = per_ctl.get("cooperative") or next(iter(per_ctl.values()))
    failures = [{"controller": r.controller, "task": r.spec.task, "height_m": r.spec.height_m,
                 "distance_m": r.spec.distance_m, "index": r.spec.index, "cause": r.cause,
                 "obstacle_source": r.obstacle_source} for r in results if not r.success]
    return {
        "synthetic": True, "preset": preset, "seed": seed, "perception": perception,
        "success_rate": main["success_rate"], "success_rate_per_task": main["success_rate_per_task"],
        "n_trials": main["n_trials"], "controllers": per_ctl, "table": rows, "failures": failures,
        "trials": [r.to_dict() for r in results], "wall_s": wall_s,
    }


#: The paper's figures (Xing et al.): 100 % success with the obstacle in view; peak knee ~80 deg with
#: obstacles, ~60 deg level; mean swing 0.81 s step-over, 0.64 s step-on, 0.61 s level.
PAPER_FIGURES = {"over": (80.0, 0.81), "on": (80.0, 0.64), "level": (60.0, 0.61)}


def format_table(summary: dict) -> str:
    lines = [f"stepsight simulate: preset {summary['preset']}, perception {summary['perception']}, seed {summary['seed']} "
             f"(synthetic: simulated user, scene and camera)",
             f"{'controller':<12}{'task':<7}{'h cm':>5}{'trials':>7}{'ok':>5}{'rate':>7}{'seen':>5}{'ok|seen':>8}{'min clr cm':>11}"
             f"{'peak knee deg':>14}{'swing s':>8}{'knee@TD':>8}   paper (knee deg, swing s)"]
    for r in summary["table"]:
        ref = PAPER_FIGURES.get(r["task"])
        lines.append(f"{r['controller']:<12}{r['task']:<7}{r['height_m'] * 100:>5.0f}{r['trials']:>7}{r['successes']:>5}"
                     f"{r['success_rate'] * 100:>6.1f}%{r['seen']:>5}{r['successes_when_seen']:>8}"
                     f"{r['min_clearance_m'] * 100:>11.1f}{r['peak_knee_deg_mean']:>14.1f}"
                     f"{r['swing_time_s_mean']:>8.2f}{r['knee_at_contact_deg_mean']:>8.1f}   "
                     + (f"~{ref[0]:.0f}, {ref[1]:.2f}" if ref and r["controller"] == "cooperative" else ""))
    for ctl, v in summary["controllers"].items():
        per = ", ".join(f"{k} {x * 100:.1f}%" for k, x in v["success_rate_per_task"].items())
        lines.append(f"{ctl}: {v['success_rate'] * 100:.1f}% of {v['n_trials']} trials ({per})")
    causes = {}
    for f in summary["failures"]:
        causes.setdefault(f["controller"], {}).setdefault(f["cause"], 0)
        causes[f["controller"]][f["cause"]] += 1
    for ctl, cs in causes.items():
        lines.append(f"failures {ctl}: " + ", ".join(f"{k} {v}" for k, v in sorted(cs.items(), key=lambda kv: -kv[1])))
    return "\n".join(lines)


def register_cli(subparsers) -> None:
    """Add ``stepsight simulate`` (entry point ``control.trials:register_cli``)."""
    p = subparsers.add_parser("simulate", help="closed-loop swing trials with a simulated user (synthetic)",
                              description="Run the paper's experiment in simulation: step-overs, step-ons and level "
                                          "steps with the cooperative controller and the baselines.")
    p.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    p.add_argument("--perception", default="gt", choices=("gt", "camera", "none"),
                   help="gt: exact geometry within the camera's view; camera: render each late-stance D435 frame and "
                        "run the real pipeline; none: no estimate (the controller's fallback)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated subset of " + ",".join(CONTROLLERS))
    p.add_argument("--pipeline-mode", default="refined", choices=("paper", "refined"),
                   help="camera mode: the pipeline's rule (paper: literal; refined: 2 cm minimum height, raw-point x_c)")
    p.add_argument("--no-level-lift-floor", action="store_true",
                   help="the paper's phase one as written: no floor at the level-walking lift-off")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--json", default=None, help="write the summary (with every trial) to this file")
    p.set_defaults(func=_cli_run)


def _cli_run(args) -> int:
    ctls = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    if args.jobs < 1:
        raise ValueError(f"--jobs: expected >= 1, got {args.jobs}")
    summary = run_preset(args.preset, args.seed, args.perception, ctls, jobs=args.jobs, progress=args.jobs == 1,
                         pipeline_mode=args.pipeline_mode,
                         config=ControllerConfig(level_lift_floor=not args.no_level_lift_floor))
    summary["level_lift_floor"] = not args.no_level_lift_floor
    print(format_table(summary))
    if args.json:
        from perception.jsonio import write_json

        write_json(args.json, summary)
    return 0
