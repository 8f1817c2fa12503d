"""Shipped methods with candidate weights, for choosing weights on phantoms (`evaluate --method`).

    BRONCHOPT_DEPTH_NET=PATH BRONCHOPT_MAX_SCORE=0.005 PYTHONPATH=benchmarks \
        .venv/bin/bronchopt evaluate DATASET --method candidates:diffrend_best --out RESULTS
    BRONCHOPT_WEIGHTS_DIR=DIR PYTHONPATH=benchmarks \
        .venv/bin/bronchopt evaluate DATASET --method candidates:bronchopt --out RESULTS
    BRONCHOPT_DEPTH_NET=PATH PYTHONPATH=benchmarks \
        .venv/bin/bronchopt track SEQ --method candidates:track_refiner --out RESULTS

`BRONCHOPT_DEPTH_NET`: a `depth_net.pt` (default: the shipped one); `BRONCHOPT_DEPTH_TTA`: its
test-time augmentation (`models.depth_net.TTA_ELEMENTS`; default `DEFAULT_TTA`);
`BRONCHOPT_DEPTH_ENSEMBLE`: instead, a `DepthEnsemble` written `PATH:K,K+PATH:K,K` (each network with
its own dihedral elements, e.g. `a.pt:0,2+b.pt:1,3`; an empty PATH is the shipped `depth_net.pt`, which is session 10's ctr since then and was ct3,
`benchmarks/weights/depth_net_s5_ct3.pt`, before); `BRONCHOPT_DEPTH_FALLBACK`: instead, `PATH:TAU`, a `DepthFallback` from the shipped estimator to
the network PATH (its own four turns) where the shipped one's turns disagree by more than TAU; `BRONCHOPT_DEPTH_ROUTER`:
instead, `PATH:TAU`, a `DepthRouter` from the shipped network (four turns) to the network PATH (four turns)
where a one-pass probe of PATH lies more than SI TAU from the shipped estimate (session 20), with
`BRONCHOPT_DEPTH_ROUTER_KEEP_MASKED=1` keeping the shipped estimate on frames with a field-of-view mask
(session 21; since session 22 `bronchopt` then registers such frames twice, `PipelineConfig.masked`:
`BRONCHOPT_PIPELINE='{"masked": "keep"}'` is session 21's route2m); `BRONCHOPT_FOV`: the verifier's
`fov` (`off` / `detect`); `BRONCHOPT_MAX_SCORE`: the
verifier's `max_score` (default: `VerifierConfig`'s; `inf`: off); `BRONCHOPT_RELATIVE_GATE`: its
`relative_gate`; `BRONCHOPT_CASE_GATE`: its `case_gate` (`none`: off); `BRONCHOPT_VERIFIER`: JSON
`VerifierConfig` fields (after the others), e.g. `{"shading": 0.3}`; `BRONCHOPT_WEIGHTS_DIR`: a folder holding the
encoder and pose-head files under their shipped names (default: the package's); `BRONCHOPT_POSE_STEPS`:
the pose head's steps per round (default: the shipped `pipeline.POSEOPT_STEPS`, 2 since session 14; the
head's own 3 before); `BRONCHOPT_REFINER`: JSON `RefinerConfig`
fields that replace `diffrend-best`'s (`RefinerConfig.search()`'s) and `bronchopt`'s
(`pipeline.pipeline_refiner()`'s), e.g. `{"contrast_fit": 0.15}`; `BRONCHOPT_PIPELINE`: JSON
`PipelineConfig` fields of `bronchopt` (e.g. `{"anchor": "current"}`; `{"polish": {}}`: the polish
with `PolishConfig`'s defaults, `{"polish": null}`: off). Everything else is the shipped
`diffrend-best` / `bronchopt` / `track-refiner`.
"""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

from bronchopt.models.checkpoint import WEIGHTS_DIR
from bronchopt.models.depth_net import load_depth_estimator
from bronchopt.register import pipeline
from bronchopt.register.diffrend import VARIANTS, DiffRendMethod
from bronchopt.register.verify import VerifierConfig


def _verifier(base: VerifierConfig) -> VerifierConfig:
    """The method's shipped verifier `base` with the environment's changes (see the module docstring)."""
    gate, relative = os.environ.get("BRONCHOPT_MAX_SCORE"), os.environ.get("BRONCHOPT_RELATIVE_GATE")
    changes = {} if gate is None else {"max_score": float(gate)}
    if os.environ.get("BRONCHOPT_FOV"):
        changes["fov"] = os.environ["BRONCHOPT_FOV"]
    if relative is not None:
        changes["relative_gate"] = float(relative)
    case_gate = os.environ.get("BRONCHOPT_CASE_GATE")
    if case_gate is not None:
        changes["case_gate"] = None if case_gate.lower() == "none" else float(case_gate)
    changes.update(json.loads(os.environ.get("BRONCHOPT_VERIFIER") or "{}"))
    return replace(base, **changes)


def ensemble_from_spec(spec: str):
    """A `DepthEnsemble` from `PATH:K,K+PATH:K,K` (an empty PATH: the shipped network)."""
    from bronchopt.models.depth_net import depth_ensemble

    return depth_ensemble(_members(spec))


def _members(spec: str) -> list[tuple[str | None, tuple[int, ...]]]:
    """`PATH:K,K+PATH:K,K` -> [(path or None, elements)] (an empty PATH: the shipped network)."""
    parts = [part.rpartition(":") for part in spec.split("+")]
    return [(path or None, tuple(int(k) for k in ks.split(","))) for path, _, ks in parts]


def _estimator():
    """The environment's depth network and test-time augmentation (see the module docstring)."""
    from bronchopt.models.depth_net import DepthFallback, DepthRouter

    ensemble, fallback = os.environ.get("BRONCHOPT_DEPTH_ENSEMBLE"), os.environ.get("BRONCHOPT_DEPTH_FALLBACK")
    router = os.environ.get("BRONCHOPT_DEPTH_ROUTER")
    if router:
        path, _, tau = router.rpartition(":")
        keep = os.environ.get("BRONCHOPT_DEPTH_ROUTER_KEEP_MASKED", "0") == "1"
        return DepthRouter(load_depth_estimator(None, 4), load_depth_estimator(path, 4), float(tau), keep_masked=keep)
    if fallback:
        path, _, tau = fallback.rpartition(":")
        primary = load_depth_estimator(None)
        return DepthFallback(primary, load_depth_estimator(path), float(tau))
    if ensemble:
        return ensemble_from_spec(ensemble)
    tta = os.environ.get("BRONCHOPT_DEPTH_TTA")
    return load_depth_estimator(os.environ.get("BRONCHOPT_DEPTH_NET") or None, None if tta is None else int(tta))


def _refiner_overrides() -> dict:
    """`BRONCHOPT_REFINER`: JSON `RefinerConfig` fields that replace the method's own (lists become tuples)."""
    text = os.environ.get("BRONCHOPT_REFINER")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(text).items()} if text else {}


def diffrend_best() -> DiffRendMethod:
    """`diffrend-best` with the environment's depth network, gate and refiner settings (see the module docstring)."""
    args = dict(VARIANTS["diffrend-best"])
    args["config"] = replace(args["config"], **_refiner_overrides())
    args["verifier"] = _verifier(args.get("verifier", VerifierConfig()))
    return DiffRendMethod(**args, estimator=_estimator())


def bronchopt() -> pipeline.BronchOptPipeline:
    """`bronchopt` with the environment's encoder / pose-head folder, depth network and gate (see the
    module docstring). Before session 13 it ignored the depth variables; without one it reads depth as
    the shipped `bronchopt` does (since session 21 the router, `models.depth_net.load_looks_router`)."""
    weights = Path(os.environ.get("BRONCHOPT_WEIGHTS_DIR") or WEIGHTS_DIR)
    steps = os.environ.get("BRONCHOPT_POSE_STEPS")
    changes = json.loads(os.environ.get("BRONCHOPT_PIPELINE") or "{}")
    if isinstance(changes.get("polish"), dict):  # session 18: {"polish": {"steps": 6}}
        from bronchopt.register.polish import PolishConfig

        changes["polish"] = PolishConfig(**changes["polish"])
    if os.environ.get("BRONCHOPT_REFINER"):
        changes["refiner"] = pipeline.pipeline_refiner(**_refiner_overrides())
    depth_env = any(os.environ.get(k) for k in ("BRONCHOPT_DEPTH_NET", "BRONCHOPT_DEPTH_TTA", "BRONCHOPT_DEPTH_ENSEMBLE",
                                                "BRONCHOPT_DEPTH_FALLBACK", "BRONCHOPT_DEPTH_ROUTER"))
    if steps is not None:
        changes["pose_steps"] = int(steps)
    return pipeline.shipped_pipeline(**{**pipeline.VARIANTS["bronchopt"], **changes}, weights=weights,
                                     estimator=_estimator() if depth_env else None,
                                     verifier=_verifier(pipeline.PipelineConfig().verifier))


def track_refiner() -> DiffRendMethod:
    """`track-refiner` (the tracking default) with the environment's depth network (see the module docstring)."""
    from bronchopt.register.tracking import track_refiner as shipped_track_refiner

    return shipped_track_refiner(estimator=_estimator())
