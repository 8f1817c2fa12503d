"""The BronchOpt pipeline: latency per frame and its stages, training wall times, accuracy on held-out
phantoms, and the ATM_001 Tables 2 and 3.

    .venv/bin/python benchmarks/bench_pipeline.py [--phantom-bench DIR] [--atm-bench DIR] [--skip-atm]

(a) Latency per frame of `bronchopt` (the full nested loop, k = 3) and of the single-stage methods, at
    the default preset, median over phantom pairs, torch on 2 threads and on 1; each stage's share of
    the full pipeline's time. Target: <= 100 ms per frame on 2 cores.
(b) Training wall time of each task of `bronchopt train all --preset cpu` (from its train_all.json and
    each task's json).
(c) Every method on held-out procedural phantoms (seeds 200-203, never trained on): the evidence the
    pipeline settings were chosen by.
(d) Every method on the ATM_001 benchmark (the evaluation case; nothing was tuned on it) through
    `bronchopt evaluate`, then `evaluate --compare` into benchmarks/results/pipeline_compare.md: the
    paper's Table 2 (per level) and Table 3 (ablations), over all pairs and in-lumen pairs, and the
    issue's targets for `bronchopt`.

Results go to benchmarks/results/pipeline.txt.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import spread_evenly
from bronchopt.register.base import Frame, make_method

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TARGET_MS = 100.0
LEVELS = ("easy", "medium", "hard", "all")
TABLE2 = ["init", "offsetnet", "diffrend", "diffrend-best", "bronchopt"]
TABLE3 = ["bronchopt-untuned-mlp", "bronchopt-untuned-mlp-diffrend", "bronchopt-untuned-no-diffrend",
          "bronchopt-untuned", "bronchopt-mlp", "bronchopt-mlp-diffrend", "bronchopt-no-diffrend", "bronchopt"]
PAPER = {  # all pairs of the paper's benchmark: mean trans mm, mean rot rad, success %
    "offsetnet": (5.87, 0.28, 43.0), "bronchopt": (2.65, 0.19, 96.0),
    "bronchopt-untuned-mlp": (6.96, 0.31, 45.7), "bronchopt-untuned-mlp-diffrend": (6.32, 0.31, 69.4),
    "bronchopt-untuned-no-diffrend": (3.75, 0.27, 90.0), "bronchopt-untuned": (3.56, 0.27, 93.5),
    "bronchopt-mlp": (5.50, 0.26, 68.7), "bronchopt-mlp-diffrend": (5.03, 0.25, 85.5),
    "bronchopt-no-diffrend": (2.87, 0.19, 93.0),
}
STAGES = ("encode_frame_s", "depth_s", "render_s", "encode_depth_s", "pose_s", "refine_s", "verify_s")


def latency_section(bench: Path, n: int) -> list[str]:
    ds = load_dataset(bench)
    pairs = spread_evenly(ds.pairs(), n)
    lines = [f"(a) latency per frame ({n} phantom pairs of {bench}, median; per-case setup excluded)"]
    threads0 = torch.get_num_threads()
    shares = None
    for threads in (2, 1):
        torch.set_num_threads(threads)
        for name in ("bronchopt", "bronchopt-no-diffrend", "offsetnet", "diffrend-best"):
            method = make_method(name)
            walls, stage = [], {s: [] for s in STAGES}
            for k, p in enumerate(pairs):
                case = ds.cases[p.case]
                frame = Frame(case=p.case, frame_id=p.frame_id, rgb=case.image(p.frame_id))
                t0 = time.perf_counter()
                res = method.register(frame, case.anatomy(), p.T_init, case.camera)
                if k == 0:
                    continue  # builds the per-case state and loads the weights
                # the first frame of each further case also builds its state (setup_s): not per-frame work
                walls.append(time.perf_counter() - t0 - res.timings.get("setup_s", 0.0))
                for s in STAGES:
                    stage[s].append(res.timings.get(s, 0.0))
            ms = 1e3 * float(np.median(walls))
            verdict = ("met" if ms <= TARGET_MS else "MISSED") if name == "bronchopt" else ""
            lines.append(f"    {name:<24} {threads} thread(s): {ms:7.1f} ms  {verdict}")
            if name == "bronchopt" and threads == 2:
                shares = {s: float(np.median(v)) for s, v in stage.items()}
                shares["wall"] = float(np.median(walls))
    torch.set_num_threads(threads0)
    if shares:
        wall = shares.pop("wall")
        lines.append("    bronchopt stages (2 threads, median ms and share of the median frame): " + ", ".join(
            f"{s[:-2]} {1e3 * v:.0f} ms ({100 * v / wall:.0f} %)" for s, v in shares.items()))
    return lines


def training_section(run: Path) -> list[str]:
    path = run / "train_all.json"
    if not path.is_file():
        return [f"(b) training: {path} not found"]
    s = json.loads(path.read_text())
    lines = [f"(b) training wall time per task (`bronchopt train all --preset cpu --out {run}`)"]
    total = 0.0
    for stage, info in s["stages"].items():
        secs = info.get("seconds")
        note = ""
        if stage == "depth":  # the depth net's own record, when the stage was carried over
            meta = run / "runs" / "depth" / "depth_net.json"
            if meta.is_file():
                secs = json.loads(meta.read_text())["train_seconds"]
                note = f" (its own training record; threads 1)"
        if secs is None:
            continue
        total += secs
        lines.append(f"    {stage:<18} {secs / 60:6.1f} min{note}")
    lines.append(f"    total              {total / 60:6.1f} min (target <= 120 min)  "
                 f"{'met' if total <= 7200 else 'MISSED'}")
    lines.append(f"    weights: {s.get('weights_bytes', 0) / 2 ** 20:.1f} MB (target <= 20 MB, depth net included)")
    return lines


def _table(summaries: dict, methods: list[str], level: str, subset: str = "all_pairs") -> list[str]:
    lines = []
    for m in methods:
        if m not in summaries:
            continue
        s = summaries[m]["levels"][level]
        a = s[subset]
        paper = PAPER.get(m)
        ptxt = f"   paper {paper[0]:.2f} / {paper[1]:.2f} / {paper[2]:.1f} %" if paper and level == "all" else ""
        n = s["n"] if subset == "all_pairs" else int(round(s["n"] * s["in_lumen_rate"]))
        lines.append(f"      {m:<32}{n:>5}{a['trans_err_mm']['mean']:>9.2f}{a['rot_err_rad']['mean']:>9.3f}"
                     f"{100 * s['in_lumen_rate']:>8.1f}%{s['acc_2mm_0.1rad']:>7.2f}{a['ms']['median']:>9.1f}{ptxt}")
    return lines


def evaluate_section(label: str, bench: Path, results: Path, methods: list[str], workers: int,
                     compare_md: Path | None, max_pairs: int | None = None, reuse: bool = False
                     ) -> tuple[list[str], dict]:
    from bronchopt.cli import main as cli
    from bronchopt.eval.harness import evaluate
    from bronchopt.eval.report import load_summary

    summaries, walls = {}, {}
    for m in methods:
        if reuse and (results / m / "summary.json").is_file():  # an earlier `evaluate` of the same method
            summaries[m] = load_summary(results / m)
            continue
        t0 = time.perf_counter()
        summaries[m] = evaluate(bench, m, results / m, workers=workers, progress=False, figures=0,
                                max_pairs=max_pairs)
        walls[m] = time.perf_counter() - t0
    if compare_md is not None:
        cli(["evaluate", "--compare", *[str(results / m) for m in methods], "--out", str(compare_md)])
    n = summaries["init"]["levels"]["all"]["n"]
    head = f"      {'method':<32}{'n':>5}{'trans mm':>9}{'rot rad':>9}{'in lumen':>9}{'acc2':>7}{'ms/pair':>9}"
    lines = [f"{label} ({bench}, {n} pairs; {workers} worker(s)); all pairs"]
    for level in LEVELS:
        lines += [f"    Table 2, {level}", head] + _table(summaries, TABLE2, level)
    lines += ["    Table 3 (ablations), all levels", head] + _table(summaries, ["init", *TABLE3], "all")
    lines += ["    Table 3, in-lumen pairs", head] + _table(summaries, ["init", *TABLE3], "all", "in_lumen_pairs")
    lines.append("    evaluate wall time: " + ", ".join(f"{m} {w:.0f} s" for m, w in walls.items()))
    return lines, summaries


def settings_section(bench: Path, results: Path, max_pairs: int, reuse: bool = False) -> list[str]:
    """(c2) the nested loop's settings on the held-out phantoms (in-process, one worker)."""
    from bronchopt.eval.harness import evaluate
    from bronchopt.register.base import register_method
    from bronchopt.register.pipeline import shipped_pipeline
    from bronchopt.register.refiner import RefinerConfig

    three = RefinerConfig(start_angles_rad=(), keep_starts=0, sizes=(32, 64), steps=(2, 1))  # j = 3 LM steps
    variants = {  # label -> (method name, pipeline settings)
        "k=1, refiner 3 LM steps": ("pipeline-k1", dict(rounds=1, refiner=three)),
        "k=2, refiner 3 LM steps": ("pipeline-k2", dict(rounds=2, refiner=three)),
        "k=3, refiner 3 LM steps": ("pipeline-k3", dict(rounds=3, refiner=three)),
        "k=3, refiner diffrend-best": ("pipeline-k3-best-refiner", dict(rounds=3, refiner=RefinerConfig())),
        "k=1, refiner diffrend-best (default)": ("pipeline-k1-best-refiner", dict(rounds=1, refiner=RefinerConfig())),
    }
    lines = [f"(c2) pipeline settings on the held-out phantoms ({max_pairs} pairs, 1 worker): all pairs",
             f"      {'setting':<32}{'trans mm':>9}{'rot rad':>9}{'in lumen':>9}{'acc2':>7}{'ms/pair':>9}"]
    for label, (name, kw) in variants.items():
        register_method(name, lambda kw=kw: shipped_pipeline("tuned", "poseopt", True, **kw))
        if reuse and (results / name / "summary.json").is_file():
            from bronchopt.eval.report import load_summary

            s = load_summary(results / name)
        else:
            s = evaluate(bench, name, results / name, workers=1, progress=False, figures=0, max_pairs=max_pairs)
        a, lv = s["levels"]["all"]["all_pairs"], s["levels"]["all"]
        lines.append(f"      {label:<32}{a['trans_err_mm']['mean']:>9.2f}{a['rot_err_rad']['mean']:>9.3f}"
                     f"{100 * lv['in_lumen_rate']:>8.1f}%{lv['acc_2mm_0.1rad']:>7.2f}{a['ms']['median']:>9.1f}")
    return lines


def targets(summaries: dict) -> list[str]:
    b = summaries["bronchopt"]["levels"]
    a = b["all"]["all_pairs"]
    checks = [(f"trans {a['trans_err_mm']['mean']:.2f} <= 1.5 mm", a["trans_err_mm"]["mean"] <= 1.5),
              (f"rot {a['rot_err_rad']['mean']:.3f} <= 0.08 rad", a["rot_err_rad"]["mean"] <= 0.08),
              (f"in lumen {100 * b['all']['in_lumen_rate']:.1f} % >= 99 %", b["all"]["in_lumen_rate"] >= 0.99)]
    for other in [m for m in TABLE3 if m != "bronchopt"] + ["offsetnet"]:
        if other not in summaries:
            continue
        o = summaries[other]["levels"]
        worse = [lv for lv in LEVELS[:3] if b[lv]["n"] and not (
            b[lv]["all_pairs"]["trans_err_mm"]["mean"] < o[lv]["all_pairs"]["trans_err_mm"]["mean"]
            and b[lv]["all_pairs"]["rot_err_rad"]["mean"] < o[lv]["all_pairs"]["rot_err_rad"]["mean"])]
        checks.append((f"below {other} on every level" + (f" (not on {', '.join(worse)})" if worse else ""),
                       not worse))
    return ["    targets for bronchopt: " + "; ".join(f"{t} {'met' if ok else 'MISSED'}" for t, ok in checks)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--phantom-bench", type=Path, default=REPO / "out" / "refiner" / "ph_bench")
    parser.add_argument("--latency-pairs", type=int, default=30)
    parser.add_argument("--train-run", type=Path, default=REPO / "out" / "train")
    parser.add_argument("--atm-bench", type=Path, default=REPO / "out" / "refiner" / "atm_bench")
    parser.add_argument("--results", type=Path, default=REPO / "out" / "pipeline")
    parser.add_argument("--compare", type=Path, default=REPO / "benchmarks" / "results" / "pipeline_compare.md")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--phantom-pairs", type=int, default=60, help="pairs of the phantom benchmark for (c)")
    parser.add_argument("--phantom-methods", action="store_true",
                        help="also evaluate every method on the phantoms (c); default: only the settings (c2)")
    parser.add_argument("--skip-latency", action="store_true")
    parser.add_argument("--skip-phantoms", action="store_true")
    parser.add_argument("--skip-atm", action="store_true")
    parser.add_argument("--reuse", action="store_true",
                        help="take the summaries already in --results instead of evaluating those methods again")
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks" / "results" / "pipeline.txt")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    methods = ["init", "offsetnet", "diffrend", "diffrend-best"] + TABLE3
    lines = machine_lines() + [""]
    if not args.skip_latency:
        lines += latency_section(args.phantom_bench, args.latency_pairs) + [""]
    lines += training_section(args.train_run) + [""]
    if not args.skip_phantoms:
        if args.phantom_methods:
            sec, _ = evaluate_section("(c) held-out phantoms", args.phantom_bench, args.results / "phantoms",
                                      methods, args.workers, None, args.phantom_pairs, reuse=args.reuse)
            lines += sec + [""]
        lines += settings_section(args.phantom_bench, args.results / "settings", args.phantom_pairs,
                                  args.reuse) + [""]
    if not args.skip_atm:
        sec, summaries = evaluate_section("(d) ATM_001", args.atm_bench, args.results / "atm", methods, args.workers,
                                          args.compare, reuse=args.reuse)
        lines += sec + targets(summaries) + [f"    comparison table: {args.compare}"]
    write_results("\n".join(lines) + "\n", args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
