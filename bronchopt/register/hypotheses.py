"""Anatomy-aware pose hypotheses near the tracked pose (issue 9).

The refiner's own starts are rotations about the initial camera centre; when that centre is a few mm
off in a bronchus of a few mm, none of them is in the right basin. These hypotheses move the centre:

    centres   centerline points within `radius_mm` of T_init's centre, reachable from the nearest
              centerline point through points inside that ball (so the neighbouring branches at a
              bifurcation count, a branch that only passes nearby on the other side of a wall does not)
    axes      the local distal tangent of the centerline, and T_init's optical axis
    rolls     T_init's roll (for the tangent axis: the roll whose x axis is nearest T_init's) plus
              `rolls_rad` offsets

`candidates` builds them deterministically (a seeded subsample when there are more than
`max_candidates`); `select` scores them all in one batched cast at `coarse_size` with the verifier and
keeps the best `keep` that differ by at least `min_separation_mm` or `min_separation_rad`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from bronchopt.anatomy.tree import AirwayTree, unit_tangents
from bronchopt.geometry.se3 import look_along, rotation_angle


@dataclass(frozen=True)
class HypothesisConfig:
    """Settings of the hypothesis search; chosen on procedural phantoms (`benchmarks/bench_verify.py`)."""

    radius_mm: float = 8.0
    """centres within this distance (mm) of T_init's camera centre."""
    spacing_mm: float = 1.0
    """spacing (mm) of the centerline points used as centres."""
    axes: tuple[str, ...] = ("tangent",)
    """optical axes per centre: `tangent` (local distal centerline direction), `init` (T_init's). On
    the phantoms `init` alone was worse than no hypotheses, and with both the kept ones were always
    tangent ones (the same results at a higher cost), so the default is the tangent alone."""
    rolls_rad: tuple[float, ...] = (-0.6, -0.3, 0.0, 0.3, 0.6)
    """roll offsets (rad) about the optical axis from T_init's roll."""
    max_candidates: int = 480
    """at most this many candidates (a seeded subsample beyond it)."""
    coarse_size: int = 24
    """width (px) at which all candidates are scored."""
    keep: int = 4
    """the best candidates that differ, kept for refinement."""
    min_separation_mm: float = 1.0
    """two kept candidates differ by at least this translation ..."""
    min_separation_rad: float = 0.15
    """... or this rotation."""
    seed: int = 0
    """seed of the subsample."""

    def __post_init__(self) -> None:
        if self.radius_mm <= 0 or self.spacing_mm <= 0 or self.keep < 1 or self.coarse_size < 8:
            raise ValueError("radius_mm and spacing_mm must be > 0, keep >= 1 and coarse_size >= 8")
        if not self.axes or any(a not in ("tangent", "init") for a in self.axes):
            raise ValueError(f"axes must be a non-empty subset of ('tangent', 'init'), got {self.axes!r}")


class CenterlineGraph:
    """The airway tree's centerline as one point graph (consecutive points of a branch, and each
    branch's first point to its parent's nearest point), with the distal unit tangent per point."""

    def __init__(self, tree: AirwayTree, spacing_mm: float) -> None:
        pts, tangents, first_last = [], [], {}
        for b in tree.branches:
            P = np.asarray(b.points, dtype=np.float64)
            if len(P) == 0:
                continue
            arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))]
            keep = np.unique(np.searchsorted(arc, np.arange(0.0, arc[-1] + 1e-9, spacing_mm)).clip(0, len(P) - 1))
            keep = np.unique(np.r_[keep, len(P) - 1])
            T = unit_tangents(P) if len(P) > 1 else np.array([[0.0, 0.0, 1.0]])
            start = sum(len(p) for p in pts)
            pts.append(P[keep])
            tangents.append(T[keep])
            first_last[b.id] = (start, start + len(keep) - 1, b.parent)
        self.points = np.concatenate(pts)  # (N, 3) mm
        self.tangents = np.concatenate(tangents)  # (N, 3) distal unit
        rows, cols = [], []
        for start, end, parent in first_last.values():
            rows += list(range(start, end))
            cols += list(range(start + 1, end + 1))
            if parent is not None and parent in first_last:
                ps, pe, _ = first_last[parent]
                near = ps + int(np.argmin(np.linalg.norm(self.points[ps:pe + 1] - self.points[start], axis=1)))
                rows.append(near)
                cols.append(start)
        r, c = np.array(rows, dtype=np.int64), np.array(cols, dtype=np.int64)
        w = np.linalg.norm(self.points[r] - self.points[c], axis=1) + 1e-9
        n = len(self.points)
        self._graph = coo_matrix((np.r_[w, w], (np.r_[r, c], np.r_[c, r])), shape=(n, n)).tocsr()

    def near(self, centre: np.ndarray, radius_mm: float) -> np.ndarray:
        """Indices of the points within `radius_mm` of `centre (3,)` reachable from the nearest point
        through points inside that ball (sorted)."""
        dist = np.linalg.norm(self.points - centre, axis=1)
        inside = np.flatnonzero(dist <= radius_mm)
        if len(inside) == 0:
            return inside
        sub = self._graph[inside][:, inside]
        start = int(np.argmin(dist[inside]))
        reach = dijkstra(sub, indices=start, directed=False)
        return inside[np.isfinite(reach)]


class Hypotheses:
    """Hypothesis poses for one case (build once per case: it holds the centerline graph)."""

    def __init__(self, tree: AirwayTree, config: HypothesisConfig = HypothesisConfig()) -> None:
        self.config = config
        self.graph = CenterlineGraph(tree, config.spacing_mm)

    def candidates(self, T_init: np.ndarray) -> np.ndarray:
        """(N, 4, 4) float64 T_world_cam hypotheses near `T_init (4, 4)`, deterministic for the config's
        seed (see the module docstring); empty (0, 4, 4) when no centerline point is near."""
        cfg = self.config
        T0 = np.asarray(T_init, dtype=np.float64)
        idx = self.graph.near(T0[:3, 3], cfg.radius_mm)
        x0, z0 = T0[:3, 0], T0[:3, 2]
        out = []
        for i in idx:
            p = self.graph.points[i]
            for axis in cfg.axes:
                z = self.graph.tangents[i] if axis == "tangent" else z0
                if np.linalg.norm(z) < 0.5:  # no tangent (repeated centerline points): no axis
                    continue
                base = _with_axis(p, z, x0)
                for roll in cfg.rolls_rad:
                    out.append(base @ _rot_z(roll))
        if not out:
            return np.zeros((0, 4, 4))
        C = np.stack(out)
        if len(C) > cfg.max_candidates:
            rng = np.random.default_rng(cfg.seed)
            C = C[np.sort(rng.choice(len(C), cfg.max_candidates, replace=False))]
        return C

    def select(self, candidates: np.ndarray, scores: np.ndarray) -> np.ndarray:
        """The best `keep` candidates `(K, 4, 4)` by `scores (N,)` (lower is better) that differ pairwise
        by at least the separation (translation or rotation)."""
        cfg = self.config
        order = np.argsort(scores, kind="stable")
        kept: list[np.ndarray] = []
        for i in order:
            if not np.isfinite(scores[i]) or len(kept) == cfg.keep:
                break
            T = candidates[i]
            if all(np.linalg.norm(T[:3, 3] - K[:3, 3]) >= cfg.min_separation_mm
                   or float(rotation_angle(torch.from_numpy(T), torch.from_numpy(K))) >= cfg.min_separation_rad
                   for K in kept):
                kept.append(T)
        return np.stack(kept) if kept else np.zeros((0, 4, 4))


def _with_axis(centre: np.ndarray, z: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
    """(4, 4) pose at `centre` looking along `z`, rolled so that its x axis is nearest `x_ref`."""
    z = z / np.linalg.norm(z)
    x = x_ref - np.dot(x_ref, z) * z
    if np.linalg.norm(x) < 1e-6:  # x_ref along z: any perpendicular roll
        return look_along(torch.tensor(centre), torch.tensor(z), roll=0.0).numpy()
    x = x / np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, centre
    return T


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.eye(4)
    R[:2, :2] = [[c, -s], [s, c]]
    return R
