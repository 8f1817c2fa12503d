"""Where the search misses, and what fixes it (issue 9, session 2), on procedural phantoms only.

    .venv/bin/python benchmarks/bench_search.py --bench DIR --part diagnose [--levels hard] [--pairs N]
    .venv/bin/python benchmarks/bench_search.py --bench DIR --part sweep --configs a,b [--depths oracle,estimate]
    .venv/bin/python benchmarks/bench_search.py --bench DIR --part latency [--methods a,b] [--poses RUN.npz]
    .venv/bin/python benchmarks/bench_search.py --bench DIR --part none --compare A.npz B.npz

(diagnose) With the true depth, per pair of the chosen levels, follows the search of `diffrend-oracle`
    stage by stage and names the first stage that loses the truth:
      candidates   no hypothesis within 1.5 mm & 0.2 rad of the truth (not in the basin)
      kept         one is, but none of the kept hypotheses is (coarse scoring / kept set)
      lm           a kept one is, but LM from it does not end within 1 mm & 0.05 rad (convergence)
      chains       LM from a kept one would end precise, but the refiner drops it (keep_starts)
      pick         a visited pose is precise but the refiner picks another (the final pick)
      gate         the refiner's result is precise but the verifier keeps T_init
(sweep) The share within 1 mm & 0.05 rad per level, mean errors and the share made worse than T_init
    (> 1 mm or > 0.05 rad) of `diffrend-best`/`diffrend-oracle` under named search settings (`CONFIGS`).
(latency) Per-frame wall time and each stage's median of the registered methods, one torch thread
    (`bronchopt+overlap`: the pipeline with `PipelineConfig.overlap`, a second thread for the depth
    estimate and the hypotheses, i.e. two cores; `+current` / `+head`: `PipelineConfig.anchor`;
    `+other` / `+noother`: `PipelineConfig.other_start`; `+keepN`: the refiner's `keep_starts`;
    `+stepsN`: `PipelineConfig.pose_steps`; `+shadingW`: the verifier's shading weight; `+screenS_K`:
    its coarse screen, `screen_size` S and `screen_keep` K, `+screen0` off; `+polishN`:
    `PipelineConfig.polish` with N steps, `+polish0` off, `+polishNflat`: N steps without the pivot
    turns, e.g. `+polish6flat`, session 18's polish);
    `--poses` keeps the registered poses, and `--compare` gives the largest pose difference between
    two such runs (the same pairs): a pure-engineering change must leave it at float noise.
Raw lines are appended to benchmarks/results/search.txt.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import spread_evenly
from bronchopt.eval.metrics import rotation_error_rad, translation_error_mm
from bronchopt.images import detect_fov_mask
from bronchopt.register.base import Frame
from bronchopt.register.diffrend import VARIANTS, DiffRendMethod
from bronchopt.register.hypotheses import HypothesisConfig
from bronchopt.register.verify import Evidence, VerifierConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LEVELS = ("easy", "medium", "hard")


def _err(T, T_gt) -> tuple[float, float]:
    return translation_error_mm(T, T_gt), rotation_error_rad(T, T_gt)


def _precise(T, T_gt) -> bool:
    t, r = _err(T, T_gt)
    return t <= 1.0 and r <= 0.05


def _near(T, T_gt, mm=1.5, rad=0.2) -> bool:
    t, r = _err(T, T_gt)
    return t <= mm and r <= rad


def _pairs(ds, n: int, levels) -> list:
    out = []
    for level in levels:
        out += spread_evenly([p for p in ds.pairs() if p.level == level], n // len(levels))
    return out


def _frame(case, pair, oracle: bool) -> Frame:
    return Frame(case=case.name, frame_id=pair.frame_id, rgb=case.image(pair.frame_id),
                 true_depth=case.depth(pair.frame_id) if oracle else None)


def diagnose(ds, pairs, method: DiffRendMethod, lines: list[str]) -> None:
    stages = Counter()
    for pair in pairs:
        case = ds.cases[pair.case]
        anatomy = case.anatomy()
        T_gt = np.asarray(case.poses[pair.frame_id])
        T0 = np.asarray(pair.T_init, dtype=np.float64)
        frame = _frame(case, pair, True)
        parts, _ = method.parts_for(anatomy)
        ev = Evidence(method.depth(frame, case.camera), T0, frame.rgb)
        hyp = parts.hypotheses
        C = hyp.candidates(T0)
        near = np.array([_near(T, T_gt) for T in C], dtype=bool) if len(C) else np.zeros(0, bool)
        scores = parts.verifier.score(C, ev, case.camera, size=hyp.config.coarse_size) if len(C) else np.zeros(0)
        kept = hyp.select(C, scores) if len(C) else np.zeros((0, 4, 4))
        kept_near = [K for K in kept if _near(K, T_gt)]
        rank_near = int(np.min(np.argsort(np.argsort(scores))[near])) if near.any() else -1
        # LM from each kept hypothesis alone (the refiner's schedule, one start, no rotations)
        solo = parts.refiner.config.with_(start_angles_rad=())
        from bronchopt.register.refiner import Refiner

        r_solo = Refiner(parts.refiner.renderer, anatomy.sdf, solo)
        solo_ok = [_precise(r_solo.refine(K, ev.depth, case.camera).pose, T_gt) for K in kept]
        res = parts.refiner.refine(T0, ev.depth, case.camera, starts=kept if len(kept) else None)
        visited_ok = any(_precise(T, T_gt) for T in res.trajectory)
        result_ok = _precise(res.pose, T_gt)
        out = method.register(frame, anatomy, T0, case.camera)
        final_ok = _precise(out.pose, T_gt)
        s_gt, s_res = parts.verifier.score(np.stack([T_gt, res.pose]), ev, case.camera)
        if final_ok:
            stage = "ok"
        elif not near.any():
            stage = "candidates"
        elif not kept_near:
            stage = "kept"
        elif not any(solo_ok):
            stage = "lm"
        elif not visited_ok:
            stage = "chains"
        elif not result_ok:
            stage = "pick"
        else:
            stage = "gate"
        stages[stage] += 1
        t0_, r0_ = _err(T0, T_gt)
        t, r = _err(out.pose, T_gt)
        lines.append(f"  {pair.case} {pair.pair_id:>5} {pair.level:6s} init {t0_:.2f}/{r0_:.3f} -> {t:.2f}/{r:.3f} "
                     f"cands {len(C)} near {int(near.sum())} rank_near {rank_near} kept {len(kept)} "
                     f"kept_near {len(kept_near)} solo_ok {sum(solo_ok)} visited_ok {int(visited_ok)} "
                     f"s_gt {s_gt:.5f} s_res {s_res:.5f} -> {stage}")
        print(lines[-1], flush=True)
    lines.append("  stages: " + ", ".join(f"{k} {v}" for k, v in stages.most_common()))
    print(lines[-1], flush=True)


CONFIGS: dict[str, dict] = {
    "default": {},
    "ks3": {"refiner": dict(keep_starts=3)},
    "ks5": {"refiner": dict(keep_starts=5)},
    "noprior": {"refiner": dict(prior_rot=0.0)},
    "ks3-noprior": {"refiner": dict(keep_starts=3, prior_rot=0.0)},
    "ks5-noprior": {"refiner": dict(keep_starts=5, prior_rot=0.0)},
    "prior.01": {"refiner": dict(prior_rot=0.01)},
    "ks3-prior.01": {"refiner": dict(keep_starts=3, prior_rot=0.01)},
    "prior.003": {"refiner": dict(prior_rot=0.003)},
    "prior.02": {"refiner": dict(prior_rot=0.02)},
    "prior.03": {"refiner": dict(prior_rot=0.03)},
    "ks2-prior.01": {"refiner": dict(keep_starts=2, prior_rot=0.01)},
    "steps-3-7-8": {"refiner": dict(steps=(3, 7, 8))},
    "ks3-steps-3-7-8": {"refiner": dict(keep_starts=3, steps=(3, 7, 8))},
    "visited": {"refiner": dict(select="visited")},
    "c16": {"hypotheses": dict(coarse_size=16)},
    "angles-none": {"refiner": dict(start_angles_rad=())},
    "angles-.25": {"refiner": dict(start_angles_rad=(0.25,))},
    "bronchopt": {"pipeline": {}},
    "bronchopt-1step": {"pipeline": dict(pose_steps=1)},
    "bronchopt-0step": {"pipeline": dict(pose_steps=0)},
    "fov-detect": {"verifier": dict(fov="detect")},
    "nogate": {"verifier": dict(max_score=float("inf"))},
}
"""name -> overrides: `refiner`, `hypotheses`, `verifier` dicts of field changes."""


def make(name: str, depth: str):
    over = CONFIGS[name]
    if "pipeline" in over:  # the full method (`bronchopt`) with pipeline overrides
        from bronchopt.register.pipeline import VARIANTS as PIPELINES, shipped_pipeline

        return shipped_pipeline(**{**PIPELINES["bronchopt"], "depth": depth, **over["pipeline"]})
    base = VARIANTS["diffrend-oracle" if depth == "oracle" else "diffrend-best"]
    return DiffRendMethod(config=base["config"].with_(**over.get("refiner", {})), depth=depth,
                          hypotheses=HypothesisConfig(**{**HypothesisConfig().__dict__, **over.get("hypotheses", {})}),
                          verifier=VerifierConfig(**{**VerifierConfig().__dict__, **over.get("verifier", {})}))


def sweep(ds, pairs, names, depths, lines: list[str]) -> None:
    for name in names:
        for depth in depths:
            method = make(name, depth)
            rows, walls = [], []
            for pair in pairs:
                case = ds.cases[pair.case]
                T_gt = np.asarray(case.poses[pair.frame_id])
                t0 = time.perf_counter()
                res = method.register(_frame(case, pair, depth == "oracle"), case.anatomy(), pair.T_init, case.camera)
                walls.append(time.perf_counter() - t0 - res.timings.get("setup_s", 0.0))
                t, r = _err(res.pose, T_gt)
                t0_, r0_ = _err(pair.T_init, T_gt)
                rows.append((pair.level, t, r, t <= 1.0 and r <= 0.05, (t > t0_ + 1.0) or (r > r0_ + 0.05),
                             detect_fov_mask(case.image(pair.frame_id)) is not None))
            cells = []
            for level in LEVELS + ("all", "fov"):  # fov: the frames with a detected field-of-view mask
                sel = [x for x in rows if level == "all" or x[0] == level or (level == "fov" and x[5])]
                if not sel:
                    continue
                cells.append(f"{level}{len(sel) if level == 'fov' else ''} p{100 * np.mean([x[3] for x in sel]):3.0f}% {np.mean([x[1] for x in sel]):.2f}/"
                             f"{np.mean([x[2] for x in sel]):.3f} w{100 * np.mean([x[4] for x in sel]):.1f}%")
            lines.append(f"  {name:24s} {depth:8s} " + " | ".join(cells)
                         + f" | median {1e3 * np.median(walls[1:] or walls):.0f} ms")
            print(lines[-1], flush=True)


def time_frame(method, frame: Frame, case, T_init, camera, walls: list, stages: dict, keep: bool = True):
    """`method.register(frame, case, T_init, camera)`; when `keep`, its wall time (per-case setup
    excluded) joins `walls` and each stage's seconds join `stages[stage]`."""
    t0 = time.perf_counter()
    res = method.register(frame, case, T_init, camera)
    wall = time.perf_counter() - t0 - res.timings.get("setup_s", 0.0)
    if keep:
        walls.append(wall)
        for k, v in res.timings.items():
            if k != "setup_s":
                stages.setdefault(k, []).append(v)
    return res


def stage_summary(walls: list, stages: dict) -> tuple[float, str]:
    """(median seconds per frame, "stage median ms (share of the median frame %), ...")."""
    med = float(np.median(walls))
    return med, ", ".join(f"{k[:-2]} {1e3 * np.median(v):.0f} ms ({100 * np.median(v) / med:.0f} %)"
                          for k, v in stages.items())


def latency(ds, pairs, names: list[str], lines: list[str], poses: Path | None = None) -> None:
    """Per-frame wall time (median, per-case setup and the first frame excluded) of the registered
    methods `names`, one torch thread, with each stage's median and share of the median frame.
    `poses`: also write every registered pose and confidence there (`.npz`, keys `NAME/pose`
    (N, 4, 4), `NAME/confidence` (N,), `NAME/wall_s` (N - 1,)), to check that a pure-engineering
    change left the decisions as they were (`--compare`)."""
    from bronchopt.register.base import make_method

    out = {}
    for name in names:
        base, *extras = name.split("+")
        method = make_method(base)
        for extra in extras:
            if extra == "overlap":  # `PipelineConfig.overlap`: the evidence on a second thread (2 cores)
                method.config = replace(method.config, overlap=True)
            elif extra in ("current", "head"):  # `PipelineConfig.anchor`
                method.config = replace(method.config, anchor=extra)
            elif extra in ("other", "noother"):  # `PipelineConfig.other_start`
                method.config = replace(method.config, other_start=extra == "other")
            elif extra.startswith("steps"):  # `PipelineConfig.pose_steps`, e.g. +steps3
                method.config = replace(method.config, pose_steps=int(extra[5:]))
            elif extra.startswith("shading"):  # the verifier's `shading` weight, e.g. +shading0
                w = float(extra[7:])
                if hasattr(method, "verifier"):  # a DiffRend method
                    method.verifier = replace(method.verifier, shading=w)
                else:
                    method.config = replace(method.config, verifier=replace(method.config.verifier, shading=w))
            elif extra.startswith("screen"):  # the verifier's coarse screen, e.g. +screen24_8 (+screen0: off)
                size, _, keep = extra[6:].partition("_")
                changes = dict(screen_size=int(size) or None, **({"screen_keep": int(keep)} if keep else {}))
                if hasattr(method, "verifier"):
                    method.verifier = replace(method.verifier, **changes)
                else:
                    method.config = replace(method.config, verifier=replace(method.config.verifier, **changes))
            elif extra.startswith("polish"):  # `PipelineConfig.polish`'s steps, e.g. +polish0 (off), +polish6flat
                from bronchopt.register.polish import PolishConfig

                flat = extra.endswith("flat")
                n = int(extra[6:len(extra) - 4 * flat])
                polish = PolishConfig(steps=n, **({"pivots_mm": ()} if flat else {})) if n else None
                method.config = replace(method.config, polish=polish)
            elif extra.startswith("keep"):  # the refiner's `keep_starts`, e.g. +keep1
                method.config = replace(method.config, refiner=replace(method.config.refiner,
                                                                       keep_starts=int(extra[4:])))
            elif extra == "ctr":  # the pipeline's depth from the shipped network alone (before session 21's router)
                from bronchopt.register.diffrend import DepthSource

                method.depth = DepthSource("estimate", packaged="shading")
            else:
                raise SystemExit(f"unknown method suffix +{extra} (known: +overlap, +current, +head, +other, +noother, "
                                 "+keepN, +stepsN, +shadingW, +screenS_K, +polishN, +polishNflat, +ctr)")
        walls, stages, results = [], {}, []
        for i, pair in enumerate(pairs):
            case = ds.cases[pair.case]
            frame = Frame(case.name, pair.frame_id, case.image(pair.frame_id))
            results.append(time_frame(method, frame, case.anatomy(), pair.T_init, case.camera, walls, stages,
                                      keep=i > 0))
        med, st = stage_summary(walls, stages)
        lines.append(f"  {name:16s} median {1e3 * med:.0f} ms/frame, mean {1e3 * np.mean(walls):.0f}; stage medians: {st}")
        print(lines[-1], flush=True)
        out[f"{name}/pose"] = np.stack([r.pose for r in results])
        out[f"{name}/confidence"] = np.array([r.confidence for r in results])
        out[f"{name}/wall_s"] = np.array(walls)
    if poses is not None:
        poses.parent.mkdir(parents=True, exist_ok=True)
        np.savez(poses, **out)


def compare_poses(a: Path, b: Path, ds, pairs, lines: list[str]) -> None:
    """The largest difference between the poses of two `--poses` files of the same pairs, per method:
    translation (mm) and rotation (rad), the confidences, and the pairs whose decision differs
    (kept T_init in one run, moved in the other)."""
    A, B = np.load(a), np.load(b)
    T0 = np.stack([np.asarray(p.T_init, dtype=np.float64) for p in pairs])
    for key in sorted(k for k in A.files if k.endswith("/pose") and k in B.files):
        name = key[: -len("/pose")]
        Pa, Pb = A[key], B[key]
        dt = max(translation_error_mm(x, y) for x, y in zip(Pa, Pb))
        dr = max(rotation_error_rad(x, y) for x, y in zip(Pa, Pb))
        dc = float(np.nanmax(np.abs(A[f"{name}/confidence"] - B[f"{name}/confidence"]))) if len(Pa) else 0.0
        kept_a = np.all(np.isclose(Pa, T0[: len(Pa)], atol=0, rtol=0), axis=(1, 2))
        kept_b = np.all(np.isclose(Pb, T0[: len(Pb)], atol=0, rtol=0), axis=(1, 2))
        lines.append(f"  {name:16s} {len(Pa)} pairs: max |dt| {dt:.2e} mm, max |dR| {dr:.2e} rad, max |dconf| "
                     f"{dc:.2e}; T_init kept {int(kept_a.sum())} / {int(kept_b.sum())}, decisions differ on "
                     f"{int((kept_a != kept_b).sum())}")
        print(lines[-1], flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bench", type=Path, required=True, help="a phantom benchmark dataset")
    parser.add_argument("--part", default="diagnose")
    parser.add_argument("--levels", default="hard")
    parser.add_argument("--pairs", type=int, default=40)
    parser.add_argument("--configs", default="default")
    parser.add_argument("--methods", default="diffrend-best,bronchopt", help="(latency) methods")
    parser.add_argument("--depths", default="oracle,estimate")
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks" / "results" / "search.txt")
    parser.add_argument("--poses", type=Path, default=None, help="(latency) write the registered poses here (.npz)")
    parser.add_argument("--compare", type=Path, nargs=2, default=None, metavar=("A", "B"),
                        help="(compare) the largest pose differences between two --poses files")
    args = parser.parse_args()
    torch.set_num_threads(1)
    ds = load_dataset(args.bench)
    pairs = _pairs(ds, args.pairs, args.levels.split(","))
    lines = machine_lines() + [f"pairs: {len(pairs)} ({args.levels}) of {args.bench}"]
    if "diagnose" in args.part:
        lines.append("(diagnose) diffrend-oracle, true depth")
        diagnose(ds, pairs, make("default", "oracle"), lines)
    if "sweep" in args.part:
        lines.append("(sweep) p = within 1 mm & 0.05 rad, mean trans mm/rot rad, w = worse than T_init")
        sweep(ds, pairs, args.configs.split(","), args.depths.split(","), lines)
    if "latency" in args.part:
        lines.append("(latency) 1 torch thread, estimated depth, per-case setup excluded")
        latency(ds, pairs, args.methods.split(","), lines, args.poses)
    if args.compare:
        lines.append(f"(compare) {args.compare[0]} vs {args.compare[1]}")
        compare_poses(*args.compare, ds, pairs, lines)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    with open(args.output, "a") as f:
        f.write("\n".join(lines) + "\n\n")


if __name__ == "__main__":
    main()
