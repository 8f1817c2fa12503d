"""Registration metrics of DESIGN §6 as pure functions: pose errors, depth agreement, in-lumen success.

Every function computes in NumPy float64. Inputs may be NumPy arrays, torch tensors (detached and
moved to the CPU first; float32 is promoted) or nested sequences; nothing is modified. A scalar result
is a Python `float` (or `bool`), a batched one a NumPy array.

Depth maps are z-depth in mm (DESIGN §3): `d_p` rendered at the estimated pose, `d_g` at the true pose,
both `(H, W)`; leading singleton dims, as in a `(1, 1, H, W)` tensor, are dropped. A pixel takes part
only where it is **valid in both maps**: depth finite and `> 0` in each (0 means no surface; NaN and
±inf are treated like 0, so a NaN depth never reaches a result), and the optional `valid (H, W) bool`
mask is true. A metric with nothing left to average, or whose definition divides by zero (see each
function), returns NaN: it is undefined, not perfect and not zero.

Pose errors propagate NaN: a pose with a NaN entry gives NaN errors, which `accuracy_rates` counts as
a failure (the pair stays in the denominator) and `summarize` leaves out of its statistics.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
import torch

from bronchopt.anatomy.sdf import SDFGrid
from bronchopt.geometry import se3
from bronchopt.geometry.camera import Camera

# (translation mm, rotation rad) thresholds of the accuracy rates; a pair counts when both errors are
# strictly below them.
ACCURACY_THRESHOLDS: tuple[tuple[float, float], ...] = ((2.0, 0.1), (5.0, 0.2))


def _as_float64(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().to(torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def _as_pose_tensor(T: Any, name: str, rotation_ok: bool = False) -> torch.Tensor:
    T = torch.tensor(_as_float64(T))  # a copy: inputs may be read-only views
    square = (3, 4) if rotation_ok else (4,)
    if T.ndim not in (2, 3) or T.shape[-1] != T.shape[-2] or T.shape[-1] not in square:
        want = "(4, 4) or (N, 4, 4)" + (" (or 3x3 rotations)" if rotation_ok else "")
        raise ValueError(f"{name} must be {want}, got shape {tuple(T.shape)}")
    return T


def _scalar_or_array(x: torch.Tensor) -> float | np.ndarray:
    out = x.numpy()
    return float(out) if out.ndim == 0 else out


def translation_error_mm(T_est: Any, T_gt: Any) -> float | np.ndarray:
    """Camera-centre error `|t_est - t_gt|` in mm.

    Args:
        T_est, T_gt: `T_world_cam` poses `(4, 4)` or `(N, 4, 4)` (mm), broadcast against each other.

    Returns:
        `float` for single poses, else `(N,)` float64 mm.
    """
    T_est, T_gt = _as_pose_tensor(T_est, "T_est"), _as_pose_tensor(T_gt, "T_gt")
    return _scalar_or_array(se3.translation_distance(T_est, T_gt))


def rotation_error_rad(T_est: Any, T_gt: Any) -> float | np.ndarray:
    """Geodesic rotation error `arccos((tr(R_est^T R_gt) - 1) / 2)` in rad, in `[0, pi]`.

    Evaluated by `se3.rotation_angle` as `atan2(|vee(R_est^T R_gt)|, (tr - 1) / 2)`: the same angle, in
    range by construction (no clamp needed), and accurate near 0 and pi where arccos loses half the digits.

    Args:
        T_est, T_gt: poses `(4, 4)` / `(N, 4, 4)`, or rotations `(3, 3)` / `(N, 3, 3)`, broadcast.

    Returns:
        `float` for single poses, else `(N,)` float64 rad.
    """
    T_est = _as_pose_tensor(T_est, "T_est", rotation_ok=True)
    T_gt = _as_pose_tensor(T_gt, "T_gt", rotation_ok=True)
    return _scalar_or_array(se3.rotation_angle(T_est, T_gt))


def _image(a: np.ndarray, name: str) -> np.ndarray:
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) image, got shape {a.shape}")
    return a


def _valid_pair(d_p: Any, d_g: Any, valid: Any | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both maps as (H, W) float64 and the (H, W) bool mask of pixels valid in both."""
    d_p, d_g = _image(_as_float64(d_p), "d_p"), _image(_as_float64(d_g), "d_g")
    if d_p.shape != d_g.shape:
        raise ValueError(f"depth maps differ in shape: d_p {d_p.shape}, d_g {d_g.shape}")
    with np.errstate(invalid="ignore"):
        both = np.isfinite(d_p) & np.isfinite(d_g) & (d_p > 0) & (d_g > 0)
    if valid is not None:
        both &= _mask(valid, both.shape)
    return d_p, d_g, both


def _mask(valid: Any, shape: tuple[int, int]) -> np.ndarray:
    v = _image(np.asarray(valid.detach().cpu() if isinstance(valid, torch.Tensor) else valid), "valid")
    if v.shape != shape:
        raise ValueError(f"valid mask has shape {v.shape}, depth maps {shape}")
    return v.astype(bool)


def _median_normalised(x: np.ndarray) -> np.ndarray | None:
    """`(x - median(x)) / mean|x - median(x)|`, or None where x is constant (the scale is 0)."""
    dev = x - np.median(x)
    scale = np.mean(np.abs(dev))
    return None if scale == 0.0 else dev / scale


def depth_similarity(d_p: Any, d_g: Any, valid: Any | None = None) -> float:
    """Depth similarity DS in `[0, 1]` (DESIGN §6): 1 for the same relief, 0 for an inverted one.

    `m(x) = (x - median(x)) / mean|x - median(x)|` over the pixels valid in both maps,
    `DS = (cos(m(d_p), m(d_g)) + 1) / 2` with `cos(a, b) = a.b / (|a| |b|)`. Both `m` are invariant to
    a positive scale of the depth, so DS is too: it compares relief, not metric depth.

    Args:
        d_p, d_g: `(H, W)` z-depth mm, 0 (or non-finite) where there is no surface.
        valid: optional `(H, W)` bool mask further restricting the pixels.

    Returns:
        DS, or NaN when no pixel is valid in both maps or either map is constant over them (its
        `mean|x - median(x)|` is 0, so `m` is undefined).
    """
    d_p, d_g, both = _valid_pair(d_p, d_g, valid)
    if not both.any():
        return math.nan
    m_p, m_g = _median_normalised(d_p[both]), _median_normalised(d_g[both])
    if m_p is None or m_g is None:
        return math.nan
    cos = float(m_p @ m_g / (np.linalg.norm(m_p) * np.linalg.norm(m_g)))
    return (min(max(cos, -1.0), 1.0) + 1.0) / 2.0


def scale_invariant_log(d_p: Any, d_g: Any, valid: Any | None = None) -> float:
    """Scale-invariant log error SI (Eigen et al. 2014, lambda = 1), unitless, `>= 0`; 0 when equal.

    `g = log d_p - log d_g` over the pixels valid in both maps, `SI = mean(g^2) - mean(g)^2`, computed
    as the equal `mean((g - mean(g))^2)` (the population variance of g), which cannot go negative by
    cancellation. Scaling `d_p` by a constant shifts g and leaves SI unchanged.

    Args:
        d_p, d_g: `(H, W)` z-depth mm, 0 (or non-finite) where there is no surface.
        valid: optional `(H, W)` bool mask further restricting the pixels.

    Returns:
        SI, or NaN when no pixel is valid in both maps.
    """
    d_p, d_g, both = _valid_pair(d_p, d_g, valid)
    if not both.any():
        return math.nan
    g = np.log(d_p[both]) - np.log(d_g[both])
    return float(np.mean((g - g.mean()) ** 2))


@lru_cache(maxsize=8)
def _rays(camera: Camera) -> np.ndarray:
    """`K^-1 [u, v, 1]` per pixel, `(H, W, 3)` float64 (read-only, cached per camera)."""
    rays = camera.ray_directions(dtype=torch.float64).numpy()
    rays.setflags(write=False)
    return rays


def _normals_and_weights(depth: np.ndarray, valid: np.ndarray, camera: Camera) -> tuple[np.ndarray, ...]:
    """Unit normals `(H, W, 3)`, weights `(H, W)` and where both are defined `(H, W)` bool, of one map."""
    P = np.where(valid, depth, 0.0)[..., None] * _rays(camera)  # d K^-1 [u, v, 1]
    P_u, P_v = np.zeros_like(P), np.zeros_like(P)
    P_u[:, 1:-1] = 0.5 * (P[:, 2:] - P[:, :-2])
    P_v[1:-1, :] = 0.5 * (P[2:, :] - P[:-2, :])
    # A central difference needs the pixel and its two neighbours along that axis; image borders have
    # no outer neighbour.
    ok = np.zeros_like(valid)
    ok[1:-1, 1:-1] = (valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2]
                      & valid[2:, 1:-1] & valid[:-2, 1:-1])
    n = _cross3(P_u, P_v)
    norm = _norm3(n)
    ok &= norm > 0.0
    n = n / np.where(ok, norm, 1.0)[..., None]
    w = 0.5 * (_norm3(P_u) + _norm3(P_v))
    return n, w, ok


# Explicit 3-vector operations: numpy's reductions over a length-3 last axis are several times slower.
def _norm3(a: np.ndarray) -> np.ndarray:
    return np.sqrt(a[..., 0] ** 2 + a[..., 1] ** 2 + a[..., 2] ** 2)


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def normal_consistency(d_p: Any, d_g: Any, camera: Camera, valid: Any | None = None) -> float:
    """Normal consistency NC in `[-1, 1]` (DESIGN §6): weighted mean cosine between surface normals.

    Each map is lifted with the real intrinsics, `P(u, v) = d K^-1 [u, v, 1]` (camera frame, mm);
    `dP/du`, `dP/dv` are central differences (half the difference of the two neighbours), defined where
    the pixel and its four neighbours are valid *in that map* (so image borders drop out);
    `n = normalize(dP/du x dP/dv)` (pointing away from the camera for a surface facing it; the same
    orientation rule in both maps, so the cosine is signed). Each map weights a pixel by
    `w = (|dP/du| + |dP/dv|) / 2`, its surface footprint in mm; the pair uses the mean of the two maps'
    weights, `NC = sum(w_pair cos) / sum(w_pair)` over pixels where both normals are defined and the
    pixel is valid in both. A pixel outside the `valid` mask counts as having no depth in either map,
    so it is neither averaged nor used as a neighbour. No depth-discontinuity test is made: a
    difference across an occlusion edge between two valid surfaces gives a slanted normal in that map.

    Args:
        d_p, d_g: `(H, W)` z-depth mm with `(H, W) = (camera.height, camera.width)`.
        camera: the intrinsics the maps were rendered with.
        valid: optional `(H, W)` bool mask further restricting the pixels.

    Returns:
        NC (1 for identical surfaces; a plane tilted by `a` against another gives `cos a`), or NaN
        when no pixel has a normal in both maps.
    """
    d_p, d_g, both = _valid_pair(d_p, d_g, valid)
    if both.shape != (camera.height, camera.width):
        raise ValueError(f"depth maps are {both.shape} (H, W) but the camera is "
                         f"{camera.height}x{camera.width}; use camera.resized(W, H)")
    mask = np.ones_like(both) if valid is None else _mask(valid, both.shape)
    with np.errstate(invalid="ignore"):
        n_p, w_p, ok_p = _normals_and_weights(d_p, np.isfinite(d_p) & (d_p > 0) & mask, camera)
        n_g, w_g, ok_g = _normals_and_weights(d_g, np.isfinite(d_g) & (d_g > 0) & mask, camera)
    use = both & ok_p & ok_g
    w = 0.5 * (w_p[use] + w_g[use])
    if not use.any() or w.sum() <= 0.0:
        return math.nan
    a, b = n_p[use], n_g[use]
    cos = np.clip(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2], -1.0, 1.0)
    return float(np.sum(w * cos) / np.sum(w))


def in_lumen(sdf_grid: SDFGrid, position_world: Any) -> bool | np.ndarray:
    """In-lumen success: the SDF at the camera centre is `< 0` (inside the airway).

    A point outside the grid's index box counts as outside the lumen: `SDFGrid.sample` would return
    the border value there, which is negative where a tube leaves the grid. A non-finite position is
    outside too.

    Args:
        sdf_grid: the case's SDF (mm, negative inside).
        position_world: camera centre(s) `(3,)` or `(N, 3)` world mm (the `t` of `T_world_cam`).

    Returns:
        `bool` for one position, else `(N,)` bool.
    """
    p = _as_float64(position_world)
    if p.shape[-1] != 3 or p.ndim not in (1, 2):
        raise ValueError(f"position_world must be (3,) or (N, 3) mm, got shape {p.shape}")
    pts = p.reshape(-1, 3)
    inv = np.linalg.inv(sdf_grid.affine)
    ijk = pts @ inv[:3, :3].T + inv[:3, 3]
    inside_grid = np.all((ijk >= 0) & (ijk <= np.array(sdf_grid.sdf.shape) - 1), axis=-1)
    ok = np.zeros(len(pts), dtype=bool)
    if inside_grid.any():
        ok[inside_grid] = sdf_grid.sample(pts[inside_grid]) < 0.0
    return bool(ok[0]) if p.ndim == 1 else ok


def accuracy_rates(trans_err: Any, rot_err: Any) -> dict[str, float]:
    """Share of pairs with both errors strictly below each threshold of `ACCURACY_THRESHOLDS`.

    Args:
        trans_err: `(N,)` translation errors mm.
        rot_err: `(N,)` rotation errors rad, same pairs.

    Returns:
        `{"acc_2mm_0.1rad": share, "acc_5mm_0.2rad": share}` in `[0, 1]`; a NaN error fails (the pair
        counts in the denominator); NaN shares when N = 0.
    """
    t, r = _as_float64(trans_err).reshape(-1), _as_float64(rot_err).reshape(-1)
    if t.shape != r.shape:
        raise ValueError(f"trans_err has {t.size} values but rot_err {r.size}")
    out = {}
    for mm, rad in ACCURACY_THRESHOLDS:
        with np.errstate(invalid="ignore"):
            hit = (t < mm) & (r < rad)
        out[f"acc_{mm:g}mm_{rad:g}rad"] = float(hit.mean()) if t.size else math.nan
    return out


def summarize(values: Any) -> dict[str, float | int]:
    """Mean, standard deviation and median of `values` (any shape, flattened), leaving out NaN.

    NaN entries (undefined metrics) are dropped and their number is visible as `N - n`; ±inf is kept.
    `std` is the population standard deviation (ddof = 0).

    Returns:
        `{"mean", "std", "median", "n"}` with `n` the number of values used; the statistics are NaN
        when `n = 0`.
    """
    v = _as_float64(values).reshape(-1)
    v = v[~np.isnan(v)]
    if v.size == 0:
        return {"mean": math.nan, "std": math.nan, "median": math.nan, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "median": float(np.median(v)), "n": int(v.size)}


def pair_metrics(
    T_est: Any,
    T_gt: Any,
    d_p: Any,
    d_g: Any,
    camera: Camera,
    valid: Any | None = None,
    sdf_grid: SDFGrid | None = None,
) -> dict[str, float | bool]:
    """All metrics of one pair.

    Args:
        T_est, T_gt: `T_world_cam (4, 4)` mm, estimated and true.
        d_p, d_g: `(H, W)` z-depth mm rendered at `T_est` and `T_gt` with `camera`.
        camera: the intrinsics of the depth maps.
        valid: optional `(H, W)` bool mask for the depth metrics.
        sdf_grid: the case's SDF; when given, `"in_lumen"` (the estimated centre's SDF < 0) is added.

    Returns:
        `{"trans_err_mm", "rot_err_rad", "ds", "nc", "si"}` floats (NaN where undefined), plus
        `"in_lumen"` bool when `sdf_grid` is given.
    """
    T_est_np, T_gt_np = _as_float64(T_est), _as_float64(T_gt)
    if T_est_np.shape != (4, 4) or T_gt_np.shape != (4, 4):
        raise ValueError(f"pair_metrics takes one (4, 4) pose each, got {T_est_np.shape} and {T_gt_np.shape}")
    out: dict[str, float | bool] = {
        "trans_err_mm": translation_error_mm(T_est_np, T_gt_np),
        "rot_err_rad": rotation_error_rad(T_est_np, T_gt_np),
        "ds": depth_similarity(d_p, d_g, valid),
        "nc": normal_consistency(d_p, d_g, camera, valid),
        "si": scale_invariant_log(d_p, d_g, valid),
    }
    if sdf_grid is not None:
        out["in_lumen"] = in_lumen(sdf_grid, T_est_np[:3, 3])
    return out


# DESIGN §6: a pair is made worse when its final error exceeds the initial one by more than these
# (mm, rad), and precise when both final errors are within these (mm, rad).
WORSE_MARGINS: tuple[float, float] = (1.0, 0.05)
PRECISE_THRESHOLDS: tuple[float, float] = (1.0, 0.05)


def _errors(*arrays: Any) -> list[np.ndarray]:
    out = [_as_float64(a) for a in arrays]
    shape = np.broadcast_shapes(*(a.shape for a in out))
    return [np.broadcast_to(a, shape) for a in out]


def _bool_or_array(x: np.ndarray) -> bool | np.ndarray:
    return bool(x) if x.ndim == 0 else x


def worse_than_initial(trans_err: Any, rot_err: Any, init_trans_err: Any, init_rot_err: Any) -> bool | np.ndarray:
    """Whether the method made a pair worse than its initial pose (DESIGN §6).

    Worse: `trans_err - init_trans_err > 1 mm` or `rot_err - init_rot_err > 0.05 rad` (`WORSE_MARGINS`).
    A NaN final error counts as worse (it cannot be shown not to be).

    Args:
        trans_err, init_trans_err: final and initial translation errors, mm, scalars or `(N,)`.
        rot_err, init_rot_err: final and initial rotation errors, rad, same shape.

    Returns:
        `bool` for scalars, else `(N,)` bool.
    """
    t, r, t0, r0 = _errors(trans_err, rot_err, init_trans_err, init_rot_err)
    dt, dr = WORSE_MARGINS
    with np.errstate(invalid="ignore"):
        worse = (t - t0 > dt) | (r - r0 > dr) | np.isnan(t) | np.isnan(r)
    return _bool_or_array(worse)


def precise(trans_err: Any, rot_err: Any) -> bool | np.ndarray:
    """Whether a pair ends within 1 mm and 0.05 rad of the truth (`PRECISE_THRESHOLDS`, both `<=`).

    Args:
        trans_err: translation error(s) mm, scalar or `(N,)`; NaN is not precise.
        rot_err: rotation error(s) rad, same shape.

    Returns:
        `bool` for scalars, else `(N,)` bool.
    """
    t, r = _errors(trans_err, rot_err)
    mm, rad = PRECISE_THRESHOLDS
    with np.errstate(invalid="ignore"):
        hit = (t <= mm) & (r <= rad)
    return _bool_or_array(hit)
