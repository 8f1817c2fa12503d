"""Depth maps differentiable w.r.t. the camera pose, by re-intersecting Embree's hit triangles in torch.

Embree (no gradients) finds which triangle each pixel's ray hits; torch then recomputes the hit with
that triangle's plane held fixed (DESIGN §8). For a pixel with camera-frame ray `d_c = [x, y, 1]`, pose
`T_world_cam = [R, o]` and hit plane `n . p = c` (world, `c = n . p0`):

    depth = t = (c - n . o) / (n . R d_c)

This is the exact z-depth (rays have z = 1) and its gradient w.r.t. `R` and `o` is exact wherever the
hit triangle does not change; occlusion edges and triangle switches give no gradient.

The per-pixel Jacobian for a right (camera-frame) perturbation `T exp(xi)`, `xi = [v, omega]` at
`xi = 0`, follows from the plane in the camera frame, `n_c = R^T n`, `p = depth * d_c`:

    d depth / d v     = -n_c / (n_c . d_c)
    d depth / d omega = (n_c x p) / (n_c . d_c)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import trimesh

from bronchopt.geometry.camera import Camera
from bronchopt.render.raycast import Raycaster


@dataclass(frozen=True)
class DepthResult:
    """A depth map that carries gradients to the pose it was rendered from.

    Attributes:
        depth: (B, H, W) z-depth in mm, the pose's dtype; 0 where `valid` is False.
        valid: (B, H, W) bool, the ray hit a triangle (at the pose Embree was cast from).
        tri_id: (B, H, W) int64 hit face index, -1 where not valid.
        jacobian: (B, H, W, 6) `d depth / d xi` for `T exp(xi)`, `xi = [v, omega]` (mm/mm, mm/rad),
            0 where not valid; None unless asked for.
    """

    depth: torch.Tensor
    valid: torch.Tensor
    tri_id: torch.Tensor
    jacobian: torch.Tensor | None = None


class DepthRenderer:
    """Differentiable z-depth of one mesh: Embree for visibility, torch for the hit distance.

    Args:
        source: a `Raycaster` (shared, not rebuilt) or a `trimesh.Trimesh` to build one from.
    """

    def __init__(self, source: Raycaster | trimesh.Trimesh) -> None:
        self.raycaster = source if isinstance(source, Raycaster) else Raycaster.from_mesh(source)
        rc = self.raycaster
        normals = torch.as_tensor(rc.face_normals, dtype=torch.float64)
        offsets = (normals * torch.as_tensor(rc.vertices[rc.faces[:, 0]])).sum(-1)
        # Plane rows [n, c] with n . p = c; a trailing row [0, 0, 1, 0] serves tri_id = -1 so that
        # misses gather finite values (they are masked to 0 afterwards).
        miss_row = torch.tensor([[0.0, 0.0, 1.0, 0.0]], dtype=torch.float64)
        self._planes64 = torch.cat([torch.cat([normals, offsets[:, None]], dim=1), miss_row])
        self._planes: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}
        self._rays: dict[tuple[Camera, torch.dtype, torch.device], torch.Tensor] = {}

    def planes(self, dtype: torch.dtype, device: torch.device | str = "cpu") -> torch.Tensor:
        """(F + 1, 4) rows `[n, c]` of each face's plane `n . p = c` (world mm); row F is for misses."""
        key = (dtype, torch.device(device))
        if key not in self._planes:
            with torch.inference_mode(False):  # a normal tensor even when first asked in inference mode
                self._planes[key] = self._planes64.to(dtype=dtype, device=key[1])
        return self._planes[key]

    def rays(self, camera: Camera, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        """(1, H*W, 3) camera-frame ray directions with z = 1 (cached per camera, dtype, device)."""
        key = (camera, dtype, torch.device(device))
        if key not in self._rays:
            # a normal tensor even when first asked in inference mode (a registration method's scoring
            # runs in it), so that a later call with autograd (the Adam refiner) can save it for backward
            with torch.inference_mode(False):
                rays = camera.ray_directions(dtype=torch.float64).reshape(1, -1, 3)
                self._rays[key] = rays.to(dtype=dtype, device=key[2])
        return self._rays[key]

    def __call__(
        self, T_world_cam: torch.Tensor, camera: Camera, with_jacobian: bool = False
    ) -> DepthResult:
        """Render depth at `T_world_cam (B, 4, 4)` (or (4, 4)) with gradients to the pose.

        Embree runs on the detached pose; the result's `depth` is differentiable w.r.t. `T_world_cam`.
        """
        T = _batch(T_world_cam)
        with torch.no_grad():
            hits = self.raycaster.cast(T.detach(), camera)
        return self.reintersect(T, camera, hits.tri_id.to(T.device), with_jacobian=with_jacobian)

    def reintersect(
        self,
        T_world_cam: torch.Tensor,
        camera: Camera,
        tri_id: torch.Tensor,
        with_jacobian: bool = False,
    ) -> DepthResult:
        """Depth of the given triangles along each pixel's ray, `(B, H, W)`, differentiable w.r.t. T.

        Args:
            T_world_cam: (B, 4, 4) or (4, 4) pose, float32 or float64.
            camera: intrinsics of the (H, W) image.
            tri_id: (B, H, W) int64 face per pixel, -1 for none (e.g. from `Raycaster.cast` at a nearby
                pose; keeping ids fixed over a few optimisation steps avoids re-casting).
            with_jacobian: also return the analytic `d depth / d xi` (B, H, W, 6).

        A pixel is valid where `tri_id >= 0` and its ray meets the plane in front of the camera
        (`depth > 0`); invalid pixels get depth 0 and zero gradient.
        """
        T = _batch(T_world_cam)
        B, H, W = T.shape[0], camera.height, camera.width
        if tri_id.shape != (B, H, W):
            raise ValueError(f"tri_id must be {(B, H, W)}, got {tuple(tri_id.shape)}")
        planes = self.planes(T.dtype, T.device)
        idx = torch.where(tri_id >= 0, tri_id, planes.shape[0] - 1).reshape(B, H * W)
        plane = planes[idx]  # (B, HW, 4)
        n_world, c = plane[..., :3], plane[..., 3]
        R, o = T[:, :3, :3], T[:, :3, 3]
        rays = self.rays(camera, T.dtype, T.device)

        n_cam = n_world @ R  # rows R^T n
        denom = (n_cam * rays).sum(-1)
        numer = c - (n_world @ o[:, :, None]).squeeze(-1)
        valid = (tri_id.reshape(B, H * W) >= 0) & (denom.abs() > 1e-12)
        denom_safe = torch.where(valid, denom, torch.ones_like(denom))
        depth = numer / denom_safe
        valid = valid & (depth > 0)
        depth = torch.where(valid, depth, torch.zeros_like(depth))

        jacobian = None
        if with_jacobian:
            with torch.no_grad():
                inv = torch.where(valid, 1.0 / denom_safe, torch.zeros_like(denom_safe))[..., None]
                points = depth[..., None] * rays
                jacobian = torch.cat(
                    [-n_cam * inv, torch.linalg.cross(n_cam, points, dim=-1) * inv], dim=-1
                ).reshape(B, H, W, 6)
        return DepthResult(
            depth=depth.reshape(B, H, W),
            valid=valid.reshape(B, H, W),
            tri_id=torch.where(valid, tri_id.reshape(B, H * W), -1).reshape(B, H, W),
            jacobian=jacobian,
        )


def _batch(T: torch.Tensor) -> torch.Tensor:
    if not isinstance(T, torch.Tensor):
        raise TypeError(f"T_world_cam must be a torch tensor, got {type(T).__name__}")
    if T.shape == (4, 4):
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cam must be (4, 4) or (B, 4, 4), got {tuple(T.shape)}")
    if not T.is_floating_point():
        raise TypeError(f"T_world_cam must be floating point, got {T.dtype}")
    return T
