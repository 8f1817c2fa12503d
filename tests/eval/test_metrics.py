import math
import warnings

import numpy as np
import pytest
import torch

from bronchopt.anatomy.sdf import SDFGrid
from bronchopt.eval.metrics import (
    accuracy_rates,
    depth_similarity,
    in_lumen,
    normal_consistency,
    pair_metrics,
    rotation_error_rad,
    scale_invariant_log,
    summarize,
    translation_error_mm,
)
from bronchopt.geometry.camera import DEFAULT_CAMERA, Camera
from bronchopt.geometry.se3 import look_along, make_pose, se3_exp, so3_exp

F64 = torch.float64
# A small camera with fx != fy and an off-centre principal point, so intrinsics mix-ups show.
CAM = Camera(width=64, height=48, fx=40.0, fy=44.0, cx=31.3, cy=24.8)


def normalised_coords(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(x/z, y/z) of each pixel's ray, (H, W) each, computed here independently of camera.py."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    return (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy


def plane_depth(camera: Camera, z0: float, a: float = 0.0, b: float = 0.0) -> np.ndarray:
    """z-depth (H, W) mm of the plane z = z0 + a x + b y in camera coordinates: with x = z xn and
    y = z yn on a pixel's ray, z = z0 / (1 - a xn - b yn)."""
    xn, yn = normalised_coords(camera)
    den = 1.0 - a * xn - b * yn
    assert np.all(den > 0), "the plane must be in front of the camera at every pixel"
    return z0 / den


def wavy_depth(camera: Camera = CAM) -> np.ndarray:
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    return 20.0 + 3.0 * np.sin(u / 7.0) * np.cos(v / 5.0) + 0.05 * u


def random_pose(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return se3_exp(torch.randn(6, generator=g, dtype=F64) * torch.tensor([20, 20, 20, 1, 1, 1], dtype=F64))


# --- pose errors ---------------------------------------------------------------------------------

def test_translation_error_of_a_known_offset():
    T_gt = random_pose(0)
    T_est = T_gt.clone()
    T_est[:3, 3] += torch.tensor([3.0, -4.0, 12.0], dtype=F64)
    assert translation_error_mm(T_est, T_gt) == pytest.approx(13.0, abs=1e-12)
    assert isinstance(translation_error_mm(T_est, T_gt), float)
    # Batched, from float32 tensors and from numpy: one error per pose.
    batch_est = torch.stack([T_est, T_gt]).float()
    err = translation_error_mm(batch_est, torch.stack([T_gt, T_gt]).numpy())
    assert isinstance(err, np.ndarray) and err.shape == (2,)
    np.testing.assert_allclose(err, [13.0, 0.0], atol=1e-5)


@pytest.mark.parametrize("angle", [0.3, 1e-7, 1e-4, math.pi - 1e-6, math.pi - 1e-3, 2.0])
def test_rotation_error_of_a_known_rotation(angle):
    axis = torch.tensor([1.0, 2.0, -0.5], dtype=F64)
    axis = axis / axis.norm()
    T_gt = random_pose(1)
    # A right (camera-frame) rotation by `angle`: R_est^T R_gt = exp(-angle axis), angle `angle`.
    T_est = T_gt @ make_pose(so3_exp(angle * axis), torch.zeros(3, dtype=F64))
    err = rotation_error_rad(T_est, T_gt)
    # Relative to the distance from the nearer end: arccos of the trace would be off by ~1e-8 near 0
    # and ~1e-10 at pi - 1e-6.
    assert err == pytest.approx(angle, abs=1e-7 * min(angle, math.pi - angle))
    assert rotation_error_rad(T_gt, T_est) == pytest.approx(err, rel=1e-12)
    # The translation of the pose plays no part.
    T_far = T_est.clone()
    T_far[:3, 3] += 50.0
    assert rotation_error_rad(T_far, T_gt) == pytest.approx(err, rel=1e-12)


def test_rotation_error_is_pi_for_a_half_turn_and_batches():
    T_gt = random_pose(2)
    half_turn = make_pose(so3_exp(torch.tensor([0.0, 0.0, math.pi], dtype=F64)), torch.zeros(3, dtype=F64))
    errs = rotation_error_rad(torch.stack([T_gt @ half_turn, T_gt]), T_gt)
    assert errs.shape == (2,)
    np.testing.assert_allclose(errs, [math.pi, 0.0], atol=1e-12)
    # 3x3 rotations are accepted too.
    assert rotation_error_rad(T_gt[:3, :3] @ half_turn[:3, :3], T_gt[:3, :3]) == pytest.approx(math.pi)


def test_pose_errors_reject_bad_shapes():
    with pytest.raises(ValueError, match="4, 4"):
        translation_error_mm(np.eye(3), np.eye(3))
    with pytest.raises(ValueError):
        rotation_error_rad(np.eye(4)[:3], np.eye(4))


# --- depth metrics -------------------------------------------------------------------------------

def test_identical_depths_are_perfect():
    d = wavy_depth()
    assert depth_similarity(d, d) == pytest.approx(1.0, abs=1e-12)
    assert normal_consistency(d, d, CAM) == pytest.approx(1.0, abs=1e-12)
    assert scale_invariant_log(d, d) == pytest.approx(0.0, abs=1e-15)


def test_ds_matches_a_hand_computed_value():
    # Median-centred: d_g - 3 = [-2, -1, 0, 1, 7], d_p - 3 = [-1, -2, 0, 2, 1]; the normalisation by
    # the mean absolute deviation cancels in the cosine: 13 / sqrt(55 * 10).
    d_g = np.array([[1.0, 2.0, 3.0, 4.0, 10.0]])
    d_p = np.array([[2.0, 1.0, 3.0, 5.0, 4.0]])
    assert depth_similarity(d_p, d_g) == pytest.approx((13.0 / math.sqrt(550.0) + 1.0) / 2.0, rel=1e-12)


def test_ds_of_an_inverted_depth_pattern_is_zero():
    d_g = wavy_depth()
    d_p = d_g.max() + d_g.min() - d_g  # near becomes far: the median-centred relief changes sign
    assert depth_similarity(d_p, d_g) == pytest.approx(0.0, abs=1e-12)


def test_ds_and_si_are_invariant_to_scaling_the_prediction():
    d_g = wavy_depth()
    rng = np.random.default_rng(0)
    d_p = d_g * np.exp(0.2 * rng.standard_normal(d_g.shape)) + 0.3 * np.arange(d_g.shape[1])
    ds, si = depth_similarity(d_p, d_g), scale_invariant_log(d_p, d_g)
    assert ds < 0.99 and si > 0.01  # the maps differ, so invariance is not trivially 1 and 0
    for s in (0.01, 3.7, 250.0):
        assert depth_similarity(s * d_p, d_g) == pytest.approx(ds, rel=1e-12)
        assert scale_invariant_log(s * d_p, d_g) == pytest.approx(si, rel=1e-10)


def test_si_equals_the_variance_of_log_noise():
    d_g = wavy_depth()
    noise = 0.1 * np.random.default_rng(1).standard_normal(d_g.shape)
    d_p = 2.5 * d_g * np.exp(noise)
    assert scale_invariant_log(d_p, d_g) == pytest.approx(np.var(noise), rel=1e-10)
    # Only the pixels valid in both maps count.
    d_g0 = d_g.copy()
    d_g0[:, :20] = 0.0
    assert scale_invariant_log(d_p, d_g0) == pytest.approx(np.var(noise[:, 20:]), rel=1e-10)


@pytest.mark.parametrize(("a", "b"), [(math.tan(0.3), 0.0), (0.0, math.tan(0.5)), (0.4, -0.3)])
def test_nc_of_a_tilted_plane_against_a_flat_one_is_the_cosine_of_the_tilt(a, b):
    # Plane z = z0 + a x + b y has normal (-a, -b, 1) / sqrt(1 + a^2 + b^2); the flat plane (0, 0, 1).
    flat, tilted = plane_depth(CAM, 15.0), plane_depth(CAM, 15.0, a, b)
    expected = 1.0 / math.sqrt(1.0 + a * a + b * b)
    assert normal_consistency(tilted, flat, CAM) == pytest.approx(expected, abs=1e-10)
    assert normal_consistency(flat, tilted, CAM) == pytest.approx(expected, abs=1e-10)
    assert normal_consistency(tilted, tilted, CAM) == pytest.approx(1.0, abs=1e-12)


def test_nc_uses_the_real_intrinsics():
    a = math.tan(0.3)
    flat, x_tilted = plane_depth(DEFAULT_CAMERA, 15.0), plane_depth(DEFAULT_CAMERA, 15.0, a=a)
    y_tilted = plane_depth(DEFAULT_CAMERA, 15.0, b=a)
    assert normal_consistency(x_tilted, flat, DEFAULT_CAMERA) == pytest.approx(math.cos(0.3), abs=1e-10)
    # Lifting the same maps with twice the fx halves every x: the plane z = z0 + a x becomes
    # z = z0 + 2a x', while a plane tilted about x (slope in y) and the flat one are unchanged.
    wide = Camera(DEFAULT_CAMERA.width, DEFAULT_CAMERA.height, 2 * DEFAULT_CAMERA.fx, DEFAULT_CAMERA.fy,
                  DEFAULT_CAMERA.cx, DEFAULT_CAMERA.cy)
    assert normal_consistency(x_tilted, flat, wide) == pytest.approx(1 / math.sqrt(1 + 4 * a * a), abs=1e-10)
    assert normal_consistency(y_tilted, flat, wide) == pytest.approx(math.cos(0.3), abs=1e-10)


def test_nc_needs_the_camera_of_the_maps():
    with pytest.raises(ValueError, match="camera"):
        normal_consistency(wavy_depth(), wavy_depth(), DEFAULT_CAMERA)


def test_nc_weights_are_the_mean_of_both_maps_footprints():
    # Left half: the two maps agree (cos 1); right half: the prediction is tilted (cos c). The footprint
    # |dP/du| + |dP/dv| grows with depth, so making the prediction's right half far (large weight in
    # d_p only) moves NC towards c by the pair weight (w_p + w_g) / 2, which is computed here directly.
    near, tilted_far = plane_depth(CAM, 10.0), plane_depth(CAM, 40.0, a=0.5)
    d_g = near.copy()
    d_p = near.copy()
    half = CAM.width // 2
    d_p[:, half:] = tilted_far[:, half:]
    c = 1.0 / math.sqrt(1.25)
    # Over the interior pixels (the border has no central difference):
    xn, yn = normalised_coords(CAM)

    def footprint(d):
        P = np.stack([xn * d, yn * d, d], axis=-1)
        Pu = 0.5 * (P[1:-1, 2:] - P[1:-1, :-2])
        Pv = 0.5 * (P[2:, 1:-1] - P[:-2, 1:-1])
        return 0.5 * (np.linalg.norm(Pu, axis=-1) + np.linalg.norm(Pv, axis=-1))

    w = 0.5 * (footprint(d_p) + footprint(d_g))
    cos = np.ones_like(w)
    cols = np.arange(1, CAM.width - 1)
    cos[:, cols >= half + 1] = c
    # Differences across the seam would mix the surfaces: mask its two columns out, which also takes
    # away the normals of the columns beside them (a masked pixel is no neighbour).
    seam = np.zeros((CAM.height, CAM.width), dtype=bool)
    seam[:, half - 1:half + 1] = True
    use = np.ones_like(w, dtype=bool)
    use[:, (cols >= half - 2) & (cols <= half + 1)] = False
    expected = np.sum(w[use] * cos[use]) / np.sum(w[use])
    unweighted = cos[use].mean()
    got = normal_consistency(d_p, d_g, CAM, valid=~seam)
    assert got == pytest.approx(expected, abs=1e-10)
    assert abs(got - unweighted) > 1e-3  # the weights matter in this case


def test_pixels_without_depth_in_either_map_are_ignored():
    d_g = wavy_depth()
    rng = np.random.default_rng(2)
    d_p = d_g.copy()
    d_p[10:20, 5:30] = 0.0  # no surface in the prediction ...
    d_g[10:20, 5:30] = rng.uniform(1.0, 100.0, size=(10, 25))  # ... where the truth is garbage
    d_g[30:40, 40:60] = 0.0  # and the other way round
    d_p[30:40, 40:60] = rng.uniform(1.0, 100.0, size=(10, 20))
    assert depth_similarity(d_p, d_g) == pytest.approx(1.0, abs=1e-12)
    assert scale_invariant_log(d_p, d_g) == pytest.approx(0.0, abs=1e-15)
    # NC also drops pixels whose neighbours lack depth in either map (they would mix in garbage).
    assert normal_consistency(d_p, d_g, CAM) == pytest.approx(1.0, abs=1e-12)


def test_valid_mask_restricts_the_pixels():
    d_g = wavy_depth()
    d_p = d_g.copy()
    d_p[:, :16] = 100.0 - d_p[:, :16]
    mask = np.ones_like(d_g, dtype=bool)
    mask[:, :16] = False
    assert depth_similarity(d_p, d_g) < 0.99
    assert depth_similarity(d_p, d_g, valid=mask) == pytest.approx(1.0, abs=1e-12)
    assert scale_invariant_log(d_p, d_g, valid=torch.from_numpy(mask)) == pytest.approx(0.0, abs=1e-15)
    assert normal_consistency(d_p, d_g, CAM, valid=mask) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="valid"):
        depth_similarity(d_p, d_g, valid=mask[:, :10])


def test_nan_depth_counts_as_no_surface():
    d_g = wavy_depth()
    rng = np.random.default_rng(3)
    d_p = d_g * np.exp(0.05 * rng.standard_normal(d_g.shape))
    holes = np.zeros_like(d_g, dtype=bool)
    holes[5:15, 10:25] = True
    with_nan, with_zero = d_p.copy(), d_p.copy()
    with_nan[holes], with_zero[holes] = np.nan, 0.0
    for metric in (depth_similarity, scale_invariant_log, lambda p, g: normal_consistency(p, g, CAM)):
        got = metric(with_nan, d_g)
        assert np.isfinite(got)
        assert got == metric(with_zero, d_g)
        assert got != metric(d_p, d_g)  # the holes did change the pixel set
    d_inf = d_p.copy()
    d_inf[holes] = np.inf
    assert scale_invariant_log(d_inf, d_g) == scale_invariant_log(with_zero, d_g)


def test_degenerate_depth_metrics_are_nan():
    d = wavy_depth()
    empty = np.zeros_like(d)
    assert math.isnan(depth_similarity(empty, d))
    assert math.isnan(scale_invariant_log(d, empty))
    assert math.isnan(normal_consistency(empty, d, CAM))
    # A constant map has no relief: m(x) divides by mean|x - median| = 0.
    assert math.isnan(depth_similarity(np.full_like(d, 12.0), d))
    # SI and NC are defined for a constant (fronto-parallel) map.
    assert np.isfinite(scale_invariant_log(np.full_like(d, 12.0), d))
    assert np.isfinite(normal_consistency(np.full_like(d, 12.0), d, CAM))
    # Valid pixels without the neighbours a central difference needs: no normal anywhere.
    sparse = np.zeros_like(d)
    sparse[::2, ::2] = d[::2, ::2]
    assert math.isnan(normal_consistency(sparse, d, CAM))
    assert np.isfinite(depth_similarity(sparse, d))


def test_depth_metrics_accept_torch_maps_with_leading_dims():
    d_g = wavy_depth()
    d_p = d_g * 1.1 + 0.2 * np.sin(np.arange(d_g.size).reshape(d_g.shape))
    t_p = torch.from_numpy(d_p).float()[None, None].requires_grad_(True)
    t_g = torch.from_numpy(d_g).float()[None, None]
    assert depth_similarity(t_p, t_g) == pytest.approx(depth_similarity(d_p, d_g), abs=1e-6)
    assert scale_invariant_log(t_p, t_g) == pytest.approx(scale_invariant_log(d_p, d_g), rel=1e-4)
    assert normal_consistency(t_p, t_g, CAM) == pytest.approx(normal_consistency(d_p, d_g, CAM), abs=1e-5)
    with pytest.raises(ValueError, match="shape"):
        depth_similarity(d_p, d_g[:, :-1])


# --- in-lumen success ----------------------------------------------------------------------------

def tube_grid(radius: float = 4.0, spacing: float = 0.5) -> SDFGrid:
    """Analytic SDF of an infinite tube along world z (radius mm), on the box x, y in [-10, 10],
    z in [-20, 20] mm; the tube runs out through both z faces of the grid."""
    origin = np.array([-10.0, -10.0, -20.0])
    shape = (41, 41, 81)
    i, j, _ = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    x, y = origin[0] + spacing * i, origin[1] + spacing * j
    affine = np.diag([spacing, spacing, spacing, 1.0])
    affine[:3, 3] = origin
    return SDFGrid(sdf=(np.hypot(x, y) - radius).astype(np.float32), affine=affine)


def test_camera_on_the_tube_axis_is_in_the_lumen_and_outside_it_is_not():
    grid = tube_grid()
    assert in_lumen(grid, np.array([0.0, 0.0, 3.0])) is True
    assert in_lumen(grid, torch.tensor([2.5, -2.0, -7.0])) is True  # 3.2 mm off axis, r = 4
    assert in_lumen(grid, np.array([7.0, 0.0, 0.0])) is False  # in the wall tissue
    assert in_lumen(grid, np.array([0.0, 4.5, 0.0])) is False
    batch = in_lumen(grid, np.array([[0.0, 0.0, 0.0], [6.0, 6.0, 1.0]]))
    assert batch.dtype == bool and batch.tolist() == [True, False]


def test_a_camera_beyond_the_grid_is_outside_the_lumen():
    grid = tube_grid()
    beyond = np.array([[0.0, 0.0, 25.0], [0.0, 0.0, -30.0], [0.5, 0.0, 20.01]])
    # The sampler clamps to the border, where the tube's opening reads as lumen ...
    assert np.all(grid.sample(beyond) < 0)
    # ... but a centre outside the anatomy's grid is not inside the airway.
    assert in_lumen(grid, beyond).tolist() == [False, False, False]
    assert in_lumen(grid, np.array([0.0, 0.0, 20.0])) is True  # on the last grid plane
    assert in_lumen(grid, np.array([np.nan, 0.0, 0.0])) is False


# --- aggregation ---------------------------------------------------------------------------------

def test_accuracy_rates_on_a_hand_built_list():
    trans = [1.0, 1.9, 3.0, 1.0, 6.0, 2.0, np.nan, 0.5]
    rot = [0.05, 0.099, 0.15, 0.25, 0.01, 0.0, 0.0, 0.1]
    # 2 mm / 0.1 rad: pairs 0, 1 (pair 5 is at exactly 2 mm, pair 7 at exactly 0.1 rad: strict <).
    # 5 mm / 0.2 rad: pairs 0, 1, 2, 5, 7 (3 fails on rotation, 4 on translation, 6 is NaN).
    rates = accuracy_rates(trans, rot)
    assert rates == {"acc_2mm_0.1rad": pytest.approx(2 / 8), "acc_5mm_0.2rad": pytest.approx(5 / 8)}
    assert all(math.isnan(v) for v in accuracy_rates([], []).values())
    with pytest.raises(ValueError):
        accuracy_rates([1.0, 2.0], [0.1])


def test_summarize_leaves_out_nan():
    s = summarize([1.0, 2.0, np.nan, 3.0, 10.0])
    assert s["n"] == 4
    assert s["mean"] == pytest.approx(4.0)
    assert s["median"] == pytest.approx(2.5)
    assert s["std"] == pytest.approx(np.std([1.0, 2.0, 3.0, 10.0], ddof=0))
    assert s["std"] != pytest.approx(np.std([1.0, 2.0, 3.0, 10.0], ddof=1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        empty = summarize([np.nan, np.nan])
    assert empty["n"] == 0 and all(math.isnan(empty[k]) for k in ("mean", "std", "median"))


def test_nan_pose_gives_nan_errors_that_fail_accuracy_and_drop_from_summaries():
    T_gt = random_pose(4)
    T_bad = T_gt.clone()
    T_bad[0, 3] = float("nan")
    T_bad[0, 0] = float("nan")
    t = translation_error_mm(torch.stack([T_gt, T_bad]), T_gt)
    r = rotation_error_rad(torch.stack([T_gt, T_bad]), T_gt)
    assert t[0] == 0.0 and math.isnan(t[1]) and math.isnan(r[1])
    assert accuracy_rates(t, r)["acc_2mm_0.1rad"] == 0.5
    assert summarize(t)["n"] == 1


def test_pair_metrics_collects_every_metric():
    grid = tube_grid()
    T_gt = look_along(torch.tensor([0.0, 0.0, -5.0], dtype=F64), torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    T_est = T_gt @ se3_exp(torch.tensor([1.0, 0.5, 0.0, 0.0, 0.05, 0.0], dtype=F64))
    d_g = plane_depth(CAM, 15.0, b=0.2)  # not fronto-parallel, so DS is defined
    d_p = plane_depth(CAM, 16.0, a=0.1)
    out = pair_metrics(T_est, T_gt, d_p, d_g, CAM, sdf_grid=grid)
    assert out.keys() == {"trans_err_mm", "rot_err_rad", "ds", "nc", "si", "in_lumen"}
    assert out["trans_err_mm"] == pytest.approx(translation_error_mm(T_est, T_gt))
    assert out["rot_err_rad"] == pytest.approx(0.05, rel=1e-9)
    assert out["ds"] == depth_similarity(d_p, d_g)
    # Normals (-0.1, 0, 1) / sqrt(1.01) and (0, -0.2, 1) / sqrt(1.04).
    assert out["nc"] == pytest.approx(1 / math.sqrt(1.01 * 1.04), abs=1e-10)
    assert np.isfinite(out["ds"])
    assert out["si"] == scale_invariant_log(d_p, d_g)
    assert out["in_lumen"] is True
    assert "in_lumen" not in pair_metrics(T_est, T_gt, d_p, d_g, CAM)


# --- worse than initial / precise (DESIGN §6) -------------------------------------------------------

def test_worse_than_initial_hand_built():
    from bronchopt.eval.metrics import worse_than_initial

    # (final t, final r, initial t, initial r) -> worse?
    cases = [
        ((1.0, 0.10, 1.0, 0.10), False),   # unchanged
        ((2.0, 0.10, 1.0, 0.10), False),   # exactly 1 mm worse: not more than the margin
        ((2.01, 0.10, 1.0, 0.10), True),   # just over 1 mm
        ((0.5, 0.151, 1.0, 0.10), True),   # rotation 0.051 rad worse although translation improved
        ((0.5, 0.149, 1.0, 0.10), False),
        ((9.0, 0.0, 8.5, 0.0), False),     # a large error that did not grow
        ((math.nan, 0.0, 1.0, 0.0), True),  # unknown final error: counted as worse
    ]
    for (t, r, t0, r0), want in cases:
        assert worse_than_initial(t, r, t0, r0) is want, (t, r, t0, r0)
    got = worse_than_initial(np.array([c[0][0] for c in cases]), np.array([c[0][1] for c in cases]),
                             np.array([c[0][2] for c in cases]), np.array([c[0][3] for c in cases]))
    assert got.tolist() == [c[1] for c in cases]


def test_precise_hand_built():
    from bronchopt.eval.metrics import precise

    assert precise(1.0, 0.05) is True          # both on the bound: within
    assert precise(0.2, 0.051) is False
    assert precise(1.01, 0.0) is False
    assert precise(math.nan, 0.0) is False
    assert precise(np.array([0.0, 3.0]), np.array([0.0, 0.0])).tolist() == [True, False]
