"""The DiffRend refiner as registration methods for `bronchopt evaluate` (paper Table 3's "D" alone).

    diffrend         depth estimated from the RGB frame, the paper's refiner (Adam on 1 - MS-SSIM,
                     3 repeats x 3 steps; `RefinerConfig.paper()`)
    diffrend-best    depth estimated from the RGB frame, the default (benchmark-chosen) refiner:
                     multi-start coarse-to-fine Levenberg-Marquardt (`RefinerConfig.search()`: the
                     default with a weaker rotation prior), with the anatomy-aware hypotheses near
                     T_init among its starts (`HypothesisConfig()`)
    diffrend-oracle  the true depth at the true pose instead of the estimate, with the settings of
                     diffrend-best: the upper bound that separates the refiner's own error from the
                     depth estimator's (an oracle: `needs_true_depth = True`)

Every result is chosen by the verifier (`register/verify.py`) between `T_init` and the refiner's
result, so it never scores worse than `T_init`; a frame with no evidence (blank, black, saturated)
returns `T_init` with confidence 0.

Each instance keeps per-case state (`CaseParts`: the Embree scene, the refiner, the verifier, the
hypotheses) keyed by the case folder, and loads the depth estimator (`DepthSource`) on its first
frame. `RegistrationResult.timings` holds seconds per stage: `setup_s` (building the case's state,
first frame of a case only), `depth_s` (estimating the depth), `hypotheses_s`, `cast_s`,
`optimise_s`, `select_s` (the refiner's, see `RefineResult`), `refine_s` (hypotheses and refiner in
total) and `verify_s` (the verifier's decision).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from typing import Callable, Literal

import numpy as np
import torch

from bronchopt.case import Case
from bronchopt.geometry.camera import Camera
from bronchopt.images import resize_map, rgb_to_tensor
from bronchopt.register.base import Frame, RegistrationResult, Timer
from bronchopt.register.gate import calibration_views, case_threshold, true_pose_scores
from bronchopt.register.hypotheses import HypothesisConfig, Hypotheses
from bronchopt.register.refiner import RefineResult, Refiner, RefinerConfig
from bronchopt.register.verify import Evidence, Verifier, VerifierConfig, registration_verifier
from bronchopt.render.diff import DepthRenderer
from bronchopt.render.raycast import Raycaster

DepthEstimator = Callable[[torch.Tensor], torch.Tensor]
"""`(B, 3, H, W) float [0, 1] -> (B, H', W')` positive relative depth (the depth network's interface)."""


class DepthSource:
    """The depth a frame offers the refiner and the verifier: the monocular `estimate` from its RGB
    (the packaged depth estimator unless given an estimator, loaded on first use) or, for an oracle,
    its `oracle` true depth.

    Args:
        kind: `estimate` or `oracle`.
        estimator: the depth estimator to use; None loads the packaged one on first use.
        packaged: which packaged estimator that is: `shading`, the shipped network
            (`load_depth_estimator()`); `looks`, the router to the many-looks network
            (`load_looks_router()`, `bronchopt`'s since session 21).
    """

    def __init__(self, kind: Literal["estimate", "oracle"] = "estimate", estimator: DepthEstimator | None = None,
                 packaged: Literal["shading", "looks"] = "shading") -> None:
        if kind not in ("estimate", "oracle"):
            raise ValueError(f"depth must be 'estimate' or 'oracle', got {kind!r}")
        if packaged not in ("shading", "looks"):
            raise ValueError(f"packaged must be 'shading' or 'looks', got {packaged!r}")
        self.kind = kind
        self.packaged = packaged
        self._estimator = estimator
        self._loaded_shipped = False

    def weights(self) -> list[str]:
        """The weight files this source loads (the packaged estimator's, unless given an estimator)."""
        from bronchopt.models.depth_net import LOOKS_CHECKPOINT, SHIPPED_CHECKPOINT

        shipped = self.kind == "estimate" and (self._estimator is None or self._loaded_shipped)
        files = [SHIPPED_CHECKPOINT] + ([LOOKS_CHECKPOINT] if self.packaged == "looks" else [])
        return [str(f) for f in files] if shipped else []

    def tta(self) -> int | None:
        """The estimator's test-time augmentation (`models.depth_net.TTA_ELEMENTS`), for provenance:
        the packaged default when the packaged estimator is (to be) loaded; None for the oracle or an
        estimator that does not say."""
        if self.kind != "estimate":
            return None
        if self._estimator is None:
            from bronchopt.models.depth_net import DEFAULT_TTA

            return DEFAULT_TTA
        return getattr(self._estimator, "tta", None)

    def estimator(self) -> DepthEstimator:
        """The estimate's estimator: the one given, else the packaged one (loaded now, once)."""
        if self._estimator is None:
            from bronchopt.models.depth_net import load_depth_estimator, load_looks_router

            self._estimator = load_looks_router() if self.packaged == "looks" else load_depth_estimator()
            self._loaded_shipped = True
        return self._estimator

    def __call__(self, frame: Frame, camera: Camera) -> np.ndarray | torch.Tensor:
        """`(H, W)` depth of `frame` for `camera` (relative for an estimate, mm for the oracle)."""
        if self.kind == "oracle":
            if frame.true_depth is None:
                raise ValueError("an oracle method needs the frame's true depth (frame.true_depth is None)")
            return frame.true_depth
        rgb = rgb_to_tensor(frame.rgb)[None]
        with torch.inference_mode():  # a few per cent faster than no_grad alone
            d = self.estimator()(rgb)[0].to(torch.float32)
            d = resize_map(d[None], (camera.height, camera.width))[0]
        return d.clone()  # a normal tensor again: a refiner with autograd steps (Adam) may use it


@dataclass
class CaseParts:
    """What registration needs of one case: the Embree scene, the refiner on it, the verifier on the
    same scene and the hypothesis generator (None when off). Build with `CaseParts.build`."""

    raycaster: Raycaster
    refiner: Refiner
    verifier: Verifier
    hypotheses: Hypotheses | None
    gate_camera: Camera | None = None
    """the camera the verifier's gate was calibrated for (`calibrate_gate`), None: not calibrated"""
    gate_scores: np.ndarray | None = None
    """(N,) the true-pose scores of the calibration views (NaN: no evidence), once calibrated"""

    @classmethod
    def build(cls, case: Case, refiner: RefinerConfig, verifier: VerifierConfig,
              hypotheses: HypothesisConfig | None) -> "CaseParts":
        # Embree's non-robust traversal casts ~25 % faster; the few rays it lets slip through a shared
        # edge (4 in 18.6 M on ATM_001, `benchmarks/bench_render.py`) do not move an optimiser.
        raycaster = Raycaster.from_mesh(case.mesh, robust=False)
        ref = Refiner(DepthRenderer(raycaster), case.sdf, refiner)
        return cls(raycaster, ref, Verifier(ref.scene, refiner, verifier),
                   None if hypotheses is None else Hypotheses(case.tree, hypotheses))

    def calibrate_gate(self, case: Case, depth: "DepthSource", camera: Camera) -> float:
        """Set the verifier's gate to the case's own (`VerifierConfig.case_gate`, `register/gate.py`)
        for `camera`, once (a later call with the same camera does nothing); seconds spent. Off with
        `case_gate` None or the true depth (an oracle's truth scores are noise-free)."""
        cfg = self.verifier.config
        if cfg.case_gate is None or depth.kind != "estimate" or self.gate_camera == camera:
            return 0.0
        t0 = time.perf_counter()
        views = calibration_views(case, self.raycaster, camera, cfg.case_gate_views)
        with torch.no_grad():
            scores = true_pose_scores(views, self.verifier, depth, camera, case.name)
        self.verifier.max_score = case_threshold(scores, cfg.max_score, cfg.case_gate, cfg.case_gate_quantile)
        self.gate_camera, self.gate_scores = camera, scores
        return time.perf_counter() - t0

    def starts(self, evidence: Evidence, camera: Camera) -> tuple[np.ndarray | None, float]:
        """The hypotheses near `evidence.T_init` that join the refiner's starts (`(K, 4, 4)`, None
        when off or none near): all scored at the coarse size in one batch, the best that differ kept;
        and the median of their finite depth fits, the frame's own scale for the relative gate (NaN
        when none)."""
        if self.hypotheses is None:
            return None, float("nan")
        C = self.hypotheses.candidates(evidence.T_init)
        if len(C) == 0:
            return None, float("nan")
        scores, fits = self.verifier.score_and_fit(C, evidence, camera, size=self.hypotheses.config.coarse_size)
        finite = fits[np.isfinite(fits)]
        scale = float(np.median(finite)) if len(finite) else float("nan")
        kept = self.hypotheses.select(C, scores)
        return (kept if len(kept) else None), scale

    def candidates(self, result: RefineResult, limit: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """The refiner's candidates for the verifier `(N, 4, 4)` and their known verifier scores
        `(N,)` (NaN: to be scored): its result, and when the verifier weighs more than the refiner's
        loss, also (up to `limit`, evenly) every pose it visited. When the verifier's score is the
        refiner's own finest-level loss, the result's is known (`RefineResult.losses[-1]`)."""
        if self.verifier.same_as_refiner:
            known = result.losses[-1] if self.scores_are_losses else np.nan
            return result.pose[None], np.array([known])
        traj = result.trajectory
        step = max(1, len(traj) // limit)
        C = np.concatenate([result.pose[None], traj[1::step]])
        return C, np.full(len(C), np.nan)

    @property
    def scores_are_losses(self) -> bool:
        """True when the verifier's score of a pose equals the refiner's finest-level loss (no extra
        verifier term, same size, no tracker prior at the finest level)."""
        ref = self.refiner
        return self.verifier.same_as_refiner and not ref.prior_at(len(ref.config.sizes) - 1)

    def refine(self, evidence: Evidence, camera: Camera, T_start: np.ndarray | None = None,
               hypotheses: bool = True, starts: tuple[np.ndarray | None, float] | None = None,
               extra: np.ndarray | None = None) -> RefineResult:
        """The refiner from `T_start (4, 4)` (default `evidence.T_init`) and, if `hypotheses`, the
        hypotheses near `T_init`; its timings gain `hypotheses_s`, its `scale` the frame's score scale
        from the hypotheses (`starts`). `starts`: the `(kept, scale)` of an earlier `starts()` call on
        the same evidence (the pipeline scores them beside its networks), used instead of scoring again.
        `extra (E, 4, 4)`: more starts (e.g. the pose head's proposal), placed before the hypotheses."""
        t0 = time.perf_counter()
        if starts is None:
            starts = self.starts(evidence, camera) if hypotheses else (None, float("nan"))
        starts, scale = starts
        if extra is not None:
            starts = extra if starts is None else np.concatenate([extra, starts])
        t1 = time.perf_counter()
        T0 = evidence.T_init if T_start is None else T_start
        # LM needs no autograd (analytic Jacobians), and the result leaves as numpy: inference mode,
        # ~5-7 % faster than no_grad in its many small operations. Adam's steps need autograd.
        with torch.inference_mode(self.refiner.config.optimizer == "lm"):
            # the trust region is the tracker's bound: around the tracked pose, whatever T0 is
            result = self.refiner.refine(T0, evidence.depth, camera, starts=starts, mask=evidence.mask,
                                         bound_centre=evidence.T_init)
        return replace(result, timings={"hypotheses_s": t1 - t0, **result.timings}, scale=scale)


class DiffRendMethod:
    """Registration by the DiffRend refiner alone, from the initial pose, judged by the verifier.

    Per frame: the frame's depth (estimate or true); if the frame carries evidence, the hypotheses
    near `T_init` (when on) are scored at the coarse size and the best few that differ join the
    refiner's starts; the verifier then chooses between `T_init` and the refiner's result
    (`Verifier.decide`), so the result never scores worse than `T_init`.

    Args:
        config: the refiner's settings.
        depth: `estimate` (a monocular estimate from the frame's RGB) or `oracle` (the frame's true depth).
        estimator: the depth estimator to use; None loads the packaged one on first use.
        hypotheses: the anatomy-aware hypotheses' settings, None: off.
        verifier: the verifier's settings.
    """

    def __init__(self, config: RefinerConfig, depth: Literal["estimate", "oracle"] = "estimate",
                 estimator: DepthEstimator | None = None, hypotheses: HypothesisConfig | None = None,
                 verifier: VerifierConfig = VerifierConfig()) -> None:
        self.config = config
        self.depth = DepthSource(depth, estimator)
        self.hypotheses = hypotheses
        self.verifier = verifier
        self.needs_true_depth = depth == "oracle"
        self._parts: dict[str, CaseParts] = {}
        self._last: tuple[Verifier, Evidence, Camera] | None = None

    def judge(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """The verifier's scores for the last registered frame: `poses (B, 4, 4) -> (B,)`, lower is
        better (`Verifier.score` on that frame's evidence); None before the first frame and after a
        frame with no evidence. The track loop's per-axis gate asks it (`register/tracking.py`)."""
        if self._last is None:
            return None
        verifier, evidence, camera = self._last
        return lambda poses: verifier.score(poses, evidence, camera)

    def describe(self) -> dict:
        """Provenance: the resolved settings and the weight files used."""
        return {"config": {"refiner": asdict(self.config), "depth": self.depth.kind, "depth_tta": self.depth.tta(),
                           "hypotheses": None if self.hypotheses is None else asdict(self.hypotheses),
                           "verifier": asdict(self.verifier)},
                "weights": self.depth.weights()}

    def parts_for(self, case: Case) -> tuple[CaseParts, float]:
        """The case's parts (built on first use) and the seconds spent building them now."""
        key = str(case.root)
        if key in self._parts:
            return self._parts[key], 0.0
        t0 = time.perf_counter()
        self._parts[key] = CaseParts.build(case, self.config, self.verifier, self.hypotheses)
        return self._parts[key], time.perf_counter() - t0

    def register(self, frame: Frame, case: Case, T_init: np.ndarray, camera: Camera) -> RegistrationResult:
        parts, setup_s = self.parts_for(case)
        setup_s += parts.calibrate_gate(case, self.depth, camera)
        T_init = np.asarray(T_init, dtype=np.float64)
        timer = Timer(setup_s=setup_s)
        with timer("depth_s"):
            evidence = parts.verifier.evidence(self.depth(frame, camera), T_init, frame)
        self._last = (parts.verifier, evidence, camera) if parts.verifier.has_evidence(evidence) else None
        if self._last is None:
            return RegistrationResult(pose=T_init.copy(), trajectory=T_init[None].copy(), timings=timer.seconds,
                                      confidence=0.0)
        with timer("refine_s"):
            result = parts.refine(evidence, camera)
        with timer("verify_s"):
            C, known = parts.candidates(result)
            # the refiner started from T_init, so its loss of T_init (losses[0]) is T_init's score
            s_init = result.losses[0] if parts.scores_are_losses else np.nan
            decision = parts.verifier.decide(np.concatenate([T_init[None], C]), evidence, camera,
                                             known=np.r_[s_init, known], scale=result.scale)
        trajectory = result.trajectory
        if decision.index == 0 and not np.array_equal(trajectory[-1], T_init):
            trajectory = np.concatenate([trajectory, T_init[None]])
        return RegistrationResult(pose=decision.pose, trajectory=trajectory, timings={**timer.seconds, **result.timings},
                                  confidence=decision.confidence, score=decision.score)


VARIANTS: dict[str, dict] = {
    "diffrend": dict(config=RefinerConfig.paper(), depth="estimate"),
    "diffrend-best": dict(config=RefinerConfig.search(), depth="estimate", hypotheses=HypothesisConfig(),
                          verifier=registration_verifier()),
    "diffrend-oracle": dict(config=RefinerConfig.search(contrast_fit=0.0), depth="oracle", hypotheses=HypothesisConfig()),
}
"""The DiffRend methods (see the module docstring): name -> `DiffRendMethod` arguments."""


def variant(name: str) -> DiffRendMethod:
    """The DiffRend method called `name` (a key of `VARIANTS`)."""
    return DiffRendMethod(**VARIANTS[name])
