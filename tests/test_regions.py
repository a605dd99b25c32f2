"""Closed-form M_z / M_x boundaries, peak and slope, property-tested against forward kinematics."""

import math

from hypothesis import assume, given, settings, strategies as st

from control.kinematics import SwingModel
from control.regions import EMPTY, FULL, OK, in_mx, in_mz, mx_edge, mz_boundary, mz_level_crossing, mz_peak

M = SwingModel.from_geometry()
th_s = st.floats(-0.5, 1.0)
tk_s = st.floats(0.0, math.radians(85.0))
zh_s = st.floats(0.80, 1.0)
zm_s = st.floats(0.0, 0.25)


@settings(max_examples=300, deadline=None)
@given(th_s, zh_s, zm_s)
def test_boundary_puts_toe_at_obstacle_height(th, zh, zm):
    status, b, _ = mz_boundary(th, zh, zm, M)
    if status == OK:
        assert abs(M.toe(th, b, 0.0, zh)[1] - zm) < 1e-9
        # Just below b the toe is below z_m (inside M_z), just above it is above.
        assert in_mz(th, b - 1e-4, zh, zm, M)
        assert not in_mz(th, b + 1e-4, zh, zm, M)
    elif status == EMPTY:
        for tk in (0.0, 0.5, 1.0, 1.5, 2.5):
            assert M.toe(th, tk, 0.0, zh)[1] >= zm - 1e-12
    else:
        assert status == FULL


@settings(max_examples=300, deadline=None)
@given(th_s, zh_s, zm_s)
def test_slope_matches_finite_difference(th, zh, zm):
    h = 1e-6
    s0, b0, k = mz_boundary(th, zh, zm, M)
    s1, b1, _ = mz_boundary(th + h, zh, zm, M)
    s2, b2, _ = mz_boundary(th - h, zh, zm, M)
    assume(s0 == s1 == s2 == OK and abs(k) < 50)
    assert abs((b1 - b2) / (2 * h) - k) < 1e-4 * max(1.0, abs(k))


@settings(max_examples=200, deadline=None)
@given(zh_s, zm_s)
def test_peak_is_the_maximum_of_b(zh, zm):
    ok, thp, bp = mz_peak(zh, zm, M)
    assume(ok)
    assert abs(mz_boundary(thp, zh, zm, M)[2]) < 1e-7
    for d in (-0.2, -0.05, 0.05, 0.2):
        s, b, _ = mz_boundary(thp + d, zh, zm, M)
        if s == OK:
            assert b <= bp + 1e-9
    # At the peak the toe is directly below the hip (b' = 0 <=> x_toe = x_h on the boundary).
    assert abs(M.toe(thp, bp, 0.0, zh)[0]) < 1e-9


@settings(max_examples=200, deadline=None)
@given(tk_s, st.floats(-1.0, 1.0), st.floats(-0.5, 1.5))
def test_mx_edge_puts_toe_at_obstacle_front(tk, xh, xobs):
    status, the = mx_edge(tk, xh, xobs, M)
    if status == OK:
        assert abs(M.toe(the, tk, xh, 0.9)[0] - xobs) < 1e-9
        # Hip flexion moves the toe forward on this branch: behind the edge the toe is in M_x.
        assert in_mx(the - 1e-4, tk, xh, xobs, M)
        assert not in_mx(the + 1e-4, tk, xh, xobs, M)
    elif status == EMPTY:
        # The toe cannot reach x_obs at this knee angle, whatever the hip angle.
        assert max(M.toe(t / 10.0, tk, xh, 0.9)[0] for t in range(-31, 32)) < xobs + 1e-12


@settings(max_examples=200, deadline=None)
@given(st.floats(math.radians(40), math.radians(85)), zh_s, zm_s)
def test_level_crossing(kappa, zh, zm):
    ok, th = mz_level_crossing(kappa, zh, zm, M)
    assume(ok)
    s, b, k = mz_boundary(th, zh, zm, M)
    assert s == OK and abs(b - kappa) < 1e-7
    assert k >= -1e-9  # on the rising side of b


def test_regions_shrink_as_the_hip_rises():
    # Raising the hip lowers the boundary: less knee flexion clears the same obstacle.
    _, b_low, _ = mz_boundary(0.2, 0.88, 0.09, M)
    _, b_high, _ = mz_boundary(0.2, 0.94, 0.09, M)
    assert b_high < b_low
