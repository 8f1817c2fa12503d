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
from bronchopt.errors import InputError


def unit_tangents(points: np.ndarray) -> np.ndarray:
    """(M, 3) unit tangents of a polyline `points (M, 3)` mm, M >= 2 (central differences, one-sided at
    the ends); near zero where the points do not move (repeated points)."""
    t = np.gradient(np.asarray(points, dtype=np.float64), axis=0)
    return t / np.linalg.norm(t, axis=1, keepdims=True).clip(1e-12)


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
        """Build a tree from its `centerline.json` content, checked (see `_check_tree_dict`).

        Raises:
            InputError: one sentence saying what is malformed (the caller adds the file name).
        """
        _check_tree_dict(d)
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
        """Read a `centerline.json`; a missing, truncated or malformed file is an `InputError` naming it."""
        path = Path(path)
        d = fileio.read_json(path)
        try:
            return cls.from_dict(d)
        except InputError as e:
            raise InputError(f"{path}: malformed centerline ({e}).") from None


def _check_tree_dict(d) -> None:
    """A `centerline.json` dict: "root" and a non-empty "branches" list; each branch an integer id
    (unique), parent (null only for the root, else an existing id, no cycles), generation, and
    equally long finite "points" (N, 3) and non-negative "radius" (N,)."""
    if not isinstance(d, dict) or "root" not in d or not isinstance(d.get("branches"), list):
        raise InputError("expected an object with 'root' and a 'branches' list")
    if not d["branches"]:
        raise InputError("no branches")

    def integer(v, what: str) -> int:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v):
            raise InputError(f"{what} is {v!r}, not an integer")
        return int(v)

    root = integer(d["root"], "'root'")
    parents: dict[int, int | None] = {}
    for k, b in enumerate(d["branches"]):
        if not isinstance(b, dict) or not {"id", "parent", "generation", "points", "radius"} <= b.keys():
            raise InputError(f"branch {k} lacks one of id, parent, generation, points, radius")
        i = integer(b["id"], f"branch {k}'s id")
        if i in parents:
            raise InputError(f"branch id {i} occurs twice")
        parents[i] = None if b["parent"] is None else integer(b["parent"], f"branch {i}'s parent")
        integer(b["generation"], f"branch {i}'s generation")
        try:
            pts = np.asarray(b["points"], dtype=np.float64)
            rad = np.asarray(b["radius"], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"branch {i}'s points or radius are not numbers") from None
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 1:
            raise InputError(f"branch {i}'s points are not a list of [x, y, z]")
        if rad.shape != (len(pts),):
            raise InputError(f"branch {i} has {len(pts)} points but {rad.size} radii")
        if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(rad)) and np.all(rad >= 0)):
            raise InputError(f"branch {i} has NaN, infinite or negative values")
    if root not in parents or parents[root] is not None:
        raise InputError(f"the root {root} is not a branch without parent")
    for i, p in parents.items():
        if p is None and i != root:
            raise InputError(f"branch {i} has no parent but is not the root")
        if p is not None and p not in parents:
            raise InputError(f"branch {i}'s parent {p} does not exist")
    for i in parents:  # every chain of parents reaches the root
        seen, cur = set(), i
        while parents[cur] is not None:
            if cur in seen:
                raise InputError(f"the parent links of branch {i} form a cycle")
            seen.add(cur)
            cur = parents[cur]
