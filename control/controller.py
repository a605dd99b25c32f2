"""Environment-aware, human-cooperative swing controller (Xing, Ma, Zhang, Geyer) and its state machine.

Interfaces follow opensourceleg's vocabulary: sensors in (:class:`SensorReading`), actuator
command out (:class:`ActuatorCommand`), one :meth:`SwingController.step` per control tick
(1 kHz default). An OSL user reads the thigh IMU (hip angle, velocity), the knee and ankle
encoders and the load cell, fills a :class:`SensorReading`, and sends ``knee_position_rad`` to the
knee's position loop (``knee_velocity_rad_s`` as feed-forward) and ``ankle_position_rad`` to the
ankle. No hardware is needed to run anything here.

Swing control (section "Methods" of the paper; ``docs/control.md`` gives our readings):

1. Phase one: ``thetadot_k = k_1 thetadot_h``, ``k_1 = dtheta_k / dtheta_h``: ``dtheta_h`` from P^t to
   the M_x edge at the current knee angle (``theta_h'``), ``dtheta_k`` from P^t up to ``b(theta_h')``;
   ``k_1 >= k_min`` where k_min is the slope from P^t to the peak of M_z (its height over the hip
   distance to it, that distance floored at ``min_hip_distance_rad``), the peak taken within the
   knee's range (where b first rises through the knee limit, if it does). When the M_x edge
   cannot be established (obstacle beyond reach at this knee angle) k_min alone applies; when the
   toe is already at x_obs while still below z_m, ``k1_max`` applies (flex as fast as allowed).
   ``level_lift_floor``: never more lazily than the level-walking lift-off. Until the ankle is
   back to perpendicular, z_m is raised by how far the real toe hangs below the model's.
2. Phase two (toe reached z_m): ``k_2 = b'(theta_h)``; once ``k_2 < 0`` the hip height used for M_z
   is frozen for the rest of the swing so that M_z cannot inflate as the hip lowers.
3. Phase three (heel ahead of the hip): tangent rule with the running maximum of the hip velocity
   (floored at ``hip_velocity_floor_rad_s``), ``|k| <= k_max``; on saturation (or a non-negative
   slope: phase three only extends)
   ``thetadot_k = -C^t k_max thetadot_h`` with ``C^t = (theta_k - theta_h + theta_0) /
   (theta_k* - theta_h* + theta_0)``; once ``theta_k`` is within ``converge_tol_rad`` of
   ``theta_h - theta_0``, ``thetadot_k = thetadot_h`` (the shank keeps the forward lean theta_0).

Phase changes blend the command (``gamma_i = exp(-alpha_i n)``), the command velocity is saturated
at ``knee_velocity_max_rad_s``, integrated to a position command and clamped to the knee's
0 to 85 deg range. The ankle follows a minimum-jerk return from its toe-off angle to 0
(perpendicular) over ``ankle_return_s``.

Missing or bad inputs (what happens, by design):

- No obstacle estimate, an invalid one (``valid`` False), one received before the current stance
  began, or one older than ``obstacle_max_age_s`` at toe-off: the swing uses the paper's
  level-walking lift-off, ``z_m = z_t + delta`` and ``x_c = 20 cm`` from the toe at toe-off, and
  :attr:`SwingController.obstacle_source` says why (``"missing"``, ``"invalid:<reason>"``,
  ``"stale"``, ``"previous_stance"``, ``"out_of_range"``). ``"out_of_range"``: z_m or x_c outside
  the plausible range, or the estimate's toe at capture (``toe_xz_m``) not a finite (x, z) pair, so
  that the obstacle's position x_obs = toe_x + x_c cannot be formed. :func:`estimate_source` is that
  acceptance rule, shared with the planner baseline (:mod:`control.trials`). An estimate arriving
  during a swing is kept for the next one.
- An invalid (or out-of-range) estimate arriving later in the same stance as a valid one (the
  last frames before toe-off, where the tilting camera loses the obstacle): ignored, the valid one
  is kept (:meth:`SwingController.set_obstacle`).
- A non-finite sensor value: the tick is a fault; the command holds the last knee and ankle
  position command with zero velocity and ``fault`` True; the swing resumes on the next finite tick.
- A non-finite desired knee velocity or integrated position command (last line of defence; the
  checks above should make it impossible): the same fault path, so NaN never reaches the knee.
- A bounce of the load cell around T at toe-off: stance starts again only above
  ``T + grf_hysteresis_n``, so the swing (and its plan) goes on; toe-off is still the first force below T.
- The state machine never swallows an exception raised by a transition callback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.leg import LegGeometry
from perception.obstacle import DELTA_M, FALLBACK_X_C_M, ObstacleEstimate

from .kinematics import SwingModel
from .regions import EMPTY, FULL, OK, mx_edge, mz_boundary, mz_level_crossing, mz_peak

__all__ = ["ControllerConfig", "SensorReading", "ActuatorCommand", "StateMachine", "SwingController",
           "estimate_source", "STANCE", "SWING", "KNEE_MIN_RAD", "KNEE_MAX_RAD"]

KNEE_MIN_RAD = 0.0
KNEE_MAX_RAD = math.radians(85.0)
STANCE = "stance"
SWING = "swing"


@dataclass(frozen=True)
class ControllerConfig:
    """Swing controller parameters (SI). The paper hand-tunes theta_0 and k_max; ``docs/control.md``.

    Parameters
    ----------
    dt_s : float
        Control period (1 kHz in the paper).
    k_max : float
        Phase-three slope saturation |dtheta_k/dtheta_h|.
    k1_max : float
        Bound on phase one's slope (the velocity saturation bounds it too).
    theta_0_rad : float
        Shank forward lean held until contact in phase three.
    alpha_1, alpha_2 : float
        Blending decay per tick, ``gamma_i = exp(-alpha_i n)``.
    grf_threshold_n : float
        Stance/swing threshold T on the prosthesis ground reaction force: swing starts when the
        force falls below T (toe-off).
    grf_hysteresis_n : float
        Stance starts again only when the force rises above ``T + grf_hysteresis_n``, so a bounce of
        the load cell around T at toe-off (600, 40, 55, 40 N with T = 50 N) does not end the swing
        and re-plan it (which would label the estimate "previous_stance" and lift off for level
        ground). 20 N: the band width perception's capture trigger uses (``CaptureConfig``).
    knee_min_rad, knee_max_rad : float
        Knee range (hardware 0 to 85 deg).
    knee_velocity_max_rad_s : float
        Knee velocity command saturation.
    obstacle_max_age_s : float
        An estimate older than this at toe-off is stale (watchdog).
    ankle_return_s : float
        Minimum-jerk ankle return time from toe-off to perpendicular.
    hip_velocity_floor_rad_s : float
        Floor of phase three's running-max hip velocity (keeps the knee extending).
    min_hip_distance_rad : float
        Floor of the hip distance in k_min (and k_1) denominators.
    converge_tol_rad : float
        |theta_k - (theta_h - theta_0)| below which phase three mirrors the hip.
    delta_m, fallback_x_c_m : float
        The paper's height margin and level-walking x_c for fallbacks.
    level_lift_floor : bool
        Phase one lifts the toe at least as fast as the level-walking lift-off (z_t + delta within
        fallback_x_c_m of the toe) until the toe is that high (our addition; False: the paper's rule).
    """

    dt_s: float = 0.001
    k_max: float = 4.0
    k1_max: float = 8.0
    theta_0_rad: float = math.radians(12.0)
    alpha_1: float = 0.02
    alpha_2: float = 0.01
    grf_threshold_n: float = 50.0
    grf_hysteresis_n: float = 20.0
    knee_min_rad: float = KNEE_MIN_RAD
    knee_max_rad: float = KNEE_MAX_RAD
    knee_velocity_max_rad_s: float = 10.0
    obstacle_max_age_s: float = 1.0
    ankle_return_s: float = 0.25
    hip_velocity_floor_rad_s: float = 1.0
    min_hip_distance_rad: float = math.radians(3.0)
    converge_tol_rad: float = math.radians(1.0)
    delta_m: float = DELTA_M
    fallback_x_c_m: float = FALLBACK_X_C_M
    level_lift_floor: bool = True

    def __post_init__(self):
        for name, v in self.__dict__.items():
            if name == "level_lift_floor":
                if not isinstance(v, bool):
                    raise ValueError(f"ControllerConfig.level_lift_floor: expected a bool, got {v!r}")
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"ControllerConfig.{name}: expected a finite number, got {v!r}")
        positive = ("dt_s", "k_max", "k1_max", "knee_velocity_max_rad_s", "obstacle_max_age_s", "ankle_return_s",
                    "min_hip_distance_rad", "converge_tol_rad")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"ControllerConfig.{name}: expected > 0, got {getattr(self, name)!r}")
        if not 1e-5 <= self.dt_s <= 0.05:
            raise ValueError(f"ControllerConfig.dt_s: expected 1e-5 to 0.05 s, got {self.dt_s!r}")
        if self.alpha_1 < 0 or self.alpha_2 < 0:
            raise ValueError(f"ControllerConfig.alpha_1/alpha_2: expected >= 0, got {self.alpha_1}, {self.alpha_2}")
        if not 0.0 <= self.knee_min_rad < self.knee_max_rad <= KNEE_MAX_RAD + 1e-12:
            raise ValueError(f"ControllerConfig: expected 0 <= knee_min_rad < knee_max_rad <= 85 deg, got "
                             f"{self.knee_min_rad}, {self.knee_max_rad}")
        if self.grf_threshold_n <= 0:
            raise ValueError(f"ControllerConfig.grf_threshold_n: expected > 0 N, got {self.grf_threshold_n}")
        if not 0.0 <= self.grf_hysteresis_n < 2.0 * self.grf_threshold_n:
            raise ValueError(f"ControllerConfig.grf_hysteresis_n: expected 0 <= h < 2 * grf_threshold_n "
                             f"({2.0 * self.grf_threshold_n} N), got {self.grf_hysteresis_n}")
        if not -0.5 < self.theta_0_rad < 0.8:
            raise ValueError(f"ControllerConfig.theta_0_rad: expected -0.5 to 0.8 rad, got {self.theta_0_rad}")


@dataclass(frozen=True)
class SensorReading:
    """One tick of sensor data (opensourceleg-style inputs), SI units, world frame O.

    Parameters
    ----------
    time_s : float
        Controller clock.
    hip_angle_rad, hip_velocity_rad_s : float
        Thigh angle from vertical (flexion +) and its rate (thigh IMU).
    hip_x_m, hip_z_m : float
        Hip position in O (state estimate; x forward of the toe's frame, z above the ground).
    knee_angle_rad, knee_velocity_rad_s : float
        Measured knee flexion and rate (encoder).
    ankle_angle_rad : float
        Measured ankle dorsiflexion (0 = perpendicular to the shank).
    grf_n : float
        Prosthesis ground reaction force (load cell), newtons.
    """

    time_s: float
    hip_angle_rad: float
    hip_velocity_rad_s: float
    hip_x_m: float
    hip_z_m: float
    knee_angle_rad: float
    knee_velocity_rad_s: float
    ankle_angle_rad: float
    grf_n: float


@dataclass(slots=True)
class ActuatorCommand:
    """Controller output for one tick (opensourceleg-style actuator command).

    Attributes
    ----------
    time_s : float
    knee_position_rad : float
        Knee position command (integrated velocity command, clamped to the knee range).
    knee_velocity_rad_s : float
        Saturated knee velocity command (feed-forward for the position loop).
    ankle_position_rad : float
        Ankle position command (minimum-jerk return to perpendicular during swing).
    mode : str
        "stance" (the stance controller owns the joints; the command holds the measured knee) or "swing".
    phase : int
        0 in stance, 1 to 3 in swing, 4 once phase three mirrors the hip.
    fault : bool
        The tick's sensor data (or the command computed from them) were not finite; the command
        holds the previous one.
    """

    time_s: float
    knee_position_rad: float
    knee_velocity_rad_s: float
    ankle_position_rad: float
    mode: str
    phase: int
    fault: bool = False


class StateMachine:
    """Stance/swing on the prosthesis ground reaction force, with hysteresis.

    Swing starts when the force falls below the threshold T (``threshold_n``); stance starts again
    only when it rises above ``T + hysteresis_n`` (a bounce around T at toe-off stays swing).
    ``update(grf_n, time_s)`` returns the new state; transitions call ``on_swing`` / ``on_stance``
    (``callback(time_s)``) and never catch their exceptions: a failing transition propagates and
    the state stays what it was.

    Examples
    --------
    >>> sm = StateMachine(50.0, hysteresis_n=20.0)
    >>> [sm.update(f, 0.001 * i) for i, f in enumerate((600.0, 40.0, 55.0, 40.0, 80.0))]
    ['stance', 'swing', 'swing', 'swing', 'stance']
    """

    def __init__(self, threshold_n: float, on_swing=None, on_stance=None, initial: str = STANCE,
                 hysteresis_n: float = ControllerConfig.grf_hysteresis_n):
        if not (isinstance(threshold_n, (int, float)) and math.isfinite(threshold_n) and threshold_n > 0):
            raise ValueError(f"threshold_n: expected a finite force > 0 N, got {threshold_n!r}")
        if not (isinstance(hysteresis_n, (int, float)) and math.isfinite(hysteresis_n) and hysteresis_n >= 0):
            raise ValueError(f"hysteresis_n: expected a finite force >= 0 N, got {hysteresis_n!r}")
        if initial not in (STANCE, SWING):
            raise ValueError(f"initial: expected 'stance' or 'swing', got {initial!r}")
        self.threshold_n = float(threshold_n)
        self.hysteresis_n = float(hysteresis_n)
        self.state = initial
        self.on_swing = on_swing
        self.on_stance = on_stance
        self.last_transition_s = 0.0

    def update(self, grf_n: float, time_s: float) -> str:
        if self.state == STANCE:
            if grf_n < self.threshold_n:
                if self.on_swing is not None:
                    self.on_swing(time_s)
                self.state = SWING
                self.last_transition_s = time_s
        elif grf_n > self.threshold_n + self.hysteresis_n:
            if self.on_stance is not None:
                self.on_stance(time_s)
            self.state = STANCE
            self.last_transition_s = time_s
        return self.state


#: Plausible obstacle estimates (metres): outside these z_m / x_c an estimate is "out_of_range".
Z_M_RANGE_M = (-0.5, 1.5)
X_C_RANGE_M = (-0.5, 4.0)


def _is_finite_xz(v) -> bool:
    """A finite (x, z) pair: a (2,) real array (or a 2-sequence of real numbers)."""
    if isinstance(v, np.ndarray):
        return v.shape == (2,) and v.dtype.kind in "fiu" and bool(np.isfinite(v).all())
    if isinstance(v, (tuple, list)) and len(v) == 2:
        return all(isinstance(e, (int, float, np.integer, np.floating)) and not isinstance(e, bool)
                   and math.isfinite(e) for e in v)
    return False


def estimate_source(estimate: ObstacleEstimate | None, received_at_s: float, stance_start_s: float,
                    time_s: float, max_age_s: float) -> str:
    """May this estimate plan the swing starting at ``time_s``? ``"estimate"`` if so, else the fallback's reason.

    The one acceptance rule of the swing controller and the planner baseline (controller clock, s).

    Parameters
    ----------
    estimate : ObstacleEstimate or None
    received_at_s : float
        When the estimate arrived.
    stance_start_s : float
        When the current stance began (an estimate received before it was for the previous step).
    time_s : float
        Toe-off (the swing's planning time).
    max_age_s : float
        Watchdog: an estimate older than this at ``time_s`` is stale.

    Returns
    -------
    str
        ``"estimate"``, ``"missing"``, ``"invalid:<reason>"``, ``"previous_stance"``, ``"stale"`` or
        ``"out_of_range"`` (z_m outside -0.5..1.5 m, x_c outside -0.5..4 m, or ``toe_xz_m`` not a
        finite (2,) pair).

    Examples
    --------
    >>> e = ObstacleEstimate(0.09, 0.4, 0.08, 0.4, False, True, "ok", toe_xz_m=np.zeros(2))
    >>> estimate_source(e, 0.05, 0.0, 0.1, 1.0), estimate_source(e, 0.05, 0.0, 2.0, 1.0)
    ('estimate', 'stale')
    >>> e.toe_xz_m[0] = float("nan")
    >>> estimate_source(e, 0.05, 0.0, 0.1, 1.0)
    'out_of_range'
    """
    if estimate is None:
        return "missing"
    if not estimate.valid:
        return f"invalid:{estimate.reason}"
    if received_at_s < stance_start_s:
        return "previous_stance"
    if time_s - received_at_s > max_age_s:
        return "stale"
    if not _in_range(estimate):
        return "out_of_range"
    return "estimate"


def _in_range(estimate: ObstacleEstimate) -> bool:
    return (Z_M_RANGE_M[0] <= estimate.z_m <= Z_M_RANGE_M[1] and X_C_RANGE_M[0] <= estimate.x_c <= X_C_RANGE_M[1]
            and _is_finite_xz(estimate.toe_xz_m))


def _usable(estimate: ObstacleEstimate | None) -> bool:
    """Valid and in range with a finite toe: what toe-off accepts, timing aside."""
    return estimate is not None and estimate.valid and _in_range(estimate)


def _min_jerk(s: float) -> float:
    if s >= 1.0:
        return 1.0
    if s <= 0.0:
        return 0.0
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


class SwingController:
    """The three-phase swing controller with its stance/swing state machine (stateful, one step per tick).

    Parameters
    ----------
    config : ControllerConfig
    geometry : LegGeometry
        The two-link model's lengths (defaults: Winter's anthropometry, 1.75 m user).

    Examples
    --------
    >>> c = SwingController()
    >>> s = SensorReading(0.0, -0.13, 2.0, 0.42, 0.88, 0.83, 3.0, -0.35, 600.0)
    >>> c.step(s).mode
    'stance'
    >>> c.set_obstacle(None, 0.0)
    >>> cmd = c.step(SensorReading(0.001, -0.128, 2.0, 0.4207, 0.88, 0.833, 3.0, -0.35, 0.0))
    >>> cmd.mode, cmd.phase, c.obstacle_source
    ('swing', 1, 'missing')
    >>> 0.0 <= cmd.knee_position_rad <= math.radians(85)
    True
    """

    def __init__(self, config: ControllerConfig = ControllerConfig(), geometry: LegGeometry = LegGeometry()):
        if not isinstance(config, ControllerConfig):
            raise ValueError(f"config: expected a ControllerConfig, got {type(config).__name__}")
        self.config = config
        self.model = SwingModel.from_geometry(geometry)
        self.geometry = geometry
        self._h_a = geometry.ankle_height_m
        self._l_t = geometry.toe_length_m
        self.state_machine = StateMachine(config.grf_threshold_n, on_swing=self._on_swing, on_stance=self._on_stance,
                                          hysteresis_n=config.grf_hysteresis_n)
        self._estimate = None
        self._estimate_received_s = -math.inf
        self._stance_start_s = -math.inf
        # Per-swing plan (set at toe-off).
        self.z_m = 0.0
        self.x_obs = 0.0
        self.x_c = 0.0
        self._z_level = 0.0
        self._x_level = 0.0
        self.toe_capture = (0.0, 0.0)
        self.obstacle_source = "none"
        self.phase = 0
        self.phase_times_s = {}
        self._knee_cmd = 0.0
        self._ankle_cmd = 0.0
        self._ankle0 = 0.0
        self._swing_t0 = 0.0
        self._g1 = 0.0
        self._g2 = 0.0
        self._acc_ini = 0.0
        self._acc = 0.0
        self._last_kv = 0.0
        self._last_t = None
        self._mz_frozen = False
        self._z_h_mz = 0.0
        self._hipvel_max = 0.0
        self._saturated = False
        self._sat_den = 1.0
        self._pending = None  # the sensor reading that triggered the current transition
        c = config
        self._decay1 = math.exp(-c.alpha_1)
        self._decay2 = math.exp(-c.alpha_2)
        self.fault_count = 0
        self.ignored_estimates = 0

    # ------------------------------------------------------------------ perception input
    @property
    def mz_hip_z_m(self) -> float | None:
        """Hip height M_z^t is computed for while frozen (phase two once b' < 0), else None (the current hip)."""
        return self._z_h_mz if self._mz_frozen else None

    def set_obstacle(self, estimate: ObstacleEstimate | None, received_at_s: float) -> None:
        """Give the controller the latest obstacle estimate, stamped with the controller-clock time it arrived.

        The estimate is used at the next toe-off if it is valid, arrived during the current stance
        and is at most ``obstacle_max_age_s`` old then; otherwise that swing uses the level-walking
        fallback (module docstring). ``None`` clears it (the link's watchdog does).

        Within one stance an unusable estimate (``valid`` False, or out of range: see
        :func:`estimate_source`) does not replace a usable one received in the same stance: the last
        frames before toe-off lose the obstacle as the camera tilts, and must not erase a good
        estimate. A newer usable one replaces it; during a swing every estimate replaces the held one
        (that one was for the step just taken). Ignored estimates are counted in ``ignored_estimates``.
        """
        if estimate is not None and not isinstance(estimate, ObstacleEstimate):
            raise ValueError(f"estimate: expected an ObstacleEstimate or None, got {type(estimate).__name__}")
        if not (isinstance(received_at_s, (int, float)) and math.isfinite(received_at_s)):
            raise ValueError(f"received_at_s: expected a finite controller time in s, got {received_at_s!r}")
        if (estimate is not None and self.state_machine.state == STANCE and not _usable(estimate)
                and self._estimate_received_s >= self._stance_start_s and _usable(self._estimate)):
            self.ignored_estimates += 1
            return
        self._estimate = estimate
        self._estimate_received_s = float(received_at_s)

    def _plan_from_estimate(self, time_s: float, toe_x: float, toe_z: float) -> None:
        c = self.config
        est = self._estimate
        source = estimate_source(est, self._estimate_received_s, self._stance_start_s, time_s, c.obstacle_max_age_s)
        if source == "estimate":
            tx, tz = float(est.toe_xz_m[0]), float(est.toe_xz_m[1])
            self.z_m, self.x_c, self.toe_capture = float(est.z_m), float(est.x_c), (tx, tz)
        else:
            # The paper's level-walking lift-off from the toe where it leaves the ground.
            self.z_m, self.x_c, self.toe_capture = toe_z + c.delta_m, c.fallback_x_c_m, (toe_x, toe_z)
        self.x_obs = self.toe_capture[0] + self.x_c
        # The level-walking lift-off from the toe at toe-off (the floor of phase one's slope).
        self._z_level = toe_z + c.delta_m
        self._x_level = toe_x + c.fallback_x_c_m
        self.obstacle_source = source

    # ------------------------------------------------------------------ transitions
    def _on_swing(self, time_s: float) -> None:
        s = self._pending
        g = self.geometry
        # Toe at toe-off with the measured ankle angle (the foot is not yet perpendicular).
        phi = s.hip_angle_rad - s.knee_angle_rad
        psi = phi + s.ankle_angle_rad
        kx = s.hip_x_m + g.thigh_length_m * math.sin(s.hip_angle_rad)
        kz = s.hip_z_m - g.thigh_length_m * math.cos(s.hip_angle_rad)
        ax, az = kx + g.shank_length_m * math.sin(phi), kz - g.shank_length_m * math.cos(phi)
        sx, sz = ax + g.ankle_height_m * math.sin(psi), az - g.ankle_height_m * math.cos(psi)
        self._plan_from_estimate(time_s, sx + g.toe_length_m * math.cos(psi), sz + g.toe_length_m * math.sin(psi))
        self._swing_t0 = time_s
        self._ankle0 = s.ankle_angle_rad
        self._knee_cmd = min(max(s.knee_angle_rad, self.config.knee_min_rad), self.config.knee_max_rad)
        self._mz_frozen = False
        self._saturated = False
        self.phase_times_s = {}
        self._enter_phase(1, time_s)

    def _on_stance(self, time_s: float) -> None:
        self._stance_start_s = time_s
        self.phase_times_s["contact"] = time_s - self._swing_t0
        self.phase = 0

    def _enter_phase(self, phase: int, time_s: float) -> None:
        self.phase = phase
        self.phase_times_s[phase] = time_s - self._swing_t0
        self._g1 = 1.0
        self._g2 = 1.0
        self._acc_ini = self._acc
        if phase == 3:
            self._hipvel_max = -math.inf

    # ------------------------------------------------------------------ the tick
    def step(self, s: SensorReading) -> ActuatorCommand:
        """One control tick: sensors in, actuator command out (never NaN, always within limits)."""
        t = s.time_s
        vals = (t, s.hip_angle_rad, s.hip_velocity_rad_s, s.hip_x_m, s.hip_z_m, s.knee_angle_rad,
                s.knee_velocity_rad_s, s.ankle_angle_rad, s.grf_n)
        for v in vals:
            if not math.isfinite(v):
                return self._fault(t)
        # Knee acceleration estimate for the blending (finite difference of the measured velocity).
        if self._last_t is not None and t > self._last_t:
            self._acc = (s.knee_velocity_rad_s - self._last_kv) / (t - self._last_t)
        self._last_t = t
        self._last_kv = s.knee_velocity_rad_s
        self._pending = s
        state = self.state_machine.update(s.grf_n, t)
        c = self.config
        if state == STANCE:
            # Stance control (virtual neuromuscular in the paper) is outside this controller: the
            # command holds the measured knee and ankle with zero velocity.
            kp = min(max(s.knee_angle_rad, c.knee_min_rad), c.knee_max_rad)
            self._knee_cmd = kp
            self._ankle_cmd = s.ankle_angle_rad
            return ActuatorCommand(t, kp, 0.0, s.ankle_angle_rad, STANCE, 0, False)
        desired = self._desired_velocity(s, t)
        # Blend at phase changes: start from the measured velocity (plus the initial acceleration).
        g1 = self._g1
        if g1 > 1e-6:
            desired = (1.0 - g1) * desired + g1 * (s.knee_velocity_rad_s + self._g2 * self._acc_ini * c.dt_s)
            self._g1 = g1 * self._decay1
            self._g2 *= self._decay2
        if not math.isfinite(desired):
            # Last line of defence: the saturation and clamp comparisons below would let NaN through.
            return self._fault(t)
        vmax = c.knee_velocity_max_rad_s
        if desired > vmax:
            desired = vmax
        elif desired < -vmax:
            desired = -vmax
        k = self._knee_cmd + desired * c.dt_s
        if k >= c.knee_max_rad:
            k = c.knee_max_rad
            desired = 0.0 if desired > 0 else desired
        elif k <= c.knee_min_rad:
            k = c.knee_min_rad
            desired = 0.0 if desired < 0 else desired
        if not math.isfinite(k):
            return self._fault(t)
        self._knee_cmd = k
        a = self._ankle0 * (1.0 - _min_jerk((t - self._swing_t0) / c.ankle_return_s))
        self._ankle_cmd = a
        return ActuatorCommand(t, k, desired, a, SWING, self.phase, False)

    def _fault(self, t: float) -> ActuatorCommand:
        # Hold the last position command; never propagate a non-finite value.
        self.fault_count += 1
        tt = t if math.isfinite(t) else (self._last_t or 0.0)
        return ActuatorCommand(tt, self._knee_cmd, 0.0, self._ankle_cmd, self.state_machine.state, self.phase, True)

    def _desired_velocity(self, s: SensorReading, t: float) -> float:
        c = self.config
        m = self.model
        th = s.hip_angle_rad
        tk = s.knee_angle_rad
        thd = s.hip_velocity_rad_s
        xh, zh = s.hip_x_m, s.hip_z_m
        phase = self.phase
        z_m = self.z_m
        if phase <= 2:
            # Until the ankle is back to perpendicular the real toe hangs lower than the model's:
            # raise the obstacle height by that drop (0 once the foot is perpendicular).
            phi = th - tk
            psi = phi + s.ankle_angle_rad
            drop = self._h_a * (math.cos(psi) - math.cos(phi)) + self._l_t * (math.sin(phi) - math.sin(psi))
            if drop > 0.0:
                z_m += drop
            # Heel ahead of the hip: prepare for landing (also if it happens before phase two).
            hx = xh + m.thigh_m * math.sin(th) + m.r_heel_m * math.sin(th - tk + m.beta_heel_rad)
            if hx > xh:
                self._enter_phase(3, t)
                phase = 3
        if phase == 1:
            status, b, _ = mz_boundary(th, zh, z_m, m)
            if status == EMPTY or (status == OK and tk >= b):
                self._enter_phase(2, t)
                phase = 2
            else:
                return self._phase_one_slope(th, tk, xh, zh, z_m, m, c) * thd
        if phase == 2:
            zmz = self._z_h_mz if self._mz_frozen else zh
            status, b, k2 = mz_boundary(th, zmz, z_m, m)
            if status == FULL:
                k2 = 0.0
            if k2 < 0.0 and not self._mz_frozen:
                self._mz_frozen = True
                self._z_h_mz = zh
            if k2 < -c.k1_max:
                k2 = -c.k1_max
            elif k2 > c.k1_max:
                k2 = c.k1_max
            return k2 * thd
        # Phase three (3) and mirroring (4).
        if thd > self._hipvel_max:
            self._hipvel_max = thd
        hv = self._hipvel_max if self._hipvel_max > c.hip_velocity_floor_rad_s else c.hip_velocity_floor_rad_s
        if phase == 4:
            return thd
        target_err = tk - th + c.theta_0_rad
        if self._saturated:
            if target_err <= c.converge_tol_rad:
                self._enter_phase(4, t)
                return thd
            return -(target_err / self._sat_den) * c.k_max * hv
        zmz = self._z_h_mz if self._mz_frozen else zh
        status, b, k = mz_boundary(th, zmz, self.z_m, m)
        if status == FULL:
            k = 0.0
        if k < 0.0 and not self._mz_frozen:
            self._mz_frozen = True
            self._z_h_mz = zh
        # Phase three only extends: a non-negative slope (the hip moved back before the frozen peak)
        # is treated like saturation, so the knee converges to the lean instead of flexing again.
        if k <= -c.k_max or k >= 0.0 or target_err <= c.converge_tol_rad:
            if target_err <= c.converge_tol_rad:
                self._enter_phase(4, t)
                return thd
            self._saturated = True
            self._sat_den = target_err
            self.phase_times_s["saturated"] = t - self._swing_t0
            return -c.k_max * hv
        if k > c.k_max:
            k = c.k_max
        return k * hv

    def _edge_slope(self, th, tk, xh, zh, z_m, x_obs, kmin, m, c) -> float:
        # k_1 = dtheta_k / dtheta_h from P^t to the M_z boundary at the M_x edge theta_h'.
        status, th_e = mx_edge(tk, xh, x_obs, m)
        if status == OK:
            dh = th_e - th
            if dh < c.min_hip_distance_rad:
                return c.k1_max  # the toe is at (or past) x_obs while still below z_m: lift as fast as allowed
            st, b, _ = mz_boundary(th_e, zh, z_m, m)
            if st == OK:
                return (b - tk) / dh
            return 0.0 if st == EMPTY else c.k1_max
        if status == FULL:
            return c.k1_max
        return kmin  # the M_x edge cannot be established (obstacle far away): k_min alone

    def _phase_one_slope(self, th, tk, xh, zh, z_m, m, c) -> float:
        # k_min: slope from P^t to the peak of M_z (its height over the hip distance to it). The
        # peak is taken within the knee's range: where b rises past the knee limit first, that
        # crossing is the highest reachable point of M_z's boundary (docs/control.md).
        ok, th_p, b_p = mz_peak(zh, z_m, m)
        if not ok or b_p > c.knee_max_rad:
            okc, th_c = mz_level_crossing(c.knee_max_rad, zh, z_m, m)
            if okc and (not ok or th_c < th_p):
                ok, th_p, b_p = True, th_c, c.knee_max_rad
        if ok:
            dh = th_p - th
            if dh < c.min_hip_distance_rad:
                dh = c.min_hip_distance_rad
            kmin = (b_p - tk) / dh
        else:
            kmin = 0.0
        k1 = self._edge_slope(th, tk, xh, zh, z_m, self.x_obs, kmin, m, c)
        if c.level_lift_floor and self._x_level < self.x_obs:
            # Never lift more lazily than the paper's level-walking lift-off (z_t + delta within 20 cm
            # of the toe) while the toe is still below that height: a far obstacle estimate, or a
            # noise step on level ground, must not make the toe scuff the ground.
            z_lvl = self._z_level + (z_m - self.z_m)
            st, b, _ = mz_boundary(th, zh, z_lvl, m)
            if st == OK and tk < b:
                k_lvl = self._edge_slope(th, tk, xh, zh, z_lvl, self._x_level, 0.0, m, c)
                if k_lvl > k1:
                    k1 = k_lvl
        if k1 < kmin:
            k1 = kmin
        if k1 > c.k1_max:
            k1 = c.k1_max
        return k1
