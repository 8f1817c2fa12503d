"""Held-out looks: bronchoscope appearances that no training set uses, kept here to measure how the
methods cope with a look they never saw.

Each is a shader factory `NAME(raycaster, config) -> shader`, the interface of `make-dataset
--appearance FILE.py:NAME` (`bronchopt.render.appearance.make_shader`):

    bronchopt make-dataset CASE --out BENCH --mode benchmark --seed 13 --appearance benchmarks/looks.py:two_led

They share no shading code with `render/appearance.py` (only the ray-cast hits and the generic blur
and mask of `render/sensor.py`), and their parameters lie outside the randomised training family
(`render/looks.py`):

- `two_led`: two LEDs 2 mm either side of the lens (the family's lights lie within 1.6 mm), each with
  a cos^1.5 emission cone; pale mucosa with a dense network of dark vessels from domain-warped plane
  waves (not fBm); glossy Phong highlights about the mirror direction with a Schlick Fresnel term;
  mean-metered automatic exposure; Reinhard tone mapping and the sRGB transfer curve (not a power
  gamma); a 1 px blur and signal-dependent noise. The look of the issue's "another look".
- `fiberscope`: a fibre-bundle scope: one warm light off the axis (with a little ambient light), a
  hexagonal fibre pattern, half resolution, strong blur, a tight circular field of view, a
  high-contrast log tone curve.

Every look is a function of (mesh, texture seed, pose, noise seed) only: `look_seed` is ignored, as a
held-out look is one fixed style.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from bronchopt.render import sensor
from bronchopt.render.raycast import _as_batch_torch


def _vessel_field(vertices: torch.Tensor, seed: int, waves: int = 12) -> torch.Tensor:
    """(V,) in [0, 1], ~1 on a vessel network: |sum of domain-warped plane waves| near its zero set."""
    g = torch.Generator().manual_seed(int(seed) + 7919)
    dirs = F.normalize(torch.randn(waves, 3, generator=g, dtype=torch.float64), dim=-1)
    freq = 2 * math.pi / (2.0 + 6.0 * torch.rand(waves, generator=g, dtype=torch.float64))  # 2-8 mm wavelengths
    phase = 2 * math.pi * torch.rand(waves, generator=g, dtype=torch.float64)
    warp_dirs = F.normalize(torch.randn(3, 3, generator=g, dtype=torch.float64), dim=-1)
    p = vertices.to(torch.float64)
    p = p + 1.5 * torch.sin(p @ warp_dirs.T * (2 * math.pi / 9.0))  # domain warp: curvy vessels
    s = torch.sin(p @ dirs.T * freq + phase).sum(-1) / math.sqrt(waves / 2)
    return torch.exp(-(s / 0.12) ** 2).to(torch.float32)


def _shading_geometry(hits, T_world_cam, camera, vertex_normals):
    B = hits.depth.shape[0]
    points = hits.points_cam(camera)
    R = _as_batch_torch(T_world_cam, B)[:, None, :3, :3].to(torch.float32)
    normals = F.normalize(hits.interpolate(vertex_normals), dim=-1) @ R
    return points, normals, F.normalize(-points, dim=-1)


def _srgb(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0.0, 1.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(1e-8).pow(1 / 2.4) - 0.055)


class TwoLedShader:
    """Two LEDs beside the lens, vessel-rich albedo, glossy Fresnel highlights, Reinhard + sRGB, auto-exposed."""

    leds_mm = ((-2.0, 0.0, 0.0), (2.0, 0.0, 0.0))
    base_rgb = (0.80, 0.42, 0.38)
    vessel_rgb = (0.42, 0.05, 0.09)
    gloss, exponent, f0 = 0.9, 180.0, 0.04
    mean_target = 0.16  # mean-metered exposure: the mean valid linear value after the gain
    blur_px, read_noise, shot_noise = 1.0, 0.008, 0.025

    def __init__(self, raycaster, config) -> None:
        vertices = torch.as_tensor(raycaster.vertices, dtype=torch.float32)
        self.vessels = _vessel_field(vertices, config.texture_seed)[:, None]
        self.vertex_normals = torch.as_tensor(raycaster.vertex_normals)

    def __call__(self, hits, T_world_cam, camera, seed: int = 0, look_seed: int | None = None) -> torch.Tensor:
        valid = hits.valid
        points, normals, view = _shading_geometry(hits, T_world_cam, camera, self.vertex_normals)
        vessel = hits.interpolate(self.vessels)
        base, tint = torch.tensor(self.base_rgb), torch.tensor(self.vessel_rgb)
        albedo = base + 0.85 * vessel * (tint - base)
        radiance = torch.zeros_like(points)
        for led in self.leds_mm:
            to_led = torch.tensor(led) - points
            r2 = (to_led * to_led).sum(-1).clamp_min(1e-6)
            l = to_led * r2.rsqrt()[..., None]
            cone = (-l[..., 2]).clamp_min(0.0).pow(1.5)  # the LED faces +z; l points back to it
            n_l = (normals * l).sum(-1).clamp_min(0.0)
            mirror = 2.0 * n_l[..., None] * normals - l
            r_v = (mirror * view).sum(-1).clamp_min(0.0)
            fresnel = self.f0 + (1 - self.f0) * (1 - (normals * view).sum(-1).clamp(0, 1)).pow(5)
            spec = self.gloss * (fresnel + 0.3) * r_v.pow(self.exponent) * (n_l > 0)
            radiance += (cone * 100.0 / (r2 + 1.0))[..., None] * (albedo * n_l[..., None] + spec[..., None])
        radiance = radiance * valid[..., None]
        n = valid.flatten(1).sum(1).clamp_min(1)
        mean = radiance.mean(-1).flatten(1).sum(1) / n
        gain = torch.where(mean > 0, self.mean_target / mean.clamp_min(1e-12), torch.ones_like(mean))
        x = radiance * gain[:, None, None, None]
        image = _srgb(1.4 * x / (1.0 + x)).permute(0, 3, 1, 2).contiguous()
        image = sensor.gaussian_blur(image, self.blur_px)
        return sensor.sensor_noise(image, self.read_noise, self.shot_noise, torch.Generator().manual_seed(int(seed)))


class FiberscopeShader:
    """A fibre-bundle scope: one warm off-axis light, honeycomb fibres, half resolution, tight field of view."""

    light_mm = (0.5, -0.5, 0.0)
    light_rgb = (1.0, 0.82, 0.55)
    albedo_rgb = (0.78, 0.36, 0.30)
    fibre_px = 3.5
    fov = 0.78

    def __init__(self, raycaster, config) -> None:
        v = torch.as_tensor(raycaster.vertices, dtype=torch.float64)
        g = torch.Generator().manual_seed(int(config.texture_seed) + 104729)
        dirs = F.normalize(torch.randn(6, 3, generator=g, dtype=torch.float64), dim=-1)
        self.blotches = (0.5 + 0.5 * torch.sin(v @ dirs.T * 0.9).mean(-1, keepdim=True)).to(torch.float32)
        self.vertex_normals = torch.as_tensor(raycaster.vertex_normals)

    def __call__(self, hits, T_world_cam, camera, seed: int = 0, look_seed: int | None = None) -> torch.Tensor:
        valid = hits.valid
        points, normals, view = _shading_geometry(hits, T_world_cam, camera, self.vertex_normals)
        albedo = torch.tensor(self.albedo_rgb) * (0.7 + 0.6 * hits.interpolate(self.blotches))
        to_light = torch.tensor(self.light_mm) - points
        r2 = (to_light * to_light).sum(-1).clamp_min(1e-6)
        n_l = (normals * to_light * r2.rsqrt()[..., None]).sum(-1).clamp_min(0.0)
        light = torch.tensor(self.light_rgb)
        radiance = (60.0 / (r2 + 4.0) * (0.15 + n_l))[..., None] * albedo * light * valid[..., None]
        q = torch.quantile(radiance.amax(-1)[valid], 0.9) if valid.any() else torch.tensor(1.0)
        x = (radiance / q.clamp_min(1e-9)).clamp(0, 4)
        image = (torch.log1p(4.0 * x) / math.log(5.0)).clamp(0, 1).permute(0, 3, 1, 2)
        H, W = image.shape[-2:]
        image = F.interpolate(F.avg_pool2d(image, 2, ceil_mode=True), size=(H, W), mode="bilinear", align_corners=False)
        image = sensor.gaussian_blur(image, 1.5) * self._honeycomb(H, W)
        g = torch.Generator().manual_seed(int(seed))
        image = (image + 0.03 * torch.randn(image.shape, generator=g)).clamp(0, 1)
        return image * sensor.fov_mask(camera, self.fov, softness_px=3.0)

    def _honeycomb(self, H: int, W: int) -> torch.Tensor:
        """(H, W) in [0.55, 1]: dark gaps between hexagonally packed fibres of pitch `fibre_px`."""
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
        k = 2 * math.pi / self.fibre_px
        s = sum(torch.cos(k * (u * math.cos(a) + v * math.sin(a))) for a in (0.0, math.pi / 3, 2 * math.pi / 3))
        return 0.55 + 0.45 * ((s + 1.5) / 4.5).clamp(0, 1)


def two_led(raycaster, config) -> TwoLedShader:
    """Factory of the two-LED held-out look (`--appearance benchmarks/looks.py:two_led`)."""
    return TwoLedShader(raycaster, config)


def fiberscope(raycaster, config) -> FiberscopeShader:
    """Factory of the fibre-bundle held-out look (`--appearance benchmarks/looks.py:fiberscope`)."""
    return FiberscopeShader(raycaster, config)


HELD_OUT = ("two_led", "fiberscope")
