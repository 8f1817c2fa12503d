"""Centerline tree of an airway mask: 3-D skeleton -> rooted tree of branches -> pruned, smoothed polylines.

Steps: skeletonise (Lee 1994, scikit-image); build the 26-neighbour voxel graph weighted by world
distance; root it at the trachea's open end (the terminal skeleton chain with the widest lumen);
take the shortest-path tree from there (this also breaks the rare skeleton loops); split it into
branches at bifurcations; prune terminal spurs shorter than the lumen radius where they leave their
parent (they are surface bumps, not bronchi); resample and smooth each polyline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from skimage.morphology import skeletonize

from bronchopt.anatomy.io import voxel_to_world
from bronchopt.anatomy.sdf import SDFGrid
from bronchopt.anatomy.tree import AirwayTree, Branch
from bronchopt.errors import InputError


@dataclass(frozen=True)
class CenterlineConfig:
    """Centerline extraction settings.

    Attributes:
        spur_factor: a terminal branch shorter than `spur_factor x` the lumen radius at its base is pruned.
        step_mm: resampling step of the output polylines (mm).
        smooth_mm: Gaussian smoothing (sigma, mm of arc length) of each polyline; end points stay fixed.
    """

    spur_factor: float = 1.0
    step_mm: float = 0.5
    smooth_mm: float = 1.5


def extract_centerline(mask: np.ndarray, sdf: SDFGrid, config: CenterlineConfig = CenterlineConfig()) -> AirwayTree:
    """Centerline tree of a single-component lumen mask (I, J, K) bool, on the grid of its `sdf`.

    The lumen radius at a skeleton voxel is minus its signed distance; every output point is checked
    to lie inside the lumen (SDF < 0).
    """
    affine = sdf.affine
    skel = skeletonize(mask).astype(bool)
    vox = np.argwhere(skel)
    if len(vox) < 2:
        raise InputError("the airway is too thin to skeletonise into a centerline.")
    xyz = voxel_to_world(affine, vox.astype(np.float64))
    radius = np.maximum(-sdf.sdf[tuple(vox.T)], 0.0).astype(np.float64)

    graph = _voxel_graph(vox, xyz, skel.shape)
    n_comp, comp = connected_components(graph, directed=False)
    if n_comp > 1:  # keep the biggest skeleton piece; tiny detached pieces come from thin tips
        keep = np.argmax(np.bincount(comp))
        idx = np.flatnonzero(comp == keep)
        vox, xyz, radius = vox[idx], xyz[idx], radius[idx]
        graph = _voxel_graph(vox, xyz, skel.shape)

    root = _find_root(graph, radius)
    _, pred = dijkstra(graph, directed=False, indices=root, return_predecessors=True)
    children: dict[int, list[int]] = {}
    for v, p in enumerate(pred):
        if p >= 0:
            children.setdefault(int(p), []).append(v)

    chains = _split_into_chains(root, children)
    chains = _prune_spurs(chains, radius, xyz, config.spur_factor)
    return _to_tree(chains, xyz, radius, config, lambda p: sdf.sample(p) < -0.05)


def _voxel_graph(vox: np.ndarray, xyz: np.ndarray, shape) -> "coo_matrix":
    index = -np.ones(shape, dtype=np.int64)
    index[tuple(vox.T)] = np.arange(len(vox))
    rows, cols = [], []
    offsets = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                        if (a, b, c) > (0, 0, 0)])
    for off in offsets:
        nb = vox + off
        ok = np.all((nb >= 0) & (nb < np.array(shape)), axis=1)
        j = -np.ones(len(vox), dtype=np.int64)
        j[ok] = index[tuple(nb[ok].T)]
        has = j >= 0
        rows.append(np.flatnonzero(has))
        cols.append(j[has])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    w = np.linalg.norm(xyz[r] - xyz[c], axis=1)
    n = len(vox)
    g = coo_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(n, n))
    return g.tocsr()


def _find_root(graph, radius: np.ndarray) -> int:
    """The trachea's open end: among skeleton end points, the one whose terminal chain (up to the first
    junction) has the widest median lumen radius."""
    degree = np.diff(graph.indptr)
    ends = np.flatnonzero(degree == 1)
    if len(ends) == 0:
        return int(np.argmax(radius))
    best, best_r = int(ends[0]), -1.0
    for e in ends:
        chain = [int(e)]
        prev, cur = -1, int(e)
        while True:
            nbs = [int(x) for x in graph.indices[graph.indptr[cur]:graph.indptr[cur + 1]] if x != prev]
            if len(nbs) != 1 or degree[nbs[0]] > 2:
                break
            prev, cur = cur, nbs[0]
            chain.append(cur)
        r = float(np.median(radius[chain])) * min(1.0, len(chain) / 10.0)
        if r > best_r:
            best, best_r = int(e), r
    return best


@dataclass
class _Chain:
    nodes: list[int]  # voxel indices proximal -> distal; nodes[0] is the parent's last node (or the root)
    parent: int | None  # index into the chain list
    children: list[int]


def _split_into_chains(root: int, children: dict[int, list[int]]) -> list[_Chain]:
    """Cut the rooted voxel tree into chains between bifurcations. Each child chain starts with the
    bifurcation voxel (its parent's last node), so polylines join."""
    chains: list[_Chain] = []
    stack: list[tuple[int, int | None]] = [(root, None)]
    while stack:
        start, parent = stack.pop()
        nodes = [start] if parent is None else [chains[parent].nodes[-1], start]
        cur = start
        while len(children.get(cur, [])) == 1:
            cur = children[cur][0]
            nodes.append(cur)
        me = len(chains)
        chains.append(_Chain(nodes=nodes, parent=parent, children=[]))
        if parent is not None:
            chains[parent].children.append(me)
        stack.extend((k, me) for k in children.get(cur, []))
    return chains


def _chain_length(ch: _Chain, xyz: np.ndarray) -> float:
    p = xyz[ch.nodes]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _prune_spurs(chains: list[_Chain], radius: np.ndarray, xyz: np.ndarray, factor: float) -> list[_Chain]:
    """Repeatedly drop terminal chains shorter than `factor x` the radius at their base, and merge a
    chain left with a single child into it. Returns the surviving chains, re-indexed."""
    alive = [True] * len(chains)
    changed = True
    while changed:
        changed = False
        for i, ch in enumerate(chains):
            if not alive[i] or ch.parent is None or ch.children:
                continue
            base_r = float(radius[ch.nodes[0]])
            if _chain_length(ch, xyz) < factor * max(base_r, 0.5):
                alive[i] = False
                chains[ch.parent].children.remove(i)
                changed = True
        for i, ch in enumerate(chains):
            if alive[i] and len(ch.children) == 1:
                k = ch.children[0]
                child = chains[k]
                ch.nodes.extend(child.nodes[1:])
                ch.children = child.children
                for g in ch.children:
                    chains[g].parent = i
                alive[k] = False
                changed = True
    keep = [i for i, a in enumerate(alive) if a]
    new_index = {old: new for new, old in enumerate(keep)}
    out = []
    for old in keep:
        ch = chains[old]
        out.append(_Chain(nodes=ch.nodes, parent=None if ch.parent is None else new_index[ch.parent],
                          children=[new_index[c] for c in ch.children]))
    return out


def _resample_smooth(points: np.ndarray, radius: np.ndarray, step: float, sigma: float):
    """Resample a polyline every `step` mm and smooth it; returns (points, radius)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    if total <= 0:
        return points[:1].copy(), radius[:1].copy()
    n = max(2, int(np.ceil(total / step)) + 1)
    s_new = np.linspace(0.0, total, n)
    raw = np.stack([np.interp(s_new, s, points[:, k]) for k in range(3)], axis=1)
    p = raw
    r = np.interp(s_new, s, radius)
    sig = sigma / (total / (n - 1))
    if sig > 0.3 and n > 3:
        ends = p[[0, -1]].copy()
        p = ndimage.gaussian_filter1d(p, sig, axis=0, mode="nearest")
        # Keep the end points where they are (bifurcation points are shared with neighbours),
        # blending the smoothing in over the first and last sigma of arc length.
        w = np.clip(np.minimum(s_new, total - s_new) / max(sigma, 1e-9), 0.0, 1.0)[:, None]
        p = w * p + (1 - w) * raw
        p[0], p[-1] = ends
        r = ndimage.gaussian_filter1d(r, sig, mode="nearest")
    return p, r


def _to_tree(chains: list[_Chain], xyz: np.ndarray, radius: np.ndarray, config: CenterlineConfig,
             inside_fn) -> AirwayTree:
    branches = []
    generation = {0: 0}
    order = [0]
    for i in order:  # breadth-first so parents get their generation first
        for c in chains[i].children:
            generation[c] = generation[i] + 1
            order.append(c)
    for i in order:
        ch = chains[i]
        nodes = xyz[ch.nodes]
        pts, rad = _resample_smooth(nodes, radius[ch.nodes], config.step_mm, config.smooth_mm)
        # Smoothing or interpolation may cut a corner of a thin, curved bronchus out of the lumen:
        # there, fall back to the nearest skeleton voxel centre, which is inside by construction.
        out = np.flatnonzero(~inside_fn(pts))
        if len(out):
            nearest = np.argmin(np.linalg.norm(pts[out, None] - nodes[None], axis=-1), axis=1)
            pts[out] = nodes[nearest]
        branches.append(Branch(id=i, parent=ch.parent, generation=generation[i], points=pts,
                               radius=np.maximum(rad, 0.0)))
    return AirwayTree(root=0, branches=branches)
