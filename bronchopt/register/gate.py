"""The evidence gate scaled to the case's own anatomy (issue 9, session 15).

The verifier keeps `T_init` when the best candidate scores above its gate (`VerifierConfig.max_score`):
a frame whose depth fits no pose well carries no evidence. But the score of even the *true* pose
depends on the anatomy: a real segmentation's rougher mesh and open branch ends raise the loss of
every pose. A threshold set on phantoms then refuses far more frames of a real case (ATM_001: 17 %
against 5 % of phantom pairs).

So the gate can be calibrated per case from what a user has, the case's mesh and centerline:

    views  = calibration_views(case, camera, n, seed)         n poses on the centerline, rendered
                                                              under the training look (`Shader`)
    s_k    = verifier.score(T_k, evidence(depth(view_k)))     the true pose's score, estimated depth
    gate   = max(max_score, factor * quantile(s, q))          `case_threshold`

No ground truth of the user's frames is used. Under a look the depth network was not trained on, the
estimate is poorer, the frames' scores are higher, and the gate still refuses them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from bronchopt.case import Case
from bronchopt.dataset.sampling import SamplingConfig, centerline_poses
from bronchopt.geometry.camera import Camera
from bronchopt.images import rgb_to_uint8
from bronchopt.register.base import Frame
from bronchopt.register.verify import Verifier
from bronchopt.render.appearance import Shader
from bronchopt.render.raycast import Raycaster

__all__ = ["CalibrationViews", "calibration_views", "true_pose_scores", "case_threshold"]


@dataclass(frozen=True)
class CalibrationViews:
    """Views of a case at known poses, rendered under the training look.

    Attributes:
        poses: (N, 4, 4) float64 T_world_cam (mm), on the centerline, looking distally.
        rgb: (N, H, W, 3) uint8 the frames, for the camera they were rendered for.
    """

    poses: np.ndarray
    rgb: np.ndarray


def calibration_views(case: Case, raycaster: Raycaster, camera: Camera, n: int = 32, seed: int = 0) -> CalibrationViews:
    """`n` views of `case` for `camera`: poses drawn uniformly along its centerline (`SamplingConfig`
    train mode, a camera centre at least the lumen clearance from the wall), rendered with the default
    look (`render.appearance.Shader`), sensor noise included. Deterministic for a seed."""
    if n < 1:
        raise ValueError("n must be >= 1")
    rng = np.random.default_rng(seed)
    samples = centerline_poses(case.tree, SamplingConfig(mode="train"), rng, n_train=n, sdf=case.sdf)
    if not samples:
        return CalibrationViews(np.zeros((0, 4, 4)), np.zeros((0, camera.height, camera.width, 3), np.uint8))
    poses = np.stack([s.T_world_cam for s in samples])
    shader = Shader(raycaster)
    rgb = []
    for k, T in enumerate(poses):
        T_t = torch.from_numpy(T)
        rgb.append(rgb_to_uint8(shader(raycaster.cast(T_t, camera), T_t, camera, seed=seed * 100_003 + k)[0]))
    return CalibrationViews(poses, np.stack(rgb))


def true_pose_scores(views: CalibrationViews, verifier: Verifier, depth: Callable[[Frame, Camera], object],
                     camera: Camera, case_name: str = "") -> np.ndarray:
    """(N,) the verifier's score of each view's true pose, against `depth(frame, camera)` (the
    method's own depth source); NaN where the view carries no evidence (e.g. it sees no wall)."""
    out = np.full(len(views.poses), np.nan)
    for k, (T, rgb) in enumerate(zip(views.poses, views.rgb)):
        frame = Frame(case=case_name, frame_id=k, rgb=rgb)
        evidence = verifier.evidence(depth(frame, camera), T, frame)
        if verifier.has_evidence(evidence):
            out[k] = verifier.score(T[None], evidence, camera)[0]
    return out


def case_threshold(scores: np.ndarray, base: float, factor: float, quantile: float = 0.9) -> float:
    """The case's gate: `max(base, factor * quantile(finite scores))`; `base` when none is finite."""
    s = np.asarray(scores, dtype=np.float64)
    s = s[np.isfinite(s)]
    if len(s) == 0:
        return float(base)
    return float(max(base, factor * np.quantile(s, quantile)))
