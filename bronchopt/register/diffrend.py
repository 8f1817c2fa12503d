"""The DiffRend refiner as registration methods for `bronchopt evaluate` (paper Table 3's "D" alone).

    diffrend         depth estimated from the RGB frame, the paper's refiner (Adam on 1 - MS-SSIM,
                     3 outer rounds x 3 steps; `RefinerConfig.paper()`)
    diffrend-best    depth estimated from the RGB frame, the default (benchmark-chosen) refiner:
                     multi-start coarse-to-fine Levenberg-Marquardt (`RefinerConfig()`)
    diffrend-oracle  the true depth at the true pose instead of the estimate, with the settings of
                     diffrend-best: the upper bound that separates the refiner's own error from the
                     depth estimator's (an oracle: `needs_true_depth = True`)

Each instance keeps per-case state (the Embree scene with its `DepthRenderer`, the SDF tensors) keyed
by the case folder, and loads the depth estimator (`bronchopt.models.depth_net.load_depth_estimator`)
on its first frame. `RegistrationResult.timings` holds seconds per stage: `setup_s` (building the
case's state, first frame of a case only), `depth_s` (estimating the depth), `cast_s`, `optimise_s`,
`select_s` (the refiner's, see `RefineResult`) and `refine_s` (the refiner in total).
"""

from __future__ import annotations

import time
from typing import Callable, Literal

import numpy as np
import torch

from bronchopt.case import Case
from bronchopt.geometry.camera import Camera
from bronchopt.images import resize_map, rgb_to_tensor
from bronchopt.register.base import Frame, RegistrationResult
from bronchopt.register.refiner import Refiner, RefinerConfig
from bronchopt.render.diff import DepthRenderer
from bronchopt.render.raycast import Raycaster

DepthEstimator = Callable[[torch.Tensor], torch.Tensor]
"""`(B, 3, H, W) float [0, 1] -> (B, H', W')` positive relative depth (the depth network's interface)."""


class DiffRendMethod:
    """Registration by the DiffRend refiner alone, from the initial pose.

    Args:
        config: the refiner's settings.
        depth: `estimate` (a monocular estimate from the frame's RGB) or `oracle` (the frame's true depth).
        estimator: the depth estimator to use; None loads the packaged one on first use.
    """

    def __init__(self, config: RefinerConfig, depth: Literal["estimate", "oracle"] = "estimate",
                 estimator: DepthEstimator | None = None) -> None:
        if depth not in ("estimate", "oracle"):
            raise ValueError(f"depth must be 'estimate' or 'oracle', got {depth!r}")
        self.config = config
        self.depth = depth
        self.needs_true_depth = depth == "oracle"
        self._estimator = estimator
        self._refiners: dict[str, Refiner] = {}

    def refiner_for(self, case: Case) -> tuple[Refiner, float]:
        """The case's refiner (built on first use) and the seconds spent building it now."""
        key = str(case.root)
        if key in self._refiners:
            return self._refiners[key], 0.0
        t0 = time.perf_counter()
        # Embree's non-robust traversal casts ~25 % faster; the few rays it lets slip through a shared
        # edge (4 in 18.6 M on ATM_001, `benchmarks/bench_render.py`) do not move an optimiser.
        refiner = Refiner(DepthRenderer(Raycaster.from_mesh(case.mesh, robust=False)), case.sdf, self.config)
        self._refiners[key] = refiner
        return refiner, time.perf_counter() - t0

    def target_depth(self, frame: Frame, camera: Camera) -> np.ndarray | torch.Tensor:
        """The depth the refiner aligns to: the estimate from the frame's RGB (or the true depth)."""
        if self.depth == "oracle":
            if frame.true_depth is None:
                raise ValueError("diffrend-oracle needs the frame's true depth (frame.true_depth is None)")
            return frame.true_depth
        if self._estimator is None:
            from bronchopt.models.depth_net import load_depth_estimator

            self._estimator = load_depth_estimator()
        rgb = rgb_to_tensor(frame.rgb)[None]
        with torch.no_grad():
            d = self._estimator(rgb)[0].to(torch.float32)
        d = resize_map(d[None], (camera.height, camera.width))[0]
        return d

    def register(self, frame: Frame, case: Case, T_init: np.ndarray, camera: Camera) -> RegistrationResult:
        refiner, setup_s = self.refiner_for(case)
        t0 = time.perf_counter()
        target = self.target_depth(frame, camera)
        t1 = time.perf_counter()
        result = refiner.refine(T_init, target, camera)
        t2 = time.perf_counter()
        timings = {"setup_s": setup_s, "depth_s": t1 - t0, **result.timings, "refine_s": t2 - t1}
        return RegistrationResult(pose=result.pose, trajectory=result.trajectory, timings=timings)


def diffrend() -> DiffRendMethod:
    """`diffrend`: estimated depth, the paper's refiner settings."""
    return DiffRendMethod(RefinerConfig.paper(), depth="estimate")


def diffrend_best() -> DiffRendMethod:
    """`diffrend-best`: estimated depth, the benchmark-chosen refiner settings."""
    return DiffRendMethod(RefinerConfig(), depth="estimate")


def diffrend_oracle() -> DiffRendMethod:
    """`diffrend-oracle`: the true depth, the settings of diffrend-best."""
    return DiffRendMethod(RefinerConfig(), depth="oracle")
