"""How well an extracted airway tree matches a ground-truth one (the phantom's exact centerline).

Distances are from points to the other tree's polylines (segments, not just their vertices), in mm.
A ground-truth branch counts as *found* when most of its interior — the points more than one local
radius away from either end, where bifurcations blur the skeleton — lies within half its radius of
the extracted centerline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from bronchopt.anatomy.tree import AirwayTree

_DENSE_STEP_MM = 0.1


@dataclass(frozen=True)
class TreeComparison:
    """Attributes:
    mean_distance_mm: mean distance of extracted points to the ground-truth centerline.
    p95_distance_mm: 95th percentile of the same.
    found: ground-truth branch id -> whether the extraction found it.
    found_by_generation: generation -> (found, total).
    generation: ground-truth branch id -> its generation.
    """

    mean_distance_mm: float
    p95_distance_mm: float
    found: dict[int, bool]
    found_by_generation: dict[int, tuple[int, int]]
    generation: dict[int, int]

    def missing(self, max_generation: int) -> list[int]:
        """Ids of ground-truth branches of generation <= `max_generation` that were not found."""
        return sorted(i for i, ok in self.found.items() if not ok and self.generation[i] <= max_generation)


def densify(tree: AirwayTree, step_mm: float = _DENSE_STEP_MM) -> np.ndarray:
    """Points along every branch polyline at most `step_mm` apart, (M, 3) world mm."""
    out = []
    for b in tree.branches:
        p = b.points
        if len(p) == 1:
            out.append(p)
            continue
        seg = np.diff(p, axis=0)
        n = np.maximum(1, np.ceil(np.linalg.norm(seg, axis=1) / step_mm).astype(int))
        for a, d, k in zip(p[:-1], seg, n):
            out.append(a + np.arange(k)[:, None] / k * d)
        out.append(p[-1:])
    return np.concatenate(out)


def compare_trees(extracted: AirwayTree, truth: AirwayTree, found_fraction: float = 0.8) -> TreeComparison:
    """Compare an extracted centerline with the ground truth (both world mm)."""
    truth_index = cKDTree(densify(truth))
    dist, _ = truth_index.query(extracted.all_points())
    extracted_index = cKDTree(densify(extracted))
    found: dict[int, bool] = {}
    generations: dict[int, int] = {}
    for b in truth.branches:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(b.points, axis=0), axis=1))])
        interior = (s > b.radius) & (s < s[-1] - b.radius)
        pts, rad = (b.points[interior], b.radius[interior]) if interior.any() else (b.points, b.radius)
        d, _ = extracted_index.query(pts)
        found[b.id] = bool(np.mean(d <= 0.5 * rad) >= found_fraction)
        generations[b.id] = b.generation
    by_gen: dict[int, tuple[int, int]] = {}
    for i, g in generations.items():
        f, t = by_gen.get(g, (0, 0))
        by_gen[g] = (f + found[i], t + 1)
    return TreeComparison(
        mean_distance_mm=float(dist.mean()),
        p95_distance_mm=float(np.percentile(dist, 95)),
        found=found,
        found_by_generation=dict(sorted(by_gen.items())),
        generation=generations,
    )
