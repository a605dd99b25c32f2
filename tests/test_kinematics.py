"""Two-link swing model: closed forms against the explicit chain, and the real-ankle foot."""

import math

import numpy as np
from hypothesis import given, settings, strategies as st

from control.kinematics import SwingModel, foot_points, forward_kinematics
from perception.leg import LegGeometry, stance_chain

angles_h = st.floats(-0.6, 1.0)
angles_k = st.floats(0.0, math.radians(85.0))
pos = st.floats(-2.0, 2.0)
height = st.floats(0.6, 1.1)


@settings(max_examples=200, deadline=None)
@given(angles_h, angles_k, pos, height)
def test_model_toe_heel_match_chain(th, tk, xh, zh):
    m = SwingModel.from_geometry()
    p = forward_kinematics(th, tk, xh, zh)
    assert np.allclose(m.toe(th, tk, xh, zh), p["toe"], atol=1e-12)
    assert np.allclose(m.heel(th, tk, xh, zh), p["heel"], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(angles_h, angles_k, st.floats(-0.5, 0.5), pos, height)
def test_foot_points_agree_with_stance_chain(th, tk, ta, xh, zh):
    # The stance chain goes from the toe up; the swing chain from the hip down: same leg.
    p = foot_points(th, tk, ta, xh, zh)
    c = stance_chain(th, tk, ta, p["toe"])
    assert np.allclose(c.hip, (xh, zh), atol=1e-9)
    assert np.allclose(c.heel, p["heel"], atol=1e-9)


def test_segment_lengths_and_perpendicular_foot():
    g = LegGeometry()
    p = forward_kinematics(0.3, 0.9, 0.1, 0.9)
    assert math.isclose(np.linalg.norm(p["knee"] - (0.1, 0.9)), g.thigh_length_m)
    assert math.isclose(np.linalg.norm(p["ankle"] - p["knee"]), g.shank_length_m)
    shank = p["ankle"] - p["knee"]
    sole = p["toe"] - p["heel"]
    assert abs(float(shank @ sole)) < 1e-12
    assert math.isclose(np.linalg.norm(sole), g.toe_length_m + g.heel_length_m)


def test_ankle_zero_is_model():
    p = foot_points(0.2, 0.7, 0.0, 0.0, 0.9)
    q = forward_kinematics(0.2, 0.7, 0.0, 0.9)
    assert np.allclose(p["toe"], q["toe"]) and np.allclose(p["heel"], q["heel"])


def test_plantarflexion_lowers_a_level_toe():
    # Foot flat (shank vertical): plantarflexion (theta_a < 0) points the toe down.
    flat = foot_points(0.0, 0.0, 0.0, 0.0, 0.9)["toe"][1]
    down = foot_points(0.0, 0.0, -0.3, 0.0, 0.9)["toe"][1]
    assert down < flat - 0.03


def test_bad_geometry_is_rejected():
    import pytest
    with pytest.raises(ValueError, match="geometry: expected a LegGeometry"):
        SwingModel.from_geometry("tall")
