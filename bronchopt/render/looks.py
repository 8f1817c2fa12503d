"""The randomised family of bronchoscope looks (DESIGN §5 "Appearance"): one `Look` per training frame.

A `Look` holds every per-frame appearance parameter the randomised shader (`appearance.RandomizedShader`)
and the sensor model (`sensor.py`) use; `sample_look(rng, LookRanges())` draws one. The texture itself is
not part of a look: it is a set of fields fixed to the anatomy (precomputed per mesh vertex), and a look
only chooses how they are coloured and mixed, so two views of the same place with the same look agree.

Units: millimetres in the camera frame (OpenCV: x right, y down, z forward) for light positions, pixels
for blur and the field-of-view radius, linear RGB in [0, 1] for colours, output [0, 1] units for noise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

RGB = tuple[float, float, float]
Range = tuple[float, float]


@dataclass(frozen=True)
class Look:
    """One frame's appearance.

    Attributes:
        light_positions_mm: (x, y, z) of each point light in the camera frame, mm (1 to 3 lights on the
            scope's tip, around the lens at the origin).
        light_intensities: radiance scale of each light (a white head-on wall at `reference_distance_mm`
            from a light of intensity 1 reaches 1 before exposure).
        falloff_power: p of the falloff `((r_ref^2 + eps^2) / (r^2 + eps^2))^(p / 2)`; 2 = inverse square.
        falloff_epsilon_mm: softening length eps (mm) of the falloff.
        reference_distance_mm: r_ref (mm), where the falloff equals 1.
        mucosa_rgb: base linear albedo of the mucosa.
        tint_rgb: the colour the mucosa texture blends towards (darker, vascular).
        texture_strength: blend weight in [0, 1] from `mucosa_rgb` to `tint_rgb` at full texture.
        texture_contrast: gain of the texture field about 0.5 before clipping.
        texture_fine: mix in [0, 1] of the fine (2 mm) against the coarse (6 mm) texture field, i.e.
            the texture's scale.
        vessel_rgb: albedo of the vessel-like streaks.
        vessel_strength: blend weight in [0, 1] of the streaks.
        vessel_width: width in (0, 1) of the streaks on the ridge field `|2 fbm - 1|` (a streak where it
            is below the width: about 3 % of the surface at 0.01, 20 % at 0.06).
        spot_threshold: mucus/specular spots where the spot field exceeds it (higher = fewer spots).
        spot_strength: in [0, 1]: how white and how glossy the spots are.
        wrap: wrap lighting `max((n.l + w) / (1 + w), 0)` instead of `max(n.l, 0)`: light scattered round
            the folds, so that a wall turned from an off-axis light is dim rather than black.
        specular_strength: weight of the Blinn-Phong lobe.
        shininess: Blinn-Phong exponent.
        auto_exposure: meter each image (`exposure_percentile` brightest valid pixel -> `exposure_target`)
            or use the fixed `exposure_gain`.
        exposure_percentile: metered pixel's rank among the valid pixels, as a fraction.
        exposure_target: linear value the metered pixel is brought to; above 1 over-exposes.
        exposure_gain: fixed gain when not `auto_exposure`.
        white_balance: per-channel linear gain (colour balance).
        gamma: display gamma, `y = x^(1/gamma)`.
        tone_contrast: S-curve strength c of `y <- (1 - c) y + c (3y^2 - 2y^3)`; negative flattens.
        vignetting_strength: 0 = none, 1 = the full cos^4 law.
        blur_sigma_px: gaussian blur (px) of the final image; 0 = none.
        read_noise: std of additive gaussian noise (output units).
        shot_noise: std of signal-dependent noise `shot_noise * sqrt(y)` (output units).
        jpeg_quality: JPEG round-trip quality 1-95; 0 = none.
        fov_radius: radius of the circular field-of-view mask as a fraction of half the image's smaller
            side, centred on the principal point; 0 = no mask.
    """

    light_positions_mm: tuple[tuple[float, float, float], ...]
    light_intensities: tuple[float, ...]
    falloff_power: float
    falloff_epsilon_mm: float
    reference_distance_mm: float
    mucosa_rgb: RGB
    tint_rgb: RGB
    texture_strength: float
    texture_contrast: float
    texture_fine: float
    vessel_rgb: RGB
    vessel_strength: float
    vessel_width: float
    spot_threshold: float
    spot_strength: float
    wrap: float
    specular_strength: float
    shininess: float
    auto_exposure: bool
    exposure_percentile: float
    exposure_target: float
    exposure_gain: float
    white_balance: RGB
    gamma: float
    tone_contrast: float
    vignetting_strength: float
    blur_sigma_px: float
    read_noise: float
    shot_noise: float
    jpeg_quality: int
    fov_radius: float

    def __post_init__(self) -> None:
        if not 1 <= len(self.light_positions_mm) == len(self.light_intensities):
            raise ValueError("a look needs at least one light, with one intensity per light position")
        if self.falloff_power <= 0 or self.reference_distance_mm <= 0 or self.falloff_epsilon_mm < 0:
            raise ValueError("falloff_power and reference_distance_mm must be > 0, falloff_epsilon_mm >= 0")
        if self.gamma <= 0 or not 0.0 < self.vessel_width < 1.0 or not 0 <= self.jpeg_quality <= 95:
            raise ValueError("gamma must be > 0, vessel_width in (0, 1), jpeg_quality in 0..95")
        if self.blur_sigma_px < 0 or self.read_noise < 0 or self.shot_noise < 0 or self.fov_radius < 0:
            raise ValueError("blur, noise and the field-of-view radius must be >= 0")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class LookRanges:
    """The family `sample_look` draws from: uniform in each (low, high) range unless stated.

    Attributes:
        lights: (fewest, most) lights, drawn uniformly.
        light_ring_mm: radius range (mm) of the lights' positions around the lens; a ring of random
            phase, lights evenly spaced on it with jitter; z (tip plane) within `light_depth_mm`.
        light_depth_mm: z range (mm) of the lights, just behind or in front of the lens.
        light_intensity: range of each light's intensity (log-uniform).
        falloff_power, falloff_epsilon_mm, reference_distance_mm: falloff ranges.
        mucosa_red, mucosa_green_ratio, mucosa_blue_ratio: the base albedo's red, green = red * ratio,
            blue = green * ratio (pink to orange-red mucosa).
        tint_scale: the tint is the base albedo times this (per channel); the streaks' colour is the base
            albedo times 0.25-0.6.
        texture_strength, texture_contrast, texture_fine: texture ranges.
        vessel_probability: share of looks with streaks; their strength and width ranges follow.
        vessel_strength, vessel_width: ranges.
        spot_probability: share of looks with mucus spots; threshold and strength ranges follow.
        spot_threshold, spot_strength: ranges.
        wrap, specular_strength, shininess (log-uniform): ranges.
        auto_exposure_probability: share of auto-exposed looks; the rest use a fixed gain.
        exposure_percentile, exposure_target, exposure_gain (log-uniform): ranges (a target above 1
            over-exposes).
        white_balance: per-channel gain range (log-uniform).
        gamma, tone_contrast, vignetting_strength: ranges.
        blur_probability, blur_sigma_px: share of blurred looks and their sigma range.
        read_noise, shot_noise: ranges.
        jpeg_probability, jpeg_quality: share of JPEG-compressed looks and their quality range.
        fov_probability, fov_radius: share of masked looks and the mask radius range.
    """

    lights: tuple[int, int] = (1, 3)
    light_ring_mm: Range = (0.0, 1.6)
    light_depth_mm: Range = (-0.3, 0.3)
    light_intensity: Range = (0.6, 1.6)
    falloff_power: Range = (1.4, 2.6)
    falloff_epsilon_mm: Range = (0.5, 4.0)
    reference_distance_mm: Range = (8.0, 16.0)
    mucosa_red: Range = (0.6, 0.95)
    mucosa_green_ratio: Range = (0.22, 0.6)
    mucosa_blue_ratio: Range = (0.55, 1.05)
    tint_scale: Range = (0.3, 0.8)
    texture_strength: Range = (0.1, 0.9)
    texture_contrast: Range = (1.0, 4.0)
    texture_fine: Range = (0.0, 1.0)
    vessel_probability: float = 0.7
    vessel_strength: Range = (0.2, 0.9)
    vessel_width: Range = (0.012, 0.06)
    spot_probability: float = 0.5
    spot_threshold: Range = (0.68, 0.85)
    spot_strength: Range = (0.3, 1.0)
    wrap: Range = (0.0, 0.3)
    specular_strength: Range = (0.0, 0.8)
    shininess: Range = (6.0, 120.0)
    auto_exposure_probability: float = 0.75
    exposure_percentile: Range = (0.85, 0.99)
    exposure_target: Range = (0.5, 1.25)
    exposure_gain: Range = (0.1, 1.0)
    white_balance: Range = (0.8, 1.25)
    gamma: Range = (1.6, 2.8)
    tone_contrast: Range = (-0.4, 0.8)
    vignetting_strength: Range = (0.0, 1.0)
    blur_probability: float = 0.6
    blur_sigma_px: Range = (0.3, 1.6)
    read_noise: Range = (0.0, 0.03)
    shot_noise: Range = (0.0, 0.04)
    jpeg_probability: float = 0.5
    jpeg_quality: tuple[int, int] = (25, 90)
    fov_probability: float = 0.5
    fov_radius: Range = (0.85, 1.2)


def sample_look(rng: np.random.Generator, ranges: LookRanges = LookRanges()) -> Look:
    """Draw one `Look` from the family; the same generator state gives the same look."""
    def u(r: Range) -> float:
        return float(rng.uniform(*r))

    def logu(r: Range) -> float:
        return float(np.exp(rng.uniform(np.log(r[0]), np.log(r[1]))))

    def chance(p: float) -> bool:
        return bool(rng.random() < p)

    n = int(rng.integers(ranges.lights[0], ranges.lights[1] + 1))
    phase, radius = rng.uniform(0.0, 2.0 * np.pi), u(ranges.light_ring_mm)
    angles = phase + 2.0 * np.pi * np.arange(n) / n + rng.uniform(-0.4, 0.4, n)
    positions = tuple((float(radius * np.cos(a)), float(radius * np.sin(a)), u(ranges.light_depth_mm))
                      for a in angles)
    red = u(ranges.mucosa_red)
    green = red * u(ranges.mucosa_green_ratio)
    mucosa = (red, green, green * u(ranges.mucosa_blue_ratio))
    tint = tuple(float(m * rng.uniform(*ranges.tint_scale)) for m in mucosa)
    vessel = tuple(float(m * rng.uniform(0.25, 0.6)) for m in mucosa)
    has_vessels, has_spots = chance(ranges.vessel_probability), chance(ranges.spot_probability)
    auto = chance(ranges.auto_exposure_probability)
    return Look(
        light_positions_mm=positions,
        light_intensities=tuple(logu(ranges.light_intensity) for _ in range(n)),
        falloff_power=u(ranges.falloff_power), falloff_epsilon_mm=u(ranges.falloff_epsilon_mm),
        reference_distance_mm=u(ranges.reference_distance_mm),
        mucosa_rgb=mucosa, tint_rgb=tint,
        texture_strength=u(ranges.texture_strength), texture_contrast=u(ranges.texture_contrast),
        texture_fine=u(ranges.texture_fine),
        vessel_rgb=vessel, vessel_strength=u(ranges.vessel_strength) if has_vessels else 0.0,
        vessel_width=u(ranges.vessel_width),
        spot_threshold=u(ranges.spot_threshold), spot_strength=u(ranges.spot_strength) if has_spots else 0.0,
        wrap=u(ranges.wrap), specular_strength=u(ranges.specular_strength), shininess=logu(ranges.shininess),
        auto_exposure=auto, exposure_percentile=u(ranges.exposure_percentile),
        exposure_target=u(ranges.exposure_target), exposure_gain=logu(ranges.exposure_gain),
        white_balance=tuple(logu(ranges.white_balance) for _ in range(3)),
        gamma=u(ranges.gamma), tone_contrast=u(ranges.tone_contrast),
        vignetting_strength=u(ranges.vignetting_strength),
        blur_sigma_px=u(ranges.blur_sigma_px) if chance(ranges.blur_probability) else 0.0,
        read_noise=u(ranges.read_noise), shot_noise=u(ranges.shot_noise),
        jpeg_quality=int(rng.integers(ranges.jpeg_quality[0], ranges.jpeg_quality[1] + 1))
        if chance(ranges.jpeg_probability) else 0,
        fov_radius=u(ranges.fov_radius) if chance(ranges.fov_probability) else 0.0,
    )
