"""The full BronchOpt pipeline (paper Fig. 1, DESIGN §5): the pose network and the DiffRend refiner in
a closed loop, and the ablations of the paper's Table 3.

    F_I = E(frame)                                   once per frame
    d_e = depth estimate of the frame                once per frame (for the refiner)
    T = T_init
    for k in range(outer):                           paper k = 3
        d_k = render(T);  F_d = E(d_k)               re-rendered at the refined pose every round
        T = PoseOpt(F_I, F_d, d_k, T)  (i steps)     paper i = 3 (the MLP head: 1, single shot)
        T = DiffRend(T, d_e)           (j steps)     paper j = 3; skipped without the refiner
    every intermediate pose goes into the trajectory

Ablations (Table 3: encoder E fine-tuned or not, pose head PoseOpt or MLP, refiner D on or off):

    method                       E            head      D
    bronchopt                    fine-tuned   PoseOpt   yes    (full)
    bronchopt-no-diffrend        fine-tuned   PoseOpt   no
    bronchopt-mlp-diffrend       fine-tuned   MLP       yes    (paper "w/o PoseOpt.")
    bronchopt-mlp                fine-tuned   MLP       no
    bronchopt-untuned            untuned      PoseOpt   yes
    bronchopt-untuned-no-diffrend untuned     PoseOpt   no
    bronchopt-untuned-mlp-diffrend untuned    MLP       yes
    bronchopt-untuned-mlp        untuned      MLP       no

The paper's "not fine-tuned" encoder is DINOv3 as released; no DINOv3 weights ship here (nothing is
downloaded), so the shipped "untuned" encoder is the same architecture at its seeded random
initialisation, frozen, with pose heads trained on it — a weaker stand-in, named for what it is. With
an official checkpoint on disk, load it (`models.encoder.load_dinov3`), save it as an encoder file
(`save_encoder`) and train a head on it with `bronchopt train pose --encoder FILE` for the paper's row.

Each pose head is trained for its own encoder; the shipped weights are in `bronchopt/weights/`
(`bronchopt train all`). Defaults, chosen on held-out procedural phantoms (`benchmarks/bench_pipeline.py`
(c2)): one outer round (k = 1) and the `diffrend-best` refiner. With the shipped CPU-trained heads,
more rounds made the translation worse (k = 1, 2, 3 with a 3-step refiner: 2.28, 4.36, 6.47 mm on
60 phantom pairs): re-rendered at an already refined pose, the head keeps stepping instead of
standing still. The paper's loop (k = i = j = 3) is `PipelineConfig.paper()`.

`RegistrationResult.timings` (seconds): `setup_s` (per-case state, first frame of a case),
`encode_frame_s`, `depth_s` (the estimate), `render_s` (depth at each round's pose), `encode_depth_s`,
`pose_s` (the head's steps and warps), `refine_s` (the refiner in all rounds).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import nn

from bronchopt.case import Case
from bronchopt.geometry.camera import Camera
from bronchopt.models.checkpoint import WEIGHTS_DIR
from bronchopt.images import rgb_to_tensor
from bronchopt.images import resize_rgb
from bronchopt.images import depth_to_input, rgb_to_input
from bronchopt.models.encoder import BronchoEncoder
from bronchopt.register.base import Frame, RegistrationResult
from bronchopt.register.diffrend import DepthEstimator, DiffRendMethod
from bronchopt.register.refiner import RefinerConfig

__all__ = ["PipelineConfig", "BronchOptPipeline", "shipped_pipeline"]


@dataclass(frozen=True)
class PipelineConfig:
    """The nested loop's settings.

    Attributes:
        outer: rounds k of (pose network -> refiner); paper 3, default 1 (see the module docstring).
        pose_steps: steps i of the pose head per round (None: the head's own `config.steps`).
        refine: run the refiner after the pose head each round (the "D" of Table 3).
        refiner: the refiner's settings (j = its steps).
        depth: what the refiner aligns to: the `estimate` from the frame, or the `oracle` true depth.
    """

    outer: int = 1
    pose_steps: int | None = None
    refine: bool = True
    refiner: RefinerConfig = field(default_factory=RefinerConfig)
    depth: Literal["estimate", "oracle"] = "estimate"

    def __post_init__(self) -> None:
        if self.outer < 1 or (self.pose_steps is not None and self.pose_steps < 0):
            raise ValueError("outer must be >= 1 and pose_steps >= 0")

    @classmethod
    def paper(cls, **overrides) -> "PipelineConfig":
        """The paper's loop: k = i = 3, the paper's refiner (Adam on 1 - MS-SSIM) for j = 3 steps."""
        base = dict(outer=3, pose_steps=3, refine=True, refiner=RefinerConfig.paper(outer=1))
        return cls(**{**base, **overrides})

    def with_(self, **changes) -> "PipelineConfig":
        return replace(self, **changes)


class BronchOptPipeline:
    """Registration by the nested loop (see the module docstring).

    Args:
        encoder: the Broncho Encoder (frozen, eval mode).
        head: the pose head (`PoseNet` or `PoseMLP`) trained on that encoder's features.
        size: side of the square frames the head was trained at (the frame is resized to it).
        config: the loop's settings.
        estimator: the depth estimator for the refiner; None loads the shipped one on first use.
    """

    def __init__(self, encoder: BronchoEncoder, head: nn.Module, size: int, config: PipelineConfig = PipelineConfig(),
                 estimator: DepthEstimator | None = None) -> None:
        if size % encoder.config.patch_size:
            raise ValueError(f"size {size} is not a multiple of the encoder's patch size {encoder.config.patch_size}")
        self.encoder = encoder.eval()
        self.head = head.eval()
        self.size = size
        self.config = config
        self.needs_true_depth = config.refine and config.depth == "oracle"
        self._diffrend = DiffRendMethod(config.refiner, depth=config.depth, estimator=estimator)

    @torch.no_grad()
    def register(self, frame: Frame, case: Case, T_init: np.ndarray, camera: Camera) -> RegistrationResult:
        cfg = self.config
        timings = dict.fromkeys(("setup_s", "encode_frame_s", "depth_s", "render_s", "encode_depth_s", "pose_s",
                                 "refine_s"), 0.0)
        refiner, timings["setup_s"] = self._diffrend.refiner_for(case)
        raycaster = refiner.renderer.raycaster
        cam = camera.resized(self.size, self.size)
        t0 = time.perf_counter()
        rgb = rgb_to_tensor(frame.rgb)[None]
        F_I = self.encoder(rgb_to_input(resize_rgb(rgb, self.size))).features
        t1 = time.perf_counter()
        timings["encode_frame_s"] = t1 - t0
        target = None
        if cfg.refine:
            target = self._diffrend.target_depth(frame, camera)
            timings["depth_s"] = time.perf_counter() - t1

        T = torch.tensor(np.array(T_init, dtype=np.float64))[None]
        trajectory = [T[0].numpy().copy()]
        for _ in range(cfg.outer):
            t = time.perf_counter()
            depth = raycaster.cast(T, cam).depth.to(torch.float64)  # (1, S, S) mm, 0 = no surface
            timings["render_s"] += time.perf_counter() - t
            t = time.perf_counter()
            F_d = self.encoder(depth_to_input(depth)).features
            timings["encode_depth_s"] += time.perf_counter() - t
            t = time.perf_counter()
            it = self.head.iterate_features(F_I, F_d, depth, T, cam, steps=cfg.pose_steps)
            T = it.pose
            trajectory += [p[0].numpy().copy() for p in it.poses]
            timings["pose_s"] += time.perf_counter() - t
            if cfg.refine:
                t = time.perf_counter()
                res = refiner.refine(T[0], target, camera)
                T = torch.from_numpy(res.pose)[None]
                trajectory.extend(res.trajectory[1:])
                timings["refine_s"] += time.perf_counter() - t
        pose = T[0].numpy().copy()
        if not np.array_equal(trajectory[-1], pose):
            trajectory.append(pose)
        return RegistrationResult(pose=pose, trajectory=np.stack(trajectory), timings=timings)


# --- the shipped methods --------------------------------------------------------------------------

_ENCODERS = {"tuned": "encoder.pt", "untuned": "encoder_untuned.pt"}
_HEADS = {("tuned", "poseopt"): "pose_net.pt", ("tuned", "mlp"): "pose_mlp.pt",
          ("untuned", "poseopt"): "pose_net_untuned.pt", ("untuned", "mlp"): "pose_mlp_untuned.pt"}


def shipped_pipeline(encoder: Literal["tuned", "untuned"] = "tuned", head: Literal["poseopt", "mlp"] = "poseopt",
                     refine: bool = True, weights: str | Path = WEIGHTS_DIR, **config) -> BronchOptPipeline:
    """A pipeline from the weights in `weights` (default: the package's): the encoder `encoder.pt`
    (fine-tuned) or `encoder_untuned.pt`, and the pose head trained on it."""
    from bronchopt.models.encoder import load_encoder
    from bronchopt.models.pose_head import load_pose_head

    weights = Path(weights)
    enc = load_encoder(weights / _ENCODERS[encoder])
    net, size = load_pose_head(weights / _HEADS[(encoder, head)])
    return BronchOptPipeline(enc, net, size, PipelineConfig(refine=refine, **config))


def bronchopt() -> BronchOptPipeline:
    """`bronchopt`: the full pipeline (fine-tuned encoder, PoseOpt, refiner)."""
    return shipped_pipeline("tuned", "poseopt", True)


def bronchopt_no_diffrend() -> BronchOptPipeline:
    return shipped_pipeline("tuned", "poseopt", False)


def bronchopt_mlp_diffrend() -> BronchOptPipeline:
    return shipped_pipeline("tuned", "mlp", True)


def bronchopt_mlp() -> BronchOptPipeline:
    return shipped_pipeline("tuned", "mlp", False)


def bronchopt_untuned() -> BronchOptPipeline:
    return shipped_pipeline("untuned", "poseopt", True)


def bronchopt_untuned_no_diffrend() -> BronchOptPipeline:
    return shipped_pipeline("untuned", "poseopt", False)


def bronchopt_untuned_mlp_diffrend() -> BronchOptPipeline:
    return shipped_pipeline("untuned", "mlp", True)


def bronchopt_untuned_mlp() -> BronchOptPipeline:
    return shipped_pipeline("untuned", "mlp", False)


def bronchopt_oracle() -> BronchOptPipeline:
    """`bronchopt-oracle`: the full pipeline with the refiner on the true depth (an upper bound)."""
    return shipped_pipeline("tuned", "poseopt", True, depth="oracle")
