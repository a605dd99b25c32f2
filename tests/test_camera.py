"""Camera model: deprojection against the real pyrealsense2.rs2_deproject_pixel_to_point."""

import json

import numpy as np
import pyrealsense2 as rs
import pytest

from perception.camera import BlockRays, Intrinsics, block_rays, deproject_pixels, pixel_rays, project_points

COEFFS = (0.08, -0.04, 0.0015, -0.001, 0.006)


def rs_deproject(intr: Intrinsics, u, v, d):
    ri = intr.to_rs()
    return np.array([rs.rs2_deproject_pixel_to_point(ri, [float(a), float(b)], float(c)) for a, b, c in zip(u, v, d)])


def samples(n=300, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 848, n), rng.uniform(0, 480, n), rng.uniform(0.17, 4.0, n)


@pytest.mark.parametrize("model, coeffs", [
    ("brown_conrady", COEFFS), ("brown_conrady", (0.0,) * 5), ("none", (0.0,) * 5),
    ("none", COEFFS),  # the SDK ignores the coefficients of "none"
    ("inverse_brown_conrady", COEFFS),
])
def test_deprojection_agrees_with_pyrealsense2(model, coeffs):
    intr = Intrinsics(848, 480, 426.8, 426.1, 421.4, 240.9, model, coeffs)
    u, v, d = samples()
    ours = deproject_pixels(intr, u, v, d)
    ref = rs_deproject(intr, u, v, d)
    # the SDK computes in float32: agreement to a micrometre at 4 m
    np.testing.assert_allclose(ours, ref, atol=2e-6 * 4, rtol=1e-5)


def test_pixel_rays_agree_with_pyrealsense2_at_the_corners_and_centre():
    intr = Intrinsics(848, 480, 426.8, 426.1, 421.4, 240.9, "brown_conrady", COEFFS)
    rays = pixel_rays(intr)
    for v, u in [(0, 0), (0, 847), (479, 0), (479, 847), (240, 421)]:
        np.testing.assert_allclose(rays[v, u], rs_deproject(intr, [u], [v], [1.0])[0], atol=2e-6)


def test_round_trip_through_rs_intrinsics_and_json(tmp_path):
    intr = Intrinsics(640, 480, 380.0, 381.0, 320.5, 239.5, "brown_conrady", COEFFS, 0.0001)
    back = Intrinsics.from_rs(intr.to_rs(), 0.0001)  # the SDK stores float32
    assert (back.width, back.height, back.model) == (intr.width, intr.height, intr.model)
    np.testing.assert_allclose([back.fx, back.fy, back.ppx, back.ppy, *back.coeffs],
                               [intr.fx, intr.fy, intr.ppx, intr.ppy, *intr.coeffs], rtol=1e-6)
    path = tmp_path / "intr.json"
    path.write_text(json.dumps(intr.to_dict()))
    assert Intrinsics.from_json(path) == intr


def test_from_a_pyrealsense2_stream_profile():
    dev = rs.software_device()
    sensor = dev.add_sensor("Stereo Module")
    ri = Intrinsics(848, 480, 426.8, 426.0, 421.4, 240.9, "brown_conrady", COEFFS).to_rs()
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid = rs.stream.depth, 0, 0
    vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = 848, 480, 30, 2, rs.format.z16
    vs.intrinsics = ri
    profile = sensor.add_video_stream(vs)
    sensor.add_read_only_option(rs.option.depth_units, 0.0001)
    intr = Intrinsics.from_profile(profile, sensor=sensor)
    assert (intr.width, intr.height, intr.model) == (848, 480, "brown_conrady")
    assert intr.fx == pytest.approx(426.8, abs=1e-4) and intr.ppy == pytest.approx(240.9, abs=1e-4)
    assert intr.coeffs[0] == pytest.approx(0.08, abs=1e-6)
    assert intr.depth_units_m == pytest.approx(0.0001, rel=1e-6)
    assert Intrinsics.from_profile(profile).depth_units_m == 0.001


def test_d435_default():
    intr = Intrinsics.d435_default()
    assert (intr.width, intr.height, intr.fx, intr.ppx, intr.ppy) == (848, 480, 426.8, 421.4, 240.9)
    small = Intrinsics.d435_default(424, 240)
    assert small.fx == pytest.approx(213.4)


@pytest.mark.parametrize("field, value, message", [
    ("width", 0, "width: expected a positive integer"),
    ("fx", float("nan"), "fx: expected a finite number"),
    ("model", "fisheye", "model: expected one of"),
    ("depth_units_m", 2.0, "depth_units_m: expected metres per count"),
    ("coeffs", (1.0, 2.0), "coeffs: expected 5 finite numbers"),
])
def test_bad_intrinsics_are_rejected(field, value, message):
    kw = dict(width=848, height=480, fx=426.8, fy=426.8, ppx=421.4, ppy=240.9)
    kw[field] = value
    with pytest.raises(ValueError, match=message):
        Intrinsics(**kw)


def test_json_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="intrinsics file not found"):
        Intrinsics.from_json(tmp_path / "nope.json")
    p = tmp_path / "bad.json"
    p.write_text('{"width": 848}')
    with pytest.raises(ValueError, match=r"bad.json: intrinsics: missing field\(s\)"):
        Intrinsics.from_json(p)


def test_block_rays_hold_the_same_rays_as_pixel_rays():
    intr = Intrinsics(100, 60, 80.0, 80.0, 49.5, 29.5, "brown_conrady", COEFFS)  # not a multiple of 8
    rays = pixel_rays(intr)
    br = BlockRays.build(intr, 8, stride=2)
    depth = np.arange(100 * 60, dtype=np.float64).reshape(60, 100) + 1
    blocks = br.depth_blocks(depth)
    # every (block, pixel) entry maps back to its image pixel
    for bi, bj, k in [(0, 0, 0), (3, 5, 7), (7, 12, 15)]:
        r, c = bi * 8 + 2 * (k // 4), bj * 8 + 2 * (k % 4)
        if r < 60 and c < 100:
            assert blocks[bi, bj].reshape(-1)[k] == depth[r, c]
            assert br.rx[bi, bj, k] == pytest.approx(rays[r, c, 0], abs=1e-6)
            assert br.ry[bi, bj, k] == pytest.approx(rays[r, c, 1], abs=1e-6)
    assert br.coarse_depth(depth)[1, 2] == depth[12, 20]
    assert block_rays(intr, 8, 2) is block_rays(intr, 8, 2)
    with pytest.raises(ValueError, match="stride"):
        BlockRays.build(intr, 8, stride=3)


def test_project_points_inverts_deprojection_without_distortion():
    intr = Intrinsics.d435_default()
    u, v, d = samples(50)
    np.testing.assert_allclose(project_points(intr, deproject_pixels(intr, u, v, d)), np.stack([u, v], 1), atol=1e-9)
