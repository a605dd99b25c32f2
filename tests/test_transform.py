"""Pose sources: explicit matrix, the leg, the accelerometer with a RANSAC ground plane, ground refinement."""

import json
import math

import numpy as np
import pytest

from perception.camera import Intrinsics, pixel_rays
from perception.leg import CameraMount, LegGeometry, LegState, rot_x, rot_y, rot_z, world_from_camera_leg
from perception.scene import Box, Scene, raycast_depth
from perception.transform import (GroundPlaneError, load_pose_json, pose_problem, refine_with_ground,
                                  rotation_from_accel, thigh_quat_from_pitch_roll, world_from_camera_explicit,
                                  world_from_camera_from_accel, world_from_camera_from_leg)

INTR = Intrinsics.d435_default()
RAYS = pixel_rays(INTR)
STATE = LegState(0.0, True, -0.2, 0.0, 0.15, 0.2, 600.0, 0.0, 0.0)


def points_camera(T, boxes=(), stride=4):
    d = raycast_depth(Scene(tuple(boxes)), INTR, T, rays=RAYS)[::stride, ::stride]
    r = RAYS[::stride, ::stride]
    m = d > 0
    return r[m] * d[m][:, None]


def angle_between(Ra, Rb):
    return math.degrees(math.acos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


# ----------------------------------------------------------------------------- (a)
def test_explicit_matrix_is_checked():
    T = world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0))
    np.testing.assert_array_equal(world_from_camera_explicit(T.tolist()), T)
    with pytest.raises(ValueError, match=r"expected shape \(4, 4\), got \(3, 3\)"):
        world_from_camera_explicit(np.eye(3))
    bad = T.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="nan pose"):
        world_from_camera_explicit(bad)
    with pytest.raises(ValueError, match="pose not rigid"):
        world_from_camera_explicit(np.diag([2.0, 1, 1, 1]) @ T)
    below = T.copy()
    below[2, 3] = 0.0
    assert pose_problem(below) == "camera_below_floor"


def test_pose_json_list_and_object(tmp_path):
    T = world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0))
    (tmp_path / "a.json").write_text(json.dumps(T.tolist()))
    (tmp_path / "b.json").write_text(json.dumps({"T_world_camera": T.tolist(), "note": "synthetic"}))
    (tmp_path / "c.json").write_text(json.dumps({"pose": T.tolist()}))
    np.testing.assert_allclose(load_pose_json(tmp_path / "a.json"), T)
    np.testing.assert_allclose(load_pose_json(tmp_path / "b.json"), T)
    with pytest.raises(ValueError, match="c.json: expected a list of 4 rows or an object with 'T_world_camera'"):
        load_pose_json(tmp_path / "c.json")
    with pytest.raises(FileNotFoundError, match="pose file not found"):
        load_pose_json(tmp_path / "missing.json")


# ----------------------------------------------------------------------------- (b)
def test_leg_pose_is_the_stance_chain_and_mount():
    T = world_from_camera_from_leg(STATE)
    np.testing.assert_allclose(T, world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0)))
    # the camera sits on the thigh side above the knee, looking forward and down, above the ground
    assert 0.3 < T[2, 3] < 0.8
    optical_axis_world = T[:3, 2]
    assert optical_axis_world[0] > 0 and optical_axis_world[2] < -0.5
    # its lateral offset is the mount's (right prosthesis: the lateral side is -y)
    assert T[1, 3] == pytest.approx(CameraMount().left_m)


def test_leg_pose_with_a_quaternion_equals_pitch_and_roll():
    s = LegState(0.0, True, -0.18, 0.03, 0.12, 0.2, 600.0, 0.05, 0.0, foot_y_m=0.1)
    q = thigh_quat_from_pitch_roll(-0.18, 0.03)
    Tq, Tp = world_from_camera_from_leg(s, thigh_quat_wxyz=q), world_from_camera_from_leg(s)
    np.testing.assert_allclose(Tq[:3, :3], Tp[:3, :3], atol=1e-12)
    # with a quaternion the chain uses the thigh axis' sagittal tilt, which roll changes by cos(roll)
    np.testing.assert_allclose(Tq[:3, 3], Tp[:3, 3], atol=1e-4)
    s0 = LegState(0.0, True, -0.18, 0.0, 0.12, 0.2, 600.0, 0.05, 0.0)
    np.testing.assert_allclose(world_from_camera_from_leg(s0, thigh_quat_wxyz=thigh_quat_from_pitch_roll(-0.18)),
                               world_from_camera_from_leg(s0), atol=1e-12)


def test_leg_pose_follows_geometry_and_mount():
    g = LegGeometry.for_body_height(1.60)
    m = CameraMount(pitch_down_rad=math.radians(40.0), up_m=0.1)
    T = world_from_camera_from_leg(STATE, g, m)
    assert not np.allclose(T, world_from_camera_from_leg(STATE))
    np.testing.assert_allclose(T, world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0), geometry=g, mount=m))


# ----------------------------------------------------------------------------- (c)
def test_accel_convention_horizontal_camera():
    R = rotation_from_accel([0.0, -9.8, 0.0])
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)  # optical axis = world x
    np.testing.assert_allclose(R @ [0, -1, 0], [0, 0, 1], atol=1e-12)  # camera up (-y) = world z
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # camera right = world -y


@pytest.mark.parametrize("theta_h, roll", [(-0.2, 0.0), (-0.15, 0.05)])
def test_accel_pose_recovers_pitch_roll_and_height(theta_h, roll):
    T = world_from_camera_leg(theta_h, 0.15, 0.2, (0.0, 0.0), roll_rad=roll)
    accel = T[:3, :3].T @ np.array([0.0, 0.0, 9.80665])
    Ta = world_from_camera_from_accel(accel, points_camera(T, [Box.on_ground(0.5, 0.3, 0.4, 0.08)]))
    # gravity direction exactly; height within 2 mm; yaw is by definition the optical axis on the ground
    np.testing.assert_allclose(Ta[2, :3], T[2, :3], atol=1e-9)
    assert Ta[2, 3] == pytest.approx(T[2, 3], abs=0.002)
    fwd = Ta[:3, :3] @ [0, 0, 1]
    assert abs(fwd[1]) < 1e-9 and fwd[0] > 0
    if roll == 0.0:
        np.testing.assert_allclose(Ta[:3, :3], T[:3, :3], atol=1e-9)


def test_accel_errors():
    with pytest.raises(ValueError, match="magnitude near g"):
        rotation_from_accel([0.0, -2.0, 0.0])
    with pytest.raises(ValueError, match="within 3 deg of vertical"):
        rotation_from_accel([0.0, 0.0, -9.8])
    with pytest.raises(ValueError, match="3 finite numbers"):
        rotation_from_accel([0.0, np.nan, 9.8])
    with pytest.raises(GroundPlaneError, match="at least 100 points"):
        world_from_camera_from_accel([0.0, -9.8, 0.0], np.zeros((10, 3)))


def test_accel_finds_the_ground_under_a_big_wall():
    # a wall (vertical plane) with more points than the ground must not be taken for the ground
    T = world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0))
    wall = Box(0.45, 0.6, -1.0, 1.0, 1.5)
    accel = T[:3, :3].T @ np.array([0.0, 0.0, 9.80665])
    Ta = world_from_camera_from_accel(accel, points_camera(T, [wall]))
    assert Ta[2, 3] == pytest.approx(T[2, 3], abs=0.002)


# ----------------------------------------------------------------------------- (d)
@pytest.mark.parametrize("pitch_deg, roll_deg, dz_m", [(2.0, 1.0, 0.01), (-1.5, -0.5, -0.008)])
def test_refine_with_ground_removes_a_mount_error(pitch_deg, roll_deg, dz_m):
    T = world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0))
    pc = points_camera(T, [Box.on_ground(0.5, 0.3, 0.4, 0.12)])
    err = np.eye(4)
    err[:3, :3] = rot_y(math.radians(pitch_deg)) @ rot_x(math.radians(roll_deg))
    err[2, 3] = dz_m
    T_bad = err @ T
    T_ref, angle = refine_with_ground(T_bad, pc, (0.0, 0.0), 0.0)
    assert math.degrees(angle) == pytest.approx(math.hypot(pitch_deg, roll_deg), abs=0.2)
    # the ground is level at z = 0 again: the up axis and the height are restored
    np.testing.assert_allclose(T_ref[2, :3], T[2, :3], atol=2e-4)
    assert T_ref[2, 3] == pytest.approx(T[2, 3], abs=0.001)
    # ground points now lie at z = 0
    pw = pc @ T_ref[:3, :3].T + T_ref[:3, 3]
    ground = np.abs(pw[:, 2]) < 0.01
    assert np.abs(pw[ground, 2]).max() < 0.002


def test_refine_rejects_a_large_correction():
    T = world_from_camera_leg(-0.2, 0.15, 0.2, (0.0, 0.0))
    err = np.eye(4)
    err[:3, :3] = rot_y(math.radians(15.0))
    with pytest.raises(GroundPlaneError):
        refine_with_ground(err @ T, points_camera(T), (0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="nan pose"):
        refine_with_ground(np.full((4, 4), np.nan), points_camera(T))
