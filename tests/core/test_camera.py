"""Camera models against hand-computed pixels, OpenCV's own projection, and their own inverses."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from snapseg.geo.cameras import Camera

F64 = torch.float64


# --- strategies: realistic cameras ----------------------------------------------------------------
@st.composite
def pinhole_cameras(draw) -> Camera:
    """640x480, 65-49 deg horizontal FoV, distortion of ordinary lenses."""
    fx = draw(st.floats(700, 1000))
    return Camera.create(
        "pinhole",
        640,
        480,
        fx,
        fx * draw(st.floats(0.97, 1.03)),
        320 + draw(st.floats(-20, 20)),
        240 + draw(st.floats(-20, 20)),
        [
            draw(st.floats(-0.25, 0.25)),
            draw(st.floats(-0.05, 0.05)),
            draw(st.floats(-1e-3, 1e-3)),
            draw(st.floats(-1e-3, 1e-3)),
            draw(st.floats(-0.01, 0.01)),
        ],
        dtype=F64,
    )


@st.composite
def fisheye_cameras(draw) -> Camera:
    """800x800 equidistant fisheye, focal 200-300 px, mild Kannala-Brandt coefficients."""
    f = draw(st.floats(200, 300))
    return Camera.create(
        "fisheye",
        800,
        800,
        f,
        f * draw(st.floats(0.98, 1.02)),
        400 + draw(st.floats(-10, 10)),
        400 + draw(st.floats(-10, 10)),
        [
            draw(st.floats(-0.05, 0.05)),
            draw(st.floats(-0.01, 0.01)),
            draw(st.floats(-2e-3, 2e-3)),
            draw(st.floats(-2e-3, 2e-3)),
        ],
        dtype=F64,
    )


def opencv_K(cam: Camera) -> np.ndarray:
    """OpenCV K: pixel centres at integers, i.e. our corner-convention c minus 0.5."""
    (fx, fy), (cx, cy) = cam.f.tolist(), cam.c.tolist()
    return np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])


def rays_in_cone(seed: int, n: int, max_angle: float) -> torch.Tensor:
    """(n, 3) camera-frame points at angles up to ``max_angle`` from the optical axis, depth 0.5-50 m."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, max_angle, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    return torch.tensor(d * rng.uniform(0.5, 50, (n, 1)))


seeds = st.integers(0, 2**32 - 1)


# --- hand-computed projections --------------------------------------------------------------------
def test_pinhole_projection_by_hand():
    p = torch.tensor([[1.0, 2.0, 10.0]], dtype=F64)  # x/z = 0.1, y/z = 0.2
    plain = Camera.create("pinhole", 640, 480, 500, 400, 320, 240, dtype=F64)
    uv, valid = plain.project(p)
    torch.testing.assert_close(uv, torch.tensor([[370.0, 320.0]], dtype=F64))
    assert valid.tolist() == [True]
    # k1=0.1, k2=0.01, p1=0.001, p2=0.002, k3=0.001; r2 = 0.05
    #   radial = 1 + 0.1*0.05 + 0.01*0.05^2 + 0.001*0.05^3 = 1.005025125
    #   xd = 0.1*radial + 2*0.001*0.1*0.2 + 0.002*(0.05 + 2*0.01) = 0.1006825125
    #   yd = 0.2*radial + 0.001*(0.05 + 2*0.04) + 2*0.002*0.1*0.2 = 0.201215025
    dist = Camera.create("pinhole", 640, 480, 500, 400, 320, 240, [0.1, 0.01, 0.001, 0.002, 0.001], dtype=F64)
    uv, _ = dist.project(p)
    torch.testing.assert_close(uv, torch.tensor([[320 + 500 * 0.1006825125, 240 + 400 * 0.201215025]], dtype=F64))
    assert uv[0].tolist() == pytest.approx([370.34125625, 320.48601])


def test_fisheye_projection_by_hand():
    # 45 degrees off-axis in the x-z plane: theta = pi/4; theta_d = theta (1 + k1 theta^2)
    cam = Camera.create("fisheye", 800, 800, 300, 300, 400, 400, [0.1, 0.0, 0.0, 0.0], dtype=F64)
    uv, valid = cam.project(torch.tensor([[1.0, 0.0, 1.0], [0.0, 0.0, 5.0]], dtype=F64))
    theta_d = math.pi / 4 * (1 + 0.1 * (math.pi / 4) ** 2)  # 0.8338...
    torch.testing.assert_close(uv, torch.tensor([[400 + 300 * theta_d, 400.0], [400.0, 400.0]], dtype=F64))
    assert uv[0, 0].item() == pytest.approx(650.1535, abs=1e-3)
    assert valid.tolist() == [True, True]


def test_corner_pixel_convention():
    cam = Camera.create("pinhole", 4, 2, 1, 1, 2, 1, dtype=F64)
    centers = cam.pixel_centers()
    assert centers.shape == (8, 2)
    assert centers[:5].tolist() == [[0.5, 0.5], [1.5, 0.5], [2.5, 0.5], [3.5, 0.5], [0.5, 1.5]]
    # the principal point (2, 1) is the corner shared by four pixels; its ray is the optical axis
    torch.testing.assert_close(
        cam.unproject(torch.tensor([[2.0, 1.0]], dtype=F64)), torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    )


# --- against OpenCV ---------------------------------------------------------------------------------
@settings(max_examples=40)
@given(pinhole_cameras(), seeds)
def test_pinhole_matches_opencv(cam, seed):
    p = rays_in_cone(seed, 20, math.radians(25))
    uv, _ = cam.project(p)
    ref, _ = cv2.projectPoints(p.numpy()[:, None], np.zeros(3), np.zeros(3), opencv_K(cam), cam.dist.numpy())
    np.testing.assert_allclose(uv.numpy(), ref[:, 0] + 0.5, atol=1e-6, rtol=0)


@settings(max_examples=40)
@given(fisheye_cameras(), seeds)
def test_fisheye_matches_opencv(cam, seed):
    p = rays_in_cone(seed, 20, math.radians(85))
    uv, _ = cam.project(p)
    ref, _ = cv2.fisheye.projectPoints(p.numpy()[None], np.zeros(3), np.zeros(3), opencv_K(cam), cam.dist.numpy())
    np.testing.assert_allclose(uv.numpy(), ref[0] + 0.5, atol=1e-6, rtol=0)


# --- inverses -----------------------------------------------------------------------------------------
@given(pinhole_cameras(), seeds)
def test_pinhole_project_unproject_round_trip(cam, seed):
    rng = np.random.default_rng(seed)
    uv = torch.tensor(rng.uniform([0, 0], [640, 480], (50, 2)))
    uv2, valid = cam.project(cam.unproject(uv))
    np.testing.assert_allclose(uv2.numpy(), uv.numpy(), atol=1e-6, rtol=0)
    assert valid.all()
    p = rays_in_cone(seed, 20, math.radians(20))
    ray = cam.unproject(cam.project(p)[0])
    np.testing.assert_allclose(ray.numpy(), (p / p[:, 2:]).numpy(), atol=1e-8, rtol=0)


@given(fisheye_cameras(), seeds)
def test_fisheye_project_unproject_round_trip(cam, seed):
    rng = np.random.default_rng(seed)
    k1, k2, k3, k4 = cam.dist.tolist()
    t = math.radians(80)  # pixels of rays up to 80 deg off-axis (the model covers < 90 deg)
    theta_d_max = t * (1 + k1 * t**2 + k2 * t**4 + k3 * t**6 + k4 * t**8)
    r = float(cam.f.min()) * theta_d_max * np.sqrt(rng.uniform(0, 1, 50))
    phi = rng.uniform(-math.pi, math.pi, 50)
    uv = torch.tensor(np.stack([r * np.cos(phi), r * np.sin(phi)], -1)) + cam.c
    uv2, valid = cam.project(cam.unproject(uv))
    np.testing.assert_allclose(uv2.numpy(), uv.numpy(), atol=1e-6, rtol=0)
    assert torch.equal(valid, ((uv >= 0) & (uv < 800)).all(-1))
    p = rays_in_cone(seed, 20, math.radians(80))
    ray = cam.unproject(cam.project(p)[0])
    np.testing.assert_allclose(ray.numpy(), (p / p[:, 2:]).numpy(), rtol=1e-7, atol=1e-8)


# --- validity ---------------------------------------------------------------------------------------
def test_validity_front_inside_and_fov():
    cam = Camera.create("pinhole", 640, 480, 500, 500, 320, 240, dtype=F64)
    p = torch.tensor(
        [
            [0.0, 0.0, 5.0],  # centre: valid
            [0.0, 0.0, -5.0],  # behind
            [0.0, 0.0, 0.0],  # at the camera centre
            [-0.64, -0.48, 1.0],  # uv = (0, 0): top-left corner, inside
            [0.64, 0.0, 1.0],  # u = 640: just outside
            [0.0, 0.5, 1.0],  # v = 490: outside
        ],
        dtype=F64,
    )
    _, valid = cam.project(p)
    assert valid.tolist() == [True, False, False, True, False, False]
    narrow = Camera.create("pinhole", 4000, 4000, 500, 500, 2000, 2000, max_fov_deg=60, dtype=F64)
    deg = torch.tensor([20.0, 29.0, 31.0, 40.0], dtype=F64).deg2rad()
    q = torch.stack([torch.tan(deg), torch.zeros(4, dtype=F64), torch.ones(4, dtype=F64)], -1)
    _, valid = narrow.project(q)
    assert valid.tolist() == [True, True, False, False]


def test_fisheye_sees_wide_angles_that_pinhole_rejects():
    p = torch.tensor([[math.tan(math.radians(80)), 0.0, 1.0]], dtype=F64)  # 80 deg off-axis
    fish = Camera.create("fisheye", 800, 800, 250, 250, 400, 400, dtype=F64)
    pin = Camera.create("pinhole", 800, 800, 250, 250, 400, 400, max_fov_deg=120, dtype=F64)
    assert fish.project(p)[1].tolist() == [True]
    assert pin.project(p)[1].tolist() == [False]


# --- feature strides --------------------------------------------------------------------------------
@given(st.one_of(pinhole_cameras(), fisheye_cameras()), st.sampled_from([2.0, 4.0, 8.0, 3.5]), seeds)
def test_scaled_camera_projects_to_scaled_pixels(cam, s, seed):
    small = cam.scale(s)
    p = rays_in_cone(seed, 30, math.radians(30))
    uv, valid = cam.project(p)
    uv_s, valid_s = small.project(p)
    np.testing.assert_allclose(uv_s.numpy(), (uv / s).numpy(), rtol=1e-12, atol=1e-9)
    assert torch.equal(valid, valid_s)
    np.testing.assert_allclose(small.unproject(uv / s).numpy(), cam.unproject(uv).numpy(), atol=1e-9)


def test_scaled_pixel_centres_are_block_centres():
    cam = Camera.create("pinhole", 8, 4, 10, 10, 4, 2)
    centres = cam.scale(4).pixel_centers() * 4
    assert centres.tolist() == [[2.0, 2.0], [6.0, 2.0]]  # centres of the two 4x4 blocks


# --- batching, errors, gradients ----------------------------------------------------------------------
def test_stacked_cameras_project_each_batch_element():
    a = Camera.create("pinhole", 640, 480, 500, 500, 320, 240, [0.1, 0, 0, 0, 0], dtype=F64)
    b = Camera.create("pinhole", 320, 240, 250, 240, 160, 120, [-0.1, 0, 0, 0, 0], dtype=F64)
    both = Camera.stack([a, b])
    assert both.shape == (2,) and both[1].shape == ()
    p = rays_in_cone(1, 12, 0.5).reshape(2, 6, 3)
    uv, valid = both.project(p)
    assert uv.shape == (2, 6, 2) and valid.shape == (2, 6)
    for i, cam in enumerate((a, b)):
        torch.testing.assert_close(uv[i], cam.project(p[i])[0])
    torch.testing.assert_close(both.unproject(uv), torch.stack([a.unproject(uv[0]), b.unproject(uv[1])]))


def test_camera_errors():
    with pytest.raises(ValueError, match="unknown camera model"):
        Camera.create("orthographic", 10, 10, 1, 1, 5, 5)
    with pytest.raises(ValueError, match="5 distortion"):
        Camera.create("pinhole", 10, 10, 1, 1, 5, 5, [0.1])
    with pytest.raises(ValueError, match="cannot stack"):
        Camera.stack([Camera.create("pinhole", 10, 10, 1, 1, 5, 5), Camera.create("fisheye", 10, 10, 1, 1, 5, 5)])


def test_projection_is_differentiable():
    cam = Camera.create("pinhole", 640, 480, 500, 500, 320, 240, [0.1, -0.02, 1e-3, 1e-3, 0.0], dtype=F64)
    fish = Camera.create("fisheye", 800, 800, 250, 250, 400, 400, [0.05, 0.01, 0, 0], dtype=F64)
    p = rays_in_cone(2, 5, 0.6).requires_grad_()
    assert torch.autograd.gradcheck(lambda p: cam.project(p)[0], (p,))
    assert torch.autograd.gradcheck(lambda p: fish.project(p)[0], (p,))
