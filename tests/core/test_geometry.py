"""Pose3 / Pose2 / gravity frame: algebraic identities (hypothesis) and hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from snapseg.geo.geometry import Pose2, Pose3, gravity_frame, is_rotation, rotation_2d, rotation_z, wrap_angle

F64 = torch.float64
angles = st.floats(-math.pi, math.pi, allow_nan=False)
coords = st.floats(-100, 100, allow_nan=False)
vec3 = st.tuples(coords, coords, coords)


def axis_angle(axis, angle: float) -> np.ndarray:
    """Rodrigues' formula, written out independently of snapseg."""
    k = np.asarray(axis, np.float64)
    k = k / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def euler_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy, cp, sp, cr, sr = (
        math.cos(yaw),
        math.sin(yaw),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(roll),
        math.sin(roll),
    )
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


@st.composite
def pose3(draw) -> Pose3:
    yaw, pitch, roll = draw(angles), draw(st.floats(-1.5, 1.5)), draw(angles)
    return Pose3(torch.tensor(euler_zyx(yaw, pitch, roll)), torch.tensor(draw(vec3), dtype=F64))


@st.composite
def pose2(draw) -> Pose2:
    return Pose2(torch.tensor(draw(angles), dtype=F64), torch.tensor([draw(coords), draw(coords)], dtype=F64))


def assert_pose3_close(a: Pose3, b: Pose3, atol: float = 1e-9):
    torch.testing.assert_close(a.matrix(), b.matrix(), atol=atol, rtol=0)


def assert_pose2_close(a: Pose2, b: Pose2, atol: float = 1e-9):
    torch.testing.assert_close(a.matrix(), b.matrix(), atol=atol, rtol=0)


# --- Pose3 --------------------------------------------------------------------------------------
@given(pose3())
def test_pose3_inverse_is_identity(T):
    eye = Pose3.identity(dtype=F64)
    assert_pose3_close(T @ T.inverse(), eye)
    assert_pose3_close(T.inverse() @ T, eye)
    assert_pose3_close(T.inverse().inverse(), T)


@given(pose3(), pose3(), pose3())
def test_pose3_compose_is_associative_and_matches_matrices(A, B, C):
    assert_pose3_close((A @ B) @ C, A @ (B @ C), atol=1e-8)
    torch.testing.assert_close((A @ B).matrix(), A.matrix() @ B.matrix(), atol=1e-9, rtol=0)
    torch.testing.assert_close((A @ B).inverse().matrix(), torch.linalg.inv(A.matrix() @ B.matrix()), atol=1e-8, rtol=0)


@given(pose3(), pose3(), st.lists(vec3, min_size=1, max_size=5))
def test_pose3_transform_matches_homogeneous_matrix(A, B, pts):
    p = torch.tensor(pts, dtype=F64)
    ph = torch.cat([p, torch.ones(len(p), 1, dtype=F64)], 1)
    torch.testing.assert_close(A.transform(p), (A.matrix() @ ph.T).T[:, :3], atol=1e-9, rtol=0)
    torch.testing.assert_close((A @ B).transform(p), A.transform(B.transform(p)), atol=1e-8, rtol=0)
    assert_pose3_close(Pose3.from_matrix(A.matrix()), A)
    assert_pose3_close(Pose3.from_matrix(A.matrix()[:3]), A)


@given(angles)
def test_yaw_of_rotation_z(yaw):
    T = Pose3(rotation_z(torch.tensor(yaw, dtype=F64)), torch.zeros(3, dtype=F64))
    assert abs(float(wrap_angle(T.yaw() - yaw))) < 1e-12
    assert abs(float(wrap_angle(T.to_pose2().angle - yaw))) < 1e-12


@given(angles, st.floats(-1.4, 1.4), angles, vec3)
def test_yaw_with_roll_and_pitch_is_heading_of_rotated_x_axis(yaw, pitch, roll, t):
    R = euler_zyx(yaw, pitch, roll)
    x_axis = R @ [1.0, 0.0, 0.0]
    T = Pose3(torch.tensor(R), torch.tensor(t, dtype=F64))
    assert abs(float(wrap_angle(T.yaw() - math.atan2(x_axis[1], x_axis[0])))) < 1e-9
    assert abs(float(wrap_angle(T.yaw() - yaw))) < 1e-9  # |pitch| < 90 deg: heading is the ZYX yaw
    p2 = T.to_pose2()
    torch.testing.assert_close(p2.t, torch.tensor(t[:2], dtype=F64))


def test_rotation_z_hand_values():
    R = rotation_z(torch.tensor(math.pi / 2, dtype=F64))
    torch.testing.assert_close(R @ torch.tensor([1.0, 0, 0], dtype=F64), torch.tensor([0.0, 1, 0], dtype=F64))
    torch.testing.assert_close(
        rotation_2d(torch.tensor(0.7, dtype=F64)), rotation_z(torch.tensor(0.7, dtype=F64))[:2, :2]
    )


def test_pose3_error_hand_values():
    a = Pose3(rotation_z(torch.tensor(math.radians(179.0), dtype=F64)), torch.tensor([1.0, 2.0, 3.0], dtype=F64))
    b = Pose3(rotation_z(torch.tensor(math.radians(-179.0), dtype=F64)), torch.tensor([4.0, 6.0, 3.0], dtype=F64))
    dt, dr = a.error(b)
    assert float(dt) == pytest.approx(5.0)
    assert float(dr) == pytest.approx(2.0)


@given(pose3(), st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0.1, 1)), st.floats(0.0, 179.9))
def test_pose3_error_recovers_known_rotation(T, axis, deg):
    D = Pose3(torch.tensor(axis_angle(axis, math.radians(deg))), torch.zeros(3, dtype=F64))
    _, dr = T.error(T @ D)
    assert float(dr) == pytest.approx(deg, abs=1e-6)


def test_pose3_error_is_accurate_for_small_angles_in_float32():
    a = Pose3.identity()
    for deg in (0.01, 0.1, 1.0):
        b = Pose3(rotation_z(torch.tensor(math.radians(deg))), torch.zeros(3))
        assert float(a.error(b)[1]) == pytest.approx(deg, rel=1e-3)


def test_pose3_batched_transform_broadcasts():
    yaw = torch.tensor([0.0, math.pi / 2], dtype=F64)
    T = Pose3(rotation_z(yaw), torch.tensor([[1.0, 0, 0], [0, 0, 1]], dtype=F64))
    p = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=F64)  # (N=2, 3), shared by both poses
    out = T.transform(p.expand(2, 2, 3))
    expected = torch.tensor([[[2.0, 0, 0], [1, 1, 0]], [[0, 1, 1], [-1, 0, 1]]], dtype=F64)
    torch.testing.assert_close(out, expected)
    assert T.shape == (2,) and T[1].shape == ()


def test_pose3_transform_is_differentiable():
    R = torch.tensor(euler_zyx(0.3, 0.2, -0.1))
    t = torch.tensor([1.0, -2.0, 0.5], dtype=F64, requires_grad=True)
    p = torch.randn(4, 3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t, p: Pose3(R, t).transform(p), (t, p))


def test_identity_shapes():
    assert Pose3.identity().R.shape == (3, 3) and Pose3.identity(2, 3).t.shape == (2, 3, 3)
    assert Pose2.identity().shape == () and Pose2.identity(4).t.shape == (4, 2)
    assert Pose2.identity(dtype=F64).angle.dtype == F64
    torch.testing.assert_close(Pose3.identity(2).matrix(), torch.eye(4).expand(2, 4, 4))


# --- Pose2 --------------------------------------------------------------------------------------
@given(pose2())
def test_pose2_inverse_is_identity(T):
    eye = Pose2.identity(dtype=F64)
    assert_pose2_close(T @ T.inverse(), eye)
    assert_pose2_close(T.inverse() @ T, eye)


@given(pose2(), pose2(), pose2(), st.lists(st.tuples(coords, coords), min_size=1, max_size=5))
def test_pose2_compose_transform_and_matrix_agree(A, B, C, pts):
    assert_pose2_close((A @ B) @ C, A @ (B @ C), atol=1e-8)
    torch.testing.assert_close((A @ B).matrix(), A.matrix() @ B.matrix(), atol=1e-9, rtol=0)
    p = torch.tensor(pts, dtype=F64)
    ph = torch.cat([p, torch.ones(len(p), 1, dtype=F64)], 1)
    torch.testing.assert_close(A.transform(p), (A.matrix() @ ph.T).T[:, :2], atol=1e-9, rtol=0)
    torch.testing.assert_close((A @ B).transform(p), A.transform(B.transform(p)), atol=1e-8, rtol=0)
    assert_pose2_close(Pose2.from_matrix(A.matrix()), A)
    assert -math.pi <= float((A @ B).angle) < math.pi


@given(pose2(), st.floats(-5, 5))
def test_pose2_to_pose3_and_back(T, z):
    T3 = T.to_pose3(z)
    assert float(T3.t[2]) == z
    assert_pose2_close(T3.to_pose2(), T)
    p = torch.tensor([[1.0, 2.0]], dtype=F64)
    p3 = torch.cat([p, torch.zeros(1, 1, dtype=F64)], 1)
    torch.testing.assert_close(T3.transform(p3)[:, :2], T.transform(p))


def test_pose2_error_wraps_angles():
    a = Pose2.from_xy_angle(0.0, 0.0, math.radians(179.0), dtype=F64)
    b = Pose2.from_xy_angle(3.0, 4.0, math.radians(-179.0), dtype=F64)
    dt, dr = a.error(b)
    assert float(dt) == pytest.approx(5.0)
    assert float(dr) == pytest.approx(2.0)
    assert float(b.error(a)[1]) == pytest.approx(2.0)
    c = Pose2.from_xy_angle(0.0, 0.0, math.radians(-90.0), dtype=F64)
    d = Pose2.from_xy_angle(0.0, 0.0, math.radians(90.0), dtype=F64)
    assert float(c.error(d)[1]) == pytest.approx(180.0)


@given(angles, angles)
def test_pose2_error_is_the_smallest_angle(a, b):
    err = float(Pose2.from_xy_angle(0, 0, a, F64).error(Pose2.from_xy_angle(0, 0, b, F64))[1])
    d = math.degrees(abs(a - b)) % 360.0
    assert 0.0 <= err <= 180.0
    assert err == pytest.approx(min(d, 360.0 - d), abs=1e-9)


@given(st.floats(-50, 50))
def test_wrap_angle_range_and_equivalence(a):
    w = float(wrap_angle(torch.tensor(a, dtype=F64)))
    assert -math.pi <= w < math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-9)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-9)


# --- gravity frame ------------------------------------------------------------------------------
LOOK_ALONG_X = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=F64)


def test_gravity_frame_of_camera_looking_along_world_x():
    world_T_cam = Pose3(LOOK_ALONG_X, torch.tensor([5.0, 6.0, 1.5], dtype=F64))
    world_T_grav = gravity_frame(world_T_cam)
    R = world_T_grav.R
    torch.testing.assert_close(R[:, 1], torch.tensor([1.0, 0, 0], dtype=F64))  # +y_grav = world +x
    torch.testing.assert_close(R[:, 0], torch.tensor([0.0, -1, 0], dtype=F64))  # +x_grav = right = world -y
    torch.testing.assert_close(R[:, 2], torch.tensor([0.0, 0, 1], dtype=F64))  # z up
    torch.testing.assert_close(world_T_grav.t, world_T_cam.t)
    # a point 10 m ahead and 2 m to the camera's right
    p_cam = torch.tensor([[2.0, 0.0, 10.0]], dtype=F64)
    p_grav = world_T_grav.inverse().transform(world_T_cam.transform(p_cam))
    torch.testing.assert_close(p_grav, torch.tensor([[2.0, 10.0, 0.0]], dtype=F64))


@given(angles, st.floats(-1.2, 1.2), st.floats(-0.3, 0.3), vec3)
def test_gravity_frame_follows_heading_and_ignores_tilt(yaw, pitch, roll, t):
    # camera rotated from "looking along x" by yaw about world z, then tilted (pitch about its x, roll about z)
    tilt = torch.tensor(euler_zyx(roll, 0.0, pitch))  # in camera axes: Rz(roll) Rx(pitch)
    R = rotation_z(torch.tensor(yaw, dtype=F64)) @ LOOK_ALONG_X @ tilt
    grav = gravity_frame(Pose3(R, torch.tensor(t, dtype=F64)))
    assert is_rotation(grav.R, tol=1e-9)
    torch.testing.assert_close(grav.R[:, 2], torch.tensor([0.0, 0, 1], dtype=F64))
    fwd = R[:, 2]
    horiz = fwd[:2] / fwd[:2].norm()
    torch.testing.assert_close(grav.R[:2, 1], horiz)  # +y_grav: optical axis on the ground
    torch.testing.assert_close(grav.R[:, 0], torch.linalg.cross(grav.R[:, 1], grav.R[:, 2]))  # right-handed


# --- is_rotation --------------------------------------------------------------------------------
def test_is_rotation():
    assert is_rotation(euler_zyx(0.3, -0.2, 1.0))
    assert is_rotation(np.stack([np.eye(3), euler_zyx(1, 1, 1)]))
    assert not is_rotation(1.01 * np.eye(3))
    assert not is_rotation(np.diag([1.0, 1.0, -1.0]))  # reflection
    assert not is_rotation(np.full((3, 3), np.nan))
