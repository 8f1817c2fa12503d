"""Procedural airway phantom: a human-like bronchial tree after Kitaoka, Takaki & Suki (1999).

Kitaoka's rules, as used here:

1. Branching is dichotomous; a parent of diameter `d0` splits its flow into the fractions `r` (the
   minor daughter, `r <= 0.5`) and `1 - r` (the major one).
2. Daughter diameters follow the flow: `d1 = d0 r^(1/n)`, `d2 = d0 (1 - r)^(1/n)` (`n` ~ 2.8), so
   `d1^n + d2^n = d0^n` at every bifurcation.
3. Branching angles minimise power and volume for that split:
   `cos θ1 = (1 + r^(4/n) - (1 - r)^(4/n)) / (2 r^(2/n))`, `θ2` likewise with `r <-> 1 - r`.
4. A daughter is about three times as long as it is wide.
5. Each branching plane is rotated about 90° from the parent's.
6. The parent's region (its share of the lung) is cut in two by the plane that holds the parent's axis
   and is perpendicular to the new branching plane; `r` is the smaller share of that region (with a
   seeded jitter), and the major daughter heads into the larger part.
7. A daughter that would leave its lung or come too close to an existing branch is re-oriented by
   rotating the branching plane about the parent's axis, then shortened; if nothing fits, the parent
   ends there (both daughters are dropped, so every bifurcation keeps two children).
8. Branching stops at the generation cap or when the minor daughter would be narrower than the
   minimum diameter.

As in Kitaoka's paper, the trunk is given rather than grown: the carina is special, with the right
main bronchus wider, shorter and steeper, the left one longer and more horizontal.

World frame (mm), RAS-like as in a CT: +x towards the patient's right, +y anterior, +z superior
(head). The trachea runs along -z from its top end down to the carina, which is the world origin;
the right lung lies at +x, the left at -x. The volume's affine is diagonal (the voxel size on each
axis); its translation is the world position of voxel (0, 0, 0)'s centre, the volume's corner.

Branches are gently curved quadratic Bézier curves whose chord points along the rule-given
direction (angles are measured between chords), with a small smooth, zero-mean radius modulation
along each branch (wall irregularity), so a branch's mean radius is its nominal one. Optionally the
trachea and the main bronchi are not round tubes: an oval cross-section and cartilage rings (ridges
across the wall every few mm, none on the membranous posterior wall), as a real CT segmentation shows
them (`PhantomConfig.cartilage_ring_mm`, `large_airway_ovality`; off by default).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bronchopt.anatomy.limits import SPACING_MM, check_grid
from bronchopt.anatomy.tree import AirwayTree, Branch
from bronchopt.errors import InputError
from bronchopt.fileio import atomic_path

__all__ = [
    "PhantomConfig",
    "Phantom",
    "generate_phantom",
    "write_phantom",
    "kitaoka_angles",
    "centerline_path_for",
    "ct_noise_for",
    "check_phantom_out",
    "ct_resample",
    "ct_spacing_for",
]


@dataclass(frozen=True)
class PhantomConfig:
    """Settings of the procedural airway phantom. Lengths in mm, angles in degrees (config only)."""

    voxel_size_mm: float = 0.5
    """Isotropic voxel size of the mask."""
    generations: int = 6
    """Deepest generation grown (0 = trachea, 1 = main bronchi, ...)."""
    min_diameter_mm: float = 2.0
    """A branch only bifurcates if its minor daughter would be at least this wide."""
    trachea_diameter_mm: tuple[float, float] = (16.0, 20.0)
    """Range the trachea's diameter is drawn from."""
    trachea_length_mm: tuple[float, float] = (95.0, 115.0)
    """Range the trachea's length (top end to carina) is drawn from."""
    diameter_exponent: float = 2.8
    """Kitaoka's `n` in `d ∝ flow^(1/n)`."""
    r_range: tuple[float, float] = (0.2, 0.5)
    """Clamp for the flow-dividing ratio `r` of the minor daughter (below the carina)."""
    r_jitter: float = 0.05
    """Standard deviation of the noise added to the region-derived `r`."""
    carina_r_range: tuple[float, float] = (0.40, 0.46)
    """Range of the left main bronchus's flow share at the carina (the right lung is larger)."""
    length_to_diameter: float = 3.0
    """Daughter length over its diameter."""
    length_jitter: float = 0.15
    """Relative uniform jitter of branch lengths (±)."""
    angle_jitter_deg: float = 4.0
    """Uniform jitter (±) added to Kitaoka's branching angles."""
    plane_rotation_deg: float = 90.0
    """Rotation of each branching plane relative to the parent's."""
    plane_rotation_jitter_deg: float = 10.0
    """Uniform jitter (±) on that rotation."""
    right_main_angle_deg: tuple[float, float] = (20.0, 30.0)
    """Range of the right main bronchus's angle from the trachea's axis (steep)."""
    left_main_angle_deg: tuple[float, float] = (40.0, 50.0)
    """Range of the left main bronchus's angle from the trachea's axis (more horizontal)."""
    right_upper_lobe_r_range: tuple[float, float] = (0.20, 0.30)
    """Range of the right upper lobe bronchus's flow share of the right main bronchus."""
    left_upper_lobe_r_range: tuple[float, float] = (0.36, 0.46)
    """Range of the left upper lobe bronchus's flow share of the left main bronchus."""
    upper_lobe_angle_deg: tuple[float, float] = (75.0, 95.0)
    """Range of the upper lobe bronchi's angle from their main bronchus (they turn upwards)."""
    lobar_length_to_diameter: tuple[float, float] = (1.8, 2.4)
    """Range of the length over diameter of the two branches at each main bronchus's end (the
    upper lobe bronchus and the trunk below it), shorter than Kitaoka's 3 as in human airways."""
    right_main_length_to_diameter: tuple[float, float] = (1.5, 2.0)
    """Range of the right main bronchus's length over its diameter (short)."""
    left_main_length_to_diameter: tuple[float, float] = (3.4, 4.0)
    """Range of the left main bronchus's length over its diameter (long)."""
    curvature: float = 0.06
    """Largest Bézier control-point offset as a fraction of the branch length (0 = straight)."""
    wall_irregularity: float = 0.04
    """Peak relative amplitude of the smooth radius modulation along each branch."""
    cartilage_ring_mm: float = 0.0
    """Height of the cartilage rings on the trachea and the main bronchi (0: a smooth wall): ridges
    across the wall every `cartilage_ring_period_mm`, around all of it but the membranous posterior
    wall. Each of those branches draws U(0.5, 1) times this height."""
    cartilage_ring_period_mm: tuple[float, float] = (3.5, 5.0)
    """Range the spacing of the cartilage rings is drawn from."""
    large_airway_ovality: float = 0.0
    """Peak relative amplitude of the second and third harmonics of the trachea's and main bronchi's
    cross-section (0: round; ATM_001's trachea measures about 0.075 and 0.05). Each draws U(0.5, 1)
    times this, at a random angle."""
    clearance_mm: float = 1.0
    """Extra gap required between non-adjacent branches beyond the sum of their radii."""
    margin_mm: float = 4.0
    """Empty margin around the tree on every side of the volume."""
    sample_spacing_mm: float = 0.5
    """Spacing of the ground-truth centerline samples."""
    lung_semi_axes_mm: tuple[float, float, float] = (100.0, 70.0, 140.0)
    """Each lung is half an ellipsoid cut by its flat medial face: lateral, anteroposterior and vertical
    semi-axes."""
    lung_centre_below_carina_mm: float = 40.0
    """Height of the lungs' centres below the carina."""
    lung_medial_gap_mm: float = 4.0
    """Gap between the two lungs' flat medial faces."""
    region_points: int = 4000
    """Random points per lung that stand for its volume when regions are divided."""

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise InputError(f"PhantomConfig.{name} must be a positive number, got {value!r}.")

        def non_negative(name: str) -> None:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise InputError(f"PhantomConfig.{name} must be a non-negative number, got {value!r}.")

        def interval(name: str, low: float = 0.0, high: float = math.inf, open_low: bool = True) -> None:
            value = getattr(self, name)
            ok = (
                isinstance(value, tuple)
                and len(value) == 2
                and all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)
                and value[0] <= value[1]
                and (value[0] > low if open_low else value[0] >= low)
                and value[1] <= high
            )
            if not ok:
                raise InputError(
                    f"PhantomConfig.{name} must be a (low, high) pair with low <= high inside "
                    f"{'(' if open_low else '['}{low}, {high}], got {value!r}."
                )

        for name in ("voxel_size_mm", "min_diameter_mm", "diameter_exponent", "length_to_diameter",
                     "sample_spacing_mm"):
            positive(name)
        for name in ("lung_centre_below_carina_mm", "r_jitter", "length_jitter", "angle_jitter_deg", "plane_rotation_jitter_deg",
                     "curvature", "wall_irregularity", "clearance_mm", "lung_medial_gap_mm",
                     "cartilage_ring_mm", "large_airway_ovality"):
            non_negative(name)
        if not (isinstance(self.generations, int) and not isinstance(self.generations, bool)
                and 1 <= self.generations <= 12):
            raise InputError(f"PhantomConfig.generations must be an integer from 1 to 12, got {self.generations!r}.")
        if not (isinstance(self.region_points, int) and self.region_points >= 100):
            raise InputError(f"PhantomConfig.region_points must be an integer of at least 100, got {self.region_points!r}.")
        if not (isinstance(self.margin_mm, (int, float)) and self.margin_mm >= 3.0):
            raise InputError(f"PhantomConfig.margin_mm must be at least 3 mm, got {self.margin_mm!r}.")
        if not SPACING_MM[0] <= self.voxel_size_mm <= SPACING_MM[1]:
            raise InputError(f"The phantom voxel size must be {SPACING_MM[0]}-{SPACING_MM[1]} mm, "
                             f"got {self.voxel_size_mm!r}.")
        if self.length_jitter >= 1.0:
            raise InputError(f"PhantomConfig.length_jitter must be below 1, got {self.length_jitter!r}.")
        if self.curvature > 0.5 or self.wall_irregularity > 0.3:
            raise InputError("PhantomConfig.curvature must be at most 0.5 and wall_irregularity at most 0.3.")
        if self.cartilage_ring_mm > 2.0 or self.large_airway_ovality > 0.2:
            raise InputError("PhantomConfig.cartilage_ring_mm must be at most 2 mm and large_airway_ovality at most 0.2.")
        interval("trachea_diameter_mm")
        interval("trachea_length_mm")
        interval("r_range", 0.0, 0.5)
        interval("carina_r_range", 0.0, 0.5)
        interval("right_main_angle_deg", 0.0, 90.0)
        interval("left_main_angle_deg", 0.0, 90.0)
        interval("right_upper_lobe_r_range", 0.0, 0.5)
        interval("left_upper_lobe_r_range", 0.0, 0.5)
        interval("upper_lobe_angle_deg", 0.0, 150.0)
        interval("cartilage_ring_period_mm", 1.0, 20.0, open_low=False)
        interval("lobar_length_to_diameter")
        interval("right_main_length_to_diameter")
        interval("left_main_length_to_diameter")
        axes = self.lung_semi_axes_mm
        if not (isinstance(axes, tuple) and len(axes) == 3
                and all(isinstance(a, (int, float)) and math.isfinite(a) and a > 0 for a in axes)):
            raise InputError(f"PhantomConfig.lung_semi_axes_mm must be three positive numbers, got {axes!r}.")


@dataclass
class Phantom:
    """A generated phantom.

    Attributes:
        mask: (I, J, K) bool, True inside the airway lumen.
        affine: (4, 4) float64 voxel index -> world mm (diagonal spacing, corner voxel's centre).
        tree: ground-truth centerline in world mm (trachea = root, generation 0).
        config: the settings it was generated with.
        seed: the seed it was generated from.
    """

    mask: np.ndarray
    affine: np.ndarray
    tree: AirwayTree
    config: PhantomConfig = field(default_factory=PhantomConfig)
    seed: int = 0


def kitaoka_angles(r: float | np.ndarray, n: float = 2.8) -> tuple[np.ndarray, np.ndarray]:
    """Branching angles (rad) of the daughters taking the flow fractions `r` and `1 - r`.

    `cos θ1 = (1 + r^(4/n) - (1 - r)^(4/n)) / (2 r^(2/n))`, `θ2` likewise with `r <-> 1 - r`
    (Kitaoka et al. 1999, minimum power and volume). `r` in (0, 1).
    """
    r = np.asarray(r, dtype=np.float64)
    q = 1.0 - r
    cos1 = (1.0 + r ** (4 / n) - q ** (4 / n)) / (2.0 * r ** (2 / n))
    cos2 = (1.0 + q ** (4 / n) - r ** (4 / n)) / (2.0 * q ** (2 / n))
    return np.arccos(np.clip(cos1, -1.0, 1.0)), np.arccos(np.clip(cos2, -1.0, 1.0))


def centerline_path_for(nifti_path: str | Path) -> Path:
    """`airway.nii.gz` -> `airway.centerline.json` in the same folder."""
    nifti_path = Path(nifti_path)
    stem = re.sub(r"\.nii(\.gz)?$", "", nifti_path.name)
    return nifti_path.with_name(stem + ".centerline.json")


# ----------------------------------------------------------------------------------------------
# geometry helpers


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation of `v` about the unit `axis` by `angle` rad."""
    c, s = math.cos(angle), math.sin(angle)
    return v * c + np.cross(axis, v) * s + axis * np.dot(axis, v) * (1.0 - c)


def _perpendicular_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(np.cross(d, helper))
    return e1, np.cross(d, e1)


def _bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = t[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2


def _sample_by_arclength(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ~`spacing` mm of arc along the quadratic Bézier, and their arc lengths."""
    t = np.linspace(0.0, 1.0, 257)
    dense = _bezier(p0, p1, p2, t)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    count = max(2, int(math.ceil(s[-1] / spacing)) + 1)
    s_out = np.linspace(0.0, s[-1], count)
    t_out = np.interp(s_out, s, t)
    points = _bezier(p0, p1, p2, t_out)
    points[0], points[-1] = p0, p2
    return points, s_out


def _segment_distances(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Distances between segments p0[i]-p1[i] and q0[j]-q1[j]: (M, 3) x (K, 3) -> (M, K) mm.

    Closest points of two segments (Ericson, Real-Time Collision Detection §5.1.9), vectorised;
    segments are assumed to have positive length.
    """
    d1 = (p1 - p0)[:, None, :]
    d2 = (q1 - q0)[None, :, :]
    w = p0[:, None, :] - q0[None, :, :]
    a = np.sum(d1 * d1, axis=-1)
    e = np.sum(d2 * d2, axis=-1)
    b = np.sum(d1 * d2, axis=-1)
    c = np.sum(d1 * w, axis=-1)
    f = np.sum(d2 * w, axis=-1)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-12 * a * e, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0.0, np.clip(-c / a, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    diff = w + s[..., None] * d1 - t[..., None] * d2
    return np.linalg.norm(diff, axis=-1)


# ----------------------------------------------------------------------------------------------
# growth


@dataclass
class _Grown:
    """A branch during growth, with what the next bifurcation needs."""

    id: int
    parent: int | None
    generation: int
    points: np.ndarray  # (N, 3) fine samples
    radius: np.ndarray  # (N,)
    diameter: float  # nominal (the mean of `radius`, doubled)
    direction: np.ndarray  # unit chord
    plane_normal: np.ndarray  # normal of the plane it was born in (with its sibling)
    lung: int  # 0 right, 1 left, -1 trachea
    region: np.ndarray  # indices into the lung's region points


@dataclass
class _Candidate:
    start: np.ndarray
    end: np.ndarray
    control: np.ndarray
    diameter: float
    direction: np.ndarray
    coarse: np.ndarray


class _Lungs:
    """Two lungs beside the trachea's lower part, and random points that fill them.

    Each lung is half an ellipsoid: a flat medial face (the mediastinum) a little off the midline,
    a rounded lateral surface, an apex above the carina and a base below it.
    """

    def __init__(self, config: PhantomConfig, rng: np.random.Generator) -> None:
        self.axes = np.asarray(config.lung_semi_axes_mm, dtype=np.float64)
        half_gap = config.lung_medial_gap_mm / 2.0
        # Lung 0 is the right one (+x), lung 1 the left; their centres sit slightly posterior.
        self.sides = np.array([1.0, -1.0])
        self.centre = np.array([half_gap, -0.1 * self.axes[1], -config.lung_centre_below_carina_mm])
        self.points = [self._fill(k, config.region_points, rng) for k in range(2)]

    def _local(self, k: int, p: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(p).copy()
        p[:, 0] *= self.sides[k]
        return (p - self.centre) / self.axes

    def _fill(self, k: int, count: int, rng: np.random.Generator) -> np.ndarray:
        chunks, have = [], 0
        while have < count:
            u = rng.uniform(-1.0, 1.0, size=(2 * count, 3))
            u[:, 0] = np.abs(u[:, 0])
            u = u[np.sum(u * u, axis=1) <= 1.0]
            chunks.append(u)
            have += len(u)
        p = np.concatenate(chunks)[:count] * self.axes + self.centre
        p[:, 0] *= self.sides[k]
        return p

    def contains(self, k: int, p: np.ndarray) -> np.ndarray:
        u = self._local(k, p)
        return (u[:, 0] >= 0.0) & (np.sum(u * u, axis=1) <= 1.0)


class _Grower:
    def __init__(self, seed: int, config: PhantomConfig) -> None:
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.lungs = _Lungs(config, self.rng)
        self.branches: list[_Grown] = []
        self._coarse: list[np.ndarray] = []  # per branch: (8, 2, 3) segments
        self._coarse_radius: list[float] = []

    # -- one branch

    def _wall(self, s: np.ndarray, radius: float) -> np.ndarray:
        """Nominal radius with a smooth zero-mean modulation of peak amplitude `wall_irregularity`."""
        amp = self.config.wall_irregularity
        wavelengths = self.rng.uniform(6.0, 24.0, size=3)
        phases = self.rng.uniform(0.0, 2 * math.pi, size=3)
        weights = self.rng.uniform(0.3, 1.0, size=3)
        g = np.sum(weights[:, None] * np.sin(2 * math.pi * s[None, :] / wavelengths[:, None] + phases[:, None]), axis=0)
        g = g - g.mean()
        peak = np.max(np.abs(g))
        if amp == 0.0 or peak < 1e-9:
            return np.full_like(s, radius)
        return radius * (1.0 + amp * g / peak)

    def _candidate(self, start: np.ndarray, direction: np.ndarray, length: float, diameter: float,
                   bow: float, bow_angle: float) -> _Candidate:
        end = start + length * direction
        e1, e2 = _perpendicular_basis(direction)
        offset = bow * length * (math.cos(bow_angle) * e1 + math.sin(bow_angle) * e2)
        control = 0.5 * (start + end) + offset
        coarse = _bezier(start, control, end, np.linspace(0.0, 1.0, 9))
        return _Candidate(start, end, control, diameter, direction, coarse)

    def _add(self, cand: _Candidate, parent: int | None, generation: int, normal: np.ndarray,
             lung: int, region: np.ndarray) -> _Grown:
        points, s = _sample_by_arclength(cand.start, cand.control, cand.end, self.config.sample_spacing_mm)
        radius = self._wall(s, cand.diameter / 2.0)
        grown = _Grown(len(self.branches), parent, generation, points, radius, cand.diameter,
                       cand.direction, normal, lung, region)
        self.branches.append(grown)
        self._coarse.append(np.stack([cand.coarse[:-1], cand.coarse[1:]], axis=1))
        self._coarse_radius.append(float(radius.max()))
        return grown

    def _clear(self, cand: _Candidate, parent: int) -> bool:
        """Clearance against every branch except the parent (whose end it starts from)."""
        radius = cand.diameter / 2.0 * (1.0 + self.config.wall_irregularity)
        others = [k for k in range(len(self.branches)) if k != parent]
        if not others:
            return True
        segs = np.concatenate([self._coarse[k] for k in others])
        limits = np.repeat([self._coarse_radius[k] for k in others], 8) + radius + self.config.clearance_mm
        dist = _segment_distances(cand.coarse[:-1], cand.coarse[1:], segs[:, 0], segs[:, 1])
        return bool(np.all(dist.min(axis=0) > limits))

    def _inside(self, cand: _Candidate, lung: int) -> bool:
        """Whether the distal quarter of the branch lies in its lung (its start may sit at the hilum)."""
        return bool(np.all(self.lungs.contains(lung, cand.coarse[6:])))

    # -- the tree

    def grow(self) -> list[_Grown]:
        cfg, rng = self.config, self.rng
        d_trachea = rng.uniform(*cfg.trachea_diameter_mm)
        l_trachea = rng.uniform(*cfg.trachea_length_mm)
        down = np.array([0.0, 0.0, -1.0])
        top = -l_trachea * down
        trachea = self._candidate(top, down, l_trachea, d_trachea, rng.uniform(0.0, 0.5 * cfg.curvature),
                                  rng.uniform(0.0, 2 * math.pi))
        # The carina's branching plane is coronal: its normal is the anteroposterior axis.
        root = self._add(trachea, None, 0, np.array([0.0, 1.0, 0.0]), -1, np.empty(0, dtype=int))
        self._carina(root)
        queue = [b for b in self.branches if b.generation == 1]
        while queue:
            parent = queue.pop(0)
            queue.extend(self._bifurcate(parent))
        return self.branches

    def _carina(self, trachea: _Grown) -> None:
        cfg, rng, n = self.config, self.rng, self.config.diameter_exponent
        t = trachea.direction
        normal = trachea.plane_normal
        lateral = np.cross(t, normal)  # +x: the patient's right
        r_left = rng.uniform(*cfg.carina_r_range)
        sides = [  # (lung, flow share, angle, length ratio, sign towards that side)
            (0, 1.0 - r_left, math.radians(rng.uniform(*cfg.right_main_angle_deg)),
             rng.uniform(*cfg.right_main_length_to_diameter), 1.0),
            (1, r_left, math.radians(rng.uniform(*cfg.left_main_angle_deg)),
             rng.uniform(*cfg.left_main_length_to_diameter), -1.0),
        ]
        for lung, share, angle, ratio, sign in sides:
            d = trachea.diameter * share ** (1.0 / n)
            direction = math.cos(angle) * t + sign * math.sin(angle) * lateral
            cand = self._candidate(trachea.points[-1], direction, ratio * d, d,
                                   rng.uniform(0.0, cfg.curvature), rng.uniform(0.0, 2 * math.pi))
            self._add(cand, trachea.id, 1, normal, lung, np.arange(len(self.lungs.points[lung])))

    def _lobar(self, main: _Grown) -> list[_Grown]:
        """Main bronchus -> upper lobe bronchus (minor, turning upwards) + the continuation below.

        Part of the given trunk: the plane stays coronal (as the carina's) and the upper lobe's angle
        comes from the config; the continuation takes Kitaoka's angle for the split.
        """
        cfg, rng, n = self.config, self.rng, self.config.diameter_exponent
        r = rng.uniform(*(cfg.right_upper_lobe_r_range if main.lung == 0 else cfg.left_upper_lobe_r_range))
        theta_upper = math.radians(rng.uniform(*cfg.upper_lobe_angle_deg))
        theta_cont = float(kitaoka_angles(r, n)[1]) + math.radians(rng.uniform(-cfg.angle_jitter_deg, cfg.angle_jitter_deg))
        tilt = math.radians(rng.uniform(-cfg.plane_rotation_jitter_deg, cfg.plane_rotation_jitter_deg))
        ratios = rng.uniform(*cfg.lobar_length_to_diameter, size=2)
        bows = rng.uniform(0.0, cfg.curvature, size=2)
        bow_angles = rng.uniform(0.0, 2 * math.pi, size=2)
        t = main.direction
        start = main.points[-1]
        normal = _rotate(_unit(main.plane_normal - np.dot(main.plane_normal, t) * t), t, tilt)
        up = np.cross(t, normal)
        if up[2] < 0:
            up = -up
        dirs = [math.cos(theta_upper) * t + math.sin(theta_upper) * up,
                math.cos(theta_cont) * t - math.sin(theta_cont) * up]
        diameters = [main.diameter * r ** (1 / n), main.diameter * (1 - r) ** (1 / n)]
        region_pts = self.lungs.points[main.lung][main.region]
        upper = (region_pts - start) @ _unit(dirs[0] - dirs[1]) > 0.0
        for scale in (1.0, 0.75, 0.55):
            cands = [self._candidate(start, d, scale * ratios[k] * diam, diam,
                                     bows[k], bow_angles[k])
                     for k, (d, diam) in enumerate(zip(dirs, diameters))]
            if all(self._clear(c, main.id) for c in cands):
                return [self._add(c, main.id, 2, normal, main.lung, main.region[sel])
                        for c, sel in zip(cands, (upper, ~upper))]
        return []

    def _bifurcate(self, parent: _Grown) -> list[_Grown]:
        cfg, rng, n = self.config, self.rng, self.config.diameter_exponent
        if parent.generation >= cfg.generations:
            return []
        if parent.generation == 1:
            return self._lobar(parent)
        # Every random draw for this bifurcation happens up front, so the stream does not depend on
        # how many candidate orientations are tried.
        r_noise = rng.normal(0.0, cfg.r_jitter)
        angle_noise = np.radians(rng.uniform(-cfg.angle_jitter_deg, cfg.angle_jitter_deg, size=2))
        length_noise = 1.0 + rng.uniform(-cfg.length_jitter, cfg.length_jitter, size=2)
        plane_noise = math.radians(rng.uniform(-cfg.plane_rotation_jitter_deg, cfg.plane_rotation_jitter_deg))
        bows = rng.uniform(0.0, cfg.curvature, size=2)
        bow_angles = rng.uniform(0.0, 2 * math.pi, size=2)

        t = parent.direction
        start = parent.points[-1]
        base_normal = _unit(parent.plane_normal - np.dot(parent.plane_normal, t) * t)
        base_normal = _rotate(base_normal, t, math.radians(cfg.plane_rotation_deg) + plane_noise)
        region_pts = self.lungs.points[parent.lung][parent.region]
        # Near the size limit the split is made more even rather than the minor daughter too thin.
        r_low = max(cfg.r_range[0], (cfg.min_diameter_mm / parent.diameter) ** n)
        if r_low > cfg.r_range[1]:
            return []

        for scale in (1.0, 0.75, 0.55):
            for turn_deg in (0.0, 30.0, -30.0, 60.0, -60.0, 90.0):
                normal = _rotate(base_normal, t, math.radians(turn_deg))
                side = np.cross(t, normal)  # in the new branching plane, perpendicular to the parent
                above = (region_pts - start) @ side > 0.0
                share_above = float(above.mean()) if len(above) else 0.5
                r = float(np.clip(min(share_above, 1.0 - share_above) + r_noise, r_low, cfg.r_range[1]))
                d_minor, d_major = parent.diameter * r ** (1 / n), parent.diameter * (1 - r) ** (1 / n)
                theta_minor, theta_major = kitaoka_angles(r, n)
                major_sign = 1.0 if share_above >= 0.5 else -1.0
                specs = [  # (diameter, angle, sign, region mask)
                    (d_major, float(theta_major) + angle_noise[0], major_sign, above if major_sign > 0 else ~above),
                    (d_minor, float(theta_minor) + angle_noise[1], -major_sign, ~above if major_sign > 0 else above),
                ]
                cands = []
                for k, (d, theta, sign, _) in enumerate(specs):
                    direction = math.cos(theta) * t + sign * math.sin(theta) * side
                    length = scale * cfg.length_to_diameter * d * length_noise[k]
                    cands.append(self._candidate(start, direction, length, d, bows[k], bow_angles[k]))
                if all(self._inside(c, parent.lung) and self._clear(c, parent.id) for c in cands):
                    return [
                        self._add(c, parent.id, parent.generation + 1, normal, parent.lung,
                                  parent.region[spec[3]])
                        for c, spec in zip(cands, specs)
                    ]
        return []


# ----------------------------------------------------------------------------------------------
# rasterisation


@dataclass(frozen=True)
class _WallShape:
    """The wall of a large airway that is not a round tube: an oval cross-section and cartilage rings
    (`PhantomConfig.cartilage_ring_mm`, `large_airway_ovality`)."""

    e1: np.ndarray  # (N, 3) unit, perpendicular to the branch at each point, towards its posterior wall
    s: np.ndarray  # (N,) arc length at each point, mm
    ring_mm: float  # ridge height, peak to trough
    period_mm: float
    phase: float
    harmonics: tuple[tuple[int, float, float], ...]  # (order, relative amplitude, angle rad)

    def radius(self, r0: np.ndarray, s: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Wall radius (mm) at nominal radius `r0` (mm), arc length `s` (mm) and angle `theta` (rad,
        0 = posterior); all broadcast."""
        shape = 1.0
        for order, amp, angle in self.harmonics:
            shape = shape + amp * np.cos(order * (theta - angle))
        # A ridge profile with zero mean along the branch, so the mean radius stays the nominal one;
        # the rings stand into the lumen, and the membranous wall (within ~50° of posterior) has none.
        ring = ((1.0 + np.cos(2 * math.pi * s / self.period_mm + self.phase)) / 2.0) ** 3 - 5.0 / 16.0
        sector = 0.5 * (1.0 + np.tanh((0.6 - np.cos(theta)) / 0.12))
        return r0 * shape - self.ring_mm * ring * sector

    @property
    def reach(self) -> tuple[float, float]:
        """How far the wall can stand outside the nominal radius: (factor on it, mm beyond that)."""
        return 1.0 + sum(a for _, a, _ in self.harmonics), self.ring_mm * 5.0 / 16.0


def _wall_shapes(grown: list[_Grown], config: PhantomConfig, seed: int) -> dict[int, _WallShape]:
    """The trachea's and main bronchi's wall shapes, drawn from their own stream of the seed (the tree
    itself is the same with and without them)."""
    if config.cartilage_ring_mm == 0.0 and config.large_airway_ovality == 0.0:
        return {}
    rng = np.random.default_rng([seed, 0x7269_6E67])
    posterior = np.array([0.0, -1.0, 0.0])
    shapes = {}
    for b in grown:
        if b.generation > 1:
            continue
        tangent = np.gradient(b.points, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        e1 = posterior[None, :] - (tangent @ posterior)[:, None] * tangent
        norm = np.linalg.norm(e1, axis=1, keepdims=True)
        if float(norm.min()) < 0.3:  # a branch that runs anteroposteriorly: any perpendicular will do
            e1 = np.stack([_perpendicular_basis(t)[0] for t in tangent])
        else:
            e1 = e1 / norm
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(b.points, axis=0), axis=1))]
        ov = config.large_airway_ovality
        shapes[b.id] = _WallShape(
            e1=e1, s=s, ring_mm=float(rng.uniform(0.5, 1.0) * config.cartilage_ring_mm),
            period_mm=float(rng.uniform(*config.cartilage_ring_period_mm)),
            phase=float(rng.uniform(0.0, 2 * math.pi)),
            harmonics=((2, float(rng.uniform(0.5, 1.0) * ov), float(rng.uniform(0.0, math.pi))),
                       (3, float(rng.uniform(0.5, 1.0) * ov), float(rng.uniform(0.0, 2 * math.pi / 3)))),
        )
    return shapes


def _rasterise(branches: list[_Grown], voxel: float, margin: float, spacing: float,
               walls: dict[int, _WallShape] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Union of tapered capsules along every branch's polyline -> (mask, affine). A branch in `walls`
    is a tube of that wall shape instead, its pieces overlapping by a voxel, with round end caps."""
    walls = walls or {}
    lo = np.min([np.min(b.points - b.radius.max(), axis=0) for b in branches], axis=0) - margin
    hi = np.max([np.max(b.points + b.radius.max(), axis=0) for b in branches], axis=0) + margin
    shape = tuple(int(v) for v in np.ceil((hi - lo) / voxel).astype(int) + 1)
    check_grid(shape, [voxel] * 3, "the phantom", "use a coarser voxel size")
    affine = np.diag([voxel, voxel, voxel, 1.0])
    affine[:3, 3] = lo
    mask = np.zeros(shape, dtype=bool)
    axes = [lo[k] + voxel * np.arange(shape[k]) for k in range(3)]
    for b in branches:
        # Capsules much shorter than their radius only repeat each other's work; a stride makes
        # each up to half a radius (at most 2 mm) long, short enough to follow the wall modulation.
        stride = max(1, int(round(min(0.5 * b.radius.min(), 2.0) / spacing)))
        idx = np.unique(np.r_[np.arange(0, len(b.points), stride), len(b.points) - 1])
        pts, rad = b.points[idx], b.radius[idx]
        wall = walls.get(b.id)
        for k, (a, c, ra, rc) in enumerate(zip(pts[:-1], pts[1:], rad[:-1], rad[1:])):
            rmax = max(ra, rc)
            if wall is not None:
                factor, extra = wall.reach
                rmax = rmax * factor + extra + voxel
            box_lo = np.maximum(np.floor((np.minimum(a, c) - rmax - lo) / voxel).astype(int), 0)
            box_hi = np.minimum(np.ceil((np.maximum(a, c) + rmax - lo) / voxel).astype(int) + 1, shape)
            gx = axes[0][box_lo[0]:box_hi[0], None, None] - a[0]
            gy = axes[1][None, box_lo[1]:box_hi[1], None] - a[1]
            gz = axes[2][None, None, box_lo[2]:box_hi[2]] - a[2]
            u = c - a
            uu = float(u @ u)
            t_raw = (gx * u[0] + gy * u[1] + gz * u[2]) / uu
            t = np.clip(t_raw, 0.0, 1.0)
            if wall is None:
                dist2 = (gx - t * u[0]) ** 2 + (gy - t * u[1]) ** 2 + (gz - t * u[2]) ** 2
                inside = dist2 <= (ra + t * (rc - ra)) ** 2
            else:
                inside = _shaped_piece(wall, idx[k], idx[k + 1], (gx, gy, gz), u, t_raw, ra, rc, voxel,
                                       first=k == 0, last=k == len(pts) - 2)
            mask[box_lo[0]:box_hi[0], box_lo[1]:box_hi[1], box_lo[2]:box_hi[2]] |= inside
    return mask, affine


def _shaped_piece(wall: _WallShape, ia: int, ic: int, g: tuple[np.ndarray, np.ndarray, np.ndarray],
                  u: np.ndarray, t_raw: np.ndarray, ra: float, rc: float, voxel: float, first: bool,
                  last: bool) -> np.ndarray:
    """Voxels inside one piece (points `ia` to `ic`) of a branch with a shaped wall: the tube between
    the piece's end planes, widened by a voxel at inner joints so that pieces overlap, plus a round cap
    (the nominal radius) at the branch's two ends. `g`: voxel centres minus the piece's start (mm)."""
    gx, gy, gz = g
    length = math.sqrt(float(u @ u))
    axis = u / length
    e1 = wall.e1[ia] - (wall.e1[ia] @ axis) * axis
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    wx, wy, wz = gx - t_raw * u[0], gy - t_raw * u[1], gz - t_raw * u[2]
    d = np.sqrt(wx**2 + wy**2 + wz**2)
    theta = np.arctan2(wx * e2[0] + wy * e2[1] + wz * e2[2], wx * e1[0] + wy * e1[1] + wz * e1[2])
    t = np.clip(t_raw, 0.0, 1.0)
    r = wall.radius(ra + t * (rc - ra), wall.s[ia] + t_raw * (wall.s[ic] - wall.s[ia]), theta)
    lo = 0.0 if first else -voxel / length
    hi = 1.0 if last else 1.0 + voxel / length
    inside = (t_raw >= lo) & (t_raw <= hi) & (d <= r)
    if first:
        inside |= (t_raw < 0) & (gx**2 + gy**2 + gz**2 <= ra**2)
    if last:
        inside |= (t_raw > 1) & ((gx - u[0]) ** 2 + (gy - u[1]) ** 2 + (gz - u[2]) ** 2 <= rc**2)
    return inside


# ----------------------------------------------------------------------------------------------
# public API


def generate_phantom(seed: int, config: PhantomConfig = PhantomConfig()) -> Phantom:
    """Grow a seeded airway tree and rasterise it.

    Args:
        seed: non-negative integer; the same seed and config give an identical phantom.
        config: phantom settings.

    Returns:
        `Phantom` with `mask` (I, J, K) bool at `config.voxel_size_mm`, its `affine` (world mm, see
        the module docstring for the frame) and the ground-truth `tree` (exact polylines sampled every
        `config.sample_spacing_mm`, radii per point).

    Raises:
        InputError: if the seed is not a non-negative integer or the config is not a PhantomConfig.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"The phantom seed must be a non-negative integer, got {seed!r}.")
    if not isinstance(config, PhantomConfig):
        raise InputError(f"The phantom config must be a PhantomConfig, got {type(config).__name__}.")
    grown = _Grower(int(seed), config).grow()
    mask, affine = _rasterise(grown, config.voxel_size_mm, config.margin_mm, config.sample_spacing_mm,
                              _wall_shapes(grown, config, int(seed)))
    tree = AirwayTree(
        root=grown[0].id,
        branches=[Branch(b.id, b.parent, b.generation, b.points, b.radius) for b in grown],
    )
    return Phantom(mask=mask, affine=affine, tree=tree, config=config, seed=int(seed))


def ct_spacing_for(seed: int) -> tuple[float, float, float]:
    """A clinical CT voxel size (mm per array axis) drawn from `seed`: two equal in-plane axes from
    U(0.6, 0.95) mm and the slice axis from U(0.5, 1.0) mm, on an array axis drawn too (real headers
    put it anywhere). Deterministic per seed; the training phantoms' coarse copies use it."""
    rng = np.random.default_rng([int(seed), 5])
    spacing = [float(rng.uniform(0.6, 0.95))] * 3
    spacing[int(rng.integers(3))] = float(rng.uniform(0.5, 1.0))
    return tuple(round(v, 3) for v in spacing)


def ct_resample(phantom: Phantom, spacing_mm: tuple[float, float, float], segmentation_noise: float = 0.0,
                seed: int = 0) -> Phantom:
    """The phantom as a CT at another voxel size (mm per array axis, e.g. anisotropic) would segment it.

    Each voxel of the coarser grid is airway when the share of the fine mask inside it (a box the size
    of the new voxel: the partial-volume effect) is at least one half. The grid keeps the phantom's
    corner voxel centre and axis directions; the ground-truth tree is unchanged (world mm). Real
    segmentations at 0.6-1 mm carry the staircase and facets this produces, which the 0.5 mm phantoms
    lack (BENCHMARKS.md, "Session 5: depth on coarse voxels").

    `segmentation_noise` > 0 also gives the boundary the voxel-scale irregularity of a real
    segmentation (a thresholded CT, or a network's mask): noise of that standard deviation, smooth over
    about one voxel (`seed`), is added to the share on the voxels within one voxel of the boundary
    before the threshold; the largest connected component is kept and its holes filled, so the tree
    stays one closed lumen (BENCHMARKS.md, "Session 7: segmentation noise").

    Raises:
        InputError: a spacing that is not three sizes within `limits.SPACING_MM`, or finer than the
            phantom's own voxels; a `segmentation_noise` outside [0, 0.5].
    """
    from scipy import ndimage

    sp = np.asarray(spacing_mm, dtype=np.float64)
    fine = np.abs(np.diag(phantom.affine)[:3])
    if sp.shape != (3,) or not np.all(np.isfinite(sp)) or np.any(sp < SPACING_MM[0]) or np.any(sp > SPACING_MM[1]):
        raise InputError(f"The CT spacing must be three voxel sizes of {SPACING_MM[0]}-{SPACING_MM[1]} mm, "
                         f"got {spacing_mm!r}.")
    if not 0.0 <= segmentation_noise <= 0.5:
        raise InputError(f"The segmentation noise must be within 0-0.5 (a share of a voxel), got {segmentation_noise!r}.")
    if np.any(sp < fine - 1e-9):
        raise InputError(f"The CT spacing {tuple(sp)} mm is finer than the phantom's voxels {tuple(fine)} mm.")
    step = sp / fine                                      # coarse voxel in fine voxels, per axis
    box = np.maximum(np.round(step), 1).astype(int)
    share = ndimage.uniform_filter(phantom.mask.astype(np.float32), size=box, mode="constant")
    shape = np.floor((np.array(phantom.mask.shape) - 1) / step).astype(int) + 1
    check_grid(tuple(int(v) for v in shape), list(sp), "the resampled phantom", "use a coarser voxel size")
    # an even box is centred half a voxel before its index: sample half a voxel on
    grid = np.meshgrid(*[np.arange(n) * st + 0.5 * (b % 2 == 0) for n, st, b in zip(shape, step, box)],
                       indexing="ij", sparse=True)
    coords = np.stack(np.broadcast_arrays(*grid)).reshape(3, -1)
    share = ndimage.map_coordinates(share, coords, order=1, mode="constant").reshape(shape)
    mask = share >= 0.5
    if segmentation_noise > 0:
        mask = _noisy_boundary(mask, share, segmentation_noise, seed)
    affine = phantom.affine.copy()
    affine[:3, :3] = phantom.affine[:3, :3] @ np.diag(step)
    return Phantom(mask=mask, affine=affine, tree=phantom.tree, config=phantom.config, seed=phantom.seed)


def _noisy_boundary(mask: np.ndarray, share: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    """`ct_resample`'s segmentation noise: the boundary band's share plus smooth noise, thresholded;
    the largest component, holes filled. mask, share: (I, J, K) bool / float."""
    from scipy import ndimage

    rng = np.random.default_rng([int(seed), 7])
    noise = ndimage.gaussian_filter(rng.standard_normal(mask.shape).astype(np.float32), 1.0)
    noise *= sigma / max(float(noise.std()), 1e-12)
    band = ndimage.binary_dilation(mask) & ~ndimage.binary_erosion(mask)
    noisy = np.where(band, share + noise >= 0.5, mask)
    labels, count = ndimage.label(noisy)
    if count > 1:
        sizes = ndimage.sum_labels(noisy, labels, index=np.arange(1, count + 1))
        noisy = labels == 1 + int(np.argmax(sizes))
    return ndimage.binary_fill_holes(noisy)


def ct_noise_for(seed: int) -> float:
    """A segmentation-noise level (`ct_resample`) drawn from `seed`: U(0.1, 0.3) of a voxel. The range
    was set before any training with it and not tuned (BENCHMARKS.md, "Session 7")."""
    return round(float(np.random.default_rng([int(seed), 9]).uniform(0.1, 0.3)), 3)


def check_phantom_out(out_path: str | Path) -> Path:
    """`out_path` as a Path if the phantom can be written there (a .nii/.nii.gz file name, not a
    folder, in a folder); else an `InputError`. Cheap: call it before generating."""
    out_path = Path(out_path)
    if not re.search(r"\.nii(\.gz)?$", out_path.name) or re.fullmatch(r"\.nii(\.gz)?", out_path.name):
        raise InputError(f"The phantom output must be a .nii or .nii.gz file name, got {str(out_path)!r}.")
    for p in (out_path, centerline_path_for(out_path)):
        if p.is_dir():
            raise InputError(f"{p}: is a folder; the phantom output must be a .nii or .nii.gz file name.")
        for parent in p.parents:
            if parent.exists():
                if not parent.is_dir():
                    raise InputError(f"{parent}: is a file, not a folder to write the phantom in.")
                break
    return out_path


def write_phantom(phantom: Phantom, out_path: str | Path) -> tuple[Path, Path]:
    """Write the mask as a uint8 binary NIfTI and the ground truth beside it, both atomically.

    Args:
        phantom: a generated phantom.
        out_path: `.nii.gz` or `.nii` file name; the centerline goes to `<name>.centerline.json`.

    Returns:
        (nifti_path, centerline_path).

    Raises:
        InputError: if `out_path` does not end in `.nii` or `.nii.gz`.
    """
    from bronchopt.anatomy.io import save_mask_nifti

    out_path = check_phantom_out(out_path)
    centerline_path = centerline_path_for(out_path)
    try:
        save_mask_nifti(phantom.mask, phantom.affine, out_path, f"bronchopt phantom seed={phantom.seed}")
        phantom.tree.save(centerline_path)
    except OSError as e:
        raise InputError(f"{out_path}: cannot write the phantom ({e.strerror or e}).") from None
    return out_path, centerline_path
