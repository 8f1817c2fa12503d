"""A last local search on the verifier's own score (issue 9, session 18).

The refiner's Levenberg-Marquardt follows the depth fit alone; the verifier then picks among the
poses it visited by the full score (depth fit + SDF + tracker prior + the shading term). So the
winner lies on the depth fit's path, not at the full score's minimum. The polish walks from the
winner to a nearby minimum of the verifier's score by a pattern search in the camera frame:

    pose, score = polish(verifier, T_world_cam, score, evidence, camera, PolishConfig())

Each step scores the 12 poses `T exp(±delta e_i)` (a shift of `trans_mm` along each camera axis and a
turn of `rot_rad` about it) in one batched render, moves to the best if it scores lower, and halves
both steps where none does. The verifier is the only judge, and the evidence gates still judge the
polished pose in the final decision, so a frame without evidence is never moved by it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bronchopt.geometry.camera import Camera
from bronchopt.geometry.se3 import right_perturb
from bronchopt.register.verify import Evidence, Verifier

__all__ = ["PolishConfig", "polish"]


@dataclass(frozen=True)
class PolishConfig:
    """Settings of the polish; chosen on procedural phantoms (BENCHMARKS.md "Session 18").

    Attributes:
        steps: pattern-search steps (each one batched render of 12 poses); 0: off.
        rot_rad: the first turn (rad) about each camera axis.
        trans_mm: the first shift (mm) along each camera axis.
    """

    steps: int = 6
    rot_rad: float = 0.04
    trans_mm: float = 0.3

    def __post_init__(self) -> None:
        if self.steps < 0 or not (self.rot_rad > 0 and self.trans_mm > 0):
            raise ValueError("steps must be >= 0, rot_rad > 0 (rad) and trans_mm > 0 (mm)")


def polish(verifier: Verifier, pose: np.ndarray, score: float, evidence: Evidence, camera: Camera,
           config: PolishConfig = PolishConfig()) -> tuple[np.ndarray, float]:
    """`(pose (4, 4) float64, its score)`: `pose` T_world_cam (mm), whose verifier score is `score`
    (NaN: scored here), moved downhill on `verifier.score` by `config.steps` pattern-search steps. The
    result never scores higher than `pose`; it is `pose` itself where no neighbour scores lower."""
    T = np.array(pose, dtype=np.float64).reshape(4, 4)
    s = float(score) if np.isfinite(score) else float(verifier.score(T, evidence, camera)[0])
    rot, trans = config.rot_rad, config.trans_mm
    basis = np.concatenate([np.eye(6), -np.eye(6)])  # (12, 6) tangents [v, omega]
    for _ in range(config.steps):
        xi = torch.from_numpy(basis * np.array([trans] * 3 + [rot] * 3))
        C = right_perturb(torch.from_numpy(T)[None].expand(len(xi), 4, 4), xi).numpy()
        scores = verifier.score(C, evidence, camera)
        j = int(np.argmin(scores))
        if scores[j] < s:
            T, s = C[j].copy(), float(scores[j])
        else:
            rot, trans = rot / 2, trans / 2
    return T, s
