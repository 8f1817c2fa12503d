"""The DiffRend refiner: speed, the phantom evidence for its defaults, and the ATM_001 acceptance run.

    .venv/bin/python benchmarks/bench_refiner.py [--phantom-bench DIR] [--atm-case DIR] [--skip-atm]

(a) Refiner time per pair on one core (`torch.set_num_threads(1)`), median over phantom pairs, for the
    paper setting (`RefinerConfig.paper()`) and the default ("best") setting, with the depth network's
    own time beside it. Target: <= 100 ms per pair.
(b1) Settings compared on the procedural phantom benchmark (never on ATM_001), each with the true
    depth (oracle), the true depth at an unknown scale, and the shipped depth network's estimate: mean
    errors per level and the share of pairs within 1 mm / 0.05 rad and 2 mm / 0.1 rad. This is the
    evidence the defaults were chosen by.
(b2) The paper's setting, the default and two variants on "deep" phantoms, whose thin distal airways
    (10+ generations, median branch radius ~0.5 mm) are closer to a real CT tree than the default
    phantom's, with balanced levels.
(c) The acceptance run on ATM_001 (the evaluation case; nothing was tuned on it): `bronchopt evaluate`
    with init, diffrend-oracle, diffrend and diffrend-best, then `bronchopt evaluate --compare`
    into benchmarks/results/refiner_compare.md, and the acceptance check per level.

The phantom benchmark is made with `bronchopt phantom --seed S` (S = 200..203), `bronchopt prepare`
and `bronchopt make-dataset ... --mode benchmark --seed 7 --pairs 60`; the deep phantoms with
`generate_phantom(S, PhantomConfig(generations=10, min_diameter_mm=1.0, trachea_diameter_mm=(13, 16),
wall_irregularity=0.08))` (S = 206, 207), `prepare_case` and `bronchopt make-dataset ... --mode
benchmark --seed 17 --balanced --pairs 150`; the ATM benchmark with
`bronchopt make-dataset out/cases/ATM_001 --out out/refiner/atm_bench --mode benchmark --seed 0`.
Results go to benchmarks/results/refiner.txt.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import spread_evenly
from bronchopt.eval.metrics import rotation_error_rad, translation_error_mm
from bronchopt.losses.sdf import SDFLossConfig
from bronchopt.register.refiner import Refiner, RefinerConfig
from bronchopt.render.diff import DepthRenderer
from bronchopt.render.raycast import Raycaster

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, median_ms, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TARGET_MS = 100.0
LEVELS = ("easy", "medium", "hard", "all")
# The paper's Table 3 row "BronchOpt (w/o PoseOpt.)": encoder + MLP, then DiffRend (all pairs of its benchmark).
PAPER_ROW = "paper, BronchoEncoder + MLP + DiffRend (w/o PoseOpt.): 5.03 mm, 0.25 rad, 85.5 % in lumen"


def settings() -> dict[str, RefinerConfig]:
    """The settings compared in (b): the paper's, the default, and the ablations that justify it."""
    best = RefinerConfig()
    return {
        "paper: adam, 1-MS-SSIM, 3x3 steps, 128 px": RefinerConfig.paper(),
        "lm, 1 start, 24->64 px": best.with_(start_angles_rad=(), sizes=(24, 64), steps=(10, 4), keep_starts=0),
        "lm, 5 starts (+-0.31 rad)": best.with_(start_angles_rad=(0.314,)),
        "lm, default with lambda_s = 0.1": best.with_(lambda_s=0.1),
        "lm, default with 48 px last": best.with_(sizes=(24, 24, 48)),
        "lm, default without the tracker prior": best.with_(prior_rot=0.0),
        "lm, default (diffrend-best)": best,
    }


def deep_settings() -> dict[str, RefinerConfig]:
    """The settings compared on the deep phantoms: the paper's, the default and two variants."""
    best = RefinerConfig()
    return {
        "paper: adam, 1-MS-SSIM, 3x3 steps, 128 px": RefinerConfig.paper(),
        "lm, default (diffrend-best)": best,
        "lm, default without the tracker prior": best.with_(prior_rot=0.0),
        "lm, default with the prior at every level": best.with_(prior_levels="all"),
        "lm, default with a 0.5 rad trust region": best.with_(max_rotation_rad=0.5),
        "lm, default with tau = 0.25 mm, gamma = 8/mm": best.with_(sdf=SDFLossConfig(tau=0.25, gamma=8.0)),
    }


class _Phantom:
    """Pairs of a phantom benchmark with their refiners, targets and ground truth."""

    def __init__(self, root: Path, n_pairs: int) -> None:
        self.ds = load_dataset(root)
        self.pairs = spread_evenly(self.ds.pairs(), n_pairs)
        self.renderers: dict[str, DepthRenderer] = {}
        self._estimator = None
        self._estimates: dict[tuple[str, int], np.ndarray] = {}

    def renderer(self, case: str) -> DepthRenderer:
        if case not in self.renderers:
            # Non-robust traversal, as the diffrend methods use (see `register/diffrend.py`).
            mesh = self.ds.cases[case].anatomy().mesh
            self.renderers[case] = DepthRenderer(Raycaster.from_mesh(mesh, robust=False))
        return self.renderers[case]

    def estimator(self):
        if self._estimator is None:
            from bronchopt.models.depth_net import load_depth_estimator

            self._estimator = load_depth_estimator()
        return self._estimator

    def rgb_tensor(self, pair) -> torch.Tensor:
        rgb = self.ds.cases[pair.case].image(pair.frame_id)
        return torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0

    def target(self, pair, source: str, rng: np.random.Generator) -> np.ndarray:
        case = self.ds.cases[pair.case]
        if source == "oracle":
            return case.depth(pair.frame_id)
        if source == "scaled":
            return case.depth(pair.frame_id) * float(np.exp(rng.uniform(-2.0, 2.0)))
        key = (pair.case, pair.frame_id)
        if key not in self._estimates:
            with torch.no_grad():
                self._estimates[key] = self.estimator()(self.rgb_tensor(pair))[0].numpy()
        return self._estimates[key]

    def run(self, config: RefinerConfig, source: str) -> dict:
        rng = np.random.default_rng(0)
        refiners = {c: Refiner(self.renderer(c), self.ds.cases[c].anatomy().sdf, config)
                    for c in dict.fromkeys(p.case for p in self.pairs)}
        rows = []
        for p in self.pairs:
            case = self.ds.cases[p.case]
            res = refiners[p.case].refine(p.T_init, self.target(p, source, rng), case.camera)
            T_gt = case.poses[p.frame_id]
            rows.append((p.level, translation_error_mm(res.pose, T_gt), rotation_error_rad(res.pose, T_gt),
                         translation_error_mm(p.T_init, T_gt), rotation_error_rad(p.T_init, T_gt),
                         float(case.anatomy().sdf.sample(res.pose[:3, 3])) < 0))
        return _level_stats(rows)


def _level_stats(rows) -> dict:
    levels = np.array([r[0] for r in rows])
    a = np.array([r[1:] for r in rows], dtype=float)
    out = {}
    for level in LEVELS:
        m = np.ones(len(rows), bool) if level == "all" else levels == level
        if m.any():
            t, r, t0, r0, inside = a[m].T
            out[level] = dict(n=int(m.sum()), t=t.mean(), r=r.mean(), t0=t0.mean(), r0=r0.mean(),
                              acc1=((t < 1) & (r < 0.05)).mean(), acc2=((t < 2) & (r < 0.1)).mean(),
                              inside=inside.mean())
    return out


def timing_section(ph: _Phantom, n: int) -> list[str]:
    pairs = ph.pairs[:n]
    lines = [f"(a) time per pair, 1 core, median over {len(pairs)} phantom pairs; target <= {TARGET_MS:g} ms",
             f"    {'setting':<34}{'depth':>8}{'ms':>9}{'cast':>8}{'optimise':>10}{'select':>8}  notes"]
    estimator = ph.estimator()
    est_ms = median_ms(lambda p: estimator(ph.rgb_tensor(p)), pairs)
    rng = np.random.default_rng(0)
    for name, cfg in (("paper (diffrend)", RefinerConfig.paper()), ("default (diffrend-best)", RefinerConfig())):
        for source in ("oracle", "estimate"):
            refiners = {c: Refiner(ph.renderer(c), ph.ds.cases[c].anatomy().sdf, cfg)
                        for c in dict.fromkeys(p.case for p in pairs)}
            targets = {p.pair_id: ph.target(p, source, rng) for p in pairs}
            stages = []

            def run(p):
                res = refiners[p.case].refine(p.T_init, targets[p.pair_id], ph.ds.cases[p.case].camera)
                stages.append(res.timings)

            ms = median_ms(run, pairs)
            st = {k: 1e3 * float(np.median([s[k] for s in stages])) for k in ("cast_s", "optimise_s", "select_s")}
            depth = f"{est_ms:8.1f}" if source == "estimate" else f"{'-':>8}"
            verdict = "met" if ms <= TARGET_MS else "MISSED"
            lines.append(f"    {name + ', ' + source:<34}{depth}{ms:9.1f}{st['cast_s']:8.1f}{st['optimise_s']:10.1f}"
                         f"{st['select_s']:8.1f}  refiner {verdict}")
    return lines


def settings_section(ph: _Phantom, label: str, configs: dict[str, RefinerConfig], sources: tuple[str, ...]
                     ) -> list[str]:
    lines = [f"{label} settings on {ph.ds.root} ({len(ph.pairs)} pairs): mean translation (mm) / rotation "
             "(rad) error, init -> refined;", "    acc1: < 1 mm and < 0.05 rad, acc2: < 2 mm and < 0.1 rad; "
             "in: camera inside the lumen"]
    for name, cfg in configs.items():
        for source in sources:
            t0 = time.perf_counter()
            stats = ph.run(cfg, source)
            lines.append(f"    {name} [{source} depth] ({time.perf_counter() - t0:.0f} s)")
            for level, s in stats.items():
                lines.append(f"      {level:<7}n={s['n']:<4d} {s['t0']:5.2f} -> {s['t']:5.2f} mm   {s['r0']:.3f} -> "
                             f"{s['r']:.3f} rad   acc1 {s['acc1']:.2f}  acc2 {s['acc2']:.2f}  in {s['inside']:.2f}")
            print("\n".join(lines[-len(stats) - 1:]), flush=True)
    return lines


def atm_section(atm_case: Path, bench: Path, results: Path, compare_md: Path, workers: int) -> list[str]:
    from bronchopt.cli import main as cli
    from bronchopt.dataset.writer import make_dataset
    from bronchopt.eval.harness import evaluate
    from bronchopt.models.depth_net import SHIPPED_CHECKPOINT

    if not (bench / "dataset.json").is_file():
        make_dataset([atm_case], bench, mode="benchmark", seed=0, workers=2, progress=False)
    methods = ["init", "diffrend-oracle"]
    if SHIPPED_CHECKPOINT.is_file():
        methods += ["diffrend", "diffrend-best"]
    summaries, walls = {}, {}
    for m in methods:
        t0 = time.perf_counter()
        summaries[m] = evaluate(bench, m, results / m, workers=workers, progress=False)
        walls[m] = time.perf_counter() - t0
    cli(["evaluate", "--compare", *[str(results / m) for m in methods], "--out", str(compare_md)])

    n = summaries["init"]["levels"]["all"]["n"]
    lines = [f"(c) ATM_001 acceptance ({bench}, {n} pairs, all pairs, every level; {workers} worker(s)); {PAPER_ROW}",
             f"    {'method':<17}{'level':<8}{'n':>5}{'trans mm':>10}{'rot rad':>9}{'in lumen':>10}{'acc2':>7}"
             f"{'ms/pair':>9}"]
    for m in methods:
        for level in LEVELS:
            s = summaries[m]["levels"][level]
            a = s["all_pairs"]
            lines.append(f"    {m:<17}{level:<8}{s['n']:>5}{a['trans_err_mm']['mean']:>10.2f}{a['rot_err_rad']['mean']:>9.3f}"
                         f"{100 * s['in_lumen_rate']:>9.1f}%{s['acc_2mm_0.1rad']:>7.2f}{a['ms']['median']:>9.1f}")
    if "diffrend-best" in summaries:
        best, init = summaries["diffrend-best"]["levels"], summaries["init"]["levels"]
        checks = []
        for level in LEVELS:
            b, i = best[level]["all_pairs"], init[level]["all_pairs"]
            checks.append((f"{level}: trans {b['trans_err_mm']['mean']:.2f} < {i['trans_err_mm']['mean']:.2f} mm",
                           b["trans_err_mm"]["mean"] < i["trans_err_mm"]["mean"]))
            checks.append((f"{level}: rot {b['rot_err_rad']['mean']:.3f} < {i['rot_err_rad']['mean']:.3f} rad",
                           b["rot_err_rad"]["mean"] < i["rot_err_rad"]["mean"]))
        rate = best["all"]["in_lumen_rate"]
        checks.append((f"in lumen {100 * rate:.1f} % >= 98 %", rate >= 0.98))
        lines.append("    acceptance (diffrend-best vs init): " + "; ".join(
            f"{text} {'met' if ok else 'MISSED'}" for text, ok in checks))
    else:
        lines.append(f"    diffrend and diffrend-best not run: {SHIPPED_CHECKPOINT} is missing")
    lines.append(f"    evaluate wall time: " + ", ".join(f"{m} {w:.0f} s" for m, w in walls.items()))
    lines.append(f"    comparison table: {compare_md}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--phantom-bench", type=Path, default=REPO / "out" / "refiner" / "ph_bench")
    parser.add_argument("--pairs", type=int, default=120, help="phantom pairs for (b) (default 120)")
    parser.add_argument("--timing-pairs", type=int, default=40)
    parser.add_argument("--deep-bench", type=Path, default=REPO / "out" / "refiner" / "ph_deep_bal")
    parser.add_argument("--deep-pairs", type=int, default=150, help="deep phantom pairs for (b2) (default 150)")
    parser.add_argument("--atm-case", type=Path, default=REPO / "out" / "cases" / "ATM_001")
    parser.add_argument("--atm-bench", type=Path, default=REPO / "out" / "refiner" / "atm_bench")
    parser.add_argument("--results", type=Path, default=REPO / "out" / "refiner" / "results")
    parser.add_argument("--compare", type=Path, default=REPO / "benchmarks" / "results" / "refiner_compare.md")
    parser.add_argument("--workers", type=int, default=2, help="evaluate processes for (c)")
    parser.add_argument("--skip-settings", action="store_true")
    parser.add_argument("--skip-atm", action="store_true")
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks" / "results" / "refiner.txt")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if not (args.phantom_bench / "dataset.json").is_file():
        print(f"{args.phantom_bench} is not a benchmark dataset; make one as described in --help", file=sys.stderr)
        return 2
    ph = _Phantom(args.phantom_bench, args.pairs)
    default = RefinerConfig()
    lines = machine_lines() + [f"default:  {json.dumps(asdict(default))}", ""]
    lines += timing_section(ph, args.timing_pairs) + [""]
    print("\n".join(lines), flush=True)
    if not args.skip_settings:
        lines += settings_section(ph, "(b1)", settings(), ("oracle", "scaled", "estimate")) + [""]
        if (args.deep_bench / "dataset.json").is_file():
            deep = _Phantom(args.deep_bench, args.deep_pairs)
            lines += settings_section(deep, "(b2) deep phantoms,", deep_settings(), ("oracle", "estimate")) + [""]
        else:
            lines += [f"(b2) skipped: {args.deep_bench} is not a benchmark dataset", ""]
    if not args.skip_atm:
        lines += atm_section(args.atm_case, args.atm_bench, args.results, args.compare, args.workers)
    write_results("\n".join(lines) + "\n", args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
