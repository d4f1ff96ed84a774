"""Rigid transforms in 3D and 2D, batched over leading dimensions, differentiable, in torch.

Naming: ``a_T_b`` maps coordinates in frame b to frame a, so ``a_T_b @ b_T_c == a_T_c`` and
``a_T_b.transform(p_b) == p_a``. World is gravity-aligned, z up, metres. Angles are radians.
A 2D pose keeps yaw (counter-clockwise about +z, from +x) and the xy translation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap angles (radians, any shape) to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def rotation_2d(angle: Tensor) -> Tensor:
    """(...) angles in radians -> (..., 2, 2) counter-clockwise rotation matrices."""
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def rotation_z(yaw: Tensor) -> Tensor:
    """(...) yaw in radians -> (..., 3, 3) rotation about +z."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    o, z = torch.ones_like(c), torch.zeros_like(c)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)


@dataclass
class Pose3:
    """Batched 3D rigid transform: ``R`` (..., 3, 3) rotation, ``t`` (..., 3) translation."""

    R: Tensor
    t: Tensor

    @classmethod
    def identity(cls, *batch: int, dtype: torch.dtype = torch.float32) -> Pose3:
        return cls(torch.eye(3, dtype=dtype).expand(*batch, 3, 3).clone(), torch.zeros(*batch, 3, dtype=dtype))

    @classmethod
    def from_matrix(cls, T: Tensor) -> Pose3:
        """(..., 4, 4) or (..., 3, 4) homogeneous matrix -> Pose3."""
        return cls(T[..., :3, :3], T[..., :3, 3])

    def matrix(self) -> Tensor:
        """(..., 4, 4) homogeneous matrix."""
        bottom = torch.zeros(*self.t.shape[:-1], 1, 4, dtype=self.t.dtype, device=self.t.device)
        bottom[..., 0, 3] = 1
        return torch.cat([torch.cat([self.R, self.t[..., None]], -1), bottom], -2)

    @property
    def shape(self) -> torch.Size:
        return self.t.shape[:-1]

    def __getitem__(self, idx) -> Pose3:
        return Pose3(self.R[idx], self.t[idx])

    def to(self, *args, **kwargs) -> Pose3:
        return Pose3(self.R.to(*args, **kwargs), self.t.to(*args, **kwargs))

    def inverse(self) -> Pose3:
        Rt = self.R.transpose(-1, -2)
        return Pose3(Rt, -(Rt @ self.t[..., None])[..., 0])

    def __matmul__(self, other: Pose3) -> Pose3:
        """Composition ``self @ other`` (apply ``other`` first)."""
        return Pose3(self.R @ other.R, (self.R @ other.t[..., None])[..., 0] + self.t)

    def transform(self, p: Tensor) -> Tensor:
        """Apply to points ``p`` (..., N, 3) in the source frame; the pose batch broadcasts over N."""
        return torch.einsum("...ij,...nj->...ni", self.R, p) + self.t[..., None, :]

    def yaw(self) -> Tensor:
        """(...) heading of the rotated +x axis about +z: atan2(R10, R00)."""
        return torch.atan2(self.R[..., 1, 0], self.R[..., 0, 0])

    def to_pose2(self) -> Pose2:
        """Keep yaw and xy; drop roll, pitch and z."""
        return Pose2(self.yaw(), self.t[..., :2])

    def error(self, other: Pose3) -> tuple[Tensor, Tensor]:
        """(translation error in metres, rotation angle error in degrees) between two poses, each (...)."""
        R = self.R.transpose(-1, -2) @ other.R
        # atan2(sin, cos) of the relative rotation: accurate near 0 and 180 degrees (arccos is not).
        cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
        w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
        angle = torch.atan2(w.norm(dim=-1) / 2, cos)
        return (self.t - other.t).norm(dim=-1), torch.rad2deg(angle)


@dataclass
class Pose2:
    """Batched 2D rigid transform: ``angle`` (...) radians counter-clockwise, ``t`` (..., 2) metres."""

    angle: Tensor
    t: Tensor

    @classmethod
    def identity(cls, *batch: int, dtype: torch.dtype = torch.float32) -> Pose2:
        return cls(torch.zeros(batch, dtype=dtype), torch.zeros(*batch, 2, dtype=dtype))

    @classmethod
    def from_xy_angle(cls, x: float, y: float, angle: float, dtype: torch.dtype = torch.float32) -> Pose2:
        return cls(torch.tensor(angle, dtype=dtype), torch.tensor([x, y], dtype=dtype))

    @classmethod
    def from_matrix(cls, T: Tensor) -> Pose2:
        """(..., 3, 3) homogeneous 2D matrix -> Pose2."""
        return cls(torch.atan2(T[..., 1, 0], T[..., 0, 0]), T[..., :2, 2])

    def matrix(self) -> Tensor:
        """(..., 3, 3) homogeneous matrix."""
        bottom = torch.zeros(*self.t.shape[:-1], 1, 3, dtype=self.t.dtype, device=self.t.device)
        bottom[..., 0, 2] = 1
        return torch.cat([torch.cat([self.R, self.t[..., None]], -1), bottom], -2)

    @property
    def R(self) -> Tensor:
        return rotation_2d(self.angle)

    @property
    def shape(self) -> torch.Size:
        return self.angle.shape

    def __getitem__(self, idx) -> Pose2:
        return Pose2(self.angle[idx], self.t[idx])

    def to(self, *args, **kwargs) -> Pose2:
        return Pose2(self.angle.to(*args, **kwargs), self.t.to(*args, **kwargs))

    def inverse(self) -> Pose2:
        return Pose2(-self.angle, -(rotation_2d(-self.angle) @ self.t[..., None])[..., 0])

    def __matmul__(self, other: Pose2) -> Pose2:
        """Composition ``self @ other`` (apply ``other`` first); the angle is wrapped to [-pi, pi)."""
        return Pose2(wrap_angle(self.angle + other.angle), (self.R @ other.t[..., None])[..., 0] + self.t)

    def transform(self, p: Tensor) -> Tensor:
        """Apply to points ``p`` (..., N, 2); the pose batch broadcasts over N."""
        return torch.einsum("...ij,...nj->...ni", self.R, p) + self.t[..., None, :]

    def to_pose3(self, z: float = 0.0) -> Pose3:
        t = torch.cat([self.t, torch.full_like(self.t[..., :1], z)], -1)
        return Pose3(rotation_z(self.angle), t)

    def error(self, other: Pose2) -> tuple[Tensor, Tensor]:
        """(translation error in metres, |yaw difference| in degrees folded to [0, 180]), each (...)."""
        dr = wrap_angle(self.angle - other.angle).abs()
        return (self.t - other.t).norm(dim=-1), torch.rad2deg(dr)


def gravity_frame(world_T_cam: Pose3) -> Pose3:
    """Gravity-aligned frame of an OpenCV camera (x right, y down, z forward).

    Returns ``world_T_grav``: origin at the camera centre, z up (world), +y along the optical axis
    projected onto the horizontal plane, +x to the camera's right. Query BEVs live in this frame.
    """
    fwd = world_T_cam.R[..., :, 2]  # optical axis in world
    heading = torch.atan2(fwd[..., 1], fwd[..., 0])  # direction of +y_grav
    return Pose3(rotation_z(heading - math.pi / 2), world_T_cam.t)


def is_rotation(R, tol: float = 1e-4) -> bool:
    """True if every (..., 3, 3) matrix (tensor or array) is orthonormal with det +1 within ``tol``."""
    R = torch.as_tensor(R, dtype=torch.float64)
    eye = torch.eye(R.shape[-1], dtype=torch.float64)
    ortho = (R @ R.transpose(-1, -2) - eye).abs().amax() <= tol
    return bool(ortho and (torch.linalg.det(R) - 1).abs().amax() <= tol)
