"""Camera poses on airway centerlines, their perturbation into initial poses, and difficulty levels.

DESIGN §5: ground-truth poses lie on the centerline with the optical axis on the local tangent,
pointing distally, at a random roll; an initial pose is the ground truth perturbed in the camera frame
(per-axis uniform translation and rotation vector); levels follow `D = theta + 0.1 |dt|`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from bronchopt.anatomy.tree import AirwayTree, Branch
from bronchopt.geometry.camera import Camera
from bronchopt.geometry.se3 import inverse, look_along, make_pose, pose_distance, so3_exp

Level = Literal["easy", "medium", "hard"]
LEVELS: tuple[Level, ...] = ("easy", "medium", "hard")
# Upper bounds of D for each level (DESIGN §5); pairs with D >= the last bound are not used.
LEVEL_BOUNDS = {"easy": 0.4, "medium": 0.8, "hard": 1.6}


@dataclass(frozen=True)
class SamplingConfig:
    """How poses are sampled and perturbed.

    Attributes:
        mode: "benchmark" (poses every `step_mm` along every branch, ±5 mm / ±25°) or "train" (poses
            uniform along the centerlines, ±10 mm / ±0.44 rad).
        step_mm: spacing of ground-truth poses along each branch (benchmark mode).
        max_trans_mm: per-axis bound of the uniform camera-frame translation perturbation.
        max_rot_rad: per-axis bound of the uniform rotation-vector perturbation.
        min_covisible: least share of the ground-truth view's surface that the initial view must also see.
        max_tries: perturbations drawn per pair before giving up on its frame.
        min_wall_clearance_mm: ground-truth camera centres need SDF <= -this (the camera fits in the lumen).
    """

    mode: Literal["benchmark", "train"] = "benchmark"
    step_mm: float = 5.0
    max_trans_mm: float = 5.0
    max_rot_rad: float = float(np.deg2rad(25.0))
    min_covisible: float = 0.3
    max_tries: int = 100
    min_wall_clearance_mm: float = 0.5

    @classmethod
    def for_mode(cls, mode: str, **overrides) -> "SamplingConfig":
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


def level_of(distance: float) -> Level | None:
    """Difficulty level of a pose distance D; None when D >= 1.6 (unused)."""
    for name in LEVELS:
        if distance < LEVEL_BOUNDS[name]:
            return name
    return None


def _tangent(points: np.ndarray, i: int, half_window_mm: float = 2.0) -> np.ndarray:
    """Unit proximal->distal tangent at polyline point i, from the chord over about ±half_window_mm."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    lo = int(np.searchsorted(s, s[i] - half_window_mm, side="left"))
    hi = int(np.searchsorted(s, s[i] + half_window_mm, side="right")) - 1
    lo, hi = min(lo, i), max(hi, i)
    if hi == lo:
        lo, hi = max(i - 1, 0), min(i + 1, len(points) - 1)
    d = points[hi] - points[lo]
    return d / np.linalg.norm(d)


def _point_at(branch: Branch, s_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) at arc lengths `s_query` (N,) along the branch, and the nearest polyline indices."""
    p = branch.points
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    pts = np.stack([np.interp(s_query, s, p[:, k]) for k in range(3)], axis=1)
    idx = np.clip(np.searchsorted(s, s_query), 0, len(p) - 1)
    return pts, idx


def pose_on_branch(branch: Branch, s: float, roll: float) -> np.ndarray:
    """Camera pose (4, 4) float64 at arc length `s` mm along `branch`: centre on the centerline, optical
    axis on the local tangent pointing distally, turned by `roll` rad about it."""
    pts, idx = _point_at(branch, np.array([s]))
    forward = _tangent(branch.points, int(idx[0]))
    T = look_along(torch.as_tensor(pts[0]), torch.as_tensor(forward), roll=float(roll))
    return T.numpy()


def centerline_poses(tree: AirwayTree, config: SamplingConfig, rng: np.random.Generator,
                     n_train: int | None = None) -> list[CenterlineSample]:
    """Ground-truth camera poses on the centerlines.

    Benchmark mode: every `step_mm` of arc length along each branch (starting half a step in), in
    tree order. Train mode: `n_train` positions uniform over the total centerline length.
    The roll about the optical axis is uniform in [0, 2π).
    """
    branches = [b for b in tree.branches if len(b.points) >= 2 and b.length > 0]
    out: list[CenterlineSample] = []
    if config.mode == "benchmark":
        for b in branches:
            for s in np.arange(0.5 * config.step_mm, b.length, config.step_mm):
                out.append(CenterlineSample(b.id, b.generation, float(s), pose_on_branch(b, s, rng.uniform(0, 2 * np.pi))))
        return out
    if n_train is None:
        raise ValueError("train mode needs the number of poses (n_train)")
    lengths = np.array([b.length for b in branches])
    which = rng.choice(len(branches), size=n_train, p=lengths / lengths.sum())
    for k in which:
        b = branches[k]
        s = rng.uniform(0.0, b.length)
        out.append(CenterlineSample(b.id, b.generation, float(s), pose_on_branch(b, s, rng.uniform(0, 2 * np.pi))))
    return out


def spread_evenly(samples: list, n: int | None) -> list:
    """At most `n` items picked evenly over the list (which is in centerline order)."""
    if n is None or n >= len(samples):
        return list(samples)
    idx = np.unique(np.round(np.linspace(0, len(samples) - 1, n)).astype(int))
    return [samples[i] for i in idx]


def perturb(T_world_cam: np.ndarray, config: SamplingConfig, rng: np.random.Generator) -> np.ndarray:
    """An initial pose: the camera turned by a rotation vector and shifted, both in its own frame,
    each component uniform within ±max_rot_rad / ±max_trans_mm. Returns (4, 4) float64."""
    omega = rng.uniform(-config.max_rot_rad, config.max_rot_rad, 3)
    dt = rng.uniform(-config.max_trans_mm, config.max_trans_mm, 3)
    delta = make_pose(so3_exp(torch.as_tensor(omega)), torch.as_tensor(dt))
    return T_world_cam @ delta.numpy()


def pose_distance_np(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(pose_distance(torch.as_tensor(T_a), torch.as_tensor(T_b)))


def covisible_fraction(depth_a: np.ndarray, T_world_a: np.ndarray, depth_b: np.ndarray, T_world_b: np.ndarray,
                       camera: Camera, rel_tol: float = 0.05) -> float:
    """Share of the surface seen in view A (depth (H, W) mm, 0 = none) that view B also sees.

    A pixel of A counts when its surface point projects inside B's image, in front of B, and B's depth
    there agrees within `rel_tol` (relative), i.e. it is not hidden behind another wall.
    """
    valid = depth_a > 0
    if not valid.any():
        return 0.0
    v, u = np.nonzero(valid)
    z = depth_a[v, u]
    pa = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], axis=1)
    T_b_a = inverse(torch.as_tensor(T_world_b)).numpy() @ T_world_a
    pb = pa @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    zb = pb[:, 2]
    front = zb > 1e-3
    ub = np.full_like(zb, -1.0)
    vb = np.full_like(zb, -1.0)
    ub[front] = camera.fx * pb[front, 0] / zb[front] + camera.cx
    vb[front] = camera.fy * pb[front, 1] / zb[front] + camera.cy
    ui, vi = np.round(ub).astype(int), np.round(vb).astype(int)
    inside = front & (ui >= 0) & (ui < camera.width) & (vi >= 0) & (vi < camera.height)
    seen = np.zeros_like(inside)
    d_b = depth_b[vi[inside], ui[inside]]
    seen[inside] = (d_b > 0) & (np.abs(d_b - zb[inside]) <= rel_tol * zb[inside])
    return float(seen.sum() / valid.sum())
