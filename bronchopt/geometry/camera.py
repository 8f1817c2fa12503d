"""Pinhole camera in the OpenCV convention (x right, y down, z forward), pixel centres at integers.

All lengths in mm, intrinsics in pixels. A `Camera` is a small frozen value; the tensor helpers take
`dtype`/`device` so the same camera serves float32 rendering and float64 gradient checks.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics for a `width x height` image.

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (pixel centres at integer coordinates).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")

    @property
    def K(self) -> torch.Tensor:
        """Intrinsic matrix, (3, 3) float64."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=torch.float64
        )

    def scaled(self, s: float) -> "Camera":
        """The camera for the image resized by factor `s`: f -> s*f, c -> s*(c + 0.5) - 0.5."""
        return Camera(
            width=int(round(self.width * s)),
            height=int(round(self.height * s)),
            fx=self.fx * s,
            fy=self.fy * s,
            cx=s * (self.cx + 0.5) - 0.5,
            cy=s * (self.cy + 0.5) - 0.5,
        )

    def resized(self, width: int, height: int) -> "Camera":
        """The camera for the image resized to `width x height` (per-axis scale factors)."""
        sx, sy = width / self.width, height / self.height
        return Camera(
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=sx * (self.cx + 0.5) - 0.5,
            cy=sy * (self.cy + 0.5) - 0.5,
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(
            width=int(d["width"]), height=int(d["height"]),
            fx=float(d["fx"]), fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
        )

    def pixel_grid(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """Pixel coordinates `(H, W, 2)` as (u, v) = (column, row)."""
        v, u = torch.meshgrid(
            torch.arange(self.height, dtype=dtype, device=device),
            torch.arange(self.width, dtype=dtype, device=device),
            indexing="ij",
        )
        return torch.stack([u, v], dim=-1)

    def ray_directions(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """Camera-frame ray directions `(H, W, 3)` with z = 1, so a ray parameter equals z-depth (mm)."""
        uv = self.pixel_grid(dtype, device)
        return backproject(uv, torch.ones(uv.shape[:-1], dtype=dtype, device=device), self)

    @property
    def fov_x(self) -> float:
        """Horizontal field of view in radians."""
        return 2.0 * math.atan2(self.width / 2.0, self.fx)


# A robotic bronchoscope at 200x200, about 84 degrees field of view (DESIGN §3).
DEFAULT_CAMERA = Camera(width=200, height=200, fx=110.21, fy=110.31, cx=100.58, cy=103.69)


def project(points_cam: torch.Tensor, camera: Camera) -> torch.Tensor:
    """Project camera-frame points `(..., 3)` mm to pixels `(..., 2)` (u, v). Points need z > 0."""
    z = points_cam[..., 2]
    u = camera.fx * points_cam[..., 0] / z + camera.cx
    v = camera.fy * points_cam[..., 1] / z + camera.cy
    return torch.stack([u, v], dim=-1)


def backproject(uv: torch.Tensor, depth: torch.Tensor, camera: Camera) -> torch.Tensor:
    """Lift pixels `(..., 2)` with z-depth `(...)` mm to camera-frame points `(..., 3)` mm."""
    x = (uv[..., 0] - camera.cx) / camera.fx * depth
    y = (uv[..., 1] - camera.cy) / camera.fy * depth
    return torch.stack([x, y, depth], dim=-1)
