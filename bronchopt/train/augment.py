"""Image augmentations for contrastive training: pure functions on batched tensors, plain torch.

Every random function takes an explicit `torch.Generator` (on the CPU; the draws are moved to the
tensor's device), draws one set of parameters per image and never edits its input. How many numbers
it draws does not depend on the continuous strengths (ranges, sigma, amplitude), so a strength of 0
keeps the rest of a run's random stream unchanged. At zero strength each is the identity (up to
float rounding where it resamples).

    rgb (B, 3, H, W) in [0, 1]:  photometric_jitter -> gaussian_blur -> elastic_deform -> coarse_dropout
    depth (B, H, W) mm, 0 = no surface:  filter_depth(depth, blur or warp), coarse_dropout on depth[:, None]
    a pose's RGB and depth together:  random_dihedral(rgb, depth, generator=g)

- `photometric_jitter`: per image `x' = clamp(gain * (m + c (x - m)), 0, 1) ** gamma` with `m` the
  image's mean grey level; gain, contrast `c` and gamma log-uniform in their ranges.
- `gaussian_blur`: per image sigma uniform in [0, sigma_max] px, separable kernel of radius
  `ceil(3 sigma_max)`, edges replicated.
- `elastic_deform`: a displacement field `u(p)` (px) that is a `grid x grid` lattice of N(0, amplitude²)
  vectors upsampled bicubically to the image, so it is smooth at the scale of `H / grid`; the output
  is `x(p + u(p))` (bilinear, edges reflected).
- `coarse_dropout`: per image 0..max_boxes rectangles with sides uniform in `size` (fractions of the
  image side), filled with the image's per-channel mean or a constant.
- `filter_depth`: a linear filter or resampling on a depth map with holes, as normalised convolution:
  `op` on `[d v, v]` (v: 1 where there is a surface), `d' = op(d v) / op(v)` where `op(v) > 1/2`, else 0,
  so no surface pixel bleeds its 0 into its neighbours.
- `dihedral`, `random_dihedral`: the 8 flips and quarter turns of the square (the camera rolls freely
  in the airway); `random_dihedral` applies the same one to image `i` of every tensor it is given.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
import torch.nn.functional as F

from bronchopt.images import dihedral  # noqa: F401  (re-exported: the group lives with the images)

__all__ = [
    "photometric_jitter",
    "gaussian_blur",
    "elastic_deform",
    "coarse_dropout",
    "filter_depth",
    "dihedral",
    "random_dihedral",
]


def _log_uniform(generator: torch.Generator, bounds: tuple[float, float], *shape: int) -> torch.Tensor:
    lo, hi = bounds
    u = torch.rand(*shape, generator=generator)
    return torch.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))


def _check_images(x: torch.Tensor, name: str = "x") -> None:
    if x.ndim != 4:
        raise ValueError(f"{name} must be (B, C, H, W), got shape {tuple(x.shape)}")


def photometric_jitter(rgb: torch.Tensor, generator: torch.Generator, gain: tuple[float, float] = (0.7, 1.3),
                       contrast: tuple[float, float] = (0.7, 1.3), gamma: tuple[float, float] = (0.75, 1.33)
                       ) -> torch.Tensor:
    """Brightness, contrast and gamma jitter.

    Args:
        rgb: (B, 3, H, W) float in [0, 1].
        gain, contrast, gamma: (lo, hi) positive ranges, each drawn log-uniformly per image; (1, 1) = off.
    Returns:
        (B, 3, H, W) in [0, 1].
    """
    _check_images(rgb, "rgb")
    B = rgb.shape[0]
    g = _log_uniform(generator, gain, B, 1, 1, 1).to(rgb.device, rgb.dtype)
    c = _log_uniform(generator, contrast, B, 1, 1, 1).to(rgb.device, rgb.dtype)
    e = _log_uniform(generator, gamma, B, 1, 1, 1).to(rgb.device, rgb.dtype)
    m = rgb.mean(dim=(1, 2, 3), keepdim=True)
    return (g * (m + c * (rgb - m))).clamp(0.0, 1.0) ** e


def gaussian_blur(x: torch.Tensor, generator: torch.Generator, sigma_max: float) -> torch.Tensor:
    """Gaussian blur with a random sigma per image (the same for all of its channels).

    Args:
        x: (B, C, H, W) float.
        sigma_max: sigma drawn uniformly in [0, sigma_max] px per image; 0 = off.
    Returns:
        (B, C, H, W).
    """
    _check_images(x)
    if sigma_max < 0:
        raise ValueError(f"sigma_max must not be negative, got {sigma_max}")
    B, C, H, W = x.shape
    sigma = torch.rand(B, generator=generator) * sigma_max
    r = math.ceil(3.0 * sigma_max)
    t = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (t[None] / sigma.clamp_min(1e-4)[:, None]) ** 2)  # sigma -> 0: a unit impulse
    k = (k / k.sum(dim=1, keepdim=True)).repeat_interleave(C, dim=0).to(x.device, x.dtype)  # (B*C, 2r+1)
    y = F.pad(x.reshape(1, B * C, H, W), (r, r, r, r), mode="replicate")
    y = F.conv2d(y, k[:, None, None, :], groups=B * C)
    y = F.conv2d(y, k[:, None, :, None], groups=B * C)
    return y.reshape(B, C, H, W)


def elastic_deform(x: torch.Tensor, generator: torch.Generator, amplitude: float, grid: int = 4) -> torch.Tensor:
    """Smooth random warp (the same field for all channels of an image).

    Args:
        x: (B, C, H, W) float.
        amplitude: standard deviation (px) of the displacement at the lattice points; 0 = off.
        grid: lattice points per side (>= 2); the field varies on the scale of `H / grid`.
    Returns:
        (B, C, H, W): `x(p + u(p))`, bilinear, edges reflected.
    """
    _check_images(x)
    if amplitude < 0 or grid < 2:
        raise ValueError(f"elastic_deform needs amplitude >= 0 and grid >= 2, got {amplitude} and {grid}")
    B, _, H, W = x.shape
    coarse = torch.randn(B, 2, grid, grid, generator=generator) * amplitude
    u = F.interpolate(coarse, size=(H, W), mode="bicubic", align_corners=True).to(x.device)  # (B, 2, H, W) px
    ys = (torch.arange(H, device=x.device, dtype=torch.float32) + 0.5) * (2.0 / H) - 1.0
    xs = (torch.arange(W, device=x.device, dtype=torch.float32) + 0.5) * (2.0 / W) - 1.0
    base_y, base_x = torch.meshgrid(ys, xs, indexing="ij")
    sample = torch.stack([base_x + u[:, 0] * (2.0 / W), base_y + u[:, 1] * (2.0 / H)], dim=-1)  # (B, H, W, 2)
    return F.grid_sample(x, sample.to(x.dtype), mode="bilinear", padding_mode="reflection", align_corners=False)


def coarse_dropout(x: torch.Tensor, generator: torch.Generator, max_boxes: int = 3,
                   size: tuple[float, float] = (0.1, 0.25), fill: str | float = "mean") -> torch.Tensor:
    """Blank out a few random rectangles per image.

    Args:
        x: (B, C, H, W) float.
        max_boxes: each image gets a number of rectangles uniform in 0..max_boxes; 0 = off.
        size: (lo, hi) side of a rectangle as a fraction of the image side, uniform, in (0, 1].
        fill: "mean" (the image's per-channel mean) or a constant value.
    Returns:
        (B, C, H, W).
    """
    _check_images(x)
    if max_boxes < 0 or not 0.0 < size[0] <= size[1] <= 1.0:
        raise ValueError(f"coarse_dropout needs max_boxes >= 0 and 0 < size lo <= hi <= 1, got {max_boxes}, {size}")
    B, _, H, W = x.shape
    n = max_boxes
    count = torch.randint(0, max_boxes + 1, (B, 1), generator=generator)
    frac = size[0] + torch.rand(B, n, 2, generator=generator) * (size[1] - size[0])
    pos = torch.rand(B, n, 2, generator=generator)
    h, w = (frac[..., 0] * H).round(), (frac[..., 1] * W).round()
    y0, x0 = (pos[..., 0] * (H - h + 1)).floor(), (pos[..., 1] * (W - w + 1)).floor()
    active = torch.arange(n)[None] < count  # (B, n)
    rows, cols = torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32)
    in_y = (rows[None, None] >= y0[..., None]) & (rows[None, None] < (y0 + h)[..., None])  # (B, n, H)
    in_x = (cols[None, None] >= x0[..., None]) & (cols[None, None] < (x0 + w)[..., None])  # (B, n, W)
    mask = (in_y[..., :, None] & in_x[..., None, :] & active[..., None, None]).any(dim=1)  # (B, H, W)
    mask = mask[:, None].to(x.device)
    value = x.mean(dim=(2, 3), keepdim=True) if fill == "mean" else torch.full_like(x[:, :, :1, :1], float(fill))
    return torch.where(mask, value, x)


def filter_depth(depth: torch.Tensor, op: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """Apply a linear filter or resampling `op` to a depth map with holes (normalised convolution).

    Args:
        depth: (B, H, W) mm, 0 = no surface.
        op: (B, 2, H, W) -> (B, 2, H, W), treating both channels alike, e.g.
            `lambda x: gaussian_blur(x, g, 1.5)` or `lambda x: elastic_deform(x, g, 3.0)`.
    Returns:
        (B, H, W) mm: `op(d v) / op(v)` where `op(v) > 1/2`, else 0 (v: 1 where depth > 0).
    """
    if depth.ndim != 3:
        raise ValueError(f"depth must be (B, H, W), got shape {tuple(depth.shape)}")
    valid = (depth > 0).to(depth.dtype)
    out = op(torch.stack([depth * valid, valid], dim=1))
    num, den = out[:, 0], out[:, 1]
    return torch.where(den > 0.5, num / den.clamp_min(1e-6), torch.zeros_like(num))


def random_dihedral(*tensors: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
    """One random flip / quarter turn per image, the same for image i of every tensor.

    Args:
        tensors: each (B, ..., S, S) with the same B and square images.
    Returns:
        The transformed tensors, in order.
    """
    if not tensors:
        return ()
    B = tensors[0].shape[0]
    for t in tensors:
        if t.shape[0] != B or t.ndim < 3 or t.shape[-1] != t.shape[-2]:
            raise ValueError(f"random_dihedral needs tensors (B, ..., S, S) with one B, got "
                             f"{[tuple(a.shape) for a in tensors]}")
    k = torch.randint(0, 8, (B,), generator=generator)
    outs = []
    for t in tensors:
        out = t.clone()
        for j in k.unique().tolist():
            idx = (k == j).nonzero()[:, 0].to(t.device)
            out[idx] = dihedral(t[idx], j)
        outs.append(out)
    return tuple(outs)
