"""Camera poses on airway centerlines, their perturbation into initial poses, and difficulty levels.

DESIGN §5: ground-truth poses lie on the centerline with the optical axis on the local tangent,
pointing distally, at a random roll; an initial pose is the ground truth perturbed in the camera frame
(per-axis uniform translation and rotation vector); levels follow `D = theta + 0.1 |dt|`.

Every pose that goes into a dataset is first *quantised* to the precision of its text file (6 decimals
of mm, 9 of the unit quaternion; `quantize_pose`), so images are rendered at exactly the pose a reader
gets back from `poses.txt` / `pairs.csv`, and `D` and the level recomputed from the files are the ones
the writer used. A candidate whose `D` lies within `SamplingConfig.level_margin` of a level bound is
rejected, so no recomputation in another precision can move a pair across a bound.

Co-visibility (`covisible_fraction`) is tested on a sparse grid (`covis_grid`² pixels, default 32²) of
the ground-truth view's surface points, lifted from its full-size depth map (`grid_surface_points`);
the initial view is never rendered for the check. A point counts when it projects into the initial
camera's image, in front of it, and a ray cast from the initial camera centre towards it reaches it
without hitting another wall first: an exact occlusion test for about a thousand rays, which does not
suffer the depth-lookup errors of comparing two coarse depth maps on grazing walls.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
import torch

from bronchopt.anatomy.sdf import SDFGrid
from bronchopt.anatomy.tree import AirwayTree, Branch
from bronchopt.geometry.camera import Camera
from bronchopt.geometry.se3 import look_along, make_pose, matrix_to_quat, pose_distance, quat_to_matrix, so3_exp
from bronchopt.render.raycast import Raycaster

Level = Literal["easy", "medium", "hard"]
LEVELS: tuple[Level, ...] = ("easy", "medium", "hard")
# Upper bounds of D for each level (DESIGN §5); pairs with D >= the last bound are not used.
LEVEL_BOUNDS = {"easy": 0.4, "medium": 0.8, "hard": 1.6}
MAX_DISTANCE = LEVEL_BOUNDS[LEVELS[-1]]


@dataclass(frozen=True)
class SamplingConfig:
    """How poses are sampled and perturbed.

    Attributes:
        mode: "benchmark" (poses every `step_mm` along every branch, ±5 mm / ±25°) or "train" (poses
            uniform along the centerlines, ±10 mm / ±0.44 rad).
        step_mm: spacing of ground-truth poses along each branch (benchmark mode); in train mode the
            default number of poses per case is the total centerline length / step_mm.
        max_trans_mm: per-axis bound of the uniform camera-frame translation perturbation.
        max_rot_rad: per-axis bound of the uniform rotation-vector perturbation.
        min_covisible: least share of the ground-truth view's surface that the initial view must also see.
        covis_grid: the co-visibility test uses covis_grid x covis_grid points of the ground-truth view.
        max_tries: candidates of the right level (checked for SDF, then co-visibility) per frame before
            the frame is dropped.
        max_draws: perturbations drawn per frame in total (most are rejected by the level alone when a
            target level is asked for) before the frame is dropped.
        min_wall_clearance_mm: ground-truth camera centres need SDF <= -this (the camera fits in the lumen).
        level_margin: candidates with D within this of a level bound are rejected (see module docstring).
    """

    mode: Literal["benchmark", "train"] = "benchmark"
    step_mm: float = 5.0
    max_trans_mm: float = 5.0
    max_rot_rad: float = float(np.deg2rad(25.0))
    min_covisible: float = 0.3
    covis_grid: int = 32
    max_tries: int = 1000
    max_draws: int = 65536
    min_wall_clearance_mm: float = 0.5
    level_margin: float = 1e-6

    def __post_init__(self) -> None:
        if self.mode not in ("benchmark", "train"):
            raise ValueError(f"mode must be 'benchmark' or 'train', got {self.mode!r}")
        if not (self.step_mm > 0 and self.max_trans_mm >= 0 and self.max_rot_rad >= 0):
            raise ValueError("step_mm must be > 0 and the perturbation bounds >= 0")
        if self.max_rot_rad >= np.pi / np.sqrt(3):
            raise ValueError(f"max_rot_rad must be < pi/sqrt(3) (rotation vectors stay below pi), "
                             f"got {self.max_rot_rad}")
        if not 0.0 <= self.min_covisible <= 1.0 or self.covis_grid < 2 or self.max_tries < 1 or self.max_draws < 1:
            raise ValueError("min_covisible must lie in [0, 1], covis_grid >= 2, max_tries and max_draws >= 1")

    @classmethod
    def for_mode(cls, mode: str, **overrides) -> "SamplingConfig":
        """The paper's ranges for `mode`; `overrides` that are not None replace fields."""
        if mode == "benchmark":
            base = dict(mode="benchmark", max_trans_mm=5.0, max_rot_rad=float(np.deg2rad(25.0)))
        elif mode == "train":
            base = dict(mode="train", max_trans_mm=10.0, max_rot_rad=0.44)
        else:
            raise ValueError(f"mode must be 'benchmark' or 'train', got {mode!r}")
        base.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**base)


@dataclass(frozen=True)
class CenterlineSample:
    """A ground-truth camera placement: where on which branch, and the pose there."""

    branch_id: int
    generation: int
    arclength_mm: float
    T_world_cam: np.ndarray  # (4, 4) float64


@dataclass(frozen=True)
class InitialPose:
    """An accepted perturbation of a ground-truth pose.

    Attributes:
        T_world_cam: (4, 4) float64, quantised (see `quantize_pose`).
        fields: its 7 text fields `tx ty tz qx qy qz qw` as written to pairs.csv.
        distance: D between the (quantised) ground truth and this pose.
        level: the level of `distance`.
        covisible: share of the ground-truth view's surface it sees.
        tries: candidates of the right level examined, this one included.
    """

    T_world_cam: np.ndarray
    fields: tuple[str, ...]
    distance: float
    level: Level
    covisible: float
    tries: int


def level_of(distance: float) -> Level | None:
    """Difficulty level of a pose distance D; None when D >= 1.6 (unused)."""
    for name in LEVELS:
        if distance < LEVEL_BOUNDS[name]:
            return name
    return None


def _near_bound(distance: float, margin: float) -> bool:
    return any(abs(distance - b) < margin for b in LEVEL_BOUNDS.values())


# --- quantisation to the file precision ------------------------------------------------------------

def pose_fields(T_world_cam: np.ndarray) -> tuple[str, ...]:
    """The 7 text fields `tx ty tz qx qy qz qw` of a pose, at the precision of `write_tum`."""
    T = torch.as_tensor(np.asarray(T_world_cam, dtype=np.float64))
    t = T[:3, 3].tolist()
    q = matrix_to_quat(T[:3, :3]).tolist()
    return tuple(f"{x:.6f}" for x in t) + tuple(f"{x:.9f}" for x in q)


def pose_from_values(values: Sequence[float]) -> np.ndarray:
    """(4, 4) float64 pose from `[tx, ty, tz, qx, qy, qz, qw]`, built exactly as `read_tum` builds it."""
    data = torch.tensor([list(values)], dtype=torch.float64).reshape(-1, 7)
    return make_pose(quat_to_matrix(data[:, 3:]), data[:, :3])[0].numpy()


def quantize_pose(T_world_cam: np.ndarray) -> tuple[np.ndarray, tuple[str, ...]]:
    """The pose as a reader of its text fields gets it back, and those fields.

    Iterated to a fixed point (one extra round for about 1.5 % of poses, whose re-derived quaternion
    rounds differently in the 9th decimal), so that writing the returned pose with `write_tum` gives
    exactly the returned fields.
    """
    fields = pose_fields(T_world_cam)
    T = pose_from_values([float(f) for f in fields])
    for _ in range(4):
        again = pose_fields(T)
        if again == fields:
            break
        fields, T = again, pose_from_values([float(f) for f in again])
    return T, fields


# --- ground-truth poses ----------------------------------------------------------------------------

def _arclength(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _tangents(points: np.ndarray, s_query: np.ndarray, half_window_mm: float = 2.0) -> np.ndarray:
    """Unit proximal->distal tangents (N, 3) at arc lengths `s_query` (N,): the chord between the
    polyline points about ±half_window_mm around each (at least the neighbouring points)."""
    s = _arclength(points)
    n = len(points)
    lo = np.searchsorted(s, s_query - half_window_mm, side="left")
    hi = np.searchsorted(s, s_query + half_window_mm, side="right") - 1
    lo = np.clip(np.minimum(lo, np.searchsorted(s, s_query, side="right") - 1), 0, n - 1)
    hi = np.clip(np.maximum(hi, np.searchsorted(s, s_query, side="left")), 0, n - 1)
    same = hi <= lo
    lo = np.where(same, np.maximum(lo - 1, 0), lo)
    hi = np.where(same, np.minimum(hi + 1, n - 1), hi)
    d = points[hi] - points[lo]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _points_at(branch: Branch, s_query: np.ndarray) -> np.ndarray:
    """Points (N, 3) at arc lengths `s_query` (N,) along the branch (linear interpolation)."""
    s = _arclength(branch.points)
    return np.stack([np.interp(s_query, s, branch.points[:, k]) for k in range(3)], axis=1)


def _poses(branch: Branch, s: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses on the branch at arc lengths s, looking distally, with the given rolls."""
    T = look_along(torch.as_tensor(_points_at(branch, s)), torch.as_tensor(_tangents(branch.points, s)),
                   roll=torch.as_tensor(roll, dtype=torch.float64))
    return T.numpy()


def pose_on_branch(branch: Branch, s_mm: float, roll: float = 0.0) -> np.ndarray:
    """(4, 4) float64 `T_world_cam` at arc length `s_mm` along the branch (clipped to it), optical axis
    on the local tangent pointing distally, turned by `roll` rad about it (see `look_along`)."""
    s = np.clip(np.array([float(s_mm)]), 0.0, branch.length)
    return _poses(branch, s, np.array([float(roll)]))[0]


def _usable(tree: AirwayTree) -> list[Branch]:
    return [b for b in tree.branches if len(b.points) >= 2 and b.length > 0]


def centerline_poses(tree: AirwayTree, config: SamplingConfig, rng: np.random.Generator,
                     n_train: int | None = None, sdf: SDFGrid | None = None) -> list[CenterlineSample]:
    """Ground-truth camera poses on the centerlines.

    Benchmark mode: every `step_mm` of arc length along each branch (starting half a step in), in
    tree order. Train mode: `n_train` positions uniform over the total centerline length (default:
    total length / step_mm), in draw order. The roll about the optical axis is uniform in [0, 2π).
    With `sdf`, poses whose camera centre has SDF > -min_wall_clearance_mm are left out (benchmark)
    or drawn again (train).
    """
    branches = _usable(tree)
    if not branches:
        return []

    def keep(T: np.ndarray) -> np.ndarray:
        if sdf is None:
            return np.ones(len(T), dtype=bool)
        return sdf.sample(T[:, :3, 3]) <= -config.min_wall_clearance_mm

    out: list[CenterlineSample] = []
    if config.mode == "benchmark":
        for b in branches:
            s = np.arange(0.5 * config.step_mm, b.length, config.step_mm)
            if len(s) == 0:
                continue
            T = _poses(b, s, rng.uniform(0.0, 2.0 * np.pi, len(s)))
            out += [CenterlineSample(b.id, b.generation, float(si), Ti) for si, Ti, k in zip(s, T, keep(T)) if k]
        return out

    lengths = np.array([b.length for b in branches])
    if n_train is None:
        n_train = max(1, int(round(lengths.sum() / config.step_mm)))
    # Draw in rounds; a round's rejected poses are replaced by the next round's.
    for _ in range(100):
        need = n_train - len(out)
        if need <= 0:
            break
        which = rng.choice(len(branches), size=need, p=lengths / lengths.sum())
        s = rng.uniform(0.0, lengths[which])
        roll = rng.uniform(0.0, 2.0 * np.pi, need)
        T = np.empty((need, 4, 4))
        for k in np.unique(which):
            pick = which == k
            T[pick] = _poses(branches[k], s[pick], roll[pick])
        ok = keep(T)
        out += [CenterlineSample(branches[k].id, branches[k].generation, float(s[j]), T[j])
                for j, k in enumerate(which) if ok[j]]
    return out


def spread_evenly(samples: list, n: int | None) -> list:
    """At most `n` items picked evenly over the list (which is in centerline order)."""
    if n is None or n >= len(samples):
        return list(samples)
    idx = np.unique(np.round(np.linspace(0, len(samples) - 1, n)).astype(int))
    return [samples[i] for i in idx]


# --- initial poses ---------------------------------------------------------------------------------

def draw_perturbations(config: SamplingConfig, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """`n` camera-frame perturbations: rotation vectors (n, 3) rad and translations (n, 3) mm, each
    component uniform within ±max_rot_rad / ±max_trans_mm."""
    omega = rng.uniform(-config.max_rot_rad, config.max_rot_rad, (n, 3))
    dt = rng.uniform(-config.max_trans_mm, config.max_trans_mm, (n, 3))
    return omega, dt


def apply_perturbation(T_world_cam: np.ndarray, omega: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """`T_world_cam @ [exp(omega) | dt]`: the camera turned and shifted in its own frame. (4, 4) float64."""
    delta = make_pose(so3_exp(torch.as_tensor(omega, dtype=torch.float64)), torch.as_tensor(dt, dtype=torch.float64))
    return T_world_cam @ delta.numpy()


def pose_distance_np(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """D = theta + 0.1 |dt| between two (4, 4) poses."""
    return float(pose_distance(torch.tensor(T_a, dtype=torch.float64), torch.tensor(T_b, dtype=torch.float64)))


def grid_pixels(camera: Camera, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of an n x n (at most the image size) grid of pixels spread over the image."""
    rows = np.unique(np.round(np.linspace(0, camera.height - 1, min(n, camera.height))).astype(int))
    cols = np.unique(np.round(np.linspace(0, camera.width - 1, min(n, camera.width))).astype(int))
    return rows, cols


def grid_surface_points(depth: np.ndarray, T_world_cam: np.ndarray, camera: Camera, n: int) -> np.ndarray:
    """World points (M, 3) mm of the surface seen at an n x n pixel grid (`grid_pixels`) of a z-depth
    map (H, W) mm taken at `T_world_cam`; pixels without a surface (depth 0) are left out."""
    rows, cols = grid_pixels(camera, n)
    v, u = np.meshgrid(rows, cols, indexing="ij")
    z = depth[v, u].astype(np.float64)
    hit = z > 0
    z, u, v = z[hit], u[hit], v[hit]
    p_cam = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], axis=1)
    return p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


def covisible_fraction(raycaster: Raycaster, points_world: np.ndarray, T_world_cam: np.ndarray, camera: Camera,
                       rel_tol: float = 0.01, abs_tol_mm: float = 0.05) -> float:
    """Share of surface points `points_world` (N, 3) mm that the camera at `T_world_cam` sees.

    A point is seen when it lies in front of the camera, projects inside the image, and the ray from
    the camera centre towards it hits nothing closer than `|p - c| (1 - rel_tol) - abs_tol_mm`. Returns
    0 for no points.
    """
    if len(points_world) == 0:
        return 0.0
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    p_cam = (points_world - c) @ R
    z = p_cam[:, 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    u = camera.fx * p_cam[:, 0] / zs + camera.cx
    v = camera.fy * p_cam[:, 1] / zs + camera.cy
    inside = front & (u >= -0.5) & (u < camera.width - 0.5) & (v >= -0.5) & (v < camera.height - 0.5)
    if not inside.any():
        return 0.0
    d = points_world[inside] - c
    t, tri = raycaster.intersect(np.repeat(c[None], len(d), axis=0), d)
    length = np.linalg.norm(d, axis=1)
    # A miss (a grazing ray through the point's own edge) has no occluder.
    unblocked = (tri < 0) | (t * length >= length * (1.0 - rel_tol) - abs_tol_mm)
    return float(unblocked.sum() / len(points_world))


def sample_initial_pose(T_gt: np.ndarray, gt_points_world: np.ndarray, raycaster: Raycaster, sdf: SDFGrid,
                        camera: Camera, config: SamplingConfig, rng: np.random.Generator,
                        target_level: Level | None = None, batch: int = 256) -> InitialPose | None:
    """Draw perturbations of `T_gt` until one is usable, or None after max_tries / max_draws.

    Usable: level `target_level` (any level with D < 1.6 if None), D not within `level_margin` of a
    bound, camera centre in the lumen (SDF < 0), and co-visible fraction of the ground-truth view's
    surface points `gt_points_world` (N, 3) >= min_covisible. `T_gt` must already be quantised.
    Draws are made `batch` at a time and examined in order (level first, then the SDF of the whole
    batch at once, then the rest one by one), so which one is accepted depends on `rng` only.
    """
    tries = 0
    drawn = 0
    hi = LEVEL_BOUNDS[target_level] if target_level else MAX_DISTANCE
    lo = 0.0 if target_level in (None, LEVELS[0]) else LEVEL_BOUNDS[LEVELS[LEVELS.index(target_level) - 1]]
    R_gt, t_gt = T_gt[:3, :3], T_gt[:3, 3]
    while drawn < config.max_draws and tries < config.max_tries:
        n = min(batch, config.max_draws - drawn)
        omega, dt = draw_perturbations(config, rng, n)
        drawn += n
        # Exact for perturbations in the camera frame: theta = |omega| (< pi), |dt| is frame-free.
        d_fast = np.linalg.norm(omega, axis=1) + 0.1 * np.linalg.norm(dt, axis=1)
        candidates = np.nonzero((d_fast >= lo - 1e-6) & (d_fast < hi + 1e-6))[0][: config.max_tries - tries]
        if len(candidates) == 0:
            continue
        before, tries = tries, tries + len(candidates)
        in_lumen = sdf.sample(t_gt + dt[candidates] @ R_gt.T) < 0.0
        for position, k in enumerate(candidates):
            if not in_lumen[position]:
                continue
            T, fields = quantize_pose(apply_perturbation(T_gt, omega[k], dt[k]))
            dist = pose_distance_np(T_gt, T)
            level = level_of(dist)
            if level is None or (target_level and level != target_level) or _near_bound(dist, config.level_margin):
                continue
            if not float(sdf.sample(T[:3, 3])) < 0.0:  # the quantised centre, as a reader will see it
                continue
            cov = covisible_fraction(raycaster, gt_points_world, T, camera)
            if cov >= config.min_covisible:
                return InitialPose(T, fields, dist, level, cov, before + position + 1)
    return None
