"""The verifier's shading term: the training look's light model, rendered from the depth term's own
cast, ranks the true pose of a training-look frame above turned ones; and the evidence gates judge the
depth fit alone, whatever the term adds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bronchopt.geometry.se3 import se3_exp
from bronchopt.losses.render import logdepth_render_loss
from bronchopt.register.refiner import Refiner, target_level
from bronchopt.register.verify import Evidence, Verifier, VerifierConfig
from bronchopt.render.appearance import AppearanceConfig, Shader
from bronchopt.render.sensor import vignette
from tests.register.conftest import centerline_poses, true_depth


@pytest.fixture(scope="module")
def scene(small_case, renderer):
    return Refiner(renderer, small_case.sdf).scene


def _frame(renderer, T: np.ndarray, camera) -> np.ndarray:
    """(H, W, 3) uint8 the training look's image at `T`."""
    shader = Shader(renderer.raycaster, AppearanceConfig())
    T_t = torch.from_numpy(T)[None]
    image = shader(renderer.raycaster.cast(T_t, camera), T_t, camera, seed=0)[0]
    return (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)


def _turned(T: np.ndarray, angles: list[float]) -> np.ndarray:
    """`T` turned about its camera's z (roll), x and y (tilt) axes by each angle: (3 len(angles), 4, 4)."""
    xi = [np.r_[0, 0, 0, np.eye(3)[axis] * a] for a in angles for axis in (2, 0, 1)]
    return T[None] @ se3_exp(torch.tensor(np.array(xi))).numpy()


def _shading_only(scene, config: VerifierConfig, poses, evidence, camera) -> np.ndarray:
    with_term = Verifier(scene, config=config).score(poses, evidence, camera)
    without = Verifier(scene, config=VerifierConfig()).score(poses, evidence, camera)
    return (with_term - without) / config.shading


def test_the_shading_term_ranks_the_true_pose_of_a_training_look_frame_above_turned_ones(small_case, renderer,
                                                                                         camera, scene):
    config = VerifierConfig(shading=1.0)
    for k, T_gt in enumerate(centerline_poses(small_case, n=3, seed=41)):
        rgb = _frame(renderer, T_gt, camera)
        # a flat depth: the depth term cannot tell the poses apart, only the shading can
        flat = np.ones((camera.height, camera.width))
        C = np.concatenate([T_gt[None], _turned(T_gt, [-0.3, -0.15, 0.15, 0.3])])
        term = _shading_only(scene, config, C, Evidence(flat, T_gt, rgb), camera)
        assert np.isfinite(term).all() and term.min() >= 0.0
        assert int(np.argmin(term)) == 0, f"pose {k}: {term}"


def test_the_shading_term_is_rendered_from_the_depth_terms_cast(small_case, renderer, camera, scene):
    """The term equals the same comparison computed from a separate full cast (face normals)."""
    T_gt = centerline_poses(small_case, n=1, seed=42)[0]
    rgb = _frame(renderer, T_gt, camera)
    C = np.concatenate([T_gt[None], _turned(T_gt, [0.2])])
    config = VerifierConfig(shading=1.0)
    verifier = Verifier(scene, config=config)
    evidence = Evidence(true_depth(renderer, T_gt, camera), T_gt, rgb)
    term = _shading_only(scene, config, C, evidence, camera)

    level = target_level(evidence.depth, camera, verifier.size)
    cam = level.camera
    img = torch.from_numpy(rgb).permute(2, 0, 1)[None].float().div(255).mean(1, keepdim=True)
    img = torch.nn.functional.interpolate(img, size=(cam.height, cam.width), mode="area")[:, 0]
    known = (img > 0.03) & (img < 0.97)
    linear = torch.where(known, img.clamp_min(1e-6) ** config.gamma, torch.zeros_like(img))
    T = torch.from_numpy(C)
    hits = renderer.raycaster.cast(T, cam)
    rays = cam.ray_directions(dtype=torch.float32)
    ray_len = torch.linalg.vector_norm(rays, dim=-1)
    cos = (-(hits.normals_cam(T) * rays).sum(-1) / ray_len).clamp_min(0.0)
    r = hits.depth * ray_len
    pred = cos / (r.square() + config.shading_falloff_mm**2) * vignette(cam, config.shading_vignetting)
    reference = logdepth_render_loss(pred, (hits.depth > 0) & (cos > 0.05), linear, known).numpy()
    np.testing.assert_allclose(term, reference, rtol=1e-4, atol=1e-6)
    # the light model is the training look's
    look = AppearanceConfig()
    assert (config.shading_falloff_mm, config.shading_vignetting, config.gamma) == (
        look.falloff_epsilon_mm, look.vignetting_strength, look.gamma)


def test_the_evidence_gate_judges_the_depth_fit_alone(small_case, renderer, camera, scene):
    T_gt = centerline_poses(small_case, n=1, seed=43)[0]
    rgb = _frame(renderer, T_gt, camera)
    T_init = _turned(T_gt, [0.3])[0]
    evidence = Evidence(true_depth(renderer, T_gt, camera), T_init, rgb)
    heavy = Verifier(scene, config=VerifierConfig(shading=100.0))
    C = np.stack([T_init, T_gt])
    scores = heavy.score(C, evidence, camera)
    # the sum is far above the gate, but the true depth fits the truth: it moves
    assert scores[1] > heavy.max_score
    fit = heavy.depth_fit(T_gt, evidence, camera)
    assert fit <= heavy.max_score
    np.testing.assert_allclose(fit, Verifier(scene).score(T_gt, evidence, camera)[0], rtol=1e-9)
    assert heavy.decide(C, evidence, camera).index == 1
    # a depth that fits nothing is still refused, whatever the shading says
    noise = np.exp(np.random.default_rng(4).normal(0.0, 1.0, (camera.height, camera.width)))
    assert heavy.decide(C, Evidence(noise, T_init, rgb), camera).index == 0


@pytest.mark.parametrize("bad", [dict(shading_falloff_mm=-1.0), dict(shading_vignetting=1.5), dict(gamma=0.0)])
def test_bad_shading_settings_are_refused(bad):
    with pytest.raises(ValueError):
        VerifierConfig(**bad)


def test_the_registration_methods_weigh_the_shading_and_the_oracle_and_tracker_do_not():
    from bronchopt.register.diffrend import variant
    from bronchopt.register.pipeline import PipelineConfig
    from bronchopt.register.tracking import track_refiner
    from bronchopt.register.verify import REGISTRATION_SHADING

    assert REGISTRATION_SHADING > 0
    assert PipelineConfig().verifier.shading == REGISTRATION_SHADING
    assert variant("diffrend-best").verifier.shading == REGISTRATION_SHADING
    # the true depth measures the search; the paper's loop and the tracking cells were set without it
    assert variant("diffrend-oracle").verifier.shading == 0.0
    assert PipelineConfig.paper().verifier.shading == 0.0
    assert track_refiner().verifier.shading == 0.0


def test_only_bronchopt_takes_the_look_aware_gate():
    from bronchopt.register.diffrend import variant
    from bronchopt.register.pipeline import LOOK_MAX_SCORE, PipelineConfig, pipeline_verifier
    from bronchopt.register.tracking import track_refiner

    assert PipelineConfig().verifier.look_max_score == LOOK_MAX_SCORE == 0.01
    assert PipelineConfig().verifier == pipeline_verifier()
    assert PipelineConfig().verifier.max_score == VerifierConfig().max_score  # the strict gate stays
    for other in (variant("diffrend-best").verifier, variant("diffrend-oracle").verifier,
                  PipelineConfig.paper().verifier, track_refiner().verifier):
        assert other.look_max_score is None
