"""Why level walking peaks near 71 to 80 deg knee: the paper preset's level steps, instrumented (synthetic).

For every level trial of ``stepsight simulate --preset paper`` (same trials, same users) this runs
the cooperative controller and reports, from the closed loop itself:

- the peak knee flexion, split into the steps where phase one reached the M_x edge of the paper's
  level-walking lift-off (the toe within ``min_hip_distance_rad`` of x_c = 20 cm while the real,
  still plantarflexed toe is below z_t + 1 cm: ``k1_max`` applies for a tick or two) and the others;
- the peak of M_z (``control.regions.mz_peak``) for the hip height when phase two begins, and for
  the hip height when the knee peaks, and the knee on the M_z boundary under the knee at its peak;
- the hip rise between the two.

Phase two follows the tangent of M_z's boundary (the paper's rule), which does not follow the
boundary down as the rising hip shrinks M_z, so the knee peaks near the M_z peak of the hip height
when phase two began. ``docs/control.md`` discusses the figures. Synthetic data only.

Usage: ``python tools/level_knee_peak.py --seed 1 [--perception gt|camera]``
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from control.controller import SwingController
from control.regions import OK, mx_edge, mz_boundary, mz_peak
from control.trials import make_trials, run_trial


def analyse(seed: int, perception: str = "gt") -> dict:
    """Instrumented level trials of the paper preset; returns per-trial arrays (degrees, metres)."""
    out = {k: [] for k in ("peak_deg", "edge", "bpeak_phase2_deg", "bpeak_at_peak_deg", "b_under_peak_deg",
                           "hip_rise_m", "success")}
    for spec in (t for t in make_trials("paper", seed) if t.task == "level"):
        ctl = SwingController()
        m, c = ctl.model, ctl.config
        rec = {"edge": False, "zh2": None, "k": -1.0}

        def on_tick(s, cmd, user, ctl=ctl, m=m, c=c, rec=rec):
            if cmd.mode != "swing":
                return
            if cmd.phase == 1:
                st, th_e = mx_edge(s.knee_angle_rad, s.hip_x_m, ctl.x_obs, m)
                if st == OK and th_e - s.hip_angle_rad < c.min_hip_distance_rad:
                    rec["edge"] = True
            elif cmd.phase == 2 and rec["zh2"] is None:
                rec["zh2"] = s.hip_z_m
            if s.knee_angle_rad > rec["k"]:
                rec.update(k=s.knee_angle_rad, zh=s.hip_z_m,
                           b=mz_boundary(s.hip_angle_rad, s.hip_z_m, ctl.z_m, m)[1])

        r = run_trial(spec, ctl, perception, on_tick=on_tick)
        if rec["zh2"] is None:
            continue
        out["peak_deg"].append(math.degrees(r.peak_knee_rad))
        out["edge"].append(rec["edge"])
        out["bpeak_phase2_deg"].append(math.degrees(mz_peak(rec["zh2"], ctl.z_m, m)[2]))
        out["bpeak_at_peak_deg"].append(math.degrees(mz_peak(rec["zh"], ctl.z_m, m)[2]))
        out["b_under_peak_deg"].append(math.degrees(rec["b"]))
        out["hip_rise_m"].append(rec["zh"] - rec["zh2"])
        out["success"].append(r.success)
    return {k: np.asarray(v) for k, v in out.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--perception", default="gt", choices=("gt", "camera"))
    a = p.parse_args(argv)
    d = analyse(a.seed, a.perception)
    pk, e = d["peak_deg"], d["edge"]
    rng = lambda x: f"{x.mean():.1f} ({x.min():.1f} to {x.max():.1f})" if x.size else "-"
    print(f"level steps, preset paper, seed {a.seed}, perception {a.perception} (synthetic): {pk.size} steps, "
          f"{int(d['success'].sum())} succeeded, peak knee mean {pk.mean():.1f} deg")
    print(f"  phase one reached the M_x edge (k1_max): {int(e.sum())} steps, peak knee {rng(pk[e])} deg")
    print(f"  the others: {int((~e).sum())} steps, peak knee {rng(pk[~e])} deg")
    print(f"  M_z peak for the hip height when phase two begins: {rng(d['bpeak_phase2_deg'])} deg")
    print(f"  M_z peak for the hip height when the knee peaks: {rng(d['bpeak_at_peak_deg'])} deg; "
          f"boundary under the knee then {rng(d['b_under_peak_deg'])} deg")
    print(f"  hip rise from phase two's start to the knee peak: {100 * d['hip_rise_m'].mean():.1f} cm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
