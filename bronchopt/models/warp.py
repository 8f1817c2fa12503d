"""Depth-based warping of a feature map from the view it was rendered at into another view.

The pose network compares the RGB frame's features `F_I` with the features `F_d` of a depth map
rendered at a pose `T_world_src`. Where the network currently believes the frame's camera to be,
`T_world_tgt`, differs from the render pose, `F_d` is first moved into that view (paper Sec. 2.3):

    p_tgt ~ pi(T_tgt_src pi^-1(p_src, d(p_src))),   F_d^w(p_tgt) = F_d(p_src)

with `T_tgt_src = T_src_tgt^-1` and `T_src_tgt = T_world_src^-1 T_world_tgt` (the target camera in the
source camera's frame). This is a *forward* map: every source pixel with depth lands somewhere in the
target. Splatting the features themselves along it leaves holes wherever the target view magnifies
the source (the camera moving forward) and is not the identity at zero motion unless each feature cell
holds one point. So the warp splats the map's *inverse flow* instead and then samples `F_d` with it:

1. Source points: the depth is pooled to a grid `supersample` times finer than the feature grid (the
   mean of the valid depths in each cell), back-projected with intrinsics scaled to that grid
   (`Camera.resized`), moved into the target camera, and projected with the feature-grid intrinsics.
2. Each point's flow `p_tgt - p_src` (feature-grid pixels) is splatted bilinearly onto the target
   feature grid, weighted by a soft z-buffer `exp(-z_sharpness (z - z_min) / z_mean)` (per image, target
   z-depth) so that a near surface hides a far one. The weighted mean is the flow arriving at each target
   cell; the cell samples `F_d` at `p_tgt - flow` with `grid_sample` (bilinear).
3. A target cell is valid where enough points arrived (`min_coverage`, relative to the density at zero
   motion) and it samples the source where the source had depth.

With the identity pose every flow is exactly 0, so every cell samples its own centre: the identity
warp. The mean arriving flow is the inverse flow at the cell to first order; where the map is not a
translation (rotation, magnification) a cell reached from one side only, at the border of the overlap,
is off by up to half a cell, interior cells by a few hundredths. A fronto-parallel plane at depth Z and
a target camera moved by `t_x` (mm) shifts the features by `-fx' t_x / Z` cells, `fx'` the feature-grid
focal length. The result is differentiable w.r.t. the features (`grid_sample`) and, through the flow,
w.r.t. the pose and depth almost everywhere; the pose network detaches the pose between steps, so only
the feature gradient is used there. The geometry runs in at least float32 with autocast off.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from bronchopt.geometry.camera import Camera, backproject, project
from bronchopt.geometry.se3 import inverse, transform_points

__all__ = ["WarpConfig", "WarpResult", "warp_features", "relative_pose", "pool_depth", "pixel_to_grid"]

# A target z-depth below this (mm) counts as behind the camera: the point is dropped.
_MIN_Z = 1e-3


@dataclass(frozen=True)
class WarpConfig:
    """Settings of `warp_features`."""

    supersample: int = 2
    """source points per feature cell along each axis (s x s per cell); more fills magnified regions."""
    z_sharpness: float = 8.0
    """soft z-buffer strength: a point `z_mean / z_sharpness` mm farther weighs e times less."""
    min_coverage: float = 0.05
    """a target cell is valid when the splatted bilinear weight it received, divided by the weight at
    zero motion (s^2), is at least this; 0.05 tolerates magnifications of about 4 at s = 2."""

    def __post_init__(self) -> None:
        if self.supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {self.supersample}")
        if self.z_sharpness < 0 or not 0.0 < self.min_coverage <= 1.0:
            raise ValueError("z_sharpness must be >= 0 and min_coverage in (0, 1]")



@dataclass(frozen=True)
class WarpResult:
    """Result of `warp_features`.

    Attributes:
        features: (B, C, h, w) the source features seen from the target view; 0 where not valid.
        valid: (B, 1, h, w) bool, the cell sees surface that the source view saw.
        coords: (B, h, w, 2) where each target cell sampled the source grid, (u, v) feature-grid pixels.
        coverage: (B, 1, h, w) splatted bilinear weight relative to the zero-motion density (about 1
            where the views overlap at equal scale).
    """

    features: torch.Tensor
    valid: torch.Tensor
    coords: torch.Tensor
    coverage: torch.Tensor


def relative_pose(T_world_src: torch.Tensor, T_world_tgt: torch.Tensor) -> torch.Tensor:
    """`T_src_tgt = T_world_src^-1 T_world_tgt (..., 4, 4)`: the target camera in the source camera frame."""
    return inverse(T_world_src) @ T_world_tgt


def pixel_to_grid(uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Pixel coordinates `(..., 2)` (centres at integers) -> `grid_sample` coordinates for
    `align_corners=False`, where -1 and 1 are the outer edges of the border pixels."""
    scale = torch.tensor([2.0 / width, 2.0 / height], dtype=uv.dtype, device=uv.device)
    return (uv + 0.5) * scale - 1.0


def pool_depth(depth: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of the valid depths in each cell of a `height x width` grid.

    depth: (B, H, W) mm, 0 (or non-finite) where there is no surface -> (depth (B, h, w) mm, valid
    (B, h, w) bool); a cell is valid where any of its pixels is.
    """
    ok = torch.isfinite(depth) & (depth > 0)
    d = torch.where(ok, depth, torch.zeros_like(depth))[:, None]
    m = ok.to(d.dtype)[:, None]
    if d.shape[-2:] != (height, width):
        d = F.adaptive_avg_pool2d(d, (height, width))
        m = F.adaptive_avg_pool2d(m, (height, width))
    valid = m[:, 0] > 0
    return torch.where(valid, d[:, 0] / m[:, 0].clamp_min(1e-12), torch.zeros_like(d[:, 0])), valid


def warp_features(
    features: torch.Tensor,
    depth: torch.Tensor,
    T_src_tgt: torch.Tensor,
    camera: Camera,
    config: WarpConfig = WarpConfig(),
) -> WarpResult:
    """Warp a feature map from the view its depth was rendered at (source) into a target view.

    Args:
        features: (B, C, h, w) features of the source view (e.g. the encoder's `F_d`).
        depth: (B, H, W) or (B, 1, H, W) z-depth of the source view in mm, 0 where there is no surface.
        T_src_tgt: (B, 4, 4) or (4, 4) target camera in the source camera frame (`relative_pose`), mm.
        camera: intrinsics of the `H x W` depth image; those of the feature grid follow by
            `Camera.resized(w, h)`, so the feature map must cover the image (e.g. a ViT's patch grid).
        config: supersampling, soft z-buffer and coverage threshold.
    Returns:
        `WarpResult` with features (B, C, h, w) in the target view.
    """
    if features.ndim != 4:
        raise ValueError(f"features must be (B, C, h, w), got shape {tuple(features.shape)}")
    if depth.ndim == 4 and depth.shape[1] == 1:
        depth = depth[:, 0]
    B, C, h, w = features.shape
    if depth.ndim != 3 or depth.shape[0] != B or depth.shape[-2:] != (camera.height, camera.width):
        raise ValueError(f"depth must be ({B}, {camera.height}, {camera.width}) to match the features and "
                         f"camera, got shape {tuple(depth.shape)}")
    if T_src_tgt.shape == (4, 4):
        T_src_tgt = T_src_tgt.expand(B, 4, 4)
    if T_src_tgt.shape != (B, 4, 4):
        raise ValueError(f"T_src_tgt must be (4, 4) or ({B}, 4, 4), got {tuple(T_src_tgt.shape)}")
    with torch.autocast(features.device.type, enabled=False):
        # Geometry in at least float32 (bf16 pixel coordinates would be off by a tenth of a cell).
        dtype, dev = torch.promote_types(features.dtype, torch.float32), features.device
        s = config.supersample
        cam_pts, cam_feat = camera.resized(s * w, s * h), camera.resized(w, h)

        # 1. Source points on the supersampled grid, in the source and the target camera.
        z_src, ok = pool_depth(depth.to(dtype), s * h, s * w)  # (B, sh, sw)
        uv = cam_pts.pixel_grid(dtype, dev).expand(B, -1, -1, -1)  # (B, sh, sw, 2)
        P_src = backproject(uv, z_src, cam_pts).reshape(B, -1, 3)  # (B, N, 3) mm
        P_tgt = transform_points(inverse(T_src_tgt.to(dtype)), P_src)
        z_tgt = P_tgt[..., 2]
        ok = ok.reshape(B, -1) & (z_tgt > _MIN_Z)
        safe = lambda P: torch.where(ok[..., None], P, torch.ones_like(P))  # noqa: E731 - finite projections
        # Projecting the untransformed points with the same function makes the flow exactly 0 at identity.
        uv_src = project(safe(P_src), cam_feat)  # (B, N, 2) feature-grid pixels
        uv_tgt = project(safe(P_tgt), cam_feat)
        flow = uv_tgt - uv_src

        # 2. Splat the flow bilinearly with soft z-buffer weights.
        okf = ok.to(dtype)
        z_valid = torch.where(ok, z_tgt, torch.full_like(z_tgt, float("inf")))
        z_min = z_valid.min(dim=1, keepdim=True).values.detach()
        z_mean = ((z_tgt * okf).sum(1, keepdim=True) / okf.sum(1, keepdim=True).clamp_min(1.0)).detach()
        z_min = torch.where(torch.isfinite(z_min), z_min, torch.zeros_like(z_min))
        zw = torch.exp(-config.z_sharpness * (torch.where(ok, z_tgt, z_min) - z_min) / z_mean.clamp_min(1e-6))
        x0 = torch.floor(uv_tgt[..., 0].detach())
        y0 = torch.floor(uv_tgt[..., 1].detach())
        fx, fy = uv_tgt[..., 0] - x0, uv_tgt[..., 1] - y0
        acc = torch.zeros(B * h * w, 4, dtype=dtype, device=dev)
        batch_offset = (torch.arange(B, device=dev) * (h * w))[:, None]
        corners = ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy))
        for dx, dy, bw in corners:
            xi, yi = x0 + dx, y0 + dy
            inside = ok & (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
            bw = torch.where(inside, bw, torch.zeros_like(bw))
            idx = torch.where(inside, yi * w + xi, torch.zeros_like(xi)).long() + batch_offset
            wz = bw * zw
            vals = torch.stack([bw, wz, wz * flow[..., 0], wz * flow[..., 1]], dim=-1)  # (B, N, 4)
            acc = acc.index_add(0, idx.reshape(-1), vals.reshape(-1, 4))
        acc = acc.reshape(B, h, w, 4)
        coverage = acc[..., 0] / float(s * s)
        wz_sum = acc[..., 1]
        covered = (coverage >= config.min_coverage) & (wz_sum > 0)
        mean_flow = acc[..., 2:] / torch.where(covered, wz_sum, torch.ones_like(wz_sum))[..., None]
        mean_flow = torch.where(covered[..., None], mean_flow, torch.zeros_like(mean_flow))

        # 3. Sample the source features where the arriving flow came from.
        coords = cam_feat.pixel_grid(dtype, dev) - mean_flow  # (B, h, w, 2)
        grid = pixel_to_grid(coords, w, h)
        sampled = F.grid_sample(features, grid.to(features.dtype), mode="bilinear", padding_mode="border",
                                align_corners=False)
        src_valid = pool_depth(depth.to(dtype), h, w)[1].to(dtype)[:, None]
        seen = F.grid_sample(src_valid, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        valid = (covered[:, None] & (seen > 0.5)).detach()
    return WarpResult(
        features=torch.where(valid, sampled, torch.zeros_like(sampled)),
        valid=valid,
        coords=coords,
        coverage=coverage[:, None],
    )
