"""Capture at late stance: which frame the coming swing uses.

The paper captures the cloud during late stance, when the camera on the thigh-side adapter points
down at the ground ahead, and swing starts when the prosthesis ground reaction force falls below a
threshold T. The frame for the coming swing is therefore *the last frame of late stance whose
estimate is ready at swing onset*: captured at least ``latency_s`` (processing plus link) before the
onset. A frame captured later would arrive after the controller has begun the swing; an earlier one
sees the ground from further back than necessary.

Definitions used here (leg states as :class:`perception.leg.LegState`):

* stance: the ground reaction force above T with hysteresis (on above ``T + h/2``, off below
  ``T - h/2``), or the state's ``stance`` flag when ``use_stance_flag`` is set;
* late stance: in stance for at least ``min_stance_s`` and the thigh extended to
  ``theta_h <= late_stance_thigh_rad`` (hip angle, flexion positive, so extension is negative);
* swing onset: the first state out of stance after a stance phase.

Online, :class:`LateStanceTrigger` says per leg state whether the frame at that time should be
captured (``update(state) -> bool``: in late stance), keeps the candidates offered to it, and at
swing onset picks the last one the latency budget allows (``pick``). Offline,
:func:`select_capture_frames` does the same over a recorded stream of states and frame timestamps.

What happens when an input is missing: no leg state for a frame means "not late stance" (the frame
is not used); a swing without any admissible frame yields a pick with ``frame_index`` None and a
reason, and the controller keeps its level-walking behaviour (the pipeline's fallback).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CaptureConfig:
    """Parameters of the late-stance trigger.

    grf_threshold_n : float
        T: stance while the ground reaction force is above it (newtons).
    grf_hysteresis_n : float
        Width of the hysteresis band around T (newtons; 0 = none).
    use_stance_flag : bool
        Use ``LegState.stance`` instead of the force.
    late_stance_thigh_rad : float
        Late stance once the hip angle is at most this (extension negative; -0.05 rad = 3 deg behind vertical).
    min_stance_s : float
        Late stance starts no earlier than this after stance onset (rejects a brief force spike).
    latency_s : float
        Capture-to-controller budget: the frame must be at least this old at swing onset.
    max_age_s : float
        A frame older than this at swing onset is not used (the ground it saw is far behind).

    Examples
    --------
    >>> CaptureConfig().grf_threshold_n
    50.0
    """

    grf_threshold_n: float = 50.0
    grf_hysteresis_n: float = 20.0
    use_stance_flag: bool = False
    late_stance_thigh_rad: float = -0.05
    min_stance_s: float = 0.15
    latency_s: float = 0.010
    max_age_s: float = 0.30

    def __post_init__(self):
        for name in ("grf_threshold_n", "grf_hysteresis_n", "late_stance_thigh_rad", "min_stance_s", "latency_s", "max_age_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"CaptureConfig.{name}: expected a finite number, got {v!r}")
        if self.grf_hysteresis_n < 0 or self.grf_hysteresis_n >= 2 * self.grf_threshold_n:
            raise ValueError(f"CaptureConfig.grf_hysteresis_n: expected 0 <= h < 2 T, got {self.grf_hysteresis_n}")
        if self.latency_s < 0 or self.min_stance_s < 0 or self.max_age_s <= self.latency_s:
            raise ValueError("CaptureConfig: expected latency_s >= 0, min_stance_s >= 0 and max_age_s > latency_s")


@dataclass(frozen=True)
class CapturePick:
    """The frame chosen for one swing.

    swing_onset_s : float, time of the swing onset (leg-state clock)
    frame_index : int or None, index of the chosen frame in the offered order (None: none admissible)
    frame_time_s : float, its timestamp (NaN never: 0.0 when there is none)
    reason : str, "ok" or why there is no frame ("no_late_stance_frame", "frames_too_late", "frames_too_old")
    """

    swing_onset_s: float
    frame_index: int | None
    frame_time_s: float
    reason: str

    @property
    def age_s(self) -> float:
        """How old the chosen frame is at swing onset (0 when there is none)."""
        return self.swing_onset_s - self.frame_time_s if self.frame_index is not None else 0.0


class LateStanceTrigger:
    """Online late-stance trigger over a stream of leg states (and frames).

    ``update(state)`` classifies the newest leg state and returns True while in late stance (capture
    the frame taken now). ``offer(frame_time_s, frame_index)`` records a captured frame as a
    candidate. When a state shows the swing onset, ``update`` closes the stance phase: the pick is
    available as ``last_pick`` (and returned by ``pick()``), and the candidates are cleared.

    Examples
    --------
    >>> from perception.leg import LegState
    >>> trig = LateStanceTrigger(CaptureConfig(min_stance_s=0.0))
    >>> trig.update(LegState(0.00, True, 0.1, 0.0, 0.1, 0.0, 600.0, 0.0, 0.0))
    False
    >>> trig.update(LegState(0.40, True, -0.2, 0.0, 0.1, 0.0, 400.0, 0.0, 0.0))
    True
    >>> trig.offer(0.40, 7)
    >>> trig.update(LegState(0.45, False, -0.25, 0.0, 0.3, 0.0, 5.0, 0.0, 0.0))
    False
    >>> trig.last_pick.frame_index, trig.last_pick.reason
    (7, 'ok')
    """

    def __init__(self, config: CaptureConfig = CaptureConfig()):
        self.config = config
        self.in_stance = False
        self.stance_start_s = None
        self.late = False
        self.candidates = []  # (frame_time_s, frame_index)
        self.last_pick = None
        self.picks = []
        self._last_t = -math.inf

    def _stance_now(self, state) -> bool:
        c = self.config
        if c.use_stance_flag:
            return bool(state.stance)
        h = 0.5 * c.grf_hysteresis_n
        return state.grf_n > c.grf_threshold_n - h if self.in_stance else state.grf_n > c.grf_threshold_n + h

    def update(self, state) -> bool:
        """Classify one leg state (time-ordered); True while in late stance."""
        t = float(state.timestamp_s)
        if t < self._last_t:
            raise ValueError(f"LateStanceTrigger.update: leg states must be time-ordered, got {t} after {self._last_t}")
        self._last_t = t
        stance = self._stance_now(state)
        if stance and not self.in_stance:
            self.in_stance, self.stance_start_s, self.candidates = True, t, []
        elif not stance and self.in_stance:
            self.in_stance, self.late = False, False
            self.last_pick = self.pick(t)
            self.picks.append(self.last_pick)
            self.candidates = []
            return False
        self.late = bool(stance and t - self.stance_start_s >= self.config.min_stance_s
                         and state.thigh_pitch_rad <= self.config.late_stance_thigh_rad)
        return self.late

    def offer(self, frame_time_s: float, frame_index: int) -> None:
        """Record a frame captured in late stance as a candidate for the coming swing."""
        self.candidates.append((float(frame_time_s), int(frame_index)))

    def pick(self, swing_onset_s: float) -> CapturePick:
        """The last candidate at least ``latency_s`` and at most ``max_age_s`` before the onset."""
        return _pick(self.candidates, swing_onset_s, self.config)


def _pick(candidates, t_onset: float, c: CaptureConfig) -> CapturePick:
    if not candidates:
        return CapturePick(t_onset, None, 0.0, "no_late_stance_frame")
    ok = [(t, i) for t, i in candidates if t <= t_onset - c.latency_s]
    if not ok:
        return CapturePick(t_onset, None, 0.0, "frames_too_late")
    t, i = max(ok)
    if t_onset - t > c.max_age_s:
        return CapturePick(t_onset, None, 0.0, "frames_too_old")
    return CapturePick(t_onset, i, t, "ok")


def select_capture_frames(states, frame_times_s, config: CaptureConfig = CaptureConfig()) -> list:
    """For every swing onset in a recorded stream, the frame the swing uses.

    Parameters
    ----------
    states : sequence of LegState
        Time-ordered leg states (e.g. 100 Hz to 1 kHz).
    frame_times_s : (F,) float
        Frame timestamps on the same clock, increasing.
    config : CaptureConfig

    Returns
    -------
    list of CapturePick, one per swing onset, in time order. A frame's late-stance status is that of
    the newest leg state at or before it (a frame before the first state is not late stance).

    Examples
    --------
    >>> from perception.leg import LegState
    >>> st = [LegState(t, True, 0.3 - t, 0.0, 0.1, 0.0, 600.0 if t < 0.6 else 0.0, 0.0, 0.0)
    ...       for t in np.arange(0, 0.8, 0.01)]
    >>> [p.frame_index for p in select_capture_frames(st, np.arange(0, 0.8, 1 / 30))]
    [17]
    """
    trig = LateStanceTrigger(config)
    ft = np.asarray(frame_times_s, dtype=np.float64)
    if ft.ndim != 1 or not np.all(np.isfinite(ft)) or np.any(np.diff(ft) < 0):
        raise ValueError("frame_times_s: expected increasing finite timestamps (seconds)")
    j = 0
    for k, s in enumerate(states):
        late = trig.update(s)
        t_next = states[k + 1].timestamp_s if k + 1 < len(states) else math.inf
        # frames taken between this state and the next take this state's classification
        while j < len(ft) and ft[j] < t_next:
            if ft[j] >= s.timestamp_s and late:
                trig.offer(ft[j], j)
            j += 1
    return list(trig.picks)
