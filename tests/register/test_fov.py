"""The scope's field of view: detected from a frame's black surround, and ignored outside by the
verifier's score and the refiner's loss."""

from __future__ import annotations

import numpy as np
import pytest

from bronchopt.images import detect_fov_mask, fov_disc, resize_mask
from bronchopt.register.base import Frame
from bronchopt.register.refiner import Refiner, RefinerConfig, target_level
from bronchopt.register.verify import Evidence, Verifier, VerifierConfig
from tests.register.conftest import centerline_poses, true_depth
from tests.register.test_search import _far


def _masked_frame(h=120, w=160, radius=70.0, seed=0):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(30, 220, (h, w, 3)).astype(np.uint8)
    disc = fov_disc(h, w, w / 2 - 0.5, h / 2 - 0.5, radius)
    rgb[~disc] = rng.integers(0, 5, ((~disc).sum(), 3))  # near-black with a little noise
    rgb[h // 2 - 8:h // 2 + 8, w // 2 - 8:w // 2 + 8] = 0  # a dark lumen in the middle
    return rgb, disc


def test_detect_fov_mask_finds_the_black_surround_and_keeps_a_dark_lumen():
    rgb, disc = _masked_frame()
    m = detect_fov_mask(rgb)
    assert m is not None and m.shape == disc.shape
    assert not (m & ~disc).any()  # nothing outside the disc counts as inside
    assert (~m & disc).mean() < 0.02  # only the edge ring (the margin) of the disc is lost
    assert m[60, 80]  # the dark lumen, not connected to the border, stays inside
    # a frame without a black surround has no mask
    assert detect_fov_mask(np.random.default_rng(1).integers(30, 220, (50, 60, 3)).astype(np.uint8)) is None
    assert resize_mask(disc, (12, 16)).shape == (12, 16)


def test_the_score_and_the_refiner_ignore_pixels_outside_the_mask(small_case, renderer, camera):
    verifier = Verifier(Refiner(renderer, small_case.sdf).scene)
    T_gt = centerline_poses(small_case, n=1, seed=44)[0]
    d = true_depth(renderer, T_gt, camera)
    h, w = d.shape
    disc = fov_disc(h, w, camera.cx, camera.cy, 0.42 * min(h, w))
    junk = d.copy()
    junk[~disc] = np.random.default_rng(2).uniform(0.1, 100.0, (~disc).sum())  # a meaningless estimate there
    poses = np.stack([T_gt, _far(T_gt, 1.0, 0.05, seed=4)])
    clean = verifier.score(poses, Evidence(d, T_gt, mask=disc), camera)
    masked = verifier.score(poses, Evidence(junk, T_gt, mask=disc), camera)
    unmasked = verifier.score(poses, Evidence(junk, T_gt), camera)
    np.testing.assert_allclose(masked, clean, rtol=1e-6)  # what lies outside changes nothing
    assert clean[0] < 1e-3 and unmasked[0] > 10 * max(clean[0], 1e-4)  # unmasked, the junk counts
    assert target_level(d, camera, 24, disc).mask.shape == (1, 24, 24)
    # the refiner with the mask converges through the junk
    ref = Refiner(renderer, small_case.sdf, RefinerConfig.search())
    T0 = _far(T_gt, 1.5, 0.1, seed=5)
    res = ref.refine(T0, junk, camera, mask=disc)
    assert np.linalg.norm(res.pose[:3, 3] - T_gt[:3, 3]) < 0.3


def test_the_evidence_takes_the_frames_mask_or_detects_one_when_asked(small_case, renderer):
    rgb, disc = _masked_frame()
    frame = Frame(case="c", frame_id=0, rgb=rgb)
    depth = np.ones(disc.shape, dtype=np.float32)
    scene = Refiner(renderer, small_case.sdf).scene
    off, detect = Verifier(scene), Verifier(scene, config=VerifierConfig(fov="detect"))
    assert off.config.fov == "off" and off.evidence(depth, np.eye(4), frame).mask is None
    np.testing.assert_array_equal(detect.evidence(depth, np.eye(4), frame).mask, detect_fov_mask(rgb))
    given = Frame(case="c", frame_id=0, rgb=rgb, fov_mask=disc)  # a calibrated mask is always used
    np.testing.assert_array_equal(off.evidence(depth, np.eye(4), given).mask, disc)


def test_an_unknown_fov_setting_is_refused():
    from bronchopt.config import ConfigError

    with pytest.raises(ConfigError, match="VerifierConfig.fov"):
        VerifierConfig(fov="auto")
