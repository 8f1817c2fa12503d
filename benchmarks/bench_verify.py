"""The verifier, the anatomy-aware hypotheses and the closed loop on procedural phantoms (issue 9).

    .venv/bin/python benchmarks/bench_verify.py --phantom-bench DIR [--pairs N] [--part ranking,basin,...]

Every setting here is chosen on phantoms (never on ATM_001). The phantom benchmark is two "deep"
phantoms (`generate_phantom(S, PhantomConfig(generations=10, min_diameter_mm=1.0, trachea_diameter_mm=
(13, 16), wall_irregularity=0.08))`, S = 206, 207), `prepare_case`, and `make_dataset(..., mode=
"benchmark", seed=17, pairs_per_case=60, balanced=True)`; the first `--pairs` pairs spread evenly
over the levels are used.

(ranking) How often the verifier ranks the true pose above the best wrong candidate (a pose > 1 mm or
    > 0.05 rad from the truth: T_init, every pose the refiner visited from T_init's starts and from the
    hypotheses), with the true and the estimated depth, for each candidate verifier term.
(loop) The closed loop `bronchopt` with k = 1, 2, 3 rounds (verifier-gated), estimated depth.
(atm) Per-level tables from `bronchopt evaluate` results on ATM_001 (evaluation only).
(blank) Blank frames and latency per stage of diffrend-best and bronchopt (given dataset).
(basin) The basin study: share of pairs within 1 mm & 0.05 rad per level, mean errors and the share
    made worse than T_init, with the true and the estimated depth, for each hypothesis family.
Results go to benchmarks/results/verify.txt (one block per part, appended).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import spread_evenly
from bronchopt.eval.metrics import rotation_error_rad, translation_error_mm
from bronchopt.register.base import Frame
from bronchopt.register.diffrend import DiffRendMethod
from bronchopt.register.hypotheses import HypothesisConfig
from bronchopt.register.refiner import RefinerConfig
from bronchopt.register.verify import Evidence, Verifier, VerifierConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_search import stage_summary, time_frame  # noqa: E402
from common import machine_lines  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LEVELS = ("easy", "medium", "hard")


def _pairs(ds, n: int):
    pairs = []
    for level in LEVELS:
        pairs += spread_evenly([p for p in ds.pairs() if p.level == level], n // 3)
    return pairs


def _errors(T, T_gt) -> tuple[float, float]:
    return translation_error_mm(T, T_gt), rotation_error_rad(T, T_gt)


def _precise(t, r) -> bool:
    return t <= 1.0 and r <= 0.05


def _frame(case, pair, true: bool) -> Frame:
    return Frame(case=case.name, frame_id=pair.frame_id, rgb=case.image(pair.frame_id),
                 true_depth=case.depth(pair.frame_id) if true else None)


def families() -> dict[str, tuple[HypothesisConfig | None, VerifierConfig, dict]]:
    """label -> (hypotheses, verifier, refiner overrides)."""
    base, v = HypothesisConfig(), VerifierConfig()
    return {
        "rotations about T_init's centre only (before)": (None, v, {}),
        "+ centres, tangent axis (default)": (base, v, {}),
        "+ centres, T_init's axis": (HypothesisConfig(axes=("init",)), v, {}),
        "+ centres, both axes": (HypothesisConfig(axes=("tangent", "init")), v, {}),
        "+ centres, tangent, 1 roll": (HypothesisConfig(rolls_rad=(0.0,)), v, {}),
        "+ centres, tangent, radius 5 mm": (HypothesisConfig(radius_mm=5.0), v, {}),
        "+ centres, tangent, 3 chains past 24 px": (base, v, dict(keep_starts=3)),
        "+ centres, tangent, 7 rolls": (HypothesisConfig(rolls_rad=(-0.6, -0.4, -0.2, 0.0, 0.2, 0.4, 0.6)), v, {}),
        "+ centres, tangent, 7 rolls, 3 chains": (HypothesisConfig(rolls_rad=(-0.6, -0.4, -0.2, 0.0, 0.2, 0.4, 0.6)),
                                                  v, dict(keep_starts=3)),
        "+ centres, tangent, verifier + shading 1.0": (base, VerifierConfig(shading=1.0), {}),
        "+ centres, tangent, verifier + shading 0.3": (base, VerifierConfig(shading=0.3), {}),
    }


def _row(ds, pairs, method, oracle: bool, gains: list | None = None) -> tuple[list, float, dict]:
    """Per pair (level, trans, rot, precise, worse than T_init); with `gains`, also appends per pair
    (score gain of the result over T_init, precise, worse) for the min_gain sweep (not timed)."""
    rows, stages, wall = [], {}, 0.0
    for pair in pairs:
        case = ds.cases[pair.case]
        T_gt = case.poses[pair.frame_id]
        frame = _frame(case, pair, oracle)
        t0 = time.perf_counter()
        res = method.register(frame, case.anatomy(), pair.T_init, case.camera)
        wall += time.perf_counter() - t0
        t, r = _errors(res.pose, T_gt)
        t0_, r0_ = _errors(pair.T_init, T_gt)
        rows.append((pair.level, t, r, _precise(t, r), (t > t0_ + 1.0) or (r > r0_ + 0.05)))
        if gains is not None:
            parts, _ = method.parts_for(case.anatomy())
            ev = Evidence(method.depth(frame, case.camera), np.asarray(pair.T_init), frame.rgb)
            sc = parts.verifier.score(np.stack([pair.T_init, res.pose]), ev, case.camera)
            gains.append((float(sc[0] - sc[1]), rows[-1][3], rows[-1][4], _precise(t0_, r0_)))
        for k, v in res.timings.items():
            if k != "setup_s":
                stages.setdefault(k, []).append(v)
    return rows, 1e3 * wall / len(pairs), stages


def _cells(rows) -> str:
    cells = []
    for level in LEVELS + ("all",):
        sel = [x for x in rows if level == "all" or x[0] == level]
        cells.append(f"{level} {100 * np.mean([x[3] for x in sel]):3.0f}% {np.mean([x[1] for x in sel]):.2f}/"
                     f"{np.mean([x[2] for x in sel]):.3f} w{100 * np.mean([x[4] for x in sel]):.0f}%")
    return " | ".join(cells)


def basin(ds, pairs, refiner: RefinerConfig, lines: list[str], which: list[str] | None = None,
          depths=("oracle", "estimate")) -> None:
    lines.append("(basin) share within 1 mm & 0.05 rad per level, mean trans mm/rot rad, w = share worse than "
                 f"T_init (by > 1 mm or > 0.05 rad); refiner keep_starts={refiner.keep_starts}")
    for name, (hyp, vcfg, over) in families().items():
        if which and not any(w in name for w in which):
            continue
        for depth in depths:
            gains = [] if depth == "estimate" else None
            method = DiffRendMethod(refiner.with_(**over), depth=depth, hypotheses=hyp, verifier=vcfg)
            rows, ms, _ = _row(ds, pairs, method, depth == "oracle", gains)
            lines.append(f"  {name:48s} {depth:8s} {_cells(rows)} | {ms:.0f} ms/pair")
            print(lines[-1], flush=True)
            if gains:
                g = np.array(gains, dtype=float)
                sweep = []
                for m in (0.0, 0.002, 0.005, 0.01, 0.02):
                    move = g[:, 0] > m  # below min_gain the method keeps T_init
                    precise = np.where(move, g[:, 1], g[:, 3]).mean()
                    worse = np.where(move, g[:, 2], 0.0).mean()
                    sweep.append(f"min_gain {m}: precise {100 * precise:.0f}% worse {100 * worse:.0f}%")
                lines.append("      " + "; ".join(sweep))
                print(lines[-1], flush=True)


def loop(ds, pairs, hyp: HypothesisConfig | None, lines: list[str], rounds=(1, 2, 3)) -> None:
    from bronchopt.register.pipeline import shipped_pipeline

    lines.append(f"(loop) bronchopt with k rounds (estimated depth; hypotheses {'on' if hyp else 'off'}); "
                 "columns as in (basin); stage medians ms")
    for k in rounds:
        method = shipped_pipeline("tuned", "poseopt", True, rounds=k, hypotheses=hyp)
        rows, ms, stages = _row(ds, pairs, method, False)
        st = ", ".join(f"{s[:-2]} {1e3 * np.median(v):.0f}" for s, v in stages.items())
        lines.append(f"  k={k} {_cells(rows)} | {ms:.0f} ms/pair | {st}")
        print(lines[-1], flush=True)


def verifier_terms() -> dict[str, VerifierConfig]:
    return {
        "depth + SDF (base)": VerifierConfig(),
        "+ prior 0.1 rad^-2": VerifierConfig(prior_rot=0.1),
        "+ prior 0.01 mm^-2": VerifierConfig(prior_trans=0.01),
        "+ shading 0.3": VerifierConfig(shading=0.3),
        "+ shading 1.0": VerifierConfig(shading=1.0),
    }


def ranking(ds, pairs, refiner: RefinerConfig, lines: list[str]) -> None:
    lines.append("(ranking) share of pairs where the verifier scores the true pose below every wrong candidate "
                 "(> 1 mm or > 0.05 rad), per level")
    for depth in ("oracle", "estimate"):
        method = DiffRendMethod(refiner.with_(keep_starts=0), depth=depth, hypotheses=HypothesisConfig())
        wins = {name: [] for name in verifier_terms()}
        for pair in pairs:
            case = ds.cases[pair.case]
            anatomy = case.anatomy()
            T_gt = case.poses[pair.frame_id]
            frame = _frame(case, pair, depth == "oracle")
            parts, _ = method.parts_for(anatomy)
            target = method.depth(frame, case.camera)
            evidence = Evidence(target, np.asarray(pair.T_init), frame.rgb)
            traj = parts.refine(evidence, case.camera).trajectory
            wrong = [T for T in traj if not _precise(*_errors(T, T_gt))]
            wrong = np.stack([np.asarray(pair.T_init)] + wrong[:: max(1, len(wrong) // 150)])
            for name, vcfg in verifier_terms().items():
                v = Verifier(parts.refiner.scene, refiner, vcfg)
                s = v.score(np.concatenate([T_gt[None], wrong]), evidence, case.camera)
                wins[name].append((pair.level, bool(s[0] < s[1:].min())))
        for name, w in wins.items():
            cells = [f"{lv} {100 * np.mean([x[1] for x in w if lv == 'all' or x[0] == lv]):3.0f}%"
                     for lv in LEVELS + ("all",)]
            lines.append(f"  {depth:8s} {name:24s} " + " | ".join(cells))
            print(lines[-1], flush=True)


def atm_tables(results: Path, methods: list[str], lines: list[str]) -> None:
    """Per level from `bronchopt evaluate` results folders `results/<method>` (pairs.csv; the init
    run's errors are the initial ones): mean errors, in-lumen, worse than initial, precise."""
    import csv

    def read(m):
        with open(results / m / "pairs.csv") as f:
            return {(r["case"], r["pair_id"]): r for r in csv.DictReader(f)}

    init = read("init")
    lines.append(f"(atm) ATM_001 per level: mean trans mm / rot rad, in-lumen %, worse than initial % "
                 f"(> 1 mm or > 0.05 rad more), within 1 mm & 0.05 rad %; {len(init)} pairs")
    for m in methods:
        rows = read(m)
        out = []
        for level in LEVELS + ("all",):
            sel = [k for k, r in rows.items() if level == "all" or r["level"] == level]
            t = np.array([float(rows[k]["trans_err_mm"]) for k in sel])
            r = np.array([float(rows[k]["rot_err_rad"]) for k in sel])
            t0 = np.array([float(init[k]["trans_err_mm"]) for k in sel])
            r0 = np.array([float(init[k]["rot_err_rad"]) for k in sel])
            lumen = np.mean([rows[k]["in_lumen"] in ("1", "True", "true") for k in sel])
            worse = np.mean((t > t0 + 1.0) | (r > r0 + 0.05))
            precise = np.mean((t <= 1.0) & (r <= 0.05))
            out.append(f"{level} {t.mean():.2f}/{r.mean():.3f} L{100 * lumen:.1f} w{100 * worse:.1f} p{100 * precise:.0f}")
        lines.append(f"  {m:16s} " + " | ".join(out))
        print(lines[-1], flush=True)


def blank_and_latency(ds, pairs, methods: list[str], lines: list[str]) -> None:
    """Blank (uniform grey) frames: share returned within 0.05 mm & 0.05 rad of T_init; latency per
    frame (median, per-case setup excluded) with each stage's median."""
    from bronchopt.register.base import make_method

    for name in methods:
        method = make_method(name)
        kept, walls, stages = [], [], {}
        for i, pair in enumerate(pairs):
            case = ds.cases[pair.case]
            rgb = case.image(pair.frame_id)
            blank = Frame(case=case.name, frame_id=pair.frame_id, rgb=np.full_like(rgb, 128))
            res = method.register(blank, case.anatomy(), pair.T_init, case.camera)
            dt, dr = _errors(res.pose, pair.T_init)
            kept.append(dt <= 0.05 and dr <= 0.05)
            time_frame(method, Frame(case.name, pair.frame_id, rgb), case.anatomy(), pair.T_init, case.camera,
                       walls, stages, keep=i > 0)
        med, st = stage_summary(walls, stages)
        lines.append(f"  {name:16s} blank frames kept at T_init: {100 * np.mean(kept):.0f} % of {len(kept)}; "
                     f"latency {1e3 * med:.0f} ms/frame (1 thread): {st}")
        print(lines[-1], flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--phantom-bench", type=Path, required=True, help="dataset (the ATM one for 'blank')")
    parser.add_argument("--pairs", type=int, default=60)
    parser.add_argument("--part", default="ranking,basin")
    parser.add_argument("--keep-starts", type=int, default=None)
    parser.add_argument("--atm-results", type=Path, default=REPO / "out" / "atm" / "res")
    parser.add_argument("--atm-methods", default="init,offsetnet,diffrend-best,diffrend-oracle,bronchopt")
    parser.add_argument("--depths", default="oracle,estimate", help="(basin) which depths")
    parser.add_argument("--loop-hypotheses", action="store_true", help="(loop) with the hypotheses")
    parser.add_argument("--families", default="", help="comma-separated substrings of the family names")
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks" / "results" / "verify.txt")
    args = parser.parse_args()
    torch.set_num_threads(1)
    ds = load_dataset(args.phantom_bench)
    pairs = _pairs(ds, args.pairs) if set(args.part.split(",")) & {"ranking", "basin", "loop"} else []
    refiner = RefinerConfig() if args.keep_starts is None else RefinerConfig(keep_starts=args.keep_starts)
    lines = machine_lines() + [f"phantom pairs: {len(pairs)} of {args.phantom_bench}"]
    parts = args.part.split(",")
    if "ranking" in parts:
        ranking(ds, pairs, refiner, lines)
    if "basin" in parts:
        basin(ds, pairs, refiner, lines, [f for f in args.families.split(",") if f], args.depths.split(","))
    if "atm" in parts:
        atm_tables(args.atm_results, args.atm_methods.split(","), lines)
    if "blank" in parts:
        blank_and_latency(ds, spread_evenly(ds.pairs(), args.pairs), ["diffrend-best", "bronchopt"], lines)
    if "loop" in parts:
        loop(ds, pairs, HypothesisConfig() if args.loop_hypotheses else None, lines)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    with open(args.output, "a") as f:
        f.write("\n".join(lines) + "\n\n")
    print(f"appended to {args.output}")


if __name__ == "__main__":
    main()
