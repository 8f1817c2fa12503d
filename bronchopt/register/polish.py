"""A last local search on the verifier's own score (issue 9, sessions 18 and 19).

The refiner's Levenberg-Marquardt follows the depth fit alone; the verifier then picks among the
poses it visited by the full score (depth fit + SDF + tracker prior + the shading term). So the
winner lies on the depth fit's path, not at the full score's minimum. The polish walks from the
winner to a nearby minimum of the verifier's score by a pattern search in the camera frame:

    pose, score = polish(verifier, T_world_cam, score, evidence, camera, PolishConfig())

Each step scores the 12 poses `T exp(±delta e_i)` (a shift of `trans_mm` along each camera axis and a
turn of `rot_rad` about it) in one batched render, moves to the best if it scores lower, and halves
both steps where none does. Each step also scores 4 turns per pivot of `pivots_mm` (4 and 12 mm by
default): ±`rot_rad` about the camera's x and y axes through a point that far ahead on the optical axis.
Such a turn moves the camera sideways while the point ahead stays on the same pixel: the valley of a
tube's depth map, along which a sideways shift and a tilt of the optical axis trade, and where
single-axis moves stall. By default a step scores 20 poses, 12 times.

The verifier is the only judge, and the evidence gates still judge the polished pose in the final
decision, so a frame without evidence is never moved by it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bronchopt.geometry.camera import Camera
from bronchopt.geometry.se3 import se3_exp
from bronchopt.register.verify import Evidence, Verifier

__all__ = ["PolishConfig", "moves", "polish"]


@dataclass(frozen=True)
class PolishConfig:
    """Settings of the polish; chosen on procedural phantoms (BENCHMARKS.md "Session 18"; the pivots and
    12 steps, "Session 19").

    Attributes:
        steps: pattern-search steps (each one batched render of 12 + 4 x len(pivots_mm) poses); 0: off.
        rot_rad: the first turn (rad) about each camera axis.
        trans_mm: the first shift (mm) along each camera axis.
        pivots_mm: distances (mm, > 0) ahead of the camera on its optical axis about which each step
            also turns the camera (about its x and y axes); (): the 12 single-axis moves alone.
    """

    steps: int = 12
    rot_rad: float = 0.04
    trans_mm: float = 0.3
    pivots_mm: tuple[float, ...] = (4.0, 12.0)

    def __post_init__(self) -> None:
        if self.steps < 0 or not (self.rot_rad > 0 and self.trans_mm > 0):
            raise ValueError("steps must be >= 0, rot_rad > 0 (rad) and trans_mm > 0 (mm)")
        object.__setattr__(self, "pivots_mm", tuple(float(d) for d in self.pivots_mm))
        if not all(np.isfinite(d) and d > 0 for d in self.pivots_mm):
            raise ValueError("pivots_mm must be distances > 0 (mm) ahead of the camera")


def moves(rot_rad: float, trans_mm: float, pivots_mm: tuple[float, ...] = ()) -> np.ndarray:
    """`(12 + 4 len(pivots_mm), 4, 4)` float64 camera-frame moves `M` (a pose becomes `T @ M`): the shifts
    of ±`trans_mm` along and turns of ±`rot_rad` about each camera axis, then per pivot the turns of
    ±`rot_rad` about the camera's x and y axes through the point (0, 0, pivot) mm, which each keep."""
    xi = np.concatenate([np.eye(6), -np.eye(6)]) * np.array([trans_mm] * 3 + [rot_rad] * 3)
    turns = np.concatenate([np.eye(6)[3:5], -np.eye(6)[3:5]]) * rot_rad  # (4, 6): +x, +y, -x, -y
    M = [se3_exp(torch.from_numpy(xi)).numpy()]
    R = se3_exp(torch.from_numpy(turns)).numpy()[:, :3, :3]
    for d in pivots_mm:
        p = np.array([0.0, 0.0, d])
        m = np.tile(np.eye(4), (len(R), 1, 1))
        m[:, :3, :3], m[:, :3, 3] = R, p - R @ p
        M.append(m)
    return np.concatenate(M)


def polish(verifier: Verifier, pose: np.ndarray, score: float, evidence: Evidence, camera: Camera,
           config: PolishConfig = PolishConfig()) -> tuple[np.ndarray, float]:
    """`(pose (4, 4) float64, its score)`: `pose` T_world_cam (mm), whose verifier score is `score`
    (NaN: scored here), moved downhill on `verifier.score` by `config.steps` pattern-search steps. The
    result never scores higher than `pose`; it is `pose` itself where no neighbour scores lower."""
    T = np.array(pose, dtype=np.float64).reshape(4, 4)
    s = float(score) if np.isfinite(score) else float(verifier.score(T, evidence, camera)[0])
    rot, trans = config.rot_rad, config.trans_mm
    for _ in range(config.steps):
        C = (torch.from_numpy(T)[None] @ torch.from_numpy(moves(rot, trans, config.pivots_mm))).numpy()
        scores = verifier.score(C, evidence, camera)
        j = int(np.argmin(scores))
        if scores[j] < s:
            T, s = C[j].copy(), float(scores[j])
        else:
            rot, trans = rot / 2, trans / 2
    return T, s
