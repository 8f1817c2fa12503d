"""What the scope's optics, sensor and video chain do to an image: tone curve, blur, noise, JPEG, mask.

Pure functions on `(B, 3, H, W)` float images in [0, 1] (display values unless stated); noise takes an
explicit `torch.Generator` so that a seed gives the same image.
"""

from __future__ import annotations

import io

import numpy as np
import torch
from PIL import Image

from bronchopt.geometry.camera import Camera


def tone_curve(linear: torch.Tensor, gamma: float, contrast: float = 0.0) -> torch.Tensor:
    """Display values from linear radiance: `y = clip(x)^(1/gamma)`, then the S-curve
    `y <- (1 - c) y + c (3y^2 - 2y^3)` (c > 0 steepens the mid-tones, c < 0 flattens; monotonic for
    c in [-0.5, 1])."""
    y = linear.clamp(0.0, 1.0).pow(1.0 / gamma)
    if contrast != 0.0:
        y = (1.0 - contrast) * y + contrast * (y * y * (3.0 - 2.0 * y))
    return y


def gaussian_blur(image: torch.Tensor, sigma_px: float) -> torch.Tensor:
    """Separable gaussian blur (reflect padding) of `(B, C, H, W)`; sigma 0 returns the input."""
    if sigma_px <= 0:
        return image
    radius = max(1, int(np.ceil(3.0 * sigma_px)))
    x = torch.arange(-radius, radius + 1, dtype=image.dtype)
    k = torch.exp(-0.5 * (x / sigma_px) ** 2)
    k = k / k.sum()
    C = image.shape[1]
    pad = torch.nn.functional.pad(image, (radius, radius, 0, 0), mode="reflect")
    out = torch.nn.functional.conv2d(pad, k.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    pad = torch.nn.functional.pad(out, (0, 0, radius, radius), mode="reflect")
    return torch.nn.functional.conv2d(pad, k.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)


def sensor_noise(image: torch.Tensor, read_sigma: float, shot_sigma: float, generator: torch.Generator) -> torch.Tensor:
    """Add `N(0, read^2 + shot^2 * y)` per pixel and channel, clipped to [0, 1]."""
    if read_sigma <= 0 and shot_sigma <= 0:
        return image
    sigma = (read_sigma**2 + shot_sigma**2 * image).sqrt()
    noise = torch.randn(image.shape, generator=generator, dtype=image.dtype)
    return (image + sigma * noise).clamp(0.0, 1.0)


def jpeg_roundtrip(image: torch.Tensor, quality: int) -> torch.Tensor:
    """Encode each image as JPEG at `quality` (1-95, 4:2:0 chroma) and decode it; 0 returns the input."""
    if quality <= 0:
        return image
    out = []
    for img in image:
        a = np.round(img.clamp(0.0, 1.0).permute(1, 2, 0).numpy() * 255.0).astype(np.uint8)
        buf = io.BytesIO()
        Image.fromarray(a).save(buf, format="JPEG", quality=int(quality))
        decoded = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"), dtype=np.float32) / 255.0
        out.append(torch.from_numpy(decoded).permute(2, 0, 1))
    return torch.stack(out).to(image.dtype)


def fov_mask(camera: Camera, radius: float, softness_px: float = 1.0) -> torch.Tensor:
    """(H, W) float32 circular field-of-view mask of a scope, 1 inside, 0 outside.

    Centred on the principal point, radius `radius * min(W, H) / 2` px, with a linear edge of
    `softness_px`; radius 0 means no mask (all ones).
    """
    if radius <= 0:
        return torch.ones(camera.height, camera.width)
    v, u = torch.meshgrid(torch.arange(camera.height, dtype=torch.float32),
                          torch.arange(camera.width, dtype=torch.float32), indexing="ij")
    r = torch.sqrt((u - camera.cx) ** 2 + (v - camera.cy) ** 2)
    r0 = radius * 0.5 * min(camera.width, camera.height)
    return ((r0 - r) / max(softness_px, 1e-6) + 0.5).clamp(0.0, 1.0)


def vignette(camera: Camera, strength: float) -> torch.Tensor:
    """(H, W) float32 lens vignetting `1 - s + s cos^4(theta)` (theta: the pixel ray's angle to the axis)."""
    ray_len = torch.linalg.vector_norm(camera.ray_directions(dtype=torch.float32), dim=-1)  # 1 / cos(theta)
    return 1.0 - strength * (1.0 - ray_len.pow(-4.0))
