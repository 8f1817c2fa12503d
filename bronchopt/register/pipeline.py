"""The full BronchOpt pipeline (paper Fig. 1, DESIGN §5): the pose network and the DiffRend refiner in
a closed loop, and the ablations of the paper's Table 3.

    F_I = E(frame)                                   once per frame
    d_e = depth estimate of the frame                once per frame (the refiner's and verifier's evidence)
    T = T_init                                       a blank frame (no evidence) returns T_init
    for k in range(rounds):                          paper k = 3
        d_k = render(T);  F_d = E(d_k)               re-rendered at the current pose every round
        steps = PoseOpt(F_I, F_d, d_k, T)  (i steps) paper i = 3 (the MLP head: 1, single shot)
        R = DiffRend(steps[-1], d_e)       (j steps) paper j = 3; skipped without the refiner;
                                           T is one more start (`other_start`, on by default)
        T = verifier.decide([T, *steps, R])          replaces T only if the verifier prefers a candidate
    T = polish(T)                                    downhill on the verifier's score, if T is not T_init
                                                     and the refiner ran (`polish`, since session 18)
    T = verifier.decide([T_init, T])                 the evidence gates judge the final pose
    every intermediate pose goes into the trajectory

A frame with a scope's field-of-view mask runs the loop twice, on two depth readings, and keeps the
first's pose only where the two agree (`PipelineConfig.masked`, since session 22); the second scores
inside the detected field of view only (`PipelineConfig.consensus_fov`, since session 23).

So the loop cannot walk away: the current pose is itself a candidate, and each round's result replaces
it only if it scores lower (`register/verify.py`), whatever the head or the refiner proposes.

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
(`bronchopt train all`). Defaults, chosen on held-out "deep" procedural phantoms
(`benchmarks/bench_verify.py` (loop)): one round (k = 1), two PoseOpt steps (i = 2, `POSEOPT_STEPS`,
since session 14), the `diffrend-best` refiner with the
anatomy-aware hypotheses in the first round; since session 12 it also starts from `T_init`
(`other_start`) and carries two starts past its first level (`pipeline_refiner`). Before the verifier gated each round, more rounds made
the translation worse (k = 1, 2, 3: 2.28, 4.36, 6.47 mm); with it they cannot walk away but no longer
pay either (0.57, 0.61, 0.61 mm). The paper's loop (k = i = j = 3) is `PipelineConfig.paper()`.

`RegistrationResult.timings` (seconds): `setup_s` (per-case state, first frame of a case),
`encode_frame_s`, `depth_s` (the estimate), `render_s` (depth at each round's pose), `encode_depth_s`,
`pose_s` (the head's steps and warps), `refine_s` (the refiner and the hypotheses in all rounds),
`verify_s` (the verifier's decisions), `polish_s` (the polish). A blank frame returns `T_init` with confidence 0.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import nn

from bronchopt.case import Case
from bronchopt.config import check_literals
from bronchopt.geometry.camera import Camera
from bronchopt.models.checkpoint import WEIGHTS_DIR
from bronchopt.geometry.se3 import rotation_angle, translation_distance
from bronchopt.images import depth_to_input, detect_fov_mask, resize_rgb, rgb_to_input, rgb_to_tensor
from bronchopt.models.encoder import BronchoEncoder
from bronchopt.register.base import Frame, RegistrationResult, Timer
from bronchopt.register.diffrend import CaseParts, DepthEstimator, DepthSource
from bronchopt.register.hypotheses import HypothesisConfig
from bronchopt.register.polish import PolishConfig, polish
from bronchopt.register.refiner import RefinerConfig
from bronchopt.register.verify import Evidence, VerifierConfig, registration_verifier

__all__ = ["PipelineConfig", "BronchOptPipeline", "POSEOPT_STEPS", "VARIANTS", "pipeline_refiner", "shipped_pipeline",
           "variant"]

POSEOPT_STEPS = 2
"""The PoseOpt head's steps per round in the shipped pipeline (its training unroll is 3). Chosen on
3,360 phantom pairs: 2 steps cost 0.004 mm and 0.0003 rad against 3 (0.515 / 0.0996 against 0.511 /
0.0994, the same 1.7 % made worse) and save a third of the head's time; 1 step cost 0.034 mm
(BENCHMARKS.md "Session 14"). Since session 12 the refiner also starts from `T_init` and keeps two
chains, so the head's third step no longer pays for its time (session 3, before that, kept 3)."""


def pipeline_refiner(**overrides) -> RefinerConfig:
    """The pipeline's refiner: `RefinerConfig.search()`, the refiner of `diffrend-best`, carrying two
    starts past its first level (`keep_starts` 2), with `overrides`. With the head's step and `T_init`
    both starting, that lowered the mean error on 3,360 phantom pairs from 0.514 to 0.511 mm at 0.0992
    → 0.0994 rad (BENCHMARKS.md "Session 12", round 4; a small gain)."""
    return RefinerConfig.search(**{"keep_starts": 2, **overrides})


LOOK_MAX_SCORE = 0.01
"""`bronchopt`'s looser evidence gate for frames whose brightness fits the training look's light
(`VerifierConfig.look_max_score`, with the default `look_max_shading` 0.03). Judged on fresh phantom
sets (BENCHMARKS.md "Session 17"): on 1,920 training-look pairs it took `bronchopt` from 0.431 mm /
0.0823 rad / 0.26 % made worse to 0.336 / 0.0732 / 0.31 % (5.3 -> 1.6 % kept at `T_init`); on 720
randomised-look pairs, where the frame's light does not fit, from 2.163 / 0.2770 / 2.36 % to
2.169 / 0.2758 / 2.78 %."""


def pipeline_verifier(**overrides) -> VerifierConfig:
    """The pipeline's verifier: `registration_verifier()` (the verifier of `diffrend-best`, with the
    shading term) with the look-aware gate at `LOOK_MAX_SCORE`, and `overrides`."""
    return registration_verifier(**{"look_max_score": LOOK_MAX_SCORE, **overrides})


@dataclass(frozen=True)
class PipelineConfig:
    """The nested loop's settings.

    Attributes:
        rounds: rounds k of (pose network -> refiner -> verifier); paper 3 (see the module docstring
            for the default). The only outer-round count of registration: `RefinerConfig.repeats` is the
            refiner's own schedule repeats within one call.
        pose_steps: steps i of the pose head per round (None: the head's own `config.steps`; the
            shipped PoseOpt methods set `POSEOPT_STEPS`).
        refine: run the refiner after the pose head each round (the "D" of Table 3).
        refiner: the refiner's settings (j = its steps); default `pipeline_refiner()`.
        depth: the refiner's and verifier's evidence: the `estimate` from the frame, or the `oracle` true depth.
        depth_net: the packaged estimator of `estimate` when the pipeline is given none
            (`register.diffrend.DepthSource`): `looks`, the router from the shipped network to the
            many-looks one (`models.depth_net.load_looks_router`; since session 21, BENCHMARKS.md
            "Session 21"); `shading`, the shipped network alone (the paper's loop, `paper()`).
        hypotheses: the anatomy-aware hypotheses joining the refiner's starts in the first round (None: off).
        verifier: the verifier's settings (default `pipeline_verifier()`: with the shading term and the
            look-aware gate; the paper's loop keeps `VerifierConfig()`, without either).
        anchor: what the refiner is anchored at each round, i.e. its first start and the pose its
            tracker prior, trust region and rotation starts refer to. `head` (the paper's loop): the
            head's last step. `current`: the round's current pose (`T_init` in the first round, the
            tracked pose).
        other_start: the pose the refiner is not anchored at (the head's last step with `anchor="current"`,
            the current pose with `head`) joins its starts, before the hypotheses. With `current`, the
            refiner then sees every start `diffrend-best` sees, and the head's proposal too. On by
            default (anchor `head`): on 3,360 phantom pairs it lowered `bronchopt`'s mean error from
            0.534 to 0.514 mm and 0.1024 to 0.0992 rad, and the share made worse from 2.0 to 1.5 %;
            anchored at `current` instead, translation rose to 0.547 mm (BENCHMARKS.md "Session 12").
            The paper's loop (`paper()`) keeps it off.
        overlap: use a second core for one frame: run the frame's depth estimate and the first
            round's hypothesis scoring on a second thread, beside the encoder and the first round's
            pose head (they do not depend on each other), and split the refiner's and the verifier's
            Embree casts over both threads once they are done (`Raycaster.threaded`): the same numbers,
            lower latency where a second core is free (a live system, one frame at a time). Off by
            default, as `evaluate --workers N` already uses the cores.
        polish: after the last round, a pose the verifier accepted (not `T_init`) walks downhill on
            the verifier's own score (`register/polish.py`) before the final decision, whose evidence
            gates judge the polished pose. Part of the refinement stage: it runs only with `refine`
            (Table 3's rows without the refiner have none), and the paper's loop keeps it off (None).
            On by default: on 960 fresh phantom pairs session 18's single-axis polish lowered
            `bronchopt`'s errors from 0.337 mm / 0.0724 rad to 0.287 / 0.0591, and on 960 more the turns
            about points ahead and 12 steps lowered them from 0.269 / 0.0608 to 0.249 / 0.0555
            (BENCHMARKS.md "Session 18", "Session 19").
        masked: what a frame with a field-of-view mask (a black surround, `images.detect_fov_mask`) gets
            when the depth estimate is a `models.depth_net.DepthRouter` that keeps such frames for its
            primary (`keep_masked`, as `bronchopt`'s packaged router does). `keep`: that estimate, which
            the shipped network reads so poorly there that the evidence gate keeps `T_init`.
            `consensus`: the frame is registered twice, with the router's reading as if it routed masked
            frames too (the many-looks network) and with the primary's reading of the frame with its
            surround filled (`models.depth_net.SurroundFilled`); the first pose is kept only when both
            registrations moved and ended within `consensus_mm` and `consensus_rad` of each other, else
            `T_init` (confidence 0). A masked frame costs up to two registrations. Since session 22
            (BENCHMARKS.md "Session 22"). Other estimators, and the paper's loop, keep.
        consensus_mm, consensus_rad: how far apart (mm, rad) the two registrations of `consensus` may
            end (chosen on used phantom sets, session 22).
        consensus_fov: where the second registration of `consensus` (the filled frame's) scores its
            depth: `detect`, inside the detected field of view only (`VerifierConfig.fov`'s `detect`, for
            that registration alone), as the filled surround is no reading of the airway; `off`, every
            pixel (session 22). A frame's own `fov_mask` is used by both registrations either way.
            `detect` since session 23 (BENCHMARKS.md "Session 23").
    """

    rounds: int = 1
    pose_steps: int | None = None
    refine: bool = True
    refiner: RefinerConfig = field(default_factory=pipeline_refiner)
    depth: Literal["estimate", "oracle"] = "estimate"
    depth_net: Literal["shading", "looks"] = "looks"
    hypotheses: HypothesisConfig | None = field(default_factory=HypothesisConfig)
    verifier: VerifierConfig = field(default_factory=pipeline_verifier)
    anchor: Literal["head", "current"] = "head"
    other_start: bool = True
    overlap: bool = False
    polish: PolishConfig | None = field(default_factory=PolishConfig)
    masked: Literal["keep", "consensus"] = "consensus"
    consensus_mm: float = 1.5
    consensus_rad: float = 0.1
    consensus_fov: Literal["off", "detect"] = "detect"

    def __post_init__(self) -> None:
        check_literals(self)
        if self.rounds < 1 or (self.pose_steps is not None and self.pose_steps < 0):
            raise ValueError("rounds must be >= 1 and pose_steps >= 0")
        if not (self.consensus_mm >= 0 and self.consensus_rad >= 0):
            raise ValueError("consensus_mm and consensus_rad must be >= 0 (mm, rad)")

    @classmethod
    def paper(cls, **overrides) -> "PipelineConfig":
        """The paper's loop: k = i = 3, the paper's refiner (Adam on 1 - MS-SSIM) for j = 3 steps."""
        base = dict(rounds=3, pose_steps=3, refine=True, refiner=RefinerConfig.paper(repeats=1), hypotheses=None,
                    anchor="head", other_start=False, verifier=VerifierConfig(), polish=None, depth_net="shading",
                    masked="keep")
        return cls(**{**base, **overrides})

    def with_(self, **changes) -> "PipelineConfig":
        return replace(self, **changes)


class BronchOptPipeline:
    """Registration by the nested loop (see the module docstring), built from its parts.

    Args:
        encoder: the Broncho Encoder (frozen, eval mode).
        head: the pose head (`PoseNet` or `PoseMLP`) trained on that encoder's features.
        size: side of the square frames the head was trained at (the frame is resized to it).
        config: the loop's settings.
        estimator: the depth estimator; None loads the shipped one on first use.
        weights: the weight files the encoder and head came from (for `describe`).
    """

    def __init__(self, encoder: BronchoEncoder, head: nn.Module, size: int, config: PipelineConfig = PipelineConfig(),
                 estimator: DepthEstimator | None = None, weights: list[str] | None = None) -> None:
        if size % encoder.config.patch_size:
            raise ValueError(f"size {size} is not a multiple of the encoder's patch size {encoder.config.patch_size}")
        self.encoder = encoder.eval()
        self.head = head.eval()
        self.size = size
        self.config = config
        self.needs_true_depth = config.depth == "oracle"
        self.depth = DepthSource(config.depth, estimator, packaged=config.depth_net)
        self._weights = list(weights or [])
        self._parts: dict[str, CaseParts] = {}
        self._beside: ThreadPoolExecutor | None = None  # `PipelineConfig.overlap`
        self._readings: tuple[DepthSource, DepthSource] | None = None  # `PipelineConfig.masked`, once known

    def describe(self) -> dict:
        """Provenance: the resolved settings and the weight files used."""
        return {"config": {**asdict(self.config), "size": self.size, "depth_tta": self.depth.tta()},
                "weights": self._weights + self.depth.weights()}

    def parts_for(self, case: Case) -> tuple[CaseParts, float]:
        """The case's scene, refiner, verifier and hypotheses (built on first use), seconds spent now."""
        key = str(case.root)
        if key in self._parts:
            return self._parts[key], 0.0
        t0 = time.perf_counter()
        cfg = self.config
        self._parts[key] = CaseParts.build(case, cfg.refiner, cfg.verifier, cfg.hypotheses)
        return self._parts[key], time.perf_counter() - t0

    @torch.no_grad()
    def register(self, frame: Frame, case: Case, T_init: np.ndarray, camera: Camera) -> RegistrationResult:
        readings = self._masked_readings()
        mask = detect_fov_mask(frame.rgb) if readings and frame.rgb is not None else None
        if mask is not None:
            return self._consensus(frame, case, T_init, camera, *readings, mask=mask)
        return self._register(frame, case, T_init, camera, self.depth)

    def _masked_readings(self) -> tuple[DepthSource, DepthSource] | tuple[()]:
        """The two depth readings of a masked frame under `PipelineConfig.masked="consensus"`: the
        router routing masked frames too, and its primary on the frame with the surround filled; ()
        when the consensus does not apply (another setting, the oracle, or an estimator that is not a
        router keeping masked frames)."""
        if self._readings is None:
            from bronchopt.models.depth_net import DepthRouter, SurroundFilled

            cfg, readings = self.config, ()
            if cfg.masked == "consensus" and cfg.depth == "estimate":
                est = self.depth.estimator()
                if isinstance(est, DepthRouter) and est.keep_masked:
                    routed = DepthRouter(est.primary, est.secondary, est.max_distance, keep_masked=False)
                    readings = (DepthSource("estimate", routed), DepthSource("estimate", SurroundFilled(est.primary)))
            self._readings = readings
        return self._readings

    def _consensus(self, frame: Frame, case: Case, T_init: np.ndarray, camera: Camera, first: DepthSource,
                   second: DepthSource, mask: np.ndarray) -> RegistrationResult:
        """`PipelineConfig.masked="consensus"` on a frame with the field of view `mask (H, W)` (bool,
        True inside, `images.detect_fov_mask`): the first reading's pose where the second reading's
        registration (inside `mask` only with `consensus_fov="detect"`) moved too and ended within the
        consensus bounds of it, else `T_init`."""
        a = self._register(frame, case, T_init, camera, first)
        T_init = np.array(T_init, dtype=np.float64)
        if np.array_equal(a.pose, T_init):
            return a
        inside = frame if self.config.consensus_fov == "off" or frame.fov_mask is not None \
            else replace(frame, fov_mask=mask)
        b = self._register(inside, case, T_init, camera, second)
        timings = {k: a.timings.get(k, 0.0) + b.timings.get(k, 0.0) for k in {**a.timings, **b.timings}}
        Ta, Tb = torch.from_numpy(a.pose)[None], torch.from_numpy(b.pose)[None]
        agree = (not np.array_equal(b.pose, T_init)
                 and float(translation_distance(Ta, Tb)[0]) <= self.config.consensus_mm
                 and float(rotation_angle(Ta, Tb)[0]) <= self.config.consensus_rad)
        if agree:
            return replace(a, timings=timings)
        return RegistrationResult(pose=T_init.copy(), trajectory=np.concatenate([a.trajectory, T_init[None]]),
                                  timings=timings, confidence=0.0)

    def _register(self, frame: Frame, case: Case, T_init: np.ndarray, camera: Camera,
                  depth: DepthSource) -> RegistrationResult:
        """The nested loop (the module docstring) with `depth` as the frame's evidence."""
        cfg = self.config
        parts, setup_s = self.parts_for(case)
        setup_s += parts.calibrate_gate(case, self.depth, camera)  # the case's gate: the method's own depth
        timer = Timer(setup_s=setup_s)
        T_init = np.array(T_init, dtype=np.float64)
        cam = camera.resized(self.size, self.size)
        head = cfg.pose_steps != 0  # pose_steps=0: the refiner and the verifier alone
        casts = 2 if cfg.overlap else 1  # threads the refiner's and verifier's casts split over

        def frame_evidence() -> tuple[Evidence, tuple[np.ndarray | None, float] | None, dict[str, float]]:
            """The depth evidence and (with the refiner) the first round's hypotheses `(kept, scale)`:
            what does not depend on the networks; on a second thread when `overlap`, else first."""
            with torch.no_grad():  # grad mode is per thread
                t0 = time.perf_counter()
                ev = parts.verifier.evidence(depth(frame, camera), T_init, frame)
                t1 = time.perf_counter()
                hyp = parts.starts(ev, camera) if cfg.refine and parts.verifier.has_evidence(ev) else None
                return ev, hyp, {"depth_s": t1 - t0, "hypotheses_s": time.perf_counter() - t1}

        def no_evidence() -> RegistrationResult:  # a blank frame, or a depth with no known pixel
            return RegistrationResult(pose=T_init.copy(), trajectory=T_init[None].copy(), timings=timer.seconds,
                                      confidence=0.0)

        pending = None
        if cfg.overlap and head:
            if self._beside is None:
                self._beside = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bronchopt-evidence")
            pending = self._beside.submit(frame_evidence)
        else:
            evidence, hyp, beside = frame_evidence()
            timer.seconds.update(beside)
            if not parts.verifier.has_evidence(evidence):
                return no_evidence()
        if head:
            # the networks' tensors never meet autograd (the steps leave as numpy copies): inference
            # mode, a few per cent faster than no_grad alone
            with timer("encode_frame_s"), torch.inference_mode():
                F_I = self.encoder(rgb_to_input(resize_rgb(rgb_to_tensor(frame.rgb)[None], self.size))).features

        # every score is computed once: the refiner's own losses where they are the verifier's, and
        # each decision's scores carried to the next (`Verifier.decide(known=...)`)
        T, s_T, s_init, trajectory = T_init, np.nan, np.nan, [T_init]
        # The frame's score scale (`RefineResult.scale`, for `VerifierConfig.relative_gate`) is the
        # median coarse score of the hypotheses, and only the first round scores hypotheses: it is set
        # once, there, and every later round's decision and the final one use that same scale.
        scale = float("nan")
        for k in range(cfg.rounds):
            steps = []
            if head:
                with timer("render_s"), torch.inference_mode():
                    d_k = parts.raycaster.cast(T, cam).depth.to(torch.float64)  # (1, S, S) mm, 0 = no surface
                with timer("encode_depth_s"), torch.inference_mode():
                    F_d = self.encoder(depth_to_input(d_k)).features
                with timer("pose_s"), torch.inference_mode():
                    it = self.head.iterate_features(F_I, F_d, d_k, torch.from_numpy(T)[None], cam, steps=cfg.pose_steps)
                    steps = [p[0].numpy().copy() for p in it.poses]
            if pending is not None:  # the second thread's evidence joins here (first round)
                with timer("wait_s"):
                    evidence, hyp, beside = pending.result()
                pending = None
                timer.seconds.update(beside)
                if not parts.verifier.has_evidence(evidence):
                    return no_evidence()
            candidates, known = [T, *steps], [s_T] + [np.nan] * len(steps)
            trajectory += steps
            if cfg.refine:
                with timer("refine_s"), parts.raycaster.threaded(casts):
                    # the refiner's anchor: candidates[at] (the head's last step, or the current pose)
                    at = 0 if cfg.anchor == "current" or not steps else len(steps)
                    other = len(steps) - at  # the other of (current pose, head's last step)
                    extra = candidates[other][None] if cfg.other_start and steps else None
                    result = parts.refine(evidence, camera, T_start=candidates[at], hypotheses=k == 0,
                                          starts=hyp if k == 0 else None, extra=extra)
                if k == 0:  # later rounds have no hypotheses, hence no scale of their own (NaN)
                    scale = result.scale
                C, kn = parts.candidates(result)
                if parts.scores_are_losses:
                    known[at] = result.losses[0]
                candidates += list(C)
                known += list(kn)
                trajectory += list(result.trajectory[1:])
            with timer("verify_s"), parts.raycaster.threaded(casts):
                d = parts.verifier.decide(np.stack(candidates), evidence, camera, known=np.array(known), scale=scale)
            T, s_T = d.pose, d.scores[d.index]
            s_init = d.scores[0] if k == 0 else s_init
        if cfg.refine and cfg.polish is not None and cfg.polish.steps and not np.array_equal(T, T_init):
            with timer("polish_s"), parts.raycaster.threaded(casts):
                T, s_T = polish(parts.verifier, T, s_T, evidence, camera, cfg.polish)
            if not np.array_equal(trajectory[-1], T):
                trajectory.append(T)
        with timer("verify_s"), parts.raycaster.threaded(casts):
            decision = parts.verifier.decide(np.stack([T_init, T]), evidence, camera, known=np.array([s_init, s_T]),
                                             scale=scale)
        if not np.array_equal(trajectory[-1], decision.pose):
            trajectory.append(decision.pose)
        return RegistrationResult(pose=decision.pose, trajectory=np.stack(trajectory), timings=timer.seconds,
                                  confidence=decision.confidence, score=decision.score)


# --- the shipped methods --------------------------------------------------------------------------

_ENCODERS = {"tuned": "encoder.pt", "untuned": "encoder_untuned.pt"}
_HEADS = {("tuned", "poseopt"): "pose_net.pt", ("tuned", "mlp"): "pose_mlp.pt",
          ("untuned", "poseopt"): "pose_net_untuned.pt", ("untuned", "mlp"): "pose_mlp_untuned.pt"}


def shipped_pipeline(encoder: Literal["tuned", "untuned"] = "tuned", head: Literal["poseopt", "mlp"] = "poseopt",
                     refine: bool = True, weights: str | Path = WEIGHTS_DIR, estimator: DepthEstimator | None = None,
                     **config) -> BronchOptPipeline:
    """A pipeline from the weights in `weights` (default: the package's): the encoder `encoder.pt`
    (fine-tuned) or `encoder_untuned.pt`, and the pose head trained on it. `estimator`: the depth
    estimator (default: the shipped one, loaded on first use). `config`: `PipelineConfig` fields; a
    PoseOpt head runs `POSEOPT_STEPS` steps per round unless `pose_steps` is given (the MLP head its own
    single shot)."""
    if head == "poseopt":
        config.setdefault("pose_steps", POSEOPT_STEPS)
    from bronchopt.models.encoder import load_encoder
    from bronchopt.models.pose_head import load_pose_head

    weights = Path(weights)
    files = [weights / _ENCODERS[encoder], weights / _HEADS[(encoder, head)]]
    enc = load_encoder(files[0])
    net, size = load_pose_head(files[1])
    return BronchOptPipeline(enc, net, size, PipelineConfig(refine=refine, **config), estimator=estimator,
                             weights=[str(f) for f in files])


VARIANTS: dict[str, dict] = {
    # Table 3: encoder E, pose head, refiner D
    "bronchopt": dict(encoder="tuned", head="poseopt", refine=True),  # the full method
    "bronchopt-no-diffrend": dict(encoder="tuned", head="poseopt", refine=False),
    "bronchopt-mlp-diffrend": dict(encoder="tuned", head="mlp", refine=True),  # paper "w/o PoseOpt."
    "bronchopt-mlp": dict(encoder="tuned", head="mlp", refine=False),
    "bronchopt-untuned": dict(encoder="untuned", head="poseopt", refine=True),
    "bronchopt-untuned-no-diffrend": dict(encoder="untuned", head="poseopt", refine=False),
    "bronchopt-untuned-mlp-diffrend": dict(encoder="untuned", head="mlp", refine=True),
    "bronchopt-untuned-mlp": dict(encoder="untuned", head="mlp", refine=False),
    # the full pipeline with the true depth as the refiner's and verifier's evidence (an upper bound)
    "bronchopt-oracle": dict(encoder="tuned", head="poseopt", refine=True, depth="oracle",
                             refiner=pipeline_refiner(contrast_fit=0.0)),
}
"""The shipped pipeline methods: name -> `shipped_pipeline` arguments."""


def variant(name: str) -> BronchOptPipeline:
    """The shipped pipeline method called `name` (a key of `VARIANTS`)."""
    return shipped_pipeline(**VARIANTS[name])
