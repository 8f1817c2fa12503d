"""The verifier: the one judge of which candidate pose a frame supports (issue 9).

    score(poses (B, 4, 4), evidence, camera) -> (B,)        LOWER is better

Its base is the refiner's own render-and-compare loss at a fixed size (`VerifierConfig.size`, the
refiner's finest level by default): the robust scale-invariant log-depth loss between the depth
rendered at each pose and the frame's depth (estimate or true), plus the SDF barrier that keeps the
camera in the lumen (`refiner.Objective`, with the prior off). Optional terms, each kept only where it
paid on phantoms (`benchmarks/bench_verify.py`, BENCHMARKS.md):

- `prior_rot`, `prior_trans`: the tracker prior w.r.t. `T_init` (a MAP score);
- `shading`: the brightness a point light at the tip must produce, `cos(incidence) / (r^2 + eps^2)`
  times the lens's vignetting (the light model of the training look, `render/appearance.py`),
  against the frame's linearised grey level, with the same scale-invariant robust log loss (the
  unknown albedo and exposure become a per-image offset in log). It needs no depth estimate, so it
  sees what a poor estimate hides (roll in a round airway, the branch beyond a carina). On in the
  registration methods (`registration_verifier`, weight `REGISTRATION_SHADING`); rendered from the
  depth term's own cast. The evidence gates judge the depth fit alone (`Verifier.depth_fit`).

Every registration method decides with `Verifier.decide`: the candidates (the tracked pose `T_init`
always first, then refiner results, hypotheses, pose-head steps...) are scored in one batch; the best
replaces the incumbent (`T_init`, or a loop's current pose) only if the frame has evidence
(`has_evidence`: not blank, black or saturated), the best candidate's depth fit (its score without
the added terms) is at most `max_score` (the evidence gate: when the frame's depth fits no candidate
well, the depth estimate is unreliable and the score's ranking is no evidence; with `look_max_score`,
a frame whose brightness is what the training look's light produces at that pose takes a looser
gate), and it scores at least `min_gain` below the incumbent. A candidate beyond the
refiner's trust region around `T_init` (the tracker's worst error, `refiner.TRACKER_BOUND_MM` and
`_RAD` in the registration methods) scores `inf`, whoever proposed it. Its confidence is
`1 - exp(-gain / noise)` (0 when `T_init` is kept): how much better than `T_init` the result scores
relative to the score's noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from bronchopt.config import check_literals
from bronchopt.geometry.camera import Camera
from bronchopt.images import detect_fov_mask, resize_mask, rgb_to_tensor
from bronchopt.losses.render import logdepth_render_loss
from bronchopt.render.appearance import AppearanceConfig
from bronchopt.render.sensor import vignette
from bronchopt.register.refiner import Objective, RefinerConfig, Scene, in_trust_region, target_level


@dataclass(frozen=True)
class VerifierConfig:
    """Settings of the verifier; chosen on procedural phantoms (`benchmarks/bench_verify.py`)."""

    size: int | None = None
    """width (px) the candidates are rendered at; None: the refiner's finest level."""
    screen_size: int | None = None
    """width (px) of a first, coarse scoring of a decision's many candidates: when more than
    `screen_keep` still need a score, they are scored at this width first, and only the best
    `screen_keep` at the verifier's own size (the others lose); the incumbent is always scored at
    full size. None: every candidate at full size."""
    screen_keep: int = 8
    """the candidates a coarse screen keeps for the full-size score."""
    prior_rot: float = 0.0
    """weight (per rad^2) of the tracker prior on the rotation, as in `RefinerConfig.prior_rot` (0: off)."""
    prior_trans: float = 0.0
    """weight (per mm^2) of the tracker prior on the camera centre (0: off)."""
    shading: float = 0.0
    """weight of the shading-consistency term (0: off; the registration methods use
    `REGISTRATION_SHADING`, `registration_verifier`)."""
    gamma: float = AppearanceConfig().gamma
    """display gamma of the frames (the shading term linearises the image with it)."""
    shading_falloff_mm: float = AppearanceConfig().falloff_epsilon_mm
    """softening length (mm) of the light's inverse-square falloff in the shading term,
    `1 / (r^2 + eps^2)`, as in the training look (`AppearanceConfig.falloff_epsilon_mm`)."""
    shading_vignetting: float = AppearanceConfig().vignetting_strength
    """the lens's vignetting strength in the shading term (`render.sensor.vignette`), as in the
    training look (`AppearanceConfig.vignetting_strength`); 0: none."""
    min_gain: float = 0.0
    """a candidate replaces `T_init` only if it scores at least this much lower (score units)."""
    max_score: float = 0.005
    """the evidence gate: the best candidate replaces the incumbent only if its depth fit
    (`Verifier.depth_fit`: its score without the added terms) is at most this; a frame whose depth fits no candidate better carries no evidence (inf: off).
    Chosen on phantoms only (`benchmarks/bench_gate.py`, BENCHMARKS.md "Evidence gate"): deep phantoms
    206-207, `make-dataset --mode benchmark --seed 0`, default and randomised looks, diffrend-best; the
    plateau 0.004-0.005 cut the share made worse from 49 % to 0.8 % (randomised) and 8.3 % to 5.8 %
    (default) for 1.6 / 2.5 points of the precise share; confirmed on `--seed 1` (57 -> 4.2 %, 8.3 -> 4.2 %)."""
    look_max_score: float | None = None
    """the looser evidence gate of a frame that looks like the training look: the best candidate may
    also replace the incumbent when its depth fit is at most this and its shading term (unweighted,
    whatever `shading`'s weight) is at most `look_max_shading`, i.e. the frame's brightness is what
    the training look's light produces at that pose. None: off (frames without RGB never take it).
    `bronchopt` uses 0.01 (`PipelineConfig.verifier`; BENCHMARKS.md "Session 17")."""
    look_max_shading: float = 0.03
    """the shading term (`Verifier.gate_terms`) up to which a frame takes `look_max_score`."""
    masked_max_score: float | None = None
    """the evidence gate of a frame with a field-of-view mask (a black surround that
    `images.detect_fov_mask` finds, whatever `fov`, or the frame's own `fov_mask` where it excludes a
    pixel): the best candidate replaces the incumbent only if its depth fit is at most this, and no
    other gate applies (the training look has no mask, so neither its gate nor the look-aware one was
    chosen for such frames). None: off, a masked frame takes the gates of any other. Off everywhere:
    with the depth router it was judged at 0.001 and let 4 of 350 masked randomised-look phantom pairs
    be made worse, one pair over its rule's bound (BENCHMARKS.md "Session 21", rule 3)."""
    relative_gate: float | None = None
    """the evidence gate relative to the frame: the best candidate replaces the incumbent only if its
    depth fit is at most this share of the frame's own scale (the median coarse depth fit of the
    hypotheses near `T_init`, `CaseParts.starts`; decisions without one skip this gate). None: off.
    Unlike `max_score` it does not depend on the depth network's or the anatomy's score scale
    (BENCHMARKS.md "Session 3: an evidence gate relative to the frame")."""
    case_gate: float | None = None
    """the evidence gate scaled to the case (`register/gate.py`): the case's gate becomes
    `max(max_score, case_gate * Q)`, Q the `case_gate_quantile` of the verifier's scores of the true
    poses of `case_gate_views` views rendered on the case's own centerline under the training look,
    with the method's own depth estimate. Set once per case and camera, on its first frame. None: off
    (and always off with the true depth). Off by default: on 3,360 phantom pairs m = 1-2 lowered
    `bronchopt`'s mean errors (0.515 -> 0.47 mm, 0.0996 -> 0.095 rad) but made 2.9-3.0 % of pairs worse
    against 1.7 %, 4.6-4.8 % on the noisy segmentations (BENCHMARKS.md "Session 15", rule 1)."""
    case_gate_views: int = 32
    """views rendered for the case's gate."""
    case_gate_quantile: float = 0.9
    """the quantile of their true-pose scores the case's gate scales."""
    noise: float = 0.01
    """score scale of the confidence `1 - exp(-gain / noise)`."""
    blank_std: float = 2.0
    """a frame whose grey level varies less than this (std, 0-255) carries no evidence."""
    dark_level: float = 8.0
    """a frame whose pixels are at most this (or at least 255 minus it) on 99 % carries no evidence."""
    fov: Literal["detect", "off"] = "off"
    """the scope's field of view when the frame brings none (`Frame.fov_mask`, e.g. from a sequence's
    calibrated `fov_radius_px`, is always used): `detect`, the black surround connected to the border
    (`images.detect_fov_mask`); `off`, every pixel counts. Outside the field of view the depth
    estimate is meaningless, and with a mask no score, refiner loss or blank check looks there. Off by
    default: on the phantoms' randomised look (half the looks masked) `detect` lowered the mean error
    of the masked frames (2.64 -> 2.16, 2.48 -> 2.27 mm on seeds 0, 1) but made 2-3 of their ~56
    pairs worse than T_init where none were (`benchmarks/bench_search.py`, BENCHMARKS.md "Search,
    latency and the field-of-view mask"): without the mask the junk outside inflates the score and
    the evidence gate keeps T_init; with it the gate passes poses the poor estimate supports."""

    def __post_init__(self) -> None:
        if self.size is not None and self.size < 8:
            raise ValueError("size must be >= 8 px")
        if (self.screen_size is not None and self.screen_size < 8) or self.screen_keep < 1:
            raise ValueError("screen_size must be >= 8 px (None: off) and screen_keep >= 1")
        if min(self.prior_rot, self.prior_trans, self.shading, self.min_gain) < 0 or self.noise <= 0:
            raise ValueError("the weights and min_gain must be >= 0 and noise > 0")
        if not (self.shading_falloff_mm >= 0 and 0.0 <= self.shading_vignetting <= 1.0 and self.gamma > 0):
            raise ValueError("shading_falloff_mm must be >= 0 (mm), shading_vignetting in [0, 1] and gamma > 0")
        if self.relative_gate is not None and not self.relative_gate > 0:
            raise ValueError("relative_gate must be > 0 (None: off)")
        if not self.max_score > 0:
            raise ValueError("max_score must be > 0 (inf: off)")
        if self.look_max_score is not None and not (self.look_max_score > 0 and self.look_max_shading >= 0):
            raise ValueError("look_max_score must be > 0 (None: off) and look_max_shading >= 0")
        if self.masked_max_score is not None and not self.masked_max_score > 0:
            raise ValueError("masked_max_score must be > 0 (None: off)")
        if self.case_gate is not None and not self.case_gate > 0:
            raise ValueError("case_gate must be > 0 (None: off)")
        if self.case_gate_views < 1 or not 0.0 <= self.case_gate_quantile <= 1.0:
            raise ValueError("case_gate_views must be >= 1 and case_gate_quantile in [0, 1]")
        check_literals(self)

    def passes_gates(self, fit, term, max_score: float | None = None, masked: bool = False):
        """Whether the evidence gates pass a pose whose depth fit is `fit` and whose unweighted shading
        term is `term` (scalars or (N,) arrays; `Verifier.gate_terms`): the fit is at most `max_score`
        (None: this config's; a `Verifier` passes the gate in force), or the look-aware gate's
        `look_max_score` with a term at most `look_max_shading`. On a `masked` frame (`Verifier.masked`),
        with `masked_max_score` set, the fit is at most that instead. NaN passes nothing. The relative
        gate, which needs the frame's scale, is `Verifier.decide`'s own. Returns bool or (N,) bool."""
        fit, term = np.asarray(fit, dtype=np.float64), np.asarray(term, dtype=np.float64)
        if masked and self.masked_max_score is not None:
            ok = fit <= self.masked_max_score
            return ok if ok.ndim else bool(ok)
        ok = fit <= (self.max_score if max_score is None else max_score)
        if self.look_max_score is not None:
            ok = ok | ((fit <= self.look_max_score) & (term <= self.look_max_shading))
        return ok if ok.ndim else bool(ok)


REGISTRATION_SHADING = 0.3
"""The shading weight of the registration methods' verifier (`registration_verifier`: `bronchopt`, its
Table-3 rows and `diffrend-best`). Chosen on phantoms in session 16 (BENCHMARKS.md "Session 16"); the
oracle (whose true depth measures the search) and the tracking refiner (whose cells were chosen
without it) keep `VerifierConfig`'s 0."""


def registration_verifier(**changes) -> VerifierConfig:
    """The verifier of the single-frame registration methods: `VerifierConfig` with the shading term
    at `REGISTRATION_SHADING`, and `changes`."""
    return VerifierConfig(**{"shading": REGISTRATION_SHADING, **changes})


@dataclass(frozen=True)
class Evidence:
    """What a frame offers the verifier.

    Attributes:
        depth: (H, W) the frame's depth (an estimate at any scale, or the true depth in mm); 0 or
            non-finite where unknown.
        T_init: (4, 4) float64 the tracked pose (T_world_cam, mm).
        rgb: (H, W, 3) uint8 the frame, or None (then the shading term and the blank check are off).
        mask: (H, W) bool the pixels that count (the scope's field of view), or None: all.
    """

    depth: np.ndarray | torch.Tensor
    T_init: np.ndarray
    rgb: np.ndarray | None = None
    mask: np.ndarray | None = None


@dataclass(frozen=True)
class Decision:
    """The verifier's choice among candidates.

    Attributes:
        index: index of the chosen candidate (0 = `T_init`).
        pose: (4, 4) float64 the chosen pose.
        scores: (N,) float64 every candidate's score (lower is better).
        confidence: 0-1 (0 when `T_init` is kept).
    """

    index: int
    pose: np.ndarray
    scores: np.ndarray
    confidence: float

    @property
    def score(self) -> float:
        """The chosen candidate's score (NaN when the frame had no evidence and nothing was scored)."""
        return float(self.scores[self.index])


class Verifier:
    """Scores candidate poses of one case against a frame's evidence (lower is better).

    Args:
        scene: the case's renderer and SDF (`Refiner.scene`).
        refiner: the refiner's settings (the loss's Huber delta, miss cost, SDF weights, finest size).
        config: the verifier's own settings.
    """

    def __init__(self, scene: Scene, refiner: RefinerConfig = RefinerConfig(),
                 config: VerifierConfig = VerifierConfig()) -> None:
        self.scene = scene
        self.config = config
        self.size = refiner.sizes[-1] if config.size is None else config.size
        self._refiner_size = refiner.sizes[-1]
        self.max_score = config.max_score
        """the evidence gate in force (`VerifierConfig.max_score`, or the case's own once calibrated)"""
        # the refiner's trust region is the tracker's error bound: no pose beyond it from `T_init` can
        # win, whoever proposes it (refiner, hypotheses, pose head)
        self._objective_config = refiner.with_(prior_rot=config.prior_rot, prior_trans=config.prior_trans,
                                               prior_levels="all")
        # what is known of the last evidence scored (the same object, which is never changed in
        # place): whether it has evidence, and its target at each (camera, size); a frame's decisions
        # and scores share them
        self._memo: dict = {}

    def _memo_of(self, evidence: Evidence) -> dict:
        if self._memo.get("evidence") is not evidence:
            self._memo = {"evidence": evidence, "levels": {}}
        return self._memo

    def _level(self, evidence: Evidence, camera: Camera, size: int):
        """The target of `evidence` at `size` px wide for `camera` (`refiner.target_level`), made once
        per evidence and size."""
        levels = self._memo_of(evidence)["levels"]
        key = (camera, size)
        if key not in levels:
            levels[key] = target_level(evidence.depth, camera, size, evidence.mask)
        return levels[key]

    def score(self, poses: np.ndarray | torch.Tensor, evidence: Evidence, camera: Camera,
              size: int | None = None) -> np.ndarray:
        """(B,) float64 scores of `poses (B, 4, 4)` (or (4, 4)) T_world_cam for a frame of `camera`;
        lower is better, +inf where not finite. `size`: render width other than the verifier's own
        (the coarse scoring of hypotheses; decisions always use the verifier's size)."""
        return self.score_and_fit(poses, evidence, camera, size)[0]

    def score_and_fit(self, poses: np.ndarray | torch.Tensor, evidence: Evidence, camera: Camera,
                      size: int | None = None, terms: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """`(score, fit)`, each (B,) float64, of `poses (B, 4, 4)` from one render: the score (as
        `score`) and its depth part, the refiner's loss without the tracker prior or the shading, which
        the evidence gates judge. Both +inf where not finite or beyond the trust region. Equal when the
        verifier adds no term. `terms=False`: the added terms are not computed (the score is the fit)."""
        # no score ever needs autograd: inference mode, some 5 % faster than no_grad alone in the
        # many small operations of a render-and-compare
        with torch.inference_mode():
            shading = terms and self.config.shading > 0 and evidence.rgb is not None
            cost, fit, term, ok = self._render_terms(poses, evidence, camera, self.size if size is None else size,
                                                     shading)
            if not terms:
                cost = fit
            if shading:  # from the same cast as the depth
                cost = cost + self.config.shading * term
            inf = torch.full_like(cost, np.inf)
            return (torch.where(ok & torch.isfinite(cost), cost, inf).numpy(),
                    torch.where(ok & torch.isfinite(fit), fit, inf).numpy())

    def gate_terms(self, pose: np.ndarray, evidence: Evidence, camera: Camera) -> tuple[float, float]:
        """`(depth fit, shading term)` of `pose (4, 4)` at the verifier's size, from one render: what
        the evidence gates judge. The shading term is unweighted and computed whatever `shading`'s
        weight; +inf for a frame without RGB, and both +inf where not finite or beyond the trust region."""
        with torch.inference_mode():
            has_rgb = evidence.rgb is not None
            _, fit_t, term_t, ok = self._render_terms(pose, evidence, camera, self.size, has_rgb)
            fit = float(fit_t[0])
            term = float(term_t[0]) if has_rgb else np.inf
        if not (bool(ok[0]) and np.isfinite(fit)):
            return np.inf, np.inf
        return fit, (term if np.isfinite(term) else np.inf)

    def _render_terms(self, poses: np.ndarray | torch.Tensor, evidence: Evidence, camera: Camera, size: int | None,
                      shading: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """One render of `poses (B, 4, 4)` (or (4, 4)) at width `size`, the terms every score and gate
        is made of, each (B,): the refiner's loss with the tracker prior, the same without it (the
        depth fit), the unweighted shading term from the same cast (None unless `shading`), and
        whether the pose lies in the trust region around `T_init`. Called in inference mode."""
        T = torch.from_numpy(np.array(poses, dtype=np.float64)).reshape(-1, 4, 4)
        T_init = torch.from_numpy(np.array(evidence.T_init, dtype=np.float64))
        level = self._level(evidence, camera, size)
        objective = Objective(self.scene, self._objective_config, level, T_init, prior_on=True)
        result = objective.evaluate(T, keep_render=shading)
        fit = result.cost - objective.prior(T)  # inf stays inf: the prior is finite
        term = self._shading(T, result.render, evidence, level) if shading else None
        return result.cost, fit, term, objective.in_trust_region(T)

    def depth_fit(self, pose: np.ndarray, evidence: Evidence, camera: Camera) -> float:
        """The depth part of `pose (4, 4)`'s score (`score_and_fit`): how well the frame's depth fits
        it, what the evidence gates judge. It is the score itself when the verifier adds no term."""
        return float(self.score_and_fit(pose, evidence, camera, terms=False)[1][0])

    @property
    def _extra_terms(self) -> bool:
        cfg = self.config
        return cfg.shading > 0 or cfg.prior_rot > 0 or cfg.prior_trans > 0

    def in_region(self, poses: np.ndarray, T_init: np.ndarray) -> np.ndarray:
        """(N,) bool: which of `poses (N, 4, 4)` lie within the refiner's trust region of `T_init`
        (`RefinerConfig.max_rotation_rad`, `max_translation_mm`; everywhere when it is off)."""
        T = torch.from_numpy(np.array(poses, dtype=np.float64)).reshape(-1, 4, 4)
        T0 = torch.from_numpy(np.array(T_init, dtype=np.float64))
        return in_trust_region(T, T0, self._objective_config).numpy()

    def evidence(self, depth: np.ndarray | torch.Tensor, T_init: np.ndarray, frame) -> Evidence:
        """The evidence of `frame` (`register.base.Frame`) with its `depth (H, W)`: the field of view
        is the frame's own `fov_mask`, else (`fov="detect"`) the one detected from its RGB."""
        mask = getattr(frame, "fov_mask", None)
        if mask is None and self.config.fov == "detect" and frame.rgb is not None:
            mask = detect_fov_mask(frame.rgb)
        if mask is not None:
            mask = np.asarray(mask, dtype=bool)
            shape = tuple(np.shape(depth))
            if mask.shape != shape:  # the frame's size differs from the camera's
                mask = resize_mask(mask, shape).numpy()
        return Evidence(depth, np.asarray(T_init, dtype=np.float64), frame.rgb, mask)

    @property
    def same_as_refiner(self) -> bool:
        """True when the score is the refiner's own finest-level loss (no extra term, same size), so
        that the refiner's choice among the poses it visited is already the verifier's."""
        cfg = self.config
        return cfg.shading == 0 and cfg.prior_rot == 0 and cfg.prior_trans == 0 and self.size == self._refiner_size

    def has_evidence(self, evidence: Evidence) -> bool:
        """False for a blank (uniform), black or saturated frame, or a depth with no known pixel
        (checked once per evidence: a frame's decisions ask again)."""
        memo = self._memo_of(evidence)
        if "usable" not in memo:
            memo["usable"] = self._usable(evidence)
        return memo["usable"]

    def masked(self, evidence: Evidence) -> bool:
        """Whether the frame has a field-of-view mask: its evidence's `mask` excludes a pixel, or
        `images.detect_fov_mask` finds a black surround in its RGB (whatever `fov`). Checked once per
        evidence. What `VerifierConfig.masked_max_score` gates."""
        memo = self._memo_of(evidence)
        if "masked" not in memo:
            if evidence.mask is not None:
                memo["masked"] = not bool(np.all(evidence.mask))
            else:
                memo["masked"] = evidence.rgb is not None and detect_fov_mask(evidence.rgb) is not None
        return memo["masked"]

    def _usable(self, evidence: Evidence) -> bool:
        d = np.asarray(evidence.depth, dtype=np.float64)
        if not (np.isfinite(d) & (d > 0)).any():
            return False
        if evidence.rgb is None:
            return True
        grey = np.asarray(evidence.rgb, dtype=np.float64).mean(-1)
        if evidence.mask is not None and evidence.mask.shape == grey.shape:
            grey = grey[evidence.mask]
        if grey.size == 0:
            return False
        cfg = self.config
        dark = np.mean(grey <= cfg.dark_level)
        bright = np.mean(grey >= 255 - cfg.dark_level)
        return bool(grey.std() >= cfg.blank_std and dark < 0.99 and bright < 0.99)

    def decide(self, candidates: np.ndarray | torch.Tensor, evidence: Evidence, camera: Camera,
               known: np.ndarray | None = None, scale: float = float("nan")) -> Decision:
        """Choose among `candidates (N, 4, 4)`, the first of which is the incumbent (`T_init`, or the
        current pose of a loop): the lowest score, if it beats the incumbent's by at least `min_gain`,
        is at most `max_score` (and, with `relative_gate`, at most that share of the frame's score
        `scale`, when finite) and the frame has evidence; else the incumbent. The confidence is
        relative to the incumbent. The gate is `self.max_score`: `VerifierConfig.max_score`, or the
        case's own once `CaseParts.calibrate_gate` has set it. `known (N,)`: scores already computed for this evidence (e.g. the
        refiner's own finest-level losses when `same_as_refiner`, or an earlier decision's), NaN where
        still to be scored; only those are rendered."""
        C = np.asarray(candidates, dtype=np.float64).reshape(-1, 4, 4)
        if not self.has_evidence(evidence):
            return Decision(0, C[0].copy(), np.full(len(C), np.nan), 0.0)
        scores = np.full(len(C), np.nan) if known is None else np.array(known, dtype=np.float64).reshape(len(C))
        self._screen(C, scores, evidence, camera)
        todo = np.isnan(scores)
        if todo.any():
            scores[todo] = self.score(C[todo], evidence, camera)
        if known is not None:
            # known scores come from elsewhere (the refiner's losses, anchored at its own start):
            # the tracker's bound around T_init holds for them too
            scores[~self.in_region(C, evidence.T_init)] = np.inf
        best = int(np.argmin(scores))  # the first minimum: T_init wins ties
        gain = float(scores[0] - scores[best]) if np.isfinite(scores[best]) else 0.0
        if not np.isfinite(scores[0]):
            gain = np.inf if np.isfinite(scores[best]) else 0.0
        relative = self.config.relative_gate is not None and np.isfinite(scale)
        if best == 0 or gain < self.config.min_gain:
            return Decision(0, C[0].copy(), scores, 0.0)
        # the gates judge the depth's fit alone (the score itself when no term is added)
        masked = self.config.masked_max_score is not None and self.masked(evidence)
        if self.config.look_max_score is not None and not masked:
            fit, term = self.gate_terms(C[best], evidence, camera)
        else:
            fit = scores[best] if not self._extra_terms else self.depth_fit(C[best], evidence, camera)
            term = np.inf
        if (not self.config.passes_gates(fit, term, self.max_score, masked)
                or (relative and not fit <= self.config.relative_gate * scale)):
            return Decision(0, C[0].copy(), scores, 0.0)
        return Decision(best, C[best].copy(), scores, float(1.0 - np.exp(-gain / self.config.noise)))

    def _screen(self, C: np.ndarray, scores: np.ndarray, evidence: Evidence, camera: Camera) -> None:
        """With `screen_size`: of the candidates `C (N, 4, 4)` whose `scores (N,)` are still NaN, all
        but the incumbent (index 0) are scored at the screen's width, and all but the best
        `screen_keep` of them set to +inf, in place (the rest stay NaN, to be scored at full size)."""
        cfg = self.config
        todo = np.flatnonzero(np.isnan(scores))
        todo = todo[todo != 0]
        if cfg.screen_size is None or len(todo) <= cfg.screen_keep:
            return
        coarse = self.score(C[todo], evidence, camera, size=cfg.screen_size)
        scores[todo[np.argsort(coarse, kind="stable")[cfg.screen_keep:]]] = np.inf

    def _shading(self, T: torch.Tensor, render, evidence: Evidence, level) -> torch.Tensor:
        """(B,) robust scale-invariant log difference between the predicted irradiance
        `vignette * cos(incidence) / (r^2 + eps^2)` of a point light at the camera centre and the
        frame's linear grey level at the `level`'s camera size (clipped pixels and those outside its
        field of view are unknown). `render`: the depth and faces rendered at `T (B, 4, 4)` for that
        camera (`refiner.Objective.evaluate(keep_render=True)`)."""
        cfg, camera = self.config, level.camera
        linear, known = self._linear_grey(evidence, camera)
        rays = camera.ray_directions(dtype=torch.float32)
        ray_len = torch.linalg.vector_norm(rays, dim=-1)
        n_world = self.scene.renderer.raycaster.face_normals_of(render.tri_id)  # (B, H, W, 3)
        n_cam = n_world @ T[:, None, :3, :3].to(torch.float32)  # rows R^T n
        n_dot_d = n_cam[..., 0] * rays[..., 0] + n_cam[..., 1] * rays[..., 1] + n_cam[..., 2]
        cos = (-n_dot_d / ray_len).clamp_min(0.0)
        r = render.depth.to(torch.float32) * ray_len
        pred = cos / (r.square() + cfg.shading_falloff_mm**2).clamp_min(1e-6)
        if cfg.shading_vignetting > 0:
            pred = pred * vignette(camera, cfg.shading_vignetting)
        valid = render.valid & (cos > 0.05)
        if level.mask is not None:
            valid, known = valid & level.mask, known & level.mask
        # the same robust scale-invariant log comparison as the depth term, on irradiance
        return logdepth_render_loss(pred, valid, linear, known).to(torch.float64)

    def _linear_grey(self, evidence: Evidence, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
        """The frame's linear grey level `(1, H, W)` at `camera`'s size and where it is known (not
        clipped), made once per evidence and camera."""
        memo = self._memo_of(evidence).setdefault("grey", {})
        if camera not in memo:
            img = rgb_to_tensor(np.ascontiguousarray(evidence.rgb))[None].mean(1, keepdim=True)  # (1, 1, H, W)
            img = torch.nn.functional.interpolate(img, size=(camera.height, camera.width), mode="area")[:, 0]
            known = (img > 0.03) & (img < 0.97)
            memo[camera] = (torch.where(known, img.clamp_min(1e-6) ** self.config.gamma, torch.zeros_like(img)), known)
        return memo[camera]
