"""The DiffRend refiner on a small phantom: convergence with the true depth, scale invariance, the
best-visited guarantee, finiteness from hopeless starts, the paper preset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from bronchopt.eval.metrics import rotation_error_rad, translation_error_mm
from bronchopt.geometry.se3 import se3_exp
from bronchopt.register.refiner import Refiner, RefinerConfig, lm_steps
from tests.register.conftest import centerline_poses, true_depth


def _perturb(T: np.ndarray, trans_mm: float, rot_rad: float, rng) -> np.ndarray:
    v, w = rng.normal(size=3), rng.normal(size=3)
    xi = np.r_[trans_mm * v / np.linalg.norm(v), rot_rad * w / np.linalg.norm(w)]
    return T @ se3_exp(torch.tensor(xi)).numpy()


def _proper(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return bool(np.isfinite(T).all() and np.abs(R.T @ R - np.eye(3)).max() < 1e-6 and abs(np.linalg.det(R) - 1) < 1e-6)


@pytest.fixture(scope="module")
def refiner(small_case, renderer):
    return Refiner(renderer, small_case.sdf, RefinerConfig())


def test_converges_from_2mm_5deg_with_the_true_depth(small_case, renderer, refiner, camera):
    rng = np.random.default_rng(1)
    for T_gt in centerline_poses(small_case, n=4):
        d = true_depth(renderer, T_gt, camera)
        T0 = _perturb(T_gt, 2.0, np.deg2rad(5.0), rng)
        res = refiner.refine(T0, d, camera)
        assert translation_error_mm(res.pose, T_gt) < 0.3
        assert rotation_error_rad(res.pose, T_gt) < 0.01
        assert res.losses[-1] < 0.2 * res.losses[0]
        assert set(res.timings) == {"cast_s", "optimise_s", "select_s"}


def test_the_scale_of_the_target_depth_does_not_matter(small_case, renderer, refiner, camera):
    T_gt = centerline_poses(small_case, n=1, seed=3)[0]
    d = true_depth(renderer, T_gt, camera)
    T0 = _perturb(T_gt, 2.0, 0.1, np.random.default_rng(2))
    a = refiner.refine(T0, d, camera)
    b = refiner.refine(T0, 0.037 * d, camera)
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-3)
    np.testing.assert_allclose(a.losses, b.losses, rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("config", [RefinerConfig(), RefinerConfig(start_angles_rad=(0.3,), sizes=(24, 48), steps=(6, 4), keep_starts=0),
                                    RefinerConfig.paper(sizes=(64,))], ids=["default", "multistart", "paper"])
def test_result_is_the_lowest_loss_pose_visited(small_case, renderer, camera, config):
    ref = Refiner(renderer, small_case.sdf, config)
    rng = np.random.default_rng(4)
    for T_gt in centerline_poses(small_case, n=2, seed=5):
        d = true_depth(renderer, T_gt, camera)
        T0 = _perturb(T_gt, 4.0, 0.4, rng)
        res = ref.refine(T0, d, camera)
        assert res.trajectory.shape == (len(res.losses), 4, 4) and len(res.losses) >= 2
        np.testing.assert_allclose(res.trajectory[0], T0, atol=1e-12)
        np.testing.assert_array_equal(res.pose, res.trajectory[-1])
        assert res.losses[-1] == res.losses.min()
        # Recomputed independently, the refiner's own loss of every pose it visited (the render terms
        # are float32, and Adam's come from its autograd pass, hence agreement to float32 rounding).
        recomputed = ref.loss(res.trajectory, d, camera)
        np.testing.assert_allclose(recomputed, res.losses, rtol=1e-4, atol=1e-6)
        assert recomputed[-1] <= recomputed.min() + 1e-6
        assert recomputed[-1] <= ref.loss(T0, d, camera)[0] + 1e-6
        assert all(_proper(T) for T in res.trajectory)


def test_paper_preset_runs_3_rounds_of_3_steps_and_lowers_the_loss(small_case, renderer, camera):
    cfg = RefinerConfig.paper()
    assert (cfg.optimizer, cfg.render_loss, cfg.repeats, cfg.steps, cfg.lambda_r, cfg.lambda_s) == \
        ("adam", "msssim", 3, (3,), 1.0, 0.1)
    ref = Refiner(renderer, small_case.sdf, cfg)
    T_gt = centerline_poses(small_case, n=1, seed=6)[0]
    d = true_depth(renderer, T_gt, camera)
    T0 = _perturb(T_gt, 1.5, 0.08, np.random.default_rng(6))
    res = ref.refine(T0, d, camera)
    assert len(res.trajectory) in (10, 11)  # the start, 9 steps, and the best again if it was earlier
    assert res.losses[-1] < res.losses[0]
    assert translation_error_mm(res.pose, T_gt) < translation_error_mm(T0, T_gt)


@pytest.mark.parametrize("config", [RefinerConfig(start_angles_rad=(0.3,)), RefinerConfig.paper(sizes=(64,))],
                         ids=["lm", "paper"])
def test_hopeless_starts_give_finite_poses(small_case, renderer, camera, config):
    ref = Refiner(renderer, small_case.sdf, config)
    T_gt = centerline_poses(small_case, n=1, seed=7)[0]
    d = true_depth(renderer, T_gt, camera)
    lo, hi = small_case.mesh.bounds
    # In the tissue beside the airway, looking at the wall from behind.
    trachea = small_case.tree.by_id()[small_case.tree.root]
    i = len(trachea.points) // 2
    side = np.cross(trachea.points[i + 2] - trachea.points[i - 2], [1.0, 0.0, 0.0])
    T_tissue = T_gt.copy()
    T_tissue[:3, 3] = trachea.points[i] + 1.6 * trachea.radius[i] * side / np.linalg.norm(side)
    assert small_case.sdf.sample(T_tissue[:3, 3]) > 0
    # Far outside the volume, looking away from everything.
    T_away = np.eye(4)
    T_away[:3, 3] = hi + 50.0
    cases = [(T_tissue, d), (T_away, d), (T_gt, np.zeros_like(d)), (T_away, np.full_like(d, np.nan))]
    for T0, target in cases:
        res = ref.refine(T0, target, camera)
        assert _proper(res.pose) and all(_proper(T) for T in res.trajectory)
        assert np.isfinite(res.losses).all()
        assert res.losses[-1] <= res.losses.min() + 1e-12
    # From the tissue, the SDF term moves the camera back towards the lumen.
    res = ref.refine(T_tissue, d, camera)
    assert small_case.sdf.sample(res.pose[:3, 3]) < small_case.sdf.sample(T_tissue[:3, 3])


def test_bad_configs_and_inputs_are_errors(small_case, renderer, refiner, camera):
    with pytest.raises(ValueError, match="logdepth"):
        RefinerConfig(optimizer="lm", render_loss="msssim")
    with pytest.raises(ValueError):
        RefinerConfig(sizes=(32, 64), steps=(3,))
    with pytest.raises(ValueError):
        RefinerConfig(optimizer="sgd")
    T = centerline_poses(small_case, n=1)[0]
    with pytest.raises(ValueError, match="target depth"):
        refiner.refine(T, np.ones((10, 10)), camera)
    with pytest.raises(ValueError, match="finite"):
        refiner.refine(np.full((4, 4), np.nan), np.ones((camera.height, camera.width)), camera)


def test_axial_starts_lie_on_the_optical_axis_and_reach_a_pose_along_a_tube(small_case, renderer, camera):
    from bronchopt.register.refiner import _starts

    T0 = torch.as_tensor(centerline_poses(small_case, n=1, seed=5)[0])
    S = _starts(T0, (), (2.0, 5.0)).numpy()
    assert S.shape == (5, 4, 4)
    offsets = S[:, :3, 3] - T0[:3, 3].numpy()
    np.testing.assert_allclose(offsets, np.outer([0, 2, -2, 5, -5], T0[:3, 2].numpy()), atol=1e-9)
    np.testing.assert_allclose(S[:, :3, :3], np.repeat(T0[None, :3, :3].numpy(), 5, 0), atol=1e-12)
    with pytest.raises(ValueError, match="start_axial_mm"):
        RefinerConfig(start_axial_mm=(0.0,))
    with pytest.raises(ValueError, match="contrast_fit"):
        RefinerConfig(contrast_fit=1.0)
    # a start 4 mm behind the truth along its own axis: the axial starts can only make the result better
    T_gt = centerline_poses(small_case, n=1, seed=6)[0]
    d = true_depth(renderer, T_gt, camera)
    T_back = T_gt.copy()
    T_back[:3, 3] -= 4.0 * T_gt[:3, 2]
    plain = Refiner(renderer, small_case.sdf, RefinerConfig(start_angles_rad=(), sizes=(24,), steps=(2,))).refine(T_back, d, camera)
    axial = Refiner(renderer, small_case.sdf, RefinerConfig(start_angles_rad=(), sizes=(24,), steps=(2,),
                                                            start_axial_mm=(4.0,))).refine(T_back, d, camera)
    assert translation_error_mm(plain.pose, T_gt) > 1.0  # the one start stays in the valley (2.3 mm)
    assert translation_error_mm(axial.pose, T_gt) < 0.5
    assert axial.losses.min() <= plain.losses.min() + 1e-12


def test_the_clearance_keeps_the_axial_starts_to_wide_airways(small_case, renderer, camera):
    T_gt = centerline_poses(small_case, n=1, seed=6)[0]
    d = true_depth(renderer, T_gt, camera)
    # no steps: the visited poses are the starts (and the best repeated); none beyond the lumen's radius
    cfg = dict(start_angles_rad=(), sizes=(24,), steps=(0,), start_axial_mm=(1.0,))
    everywhere = Refiner(renderer, small_case.sdf, RefinerConfig(**cfg)).refine(T_gt, d, camera)
    wide_only = Refiner(renderer, small_case.sdf, RefinerConfig(**cfg, start_axial_clearance_mm=50.0)).refine(T_gt, d, camera)
    assert len(everywhere.trajectory) >= 3 and len(wide_only.trajectory) <= 2
    with pytest.raises(ValueError, match="clearance"):
        RefinerConfig(start_axial_clearance_mm=-1.0)


def test_the_contrast_fit_makes_a_stretched_depth_estimate_harmless(small_case, renderer, camera):
    T_gt = centerline_poses(small_case, n=1, seed=3)[0]
    d = true_depth(renderer, T_gt, camera)
    stretched = np.where(d > 0, 2.0 * np.where(d > 0, d, 1.0) ** 1.1, 0.0)
    T0 = _perturb(T_gt, 1.5, 0.05, np.random.default_rng(3))
    fitted = Refiner(renderer, small_case.sdf, RefinerConfig(contrast_fit=0.15)).refine(T0, stretched, camera)
    truth = Refiner(renderer, small_case.sdf, RefinerConfig()).refine(T0, d, camera)
    nofit = Refiner(renderer, small_case.sdf, RefinerConfig()).refine(T0, stretched, camera)
    assert translation_error_mm(nofit.pose, T_gt) > 0.2  # the power law moves the plain refiner (0.34 mm)
    assert translation_error_mm(fitted.pose, T_gt) < 0.3
    assert translation_error_mm(fitted.pose, truth.pose) < 0.3


def test_trust_region_bounds_every_visited_pose(small_case, renderer, camera):
    ref = Refiner(renderer, small_case.sdf, RefinerConfig(max_rotation_rad=0.3, max_translation_mm=1.0))
    T_gt = centerline_poses(small_case, n=1, seed=8)[0]
    d = true_depth(renderer, T_gt, camera)
    T0 = _perturb(T_gt, 3.0, 0.4, np.random.default_rng(8))
    res = ref.refine(T0, d, camera)
    assert len(res.trajectory) > 1  # the 0.25 rad starts and some steps are inside the region
    for T in res.trajectory:
        assert rotation_error_rad(T, T0) <= 0.3 + 1e-9
        assert translation_error_mm(T, T0) <= 1.0 + 1e-9


def test_a_trust_region_centred_elsewhere_bounds_every_pose_but_the_start(small_case, renderer, camera):
    """`bound_centre`: the region around the tracked pose while the refiner starts from a proposal."""
    ref = Refiner(renderer, small_case.sdf, RefinerConfig(max_rotation_rad=0.3, max_translation_mm=1.5))
    T_gt = centerline_poses(small_case, n=1, seed=8)[0]
    d = true_depth(renderer, T_gt, camera)
    centre = _perturb(T_gt, 2.0, 0.2, np.random.default_rng(9))
    T0 = _perturb(centre, 1.0, 0.1, np.random.default_rng(10))  # the proposal, inside the region
    res = ref.refine(T0, d, camera, bound_centre=centre)
    assert len(res.trajectory) > 1
    np.testing.assert_array_equal(res.trajectory[0], T0)
    for T in res.trajectory:
        assert rotation_error_rad(T, centre) <= 0.3 + 1e-9
        assert translation_error_mm(T, centre) <= 1.5 + 1e-9
    # centred on the start itself, it is the plain trust region, to the bit
    same = ref.refine(T0, d, camera, bound_centre=T0)
    np.testing.assert_array_equal(same.pose, ref.refine(T0, d, camera).pose)


def test_tracker_prior_gradient_matches_finite_differences(small_case, renderer, camera):
    ref = Refiner(renderer, small_case.sdf, RefinerConfig(prior_rot=0.7, prior_trans=0.3, prior_levels="all"))
    torch.manual_seed(0)
    T_init = se3_exp(torch.randn(6, dtype=torch.float64))
    obj = ref.objective(np.ones((camera.height, camera.width)), camera, T_init)
    assert obj.prior_on
    T = T_init[None] @ se3_exp(0.5 * torch.randn(1, 6, dtype=torch.float64))
    grad, hess = torch.zeros(1, 6, dtype=torch.float64), torch.zeros(1, 6, 6, dtype=torch.float64)
    obj.add_prior_model(T, grad, hess)
    fd = []
    for i in range(6):
        e = torch.zeros(1, 6, dtype=torch.float64)
        e[0, i] = 1e-6
        fd.append(float((obj.prior(T @ se3_exp(e)) - obj.prior(T @ se3_exp(-e)))[0] / 2e-6))
    np.testing.assert_allclose(grad[0].numpy(), fd, rtol=1e-5, atol=1e-8)
    assert float(obj.prior(T_init[None])[0]) == 0.0
    np.testing.assert_allclose(torch.diagonal(hess[0]).numpy(), [0.6] * 3 + [1.4] * 3)


def _reference_targets(renderer, camera, T_gt):
    """The targets `refiner_reference.npz` was made with: the true depth, and for odd k a noisy one at
    another scale."""
    out = []
    for k, T in enumerate(T_gt):
        d = true_depth(renderer, T, camera)
        noisy = d * np.exp(0.1 * np.random.default_rng(k).normal(size=d.shape)).astype(np.float32) * 0.3
        out.append(d if k % 2 == 0 else noisy)
    return out


@pytest.mark.parametrize("name,config", [
    ("default", RefinerConfig()), ("paper", RefinerConfig.paper(sizes=(64,))),
    ("multistart", RefinerConfig(start_angles_rad=(0.3,), sizes=(24, 48), steps=(6, 4), keep_starts=0, prior_trans=0.05))])
def test_results_match_the_poses_of_the_refiner_before_its_split(small_case, renderer, camera, name, config):
    # refiner_reference.npz was written by the refiner as it was before the objective/stepper split
    # (one class with per-call state on `self`); the split must not change a single result.
    # It was made on one torch thread: float32 reductions (Adam's autograd) depend on the thread count,
    # and on the CPU's vector kernels: on the Intel Xeon it was made on the poses match to 1e-9, on an
    # AMD EPYC (session 6) they differ by up to 1.3e-3 (mm, or rotation-matrix entries) after the
    # refiner's iterations. 5e-3 is far below what a change of the refiner's logic moves a pose.
    ref = np.load(Path(__file__).parent / "data" / "refiner_reference.npz")
    refiner = Refiner(renderer, small_case.sdf, config)
    targets = _reference_targets(renderer, camera, ref["T_gt"])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for T0, d, expected in zip(ref["T0"], targets, ref[name]):
            np.testing.assert_allclose(refiner.refine(T0, d, camera).pose, expected, atol=5e-3)
    finally:
        torch.set_num_threads(threads)


def test_interleaved_refinements_do_not_interfere(small_case, renderer, camera):
    cfg = RefinerConfig(prior_trans=0.05)
    refiner = Refiner(renderer, small_case.sdf, cfg)
    rng = np.random.default_rng(12)
    gts = centerline_poses(small_case, n=2, seed=13)
    T0s = [torch.from_numpy(_perturb(T, 2.0, 0.15, rng)) for T in gts]
    targets = [true_depth(renderer, T, camera) for T in gts]

    def run(order):
        """Both problems' levels, stepped in `order` (a sequence of problem indices per level)."""
        objs = [[refiner.objective(targets[p], camera, T0s[p], size=s, level_index=li) for li, s in enumerate(cfg.sizes)]
                for p in range(2)]
        T = [T0s[p][None].clone() for p in range(2)]
        for li, n in enumerate(cfg.steps):
            for p in order:
                T[p], _ = lm_steps(objs[p][li], T[p], n, lambda *a: None, False)
                refiner.loss(T0s[1 - p], targets[1 - p], camera)  # a stray call between steps changes nothing
        return T

    alone = [run([0])[0], run([1])[1]]
    together = run([0, 1])
    for a, b in zip(alone, together):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    # and whole refinements are unchanged by another call in between
    first = refiner.refine(T0s[0], targets[0], camera).pose
    refiner.refine(T0s[1], targets[1], camera)
    np.testing.assert_array_equal(refiner.refine(T0s[0], targets[0], camera).pose, first)


def test_a_strong_prior_holds_the_pose_and_the_coarse_prior_leaves_the_final_level_free(small_case, renderer, camera):
    T_gt = centerline_poses(small_case, n=1, seed=9)[0]
    d = true_depth(renderer, T_gt, camera)
    T0 = _perturb(T_gt, 1.0, 0.15, np.random.default_rng(9))
    free = Refiner(renderer, small_case.sdf, RefinerConfig(prior_rot=0.0)).refine(T0, d, camera)
    held = Refiner(renderer, small_case.sdf, RefinerConfig(prior_rot=100.0, prior_levels="all")).refine(T0, d, camera)
    assert rotation_error_rad(free.pose, T_gt) < 0.02
    assert rotation_error_rad(held.pose, T0) < 0.3 * rotation_error_rad(free.pose, T0)
    coarse = Refiner(renderer, small_case.sdf, RefinerConfig(prior_rot=100.0, prior_levels="coarse"))
    res = coarse.refine(T0, d, camera)
    # the finest level optimises and selects without the prior, so the result is no worse than T0 by the
    # plain loss, and the loss it reports is the plain loss
    plain = Refiner(renderer, small_case.sdf, RefinerConfig(prior_rot=0.0))
    np.testing.assert_allclose(res.losses[-1], plain.loss(res.pose, d, camera)[0], rtol=1e-6)
    assert res.losses[-1] <= plain.loss(T0, d, camera)[0]
    with pytest.raises(ValueError):
        RefinerConfig(prior_levels="final")
    with pytest.raises(ValueError):
        RefinerConfig(prior_rot=-1.0)


def test_a_cost_without_the_lm_model_equals_the_cost_with_it(small_case, renderer, refiner, camera):
    # LM evaluates each level's last trial without its model (only the cost decides there): that
    # cost must be the one the model's evaluation gives, to the bit
    T_gt = centerline_poses(small_case, n=1, seed=41)[0]
    T = torch.from_numpy(np.stack([T_gt, T_gt @ se3_exp(torch.tensor([0.8, -0.5, 0.3, 0.05, -0.04, 0.1])).numpy()]))
    for size, level in ((24, 0), (64, len(refiner.config.sizes) - 1)):
        obj = refiner.objective(true_depth(renderer, T_gt, camera), camera, T[1], size=size, level_index=level)
        with_model = obj.evaluate(T, with_model=True)
        assert with_model.grad is not None
        assert torch.equal(obj.evaluate(T, with_model=False).cost, with_model.cost)


def test_the_registration_methods_hold_candidates_to_the_benchmarks_largest_initial_error():
    """The trust region of `RefinerConfig.search()` is the tracker's bound: a benchmark's initial pose
    is at most √3 times the per-axis perturbation bounds from the truth. The tracking refiner keeps none."""
    from bronchopt.dataset.sampling import SamplingConfig
    from bronchopt.register.diffrend import VARIANTS
    from bronchopt.register.pipeline import pipeline_refiner
    from bronchopt.register.refiner import TRACKER_BOUND_MM, TRACKER_BOUND_RAD
    from bronchopt.register.tracking import TRACK_REFINER

    bench = SamplingConfig.for_mode("benchmark")
    assert TRACKER_BOUND_MM == pytest.approx(bench.max_trans_mm * np.sqrt(3))
    assert TRACKER_BOUND_RAD == pytest.approx(bench.max_rot_rad * np.sqrt(3))
    for config in (RefinerConfig.search(), pipeline_refiner(), VARIANTS["diffrend-best"]["config"],
                   VARIANTS["diffrend-oracle"]["config"]):
        assert (config.max_rotation_rad, config.max_translation_mm) == (TRACKER_BOUND_RAD, TRACKER_BOUND_MM)
    tracking = RefinerConfig(**TRACK_REFINER)
    assert tracking.max_rotation_rad == float("inf") and tracking.max_translation_mm == float("inf")
