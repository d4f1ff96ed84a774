"""Camera models (OpenCV axes: x right, y down, z forward), batched and differentiable.

Pixel convention: (0, 0) is the top-left CORNER of the top-left pixel, so pixel centres are at
half-integers and a feature map of stride s is described exactly by dividing size, f and c by s.
(An OpenCV K matrix, whose pixel centres are integers, converts by adding 0.5 to cx and cy.)

Models:
- ``pinhole``: radial-tangential distortion, OpenCV order ``dist = [k1, k2, p1, p2, k3]``.
- ``fisheye``: equidistant Kannala-Brandt as OpenCV's fisheye module, ``dist = [k1, k2, k3, k4]``,
  theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor

MODELS = {"pinhole": 5, "fisheye": 4}  # model -> number of distortion coefficients
EPS_Z = 1e-3


@dataclass
class Camera:
    """A batch of cameras of one model.

    size (..., 2) [width, height] pixels; f (..., 2) [fx, fy]; c (..., 2) [cx, cy] (corner
    convention); dist (..., K) distortion; max_fov (...) full field of view in radians (points whose
    angle to the optical axis exceeds max_fov/2 are invalid).
    """

    model: str
    size: Tensor
    f: Tensor
    c: Tensor
    dist: Tensor
    max_fov: Tensor

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"unknown camera model {self.model!r}; expected one of {sorted(MODELS)}")
        if self.dist.shape[-1] != MODELS[self.model]:
            raise ValueError(f"{self.model} needs {MODELS[self.model]} distortion coefficients")

    @classmethod
    def create(
        cls,
        model: str,
        width: float,
        height: float,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        dist: list[float] | None = None,
        max_fov_deg: float | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> Camera:
        """One camera from plain numbers; ``max_fov_deg`` defaults to 179 (fisheye) or 170 (pinhole)."""
        if model not in MODELS:
            raise ValueError(f"unknown camera model {model!r}; expected one of {sorted(MODELS)}")
        dist = [0.0] * MODELS[model] if dist is None else list(dist)
        fov = max_fov_deg if max_fov_deg is not None else (179.0 if model == "fisheye" else 170.0)
        t = lambda v: torch.tensor(v, dtype=dtype)  # noqa: E731
        return cls(model, t([width, height]), t([fx, fy]), t([cx, cy]), t(dist), t(math.radians(fov)))

    @classmethod
    def stack(cls, cams: list[Camera]) -> Camera:
        """Stack single cameras of one model into a batch of shape (len(cams),)."""
        models = {c.model for c in cams}
        if len(models) != 1:
            raise ValueError(f"cannot stack camera models {sorted(models)}")
        return cls(
            cams[0].model,
            *(torch.stack([getattr(c, k) for c in cams]) for k in ("size", "f", "c", "dist", "max_fov")),
        )

    @property
    def shape(self) -> torch.Size:
        return self.size.shape[:-1]

    def __getitem__(self, idx) -> Camera:
        return replace(self, **{k: getattr(self, k)[idx] for k in ("size", "f", "c", "dist", "max_fov")})

    def to(self, *args, **kwargs) -> Camera:
        return replace(self, **{k: getattr(self, k).to(*args, **kwargs) for k in ("size", "f", "c", "dist", "max_fov")})

    def scale(self, s: float) -> Camera:
        """The camera of a feature map with stride ``s`` (size, f and c divided by s)."""
        return replace(self, size=self.size / s, f=self.f / s, c=self.c / s)

    # --- distortion on normalized coordinates (..., N, 2) ---------------------------------------
    def distort(self, xy: Tensor) -> Tensor:
        """Undistorted normalized coordinates (x/z, y/z) -> distorted ones, (..., N, 2)."""
        d = self.dist[..., None, :]
        x, y = xy[..., 0], xy[..., 1]
        if self.model == "pinhole":
            k1, k2, p1, p2, k3 = d.unbind(-1)
            r2 = x * x + y * y
            rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            return torch.stack([xd, yd], -1)
        r = xy.norm(dim=-1)
        theta = torch.atan(r)
        scale = self._fisheye_theta_d(theta) / r.clamp_min(1e-12)
        scale = torch.where(r < 1e-9, torch.ones_like(scale), scale)
        return xy * scale[..., None]

    def _fisheye_theta_d(self, theta: Tensor) -> Tensor:
        k1, k2, k3, k4 = self.dist[..., None, :].unbind(-1)
        t2 = theta * theta
        return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def undistort(self, xy_d: Tensor, iters: int = 20) -> Tensor:
        """Inverse of :meth:`distort` by Newton's method, (..., N, 2)."""
        if self.model == "fisheye":
            k1, k2, k3, k4 = self.dist[..., None, :].unbind(-1)
            rd = xy_d.norm(dim=-1)
            theta = rd.clone()
            for _ in range(iters):
                t2 = theta * theta
                g = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - rd
                dg = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
                theta = (theta - g / dg).clamp(0, math.pi / 2 - 1e-6)
            scale = torch.tan(theta) / rd.clamp_min(1e-12)
            scale = torch.where(rd < 1e-9, torch.ones_like(scale), scale)
            return xy_d * scale[..., None]
        k1, k2, p1, p2, k3 = self.dist[..., None, :].unbind(-1)
        x, y = xy_d[..., 0].clone(), xy_d[..., 1].clone()
        for _ in range(iters):
            r2 = x * x + y * y
            rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d rad / d r2
            fx = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xy_d[..., 0]
            fy = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - xy_d[..., 1]
            a = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
            b = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
            d = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
            det = a * d - b * b
            x, y = x - (d * fx - b * fy) / det, y - (a * fy - b * fx) / det
        return torch.stack([x, y], -1)

    # --- projection -------------------------------------------------------------------------
    def project(self, p_cam: Tensor) -> tuple[Tensor, Tensor]:
        """Points in the camera frame (..., N, 3) -> pixels (..., N, 2) and validity (..., N).

        Valid: in front (z > 1e-3), within max_fov/2 of the optical axis, inside [0, size).
        """
        z = p_cam[..., 2]
        front = z > EPS_Z
        xy = p_cam[..., :2] / torch.where(front, z, torch.ones_like(z))[..., None]
        angle = torch.atan2(p_cam[..., :2].norm(dim=-1), z)
        uv = self.distort(xy) * self.f[..., None, :] + self.c[..., None, :]
        size = self.size[..., None, :]
        inside = ((uv >= 0) & (uv < size)).all(-1)
        valid = front & inside & (angle < self.max_fov[..., None] / 2)
        return uv, valid

    def unproject(self, uv: Tensor) -> Tensor:
        """Pixels (..., N, 2) -> rays (..., N, 3) in the camera frame with z = 1."""
        xy_d = (uv - self.c[..., None, :]) / self.f[..., None, :]
        xy = self.undistort(xy_d)
        return torch.cat([xy, torch.ones_like(xy[..., :1])], -1)

    def pixel_centers(self) -> Tensor:
        """(H*W, 2) centres of all pixels of a single camera, row-major (v, then u)."""
        w, h = (int(round(float(v))) for v in self.size.reshape(-1, 2)[0])
        v, u = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        return torch.stack([u, v], -1).reshape(-1, 2).to(self.f.dtype) + 0.5
