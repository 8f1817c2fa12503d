"""Sequence metrics (DESIGN §6 "Sequences"), pure functions of trajectories.

Every error is in the CT frame with no alignment (no Umeyama/SE(3) fit as SLAM benchmarks do): the CT
frame is the answer a navigation system must give. Per-pose errors come from `eval/metrics.py`.

- ATE: RMSE and mean (also median, max) of `|t_est - t_gt|` (mm) over frames.
- rotation error: mean (median, max) of the geodesic angle (rad).
- RPE over `delta_s` (1 s): for each frame i and the first frame j with `t_j >= t_i + delta_s`, the
  relative-motion error `(G_i^-1 G_j)^-1 (P_i^-1 P_j)`; RMSE of its translation (mm) and mean of its
  angle (rad) — `evo_rpe` with `--delta` in frames and no alignment.
- accuracy shares within 2 mm & 0.1 rad and 5 mm & 0.2 rad (`metrics.accuracy_rates`).
- in-lumen rate (`metrics.in_lumen`).
- branch rate: share of frames whose estimated camera centre's nearest centerline point lies on the
  same branch as the true centre's nearest point.
- target distance: `|t_final - target|` (mm) for the last pose of the trajectory.
- without ground truth: DS/NC/SI between the depth rendered at the pose and the frame's estimated
  depth (`metrics.depth_similarity`, `normal_consistency`, `scale_invariant_log`; all three are
  invariant to the estimate's unknown scale), averaged over frames (`depth_agreement`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from bronchopt.anatomy.sdf import SDFGrid
from bronchopt.anatomy.tree import AirwayTree
from bronchopt.eval.metrics import (accuracy_rates, depth_similarity, in_lumen, normal_consistency,
                                    rotation_error_rad, scale_invariant_log, translation_error_mm)
from bronchopt.geometry.camera import Camera
from bronchopt.geometry.se3 import compose, inverse


def _poses(T: Any) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"a trajectory must be (N, 4, 4), got {T.shape}")
    return T


def absolute_trajectory_error(T_est: Any, T_gt: Any) -> dict[str, float]:
    """ATE of `T_est (N, 4, 4)` against `T_gt (N, 4, 4)` (mm): `{"rmse", "mean", "median", "max"}`."""
    e = np.atleast_1d(translation_error_mm(_poses(T_est), _poses(T_gt)))
    return {"rmse": float(np.sqrt(np.mean(e ** 2))), "mean": float(e.mean()), "median": float(np.median(e)),
            "max": float(e.max())}


def rotation_error(T_est: Any, T_gt: Any) -> dict[str, float]:
    """Geodesic rotation error (rad): `{"mean", "median", "max"}` over frames."""
    r = np.atleast_1d(rotation_error_rad(_poses(T_est), _poses(T_gt)))
    return {"mean": float(r.mean()), "median": float(np.median(r)), "max": float(r.max())}


def rpe_pairs(times: Any, delta_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j): j the first frame with `t_j >= t_i + delta_s` (1e-9 s tolerance)."""
    t = np.asarray(times, dtype=np.float64)
    j = np.searchsorted(t, t + delta_s - 1e-9, side="left")
    i = np.flatnonzero(j < len(t))
    return i, j[i]


def relative_pose_error(T_est: Any, T_gt: Any, times: Any, delta_s: float = 1.0) -> dict[str, float]:
    """RPE over `delta_s` seconds: `{"trans_rmse_mm", "rot_mean_rad", "pairs"}` (NaN with no pair)."""
    P, G = torch.as_tensor(_poses(T_est)), torch.as_tensor(_poses(T_gt))
    i, j = rpe_pairs(times, delta_s)
    if len(i) == 0:
        return {"trans_rmse_mm": math.nan, "rot_mean_rad": math.nan, "pairs": 0}
    rel_p = compose(inverse(P[i]), P[j])
    rel_g = compose(inverse(G[i]), G[j])
    E = compose(inverse(rel_g), rel_p).numpy()
    identity = np.broadcast_to(np.eye(4), E.shape)
    t = np.atleast_1d(translation_error_mm(E, identity))
    r = np.atleast_1d(rotation_error_rad(E, identity))
    return {"trans_rmse_mm": float(np.sqrt(np.mean(t ** 2))), "rot_mean_rad": float(r.mean()), "pairs": int(len(i))}


def nearest_branch(tree: AirwayTree, positions: Any) -> np.ndarray:
    """(N,) id of the branch holding the centerline point nearest each position `(N, 3)` mm."""
    points = np.concatenate([b.points for b in tree.branches])
    ids = np.concatenate([np.full(len(b.points), b.id) for b in tree.branches])
    _, k = cKDTree(points).query(np.asarray(positions, dtype=np.float64).reshape(-1, 3))
    return ids[k]


def branch_rate(tree: AirwayTree, T_est: Any, T_gt: Any) -> float:
    """Share of frames whose estimate's nearest centerline branch is the true centre's."""
    return float(np.mean(nearest_branch(tree, _poses(T_est)[:, :3, 3]) == nearest_branch(tree, _poses(T_gt)[:, :3, 3])))


def target_distance(T_est: Any, target_mm: Any) -> float:
    """Distance (mm) from the last pose's camera centre to the target point `(3,)` mm."""
    return float(np.linalg.norm(_poses(T_est)[-1, :3, 3] - np.asarray(target_mm, dtype=np.float64)))


def trajectory_metrics(T_est: Any, T_gt: Any, times: Any, sdf: SDFGrid, tree: AirwayTree,
                       target_mm: Any | None = None, delta_s: float = 1.0) -> dict:
    """Every ground-truth sequence metric of one trajectory (module docstring), JSON-ready."""
    P, G = _poses(T_est), _poses(T_gt)
    if P.shape != G.shape:
        raise ValueError(f"trajectories of {len(P)} and {len(G)} poses")
    t = np.atleast_1d(translation_error_mm(P, G))
    r = np.atleast_1d(rotation_error_rad(P, G))
    out = {"ate_mm": absolute_trajectory_error(P, G), "rot_rad": rotation_error(P, G),
           "rpe": {**relative_pose_error(P, G, times, delta_s), "delta_s": delta_s},
           **accuracy_rates(t, r), "in_lumen": float(np.mean(in_lumen(sdf, P[:, :3, 3]))),
           "branch_rate": branch_rate(tree, P, G), "frames": int(len(P))}
    if target_mm is not None:
        out["target_distance_mm"] = target_distance(P, target_mm)
    return out


def depth_agreement_frame(d_render: Any, d_est: Any, camera: Camera) -> dict[str, float]:
    """DS, NC, SI between the depth rendered at a pose and the frame's estimated depth (both (H, W))."""
    valid = (np.asarray(d_render) > 0) & (np.asarray(d_est) > 0)
    return {"ds": depth_similarity(d_render, d_est, valid), "nc": normal_consistency(d_render, d_est, camera, valid),
            "si": scale_invariant_log(d_render, d_est, valid)}


def depth_agreement(per_frame: list[dict[str, float]]) -> dict[str, float]:
    """Mean DS, NC, SI over frames (NaN frames left out) and the number of frames used."""
    out: dict[str, float] = {}
    for key in ("ds", "nc", "si"):
        v = np.array([f[key] for f in per_frame], dtype=np.float64)
        v = v[np.isfinite(v)]
        out[key] = float(v.mean()) if v.size else math.nan
    out["frames"] = len(per_frame)
    return out
