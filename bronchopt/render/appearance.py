"""Bronchoscope-like RGB from ray-cast geometry (DESIGN §5).

A bronchoscope carries its light next to the lens, so the light is a point at the camera centre and
the half vector of Blinn-Phong equals the direction back to the camera. Per hit point at distance `r`
(mm) with unit normal `n` and unit direction `l` towards the camera:

    falloff  = (r_ref^2 + eps^2) / (r^2 + eps^2)                    inverse-square, 1 at r = r_ref
    radiance = I * falloff * (albedo * max(n.l, 0) + k_s * max(n.l, 0)^shininess)
    image    = clip(radiance * vignette, 0, 1) ^ (1 / gamma) + N(0, sigma^2), clipped to [0, 1]

with `vignette = 1 - s + s * cos^4(theta)` (theta: angle of the pixel's ray to the optical axis). The
albedo comes from fractal value noise evaluated at the WORLD hit point, so a surface point keeps its
colour in every view; its lattice is drawn from `AppearanceConfig.texture_seed` (an anatomy property),
while `shade(seed=...)` only draws the sensor noise (a per-frame property). Misses are black (before
noise).

`RandomizedShader` draws a different look per frame from the family in `looks.py` (lights, albedo
fields fixed to the anatomy, BRDF, exposure, tone, the sensor effects of `sensor.py`); `make_shader`
gives a dataset's shader by name ("default", "randomized", or a `FILE.py:NAME` factory such as the
held-out looks of `benchmarks/looks.py`), optionally followed by a CycleGAN generator (`style.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import torch

import numpy as np

from bronchopt.errors import InputError
from bronchopt.geometry.camera import Camera
from bronchopt.render import sensor
from bronchopt.render.looks import Look, LookRanges, sample_look
from bronchopt.render.raycast import Raycaster, RayHits, _as_batch_torch

# Lattice period of the value noise in cells; with a 3 mm base cell it repeats every 768 mm, larger
# than any airway tree.
_PERIOD = 256


@dataclass(frozen=True)
class AppearanceConfig:
    """Parameters of the synthetic bronchoscope image.

    Attributes:
        light_intensity: radiance scale of the point light; a white, head-on (n.l = 1) surface at
            `reference_distance_mm` reaches `light_intensity` before vignetting and gamma.
        reference_distance_mm: distance (mm) at which the inverse-square falloff equals 1.
        falloff_epsilon_mm: softening length (mm) of the falloff, `1 / (r^2 + eps^2)`, so walls that
            touch the lens saturate instead of diverging.
        diffuse_strength: weight of the Lambertian term `albedo * max(n.l, 0)`.
        specular_strength: weight of the white Blinn-Phong lobe (wet mucosa highlights).
        shininess: Blinn-Phong exponent; larger is a tighter highlight.
        albedo_rgb: linear RGB base colour of the mucosa (pinkish red).
        texture_rgb: linear RGB colour the texture blends towards (darker, vascular red).
        texture_strength: blend weight in [0, 1] from `albedo_rgb` to `texture_rgb` at full noise.
        texture_contrast: gain of the noise about its mean 0.5 before clipping to [0, 1]; fractal
            noise has a standard deviation near 0.12, so a gain near 3 uses the full blend range.
        texture_scale_mm: size (mm) of the coarsest noise cell.
        texture_octaves: number of fractal octaves (each half the cell size of the previous).
        texture_persistence: amplitude ratio between successive octaves.
        texture_seed: seed of the noise lattice; keep it fixed per anatomy so views agree.
        vignetting_strength: 0 = none, 1 = the full cos^4 law of the lens.
        noise_sigma: standard deviation of additive gaussian sensor noise, in output [0, 1] units.
        gamma: display gamma; the output is `linear^(1/gamma)`.
        auto_exposure: scale each image's linear radiance like a bronchoscope's automatic gain, so
            that its `exposure_percentile` brightest pixel (max over RGB, valid pixels) reaches
            `exposure_target`; without it a wall a millimetre from the lens saturates to white.
        exposure_percentile: which pixel (as a fraction of the valid ones, by brightness) is metered.
        exposure_target: linear value the metered pixel is brought to.
        exposure_gain_range: (lowest, highest) gain the automatic exposure may apply.
    """

    light_intensity: float = 1.0
    reference_distance_mm: float = 12.0
    falloff_epsilon_mm: float = 2.0
    diffuse_strength: float = 1.0
    specular_strength: float = 0.25
    shininess: float = 24.0
    albedo_rgb: tuple[float, float, float] = (0.82, 0.32, 0.24)
    texture_rgb: tuple[float, float, float] = (0.45, 0.09, 0.07)
    texture_strength: float = 0.6
    texture_contrast: float = 3.0
    texture_scale_mm: float = 3.0
    texture_octaves: int = 4
    texture_persistence: float = 0.5
    texture_seed: int = 0
    vignetting_strength: float = 0.7
    noise_sigma: float = 0.01
    gamma: float = 2.2
    auto_exposure: bool = True
    exposure_percentile: float = 0.95
    exposure_target: float = 0.85
    exposure_gain_range: tuple[float, float] = (0.01, 4.0)

    def __post_init__(self) -> None:
        if self.reference_distance_mm <= 0 or self.falloff_epsilon_mm < 0:
            raise ValueError("reference_distance_mm must be > 0 and falloff_epsilon_mm >= 0")
        if self.texture_scale_mm <= 0 or self.texture_octaves < 1 or self.texture_contrast < 0:
            raise ValueError("texture_scale_mm must be > 0, texture_octaves >= 1, texture_contrast >= 0")
        if not 0.0 <= self.texture_strength <= 1.0 or not 0.0 <= self.vignetting_strength <= 1.0:
            raise ValueError("texture_strength and vignetting_strength must lie in [0, 1]")
        if self.gamma <= 0 or self.noise_sigma < 0:
            raise ValueError("gamma must be > 0 and noise_sigma >= 0")
        low, high = self.exposure_gain_range
        if not (0.0 < self.exposure_percentile <= 1.0 and 0.0 < self.exposure_target and 0.0 < low <= high):
            raise ValueError("exposure_percentile must lie in (0, 1], exposure_target > 0, 0 < gain low <= high")


def shade(
    hits: RayHits,
    T_world_cam: torch.Tensor,
    camera: Camera,
    config: AppearanceConfig = AppearanceConfig(),
    seed: int = 0,
    vertex_albedo: torch.Tensor | None = None,
    vertex_normals: torch.Tensor | None = None,
) -> torch.Tensor:
    """Render the RGB bronchoscope image of ray-cast hits.

    Args:
        hits: from `Raycaster.cast(T_world_cam, camera)`, batch B.
        T_world_cam: (4, 4) or (B, 4, 4) the poses the hits were cast from.
        camera: intrinsics of the (H, W) image.
        config: appearance parameters.
        seed: seed of the sensor noise (the same seed gives the same image).
        vertex_albedo: (V, 3) per-vertex albedo of the mesh (`mucosa_albedo` at its vertices),
            interpolated at the hits instead of evaluating the texture per pixel (much faster).
        vertex_normals: (V, 3) per-vertex normals, interpolated for smooth shading instead of the
            faceted face normals.
    Returns:
        (B, 3, H, W) float32 in [0, 1].

    `Shader` precomputes both per mesh; this function with neither is the exact per-pixel reference.
    """
    valid = hits.valid
    B, H, W = valid.shape
    rays = camera.ray_directions(dtype=torch.float32)  # (H, W, 3), z = 1
    ray_len = torch.linalg.vector_norm(rays, dim=-1)  # = 1 / cos(theta)
    distance = hits.depth * ray_len  # (B, H, W) mm from the light
    if vertex_normals is None:
        normals_cam = hits.normals_cam(T_world_cam)
    else:
        R = _as_batch_torch(T_world_cam, B)[:, None, :3, :3]
        normals_cam = torch.nn.functional.normalize(hits.interpolate(vertex_normals), dim=-1) @ R
    # n.l with l = -d / |d| towards the camera, computed in the camera frame.
    n_dot_d = normals_cam[..., 0] * rays[..., 0] + normals_cam[..., 1] * rays[..., 1] + normals_cam[..., 2]
    cos_incidence = (-n_dot_d / ray_len).clamp_min(0.0)

    eps2 = config.falloff_epsilon_mm**2
    falloff = (config.reference_distance_mm**2 + eps2) / (distance**2 + eps2)
    if vertex_albedo is None:
        albedo = mucosa_albedo(hits.points_world(T_world_cam, camera), config)  # (B, H, W, 3)
    else:
        albedo = hits.interpolate(vertex_albedo)
    diffuse = config.diffuse_strength * albedo * cos_incidence[..., None]
    specular = config.specular_strength * cos_incidence.pow(config.shininess)[..., None]
    radiance = config.light_intensity * falloff[..., None] * (diffuse + specular)

    linear = radiance * sensor.vignette(camera, config.vignetting_strength)[None, :, :, None] * valid[..., None]
    if config.auto_exposure:
        linear = linear * exposure_gain(linear, valid, config)[:, None, None, None]
    image = linear.clamp(0.0, 1.0).pow(1.0 / config.gamma).permute(0, 3, 1, 2).contiguous()
    if config.noise_sigma > 0:
        generator = torch.Generator().manual_seed(int(seed))
        noise = torch.randn(image.shape, generator=generator, dtype=image.dtype)
        image = (image + config.noise_sigma * noise).clamp(0.0, 1.0)
    return image


def exposure_gain(linear: torch.Tensor, valid: torch.Tensor, config: AppearanceConfig) -> torch.Tensor:
    """Per-image automatic gain (B,) that brings the metered pixel of `linear (B, H, W, 3)` to the target.

    Metering uses the brightest channel of every other pixel in each direction (a quarter of the
    image, enough for a percentile); images with no valid pixel get gain 1.
    """
    return metered_gain(linear, valid, config.exposure_percentile, config.exposure_target, config.exposure_gain_range)


def metered_gain(linear: torch.Tensor, valid: torch.Tensor, percentile: float, target: float,
                 gain_range: tuple[float, float]) -> torch.Tensor:
    """`exposure_gain` with explicit metering settings: gain (B,) bringing the `percentile` brightest
    valid pixel of `linear (B, H, W, 3)` to `target`, clamped to `gain_range`."""
    low, high = gain_range
    bright = linear[:, ::2, ::2].amax(-1)
    mask = valid[:, ::2, ::2]
    gains = torch.ones(linear.shape[0], dtype=linear.dtype)
    for b in range(linear.shape[0]):
        values = bright[b][mask[b]]
        if values.numel() == 0:
            continue
        k = max(1, min(values.numel(), int(round(percentile * values.numel()))))
        metered = values.kthvalue(k).values
        if metered > 0:
            gains[b] = (target / metered).clamp(low, high)
    return gains


class Shader:
    """Bronchoscope shading of one mesh with its texture and smooth normals precomputed per vertex.

    The mucosa texture is evaluated once at the mesh's vertices and interpolated at the hits (it stays
    fixed to the anatomy, and is as detailed as the mesh: about 0.5 mm vertex spacing on a 200k-face
    airway, against a finest noise cell of `texture_scale_mm / 2^(octaves-1)`); normals are
    interpolated vertex normals, so marching-cubes facets do not show.
    """

    def __init__(self, raycaster: Raycaster, config: AppearanceConfig = AppearanceConfig()) -> None:
        self.config = config
        vertices = torch.as_tensor(raycaster.vertices, dtype=torch.float32)
        self.vertex_albedo = mucosa_albedo(vertices, config)
        self.vertex_normals = torch.as_tensor(raycaster.vertex_normals)

    def __call__(self, hits: RayHits, T_world_cam: torch.Tensor, camera: Camera, seed: int = 0,
                 look_seed: int | None = None) -> torch.Tensor:
        """(B, 3, H, W) float32 in [0, 1]; see `shade`. This look is the same for every frame, so
        `look_seed` (the frame's look, see `RandomizedShader`) changes nothing."""
        return shade(hits, T_world_cam, camera, self.config, seed=seed,
                     vertex_albedo=self.vertex_albedo, vertex_normals=self.vertex_normals)


# Anatomy-fixed fields of the randomised shader: (name, coarsest cell mm, octaves, seed offset).
# Cells finer than ~2 mm would be under-resolved by a 200k-face airway's ~0.5 mm vertex spacing (the
# thresholded streaks and spots would show the triangles).
_FIELDS = (("coarse", 6.0, 3, 11), ("fine", 2.0, 2, 12), ("ridge_wide", 6.0, 2, 13), ("ridge_thin", 3.0, 2, 14),
           ("spots", 2.0, 2, 15))
_SPOT_EDGE = 0.04  # width of a spot's edge in spot-field units
_SPOT_RGB = (0.92, 0.88, 0.78)  # whitish mucus
_MAX_AUTO_GAIN = 8.0


class RandomizedShader:
    """Bronchoscope shading whose look is drawn per frame from a wide family (`looks.LookRanges`).

    Per mesh (once): five noise fields fixed to the anatomy, evaluated at the vertices (seeded by
    `config.texture_seed`) -- a coarse (6 mm) and a fine (2 mm) fBm for the mucosa texture, two
    ridge fields `|2 fbm - 1|` (6 and 3 mm) whose low values are vessel-like streaks, and a 2 mm
    fBm whose peaks are mucus spots -- and smooth vertex normals. Per frame: a `Look`
    drawn from `look_seed` (so the views of one pair can share it) colours and mixes the fields,
    places 1-3 point lights around the lens, and sets the BRDF, exposure, tone curve, colour balance
    and the sensor effects (`sensor.py`); `seed` draws the sensor noise. Everything is a function of
    (mesh, texture seed, pose, look seed, noise seed), so the same seeds give the same image.

    Per hit point P (camera frame, mm), smooth unit normal n, view direction v = -P/|P|, and per
    light j at L_j with l = (L_j - P)/|L_j - P|, r = |L_j - P|, h = normalize(l + v):

        radiance = sum_j I_j ((r_ref^2 + eps^2)/(r^2 + eps^2))^(p/2) (albedo wrap(n.l) + k_s max(n.h, 0)^s [n.l > 0])
        wrap(x) = max((x + w) / (1 + w), 0)

    then vignetting, exposure (metered or fixed), white balance, the tone curve, blur, noise, the
    field-of-view mask and a JPEG round trip.
    """

    def __init__(self, raycaster: Raycaster, config: AppearanceConfig = AppearanceConfig(),
                 ranges: LookRanges = LookRanges()) -> None:
        self.config = config
        self.ranges = ranges
        vertices = torch.as_tensor(raycaster.vertices, dtype=torch.float32)
        fields = []
        for name, scale, octaves, offset in _FIELDS:
            cfg = AppearanceConfig(texture_scale_mm=scale, texture_octaves=octaves,
                                   texture_seed=config.texture_seed * 101 + offset)
            n = fractal_noise(vertices, cfg)
            fields.append((2.0 * n - 1.0).abs() if name.startswith("ridge") else n)
        self.vertex_fields = torch.stack(fields, dim=-1)  # (V, 5)
        self.vertex_normals = torch.as_tensor(raycaster.vertex_normals)

    def look(self, look_seed: int) -> Look:
        """The frame's look drawn from `look_seed`."""
        return sample_look(np.random.default_rng(int(look_seed)), self.ranges)

    def __call__(self, hits: RayHits, T_world_cam: torch.Tensor, camera: Camera, seed: int = 0,
                 look_seed: int | None = None) -> torch.Tensor:
        """(B, 3, H, W) float32 in [0, 1] under the look drawn from `look_seed` (default: `seed`)."""
        return self.render(hits, T_world_cam, camera, self.look(seed if look_seed is None else look_seed), seed)

    def render(self, hits: RayHits, T_world_cam: torch.Tensor, camera: Camera, look: Look,
               seed: int = 0) -> torch.Tensor:
        """(B, 3, H, W) float32 in [0, 1] of the hits under `look`; `seed` draws the sensor noise."""
        valid = hits.valid
        B = valid.shape[0]
        points = hits.points_cam(camera)  # (B, H, W, 3) mm
        R = _as_batch_torch(T_world_cam, B)[:, None, :3, :3].to(torch.float32)
        normals = torch.nn.functional.normalize(hits.interpolate(self.vertex_normals), dim=-1) @ R
        view = -torch.nn.functional.normalize(points, dim=-1)
        albedo, gloss = self._albedo(hits.interpolate(self.vertex_fields), look)

        eps2 = look.falloff_epsilon_mm**2
        reference = (look.reference_distance_mm**2 + eps2) ** (0.5 * look.falloff_power)
        radiance = torch.zeros_like(points)
        for position, intensity in zip(look.light_positions_mm, look.light_intensities):
            to_light = torch.tensor(position, dtype=torch.float32) - points
            r2 = (to_light * to_light).sum(-1)
            light = to_light * r2.clamp_min(1e-12).rsqrt()[..., None]
            n_dot_l = (normals * light).sum(-1)
            half = torch.nn.functional.normalize(light + view, dim=-1)
            n_dot_h = (normals * half).sum(-1).clamp_min(0.0)
            lit = n_dot_l > 0
            falloff = intensity * reference * (r2 + eps2).pow(-0.5 * look.falloff_power)
            specular = gloss * (n_dot_h.pow(look.shininess) * lit)
            diffuse = ((n_dot_l + look.wrap) / (1.0 + look.wrap)).clamp_min(0.0)
            radiance += falloff[..., None] * (albedo * diffuse[..., None] + specular[..., None])

        linear = radiance * sensor.vignette(camera, look.vignetting_strength)[None, :, :, None] * valid[..., None]
        if look.auto_exposure:
            gain = metered_gain(linear, valid, look.exposure_percentile, look.exposure_target, (0.01, _MAX_AUTO_GAIN))
        else:
            gain = torch.full((B,), look.exposure_gain)
        linear = linear * gain[:, None, None, None] * torch.tensor(look.white_balance, dtype=torch.float32)
        image = sensor.tone_curve(linear, look.gamma, look.tone_contrast).permute(0, 3, 1, 2).contiguous()
        image = sensor.gaussian_blur(image, look.blur_sigma_px)
        image = sensor.sensor_noise(image, look.read_noise, look.shot_noise, torch.Generator().manual_seed(int(seed)))
        image = image * sensor.fov_mask(camera, look.fov_radius)
        return sensor.jpeg_roundtrip(image, look.jpeg_quality)

    @staticmethod
    def _albedo(fields: torch.Tensor, look: Look) -> tuple[torch.Tensor, torch.Tensor]:
        """Linear albedo (B, H, W, 3) and specular weight (B, H, W) from the interpolated fields (B, H, W, 5)."""
        coarse, fine, ridge_wide, ridge_thin, spots = fields.unbind(-1)
        texture = coarse + look.texture_fine * (fine - coarse)
        t = (0.5 + look.texture_contrast * (texture - 0.5)).clamp(0.0, 1.0)[..., None]
        base = torch.tensor(look.mucosa_rgb)
        albedo = base + (look.texture_strength * t) * (torch.tensor(look.tint_rgb) - base)
        if look.vessel_strength > 0:
            streak = (1.0 - torch.minimum(ridge_wide, 1.5 * ridge_thin) / look.vessel_width).clamp(0.0, 1.0)
            albedo = albedo + (look.vessel_strength * streak)[..., None] * (torch.tensor(look.vessel_rgb) - albedo)
        gloss = torch.full_like(coarse, look.specular_strength)
        if look.spot_strength > 0:
            spot = look.spot_strength * ((spots - look.spot_threshold) / _SPOT_EDGE).clamp(0.0, 1.0)
            albedo = albedo + (0.6 * spot)[..., None] * (torch.tensor(_SPOT_RGB) - albedo)
            gloss = gloss * (1.0 + 4.0 * spot) + 0.3 * spot
        return albedo, gloss


def mucosa_albedo(points_world: torch.Tensor, config: AppearanceConfig = AppearanceConfig()) -> torch.Tensor:
    """Linear RGB albedo `(..., 3)` in [0, 1] of world points `(..., 3)` mm: a function of the point only.

    `albedo = lerp(albedo_rgb, texture_rgb, texture_strength * clip(0.5 + contrast * (fbm(p) - 0.5)))`.
    """
    t = (0.5 + config.texture_contrast * (fractal_noise(points_world, config) - 0.5)).clamp(0.0, 1.0)
    t = t[..., None]
    base = torch.tensor(config.albedo_rgb, dtype=points_world.dtype)
    tint = torch.tensor(config.texture_rgb, dtype=points_world.dtype)
    return base + (config.texture_strength * t) * (tint - base)


def fractal_noise(points_world: torch.Tensor, config: AppearanceConfig = AppearanceConfig()) -> torch.Tensor:
    """Fractal (fBm) value noise `(...)` in [0, 1] at world points `(..., 3)` mm.

    Octave k samples trilinearly-smoothstepped lattice values at `p * 2^k / texture_scale_mm`, shifted
    by a per-octave random offset, with amplitude `persistence^k`; the sum is divided by the total
    amplitude.
    """
    perm, values, offsets = _lattice(config.texture_seed, config.texture_octaves)
    flat = points_world.reshape(-1, 3).to(torch.float32)
    total = torch.zeros(flat.shape[0], dtype=torch.float32)
    amplitude, norm = 1.0, 0.0
    for k in range(config.texture_octaves):
        q = flat * (2.0**k / config.texture_scale_mm) + offsets[k]
        total += amplitude * _value_noise(q, perm, values)
        norm += amplitude
        amplitude *= config.texture_persistence
    return (total / norm).reshape(points_world.shape[:-1]).to(points_world.dtype)


@lru_cache(maxsize=8)
def _lattice(seed: int, octaves: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Permutation table (2*P,), lattice values (P,) in [0, 1] and per-octave offsets (octaves, 3)."""
    generator = torch.Generator().manual_seed(int(seed))
    perm = torch.randperm(_PERIOD, generator=generator)
    values = torch.rand(_PERIOD, generator=generator)
    offsets = torch.rand(octaves, 3, generator=generator) * _PERIOD
    return torch.cat([perm, perm]), values, offsets


def _value_noise(q: torch.Tensor, perm: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Value noise (N,) in [0, 1] at lattice coordinates q (N, 3)."""
    cell = torch.floor(q)
    f = q - cell
    w = f * f * (3.0 - 2.0 * f)  # smoothstep: C1 across cell faces
    i0 = cell.to(torch.int64) & (_PERIOD - 1)
    i1 = (i0 + 1) & (_PERIOD - 1)
    ix = torch.stack([i0[:, 0], i1[:, 0]])  # (2, N)
    iy = torch.stack([i0[:, 1], i1[:, 1]])
    iz = torch.stack([i0[:, 2], i1[:, 2]])
    # Classic hashed lattice: h(x, y, z) = perm[perm[perm[x] + y] + z] (perm is doubled, no masking).
    hx = perm[ix]  # (2, N)
    hxy = perm[hx[:, None] + iy[None]]  # (2, 2, N)
    v = values[perm[hxy[:, :, None] + iz[None, None]]]  # (2, 2, 2, N) indexed [x, y, z]
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    v = v[0] + wx * (v[1] - v[0])  # (2, 2, N) [y, z]
    v = v[0] + wy * (v[1] - v[0])  # (2, N) [z]
    return v[0] + wz * (v[1] - v[0])


APPEARANCES = ("default", "randomized")


def make_shader(raycaster: Raycaster, config: AppearanceConfig = AppearanceConfig(), appearance: str = "default",
                style: str | None = None):
    """The frame shader of a dataset: `shader(hits, T_world_cam, camera, seed=, look_seed=) -> (B, 3, H, W)`.

    Args:
        raycaster: the case's mesh.
        config: shading settings (its `texture_seed` seeds every anatomy-fixed texture).
        appearance: "default" (`Shader`: the one fixed look), "randomized" (`RandomizedShader`: a look
            per frame), or `FILE.py:NAME` -- a factory `NAME(raycaster, config) -> shader` in a Python
            file (how `benchmarks/looks.py` keeps looks that training never sees).
        style: a CycleGAN generator checkpoint (`bronchopt train cyclegan`) that translates every
            rendered frame (`render/style.py`), or None.
    Raises:
        InputError: an unknown appearance, a factory file or name that is missing, a bad checkpoint.
    """
    factory = appearance_factory(appearance)
    shader = factory(raycaster, config)
    if style is not None:
        from bronchopt.render.style import StyledShader

        shader = StyledShader(shader, style)
    return shader


def appearance_factory(appearance: str):
    """The shader factory `(raycaster, config) -> shader` an appearance name stands for (see `make_shader`)."""
    if appearance == "default":
        return Shader
    if appearance == "randomized":
        return RandomizedShader
    path, sep, name = appearance.rpartition(":")
    if not sep or not path.endswith(".py"):
        raise InputError(f"Unknown appearance {appearance!r}: use one of {', '.join(APPEARANCES)} or FILE.py:NAME.")
    if not Path(path).is_file():
        raise InputError(f"{path}: no such appearance file.")
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"_bronchopt_look_{Path(path).stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    factory = getattr(module, name, None)
    if not callable(factory):
        raise InputError(f"{path} has no appearance factory named {name!r}.")
    return factory


def check_appearance(appearance: str, style: str | Path | None) -> str | None:
    """Validate a dataset's `appearance` and `style` before any work; returns the style as a string.

    Raises:
        InputError: as `make_shader` would.
    """
    appearance_factory(appearance)
    if style is None:
        return None
    from bronchopt.render.style import load_style

    load_style(style)
    return str(style)


def add_appearance_arguments(parser) -> None:
    """`--appearance` and `--style` of `bronchopt make-dataset`."""
    parser.add_argument("--appearance", default="default", metavar="LOOK",
                        help="default (the one fixed look), randomized (a look per frame from a wide family, for "
                             "training), or FILE.py:NAME (a factory in a Python file, e.g. "
                             "benchmarks/looks.py:two_led) (default: default)")
    parser.add_argument("--style", type=Path, metavar="GENERATOR",
                        help="CycleGAN generator (RUN/generator.pt from `bronchopt train cyclegan`) applied to "
                             "every rendered frame")
