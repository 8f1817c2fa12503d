"""The airway tree as data: branches with parent links, polylines and radii, in world mm.

This is the `centerline.json` format (DESIGN §4) shared by the phantom's ground truth and the
centerline extracted from a segmentation:

    {"root": id, "branches": [{"id", "parent" (null for the trachea), "generation" (0 = trachea),
                                "points": [[x, y, z], ...] proximal -> distal, "radius": [r, ...]}]}
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bronchopt import fileio


@dataclass
class Branch:
    """One airway segment between two bifurcations (or a bifurcation and a terminal end).

    Attributes:
        id: unique integer id.
        parent: id of the parent branch, None for the trachea.
        generation: 0 for the trachea, parent's + 1 below.
        points: (N, 3) float64 world mm, proximal -> distal.
        radius: (N,) float64 mm, lumen radius at each point.
    """

    id: int
    parent: int | None
    generation: int
    points: np.ndarray
    radius: np.ndarray

    @property
    def length(self) -> float:
        """Polyline length in mm."""
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


@dataclass
class AirwayTree:
    """A rooted tree of branches; `root` is the trachea's id."""

    root: int
    branches: list[Branch] = field(default_factory=list)

    def by_id(self) -> dict[int, Branch]:
        return {b.id: b for b in self.branches}

    def children(self, branch_id: int) -> list[Branch]:
        return [b for b in self.branches if b.parent == branch_id]

    def path_to(self, branch_id: int) -> list[Branch]:
        """Branches from the trachea down to `branch_id`, inclusive."""
        index = self.by_id()
        path = [index[branch_id]]
        while path[-1].parent is not None:
            path.append(index[path[-1].parent])
        return path[::-1]

    def main_path(self) -> list[Branch]:
        """The trachea followed at each bifurcation by the widest child, down to a terminal branch."""
        path = [self.by_id()[self.root]]
        while kids := self.children(path[-1].id):
            path.append(max(kids, key=lambda b: float(np.median(b.radius))))
        return path

    def all_points(self) -> np.ndarray:
        """Every centerline point, (M, 3) world mm."""
        return np.concatenate([b.points for b in self.branches], axis=0)

    def to_dict(self) -> dict:
        return {
            "root": int(self.root),
            "branches": [
                {
                    "id": int(b.id),
                    "parent": None if b.parent is None else int(b.parent),
                    "generation": int(b.generation),
                    "points": np.round(b.points, 4).tolist(),
                    "radius": np.round(b.radius, 4).tolist(),
                }
                for b in self.branches
            ],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "AirwayTree":
        branches = [
            Branch(
                id=int(b["id"]),
                parent=None if b["parent"] is None else int(b["parent"]),
                generation=int(b["generation"]),
                points=np.asarray(b["points"], dtype=np.float64).reshape(-1, 3),
                radius=np.asarray(b["radius"], dtype=np.float64).reshape(-1),
            )
            for b in d["branches"]
        ]
        return cls(root=int(d["root"]), branches=branches)

    def save(self, path: str | Path) -> None:
        fileio.write_text(path, json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path: str | Path) -> "AirwayTree":
        return cls.from_dict(json.loads(Path(path).read_text()))
