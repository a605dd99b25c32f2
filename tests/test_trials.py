"""Closed-loop trials: outcomes, baselines, perception modes, presets and the CLI."""

import json
import math

import numpy as np
import pytest

from control.controller import SwingController
from control.trials import (PRESETS, TrialSpec, _seg_hits_box, format_table, ground_truth_estimate, make_trials,
                            register_cli, run_preset, run_trial)


def test_segment_box_intersection():
    assert _seg_hits_box((0.0, 0.05), (0.5, 0.05), 0.2, 0.3, 0.1)
    assert not _seg_hits_box((0.0, 0.15), (0.5, 0.15), 0.2, 0.3, 0.1)
    assert not _seg_hits_box((0.0, 0.05), (0.15, 0.05), 0.2, 0.3, 0.1)
    assert _seg_hits_box((0.25, 0.3), (0.25, 0.05), 0.2, 0.3, 0.1)


@pytest.mark.parametrize("spec", [TrialSpec("level", 0.0, 0.0, 5), TrialSpec("over", 0.04, 0.3, 5),
                                  TrialSpec("over", 0.08, 0.5, 6), TrialSpec("on", 0.16, 0.3, 7)])
def test_cooperative_controller_succeeds(spec):
    r = run_trial(spec, "cooperative")
    assert r.success, r.cause
    assert r.peak_knee_rad <= math.radians(85.0) + 1e-9
    assert r.swing_time_s > 0.3
    assert 1 in r.phase_times_s and "contact" in r.phase_times_s
    if spec.task == "over":
        assert r.min_clearance_m > 0.0


def test_blind_controller_hits_a_high_obstacle():
    r = run_trial(TrialSpec("over", 0.16, 0.4, 5), "blind")
    assert not r.success and "hit" in r.cause


def test_obstacle_beyond_view_is_missed():
    # 1.3 m ahead: outside the late-stance frame, the controller lifts off as for level ground.
    r = run_trial(TrialSpec("over", 0.16, 1.3, 5), "cooperative", "gt")
    assert r.obstacle_source == "estimate" and r.z_m == pytest.approx(0.01)
    assert not r.success


def test_no_perception_uses_fallback():
    r = run_trial(TrialSpec("level", 0.0, 0.0, 5), "cooperative", "none")
    assert r.obstacle_source == "missing" and r.success


def test_custom_controller_object_and_ticks():
    ticks = []
    c = SwingController()
    r = run_trial(TrialSpec("level", 0.0, 0.0, 9), c, on_tick=lambda s, cmd, u: ticks.append(cmd))
    assert r.controller == "SwingController" and r.success
    assert all(math.isfinite(t.knee_position_rad) for t in ticks) and len(ticks) > 500


def _toe_off_source(ctl, est, received_at_s):
    from control.controller import SensorReading
    ctl.step(SensorReading(0.0, -0.13, 2.0, 0.42, 0.88, 0.83, 3.0, -0.35, 600.0))
    if est is not None:
        ctl.set_obstacle(est, received_at_s)
    cmd = ctl.step(SensorReading(0.1, -0.128, 2.0, 0.4207, 0.88, 0.833, 3.0, -0.35, 0.0))
    assert cmd.mode == "swing" and math.isfinite(cmd.knee_position_rad)
    return ctl.obstacle_source


def _est(z_m=0.09, x_c=0.4, toe=(0.0, 0.0), valid=True):
    from perception.obstacle import ObstacleEstimate
    if not valid:
        return ObstacleEstimate.invalid("no_points_in_strip")
    e = ObstacleEstimate(z_m=z_m, x_c=x_c, z_m_raw=z_m - 0.01, x_c_raw=x_c, fallback=False, valid=True, reason="ok")
    object.__setattr__(e, "toe_xz_m", np.asarray(toe, float))  # whatever the constructor checks
    return e


@pytest.mark.parametrize("est,received_at_s,source", [
    (None, 0.05, "missing"), (_est(valid=False), 0.05, "invalid:no_points_in_strip"),
    (_est(), -5.0, "stale"), (_est(z_m=3.0), 0.05, "out_of_range"), (_est(toe=(np.nan, 0.0)), 0.05, "out_of_range"),
    (_est(toe=(0.0, np.inf)), 0.05, "out_of_range"), (_est(), 0.05, "estimate")])
def test_planner_accepts_estimates_as_the_controller_does(est, received_at_s, source):
    from control.trials import PlannerController
    planner, coop = PlannerController(), SwingController()
    assert _toe_off_source(planner, est, received_at_s) == source == _toe_off_source(coop, est, received_at_s)
    if source != "estimate":
        assert planner.z_m == pytest.approx(0.01)  # the planner's level-walking plan
    assert np.all(np.isfinite(planner._plan_k))


def test_ground_truth_estimate():
    e = ground_truth_estimate(TrialSpec("over", 0.16, 0.5, 0))
    assert e.valid and e.z_m == pytest.approx(0.17) and e.x_c == pytest.approx(0.5)
    lvl = ground_truth_estimate(TrialSpec("level", 0.0, 0.0, 0))
    assert lvl.fallback and lvl.x_c == pytest.approx(0.2)


def test_camera_mode_runs_the_real_pipeline():
    r = run_trial(TrialSpec("over", 0.08, 0.45, 4), "cooperative", "camera")
    assert r.perception_ms > 1.0
    assert r.z_m == pytest.approx(0.09, abs=0.02) and r.x_c == pytest.approx(0.45, abs=0.05)


def test_presets_are_at_least_the_papers():
    ts = make_trials("paper", 1)
    n = {k: sum(t.task == k for t in ts) for k in ("over", "on", "level")}
    assert n["over"] >= 150 and n["on"] >= 30 and n["level"] >= 100
    assert all(0.15 <= t.distance_m <= 0.70 for t in ts if t.task != "level")
    assert all(0.70 <= t.distance_m <= 1.50 for t in make_trials("far", 1))
    with pytest.raises(ValueError, match="preset"):
        make_trials("huge", 1)


def test_quick_preset_summary_and_cli(tmp_path, capsys):
    import argparse
    s = run_preset("quick", 2, "gt", ("cooperative", "blind"))
    assert s["n_trials"] == sum(n for _, _, n, _ in PRESETS["quick"])
    assert set(s["success_rate_per_task"]) == {"over", "on", "level"}
    assert all("cause" in f for f in s["failures"])
    assert "cooperative" in format_table(s)
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    register_cli(sub)
    out = tmp_path / "sim.json"
    args = parser.parse_args(["simulate", "--preset", "quick", "--controllers", "cooperative", "--json", str(out)])
    assert args.func(args) == 0
    d = json.loads(out.read_text())
    assert d["synthetic"] and 0.0 <= d["success_rate"] <= 1.0 and d["n_trials"] == 7
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith("stepsight simulate: preset quick, perception gt, seed 1 (synthetic")
    summary_line = [ln for ln in printed if ln.startswith("cooperative:")]
    assert len(summary_line) == 1 and summary_line[0].startswith(f"cooperative: {d['success_rate'] * 100:.1f}% of 7 trials (")
    assert printed[-1] == f"wrote {out}"
    rows = [ln for ln in printed if ln.startswith("cooperative ")]
    assert [ln.split()[1] for ln in rows] == ["over", "on", "level"]  # one table row per task
    with pytest.raises(ValueError, match="controllers"):
        run_preset("quick", 2, "gt", ("magic",))


@pytest.mark.parametrize("distance", [0.55, 0.70])
def test_far_obstacles_lift_off_in_time(distance):
    # k_min: even with the M_x edge far away the toe reaches z_m before it reaches the obstacle.
    from control.kinematics import SwingModel
    m = SwingModel.from_geometry()
    seen = {}

    def tick(s, cmd, u):
        if cmd.phase >= 2 and "toe_x" not in seen:
            seen["toe_x"] = m.toe(s.hip_angle_rad, s.knee_angle_rad, s.hip_x_m, s.hip_z_m)[0]

    r = run_trial(TrialSpec("over", 0.08, distance, 8), "cooperative", "gt", on_tick=tick)
    assert r.success, r.cause
    assert seen["toe_x"] < distance


@pytest.mark.parametrize("floor,expect_ok", [(True, True), (False, False)])
def test_level_lift_floor_against_a_noise_step(floor, expect_ok):
    # The paper's literal rule on noisy level ground: z_m barely above z_t, x_c on a far noise step.
    from control.controller import ControllerConfig
    from perception.obstacle import ObstacleEstimate
    e = ObstacleEstimate(z_m=0.0105, x_c=0.88, z_m_raw=0.0005, x_c_raw=0.88, fallback=False, valid=True,
                         reason="ok", toe_xz_m=np.zeros(2))
    r = run_trial(TrialSpec("level", 0.0, 0.0, 1, 3), "cooperative", estimate=e,
                  config=ControllerConfig(level_lift_floor=floor))
    assert r.success is expect_ok
    if not expect_ok:
        assert r.cause == "toe_scuff"  # phase one lifts for an obstacle 88 cm away: too lazily
