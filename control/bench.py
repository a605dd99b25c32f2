"""Controller cost: time per :meth:`control.controller.SwingController.step` (entry point for ``stepsight bench``).

The ticks replayed are those of real closed-loop trials (a level step, a 16 cm step-over), so every
phase and every branch of the hot path is exercised in its real proportion. A reference measured
in the same run (a bare Python call that builds a :class:`SensorReading`-sized tuple) gives a
ratio that is comparable across machines. Figures only; no timing assertion anywhere.
"""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = ["benchmark", "record_ticks"]


def record_ticks(specs) -> list:
    """SensorReadings of closed-loop trials (from late stance to contact), in order."""
    from .trials import run_trial
    ticks = []
    for spec in specs:
        run_trial(spec, on_tick=lambda s, c, u: ticks.append(s))
    return ticks


def benchmark(quick: bool = False) -> dict:
    """Median and p99 microseconds per ``step()`` over replayed closed-loop ticks (synthetic trials).

    Returns
    -------
    dict
        ``median_us``, ``p99_us``, ``mean_us``, ``swing_median_us`` (swing ticks only),
        ``reference_median_us`` (timer plus an empty call), ``ratio_to_reference``, ``n_steps``,
        ``goal_median_us`` (20), ``rate_hz_at_median``.

    Examples
    --------
    >>> r = benchmark(quick=True)
    >>> r["n_steps"] > 1000 and r["median_us"] > 0
    True
    """
    from .controller import SWING, SwingController
    from .trials import TrialSpec, ground_truth_estimate

    specs = [TrialSpec("level", 0.0, 0.0, 11), TrialSpec("over", 0.16, 0.30, 12), TrialSpec("over", 0.08, 0.6, 13)]
    runs = []
    for spec in specs:
        runs.append((spec, record_ticks([spec])))
    repeats = 1 if quick else 5

    def estimate_for(run):
        spec, ticks = run
        return ground_truth_estimate(spec, (0.0, 0.0), spec.task != "level"), ticks[0].time_s

    us = []
    swing_us = []
    for spec, ticks in runs:
        for _ in range(repeats):
            ctl = SwingController()
            ctl.set_obstacle(*estimate_for((spec, ticks)))
            step = ctl.step
            pc = time.perf_counter_ns
            for s in ticks:
                t0 = pc()
                cmd = step(s)
                dt = (pc() - t0) / 1000.0
                us.append(dt)
                if cmd.mode == SWING:
                    swing_us.append(dt)
    us = np.asarray(us)
    swing_us = np.asarray(swing_us)

    def ref(x):
        return x

    ref_us = []
    pc = time.perf_counter_ns
    for s in runs[0][1] * repeats:
        t0 = pc()
        ref(s)
        ref_us.append((pc() - t0) / 1000.0)
    ref_med = float(np.median(ref_us))
    med = float(np.median(us))
    return {
        "what": "SwingController.step() on replayed closed-loop ticks (synthetic trials)",
        "median_us": med,
        "p99_us": float(np.percentile(us, 99)),
        "mean_us": float(np.mean(us)),
        "swing_median_us": float(np.median(swing_us)) if len(swing_us) else 0.0,
        "swing_p99_us": float(np.percentile(swing_us, 99)) if len(swing_us) else 0.0,
        "reference_median_us": ref_med,
        "ratio_to_reference": med / ref_med if ref_med > 0 else math.inf,
        "n_steps": int(len(us)),
        "goal_median_us": 20.0,
        "rate_hz_at_median": 1e6 / med if med > 0 else math.inf,
    }


if __name__ == "__main__":
    import json
    print(json.dumps(benchmark(), indent=1))
