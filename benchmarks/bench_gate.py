"""The verifier's evidence gate on procedural phantoms (issue 9 follow-up).

    .venv/bin/python benchmarks/bench_gate.py DATASET [DATASET ...] [--pairs N] [--table-only]
        [--depth-net depth_net.pt --tag _NAME]   (another depth network; its rows files get the tag)
    .venv/bin/python benchmarks/bench_gate.py --summarise RESULTS [RESULTS ...]   (the final measurement)

Runs `diffrend-best` (ungated, min_gain 0) on the first `--pairs` pairs of each phantom benchmark
(spread evenly over the levels) and logs, per pair, what the verifier saw at its decision: the score
of `T_init` (s0), of the best candidate (s_best), the gain s0 - s_best, and whether the chosen pose is
worse than `T_init` / precise, and the median and lowest coarse score of its hypotheses. Then simulates
gates that keep `T_init` (absolute threshold on s_best, relative gain (s0 - s_best) / s0, s_best
relative to the hypotheses' median coarse score) and prints the worse and precise shares per gate. Phantoms only:
never ATM_001 or the held-out looks. Raw rows go to benchmarks/results/gate_rows_<name>.tsv, the
table to benchmarks/results/gate.txt (appended).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import spread_evenly
from bronchopt.eval.metrics import rotation_error_rad, translation_error_mm, worse_than_initial
from bronchopt.models.depth_net import load_depth_estimator
from bronchopt.register.base import Frame
from bronchopt.register.diffrend import VARIANTS, DiffRendMethod
from bronchopt.register.verify import Verifier, VerifierConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LEVELS = ("easy", "medium", "hard")


def rows_for(ds_dir: Path, n: int, depth_net: Path | None = None) -> list[tuple]:
    """Per pair (level, s0, s_best, worse, precise) of diffrend-best with the gate off (with the depth
    network `depth_net`, default the shipped one)."""
    ds = load_dataset(ds_dir)
    pairs = []
    for level in LEVELS:
        pairs += spread_evenly([p for p in ds.pairs() if p.level == level], n // 3)
    method = DiffRendMethod(**VARIANTS["diffrend-best"], estimator=load_depth_estimator(depth_net),
                            verifier=VerifierConfig(max_score=np.inf))  # ungated
    seen: list = []
    coarse: list = []  # the coarse scores of the pair's hypotheses (the only `score` calls with a size)
    decide, score = Verifier.decide, Verifier.score

    def logging_score(self, poses, evidence, camera, size=None):
        out = score(self, poses, evidence, camera, size=size)
        if size is not None:
            coarse.append(out)
        return out

    def logging_decide(self, candidates, evidence, camera, **kw):
        d = decide(self, candidates, evidence, camera, **kw)
        seen.append(d.scores)
        return d

    Verifier.decide, Verifier.score = logging_decide, logging_score
    rows = []
    try:
        for pair in pairs:
            case = ds.cases[pair.case]
            T_gt = case.poses[pair.frame_id]
            seen.clear()
            coarse.clear()
            res = method.register(Frame(case.name, pair.frame_id, case.image(pair.frame_id)), case.anatomy(),
                                  pair.T_init, case.camera)
            sc = seen[-1] if seen else np.array([np.nan, np.nan])
            t, r = translation_error_mm(res.pose, T_gt), rotation_error_rad(res.pose, T_gt)
            t0, r0 = translation_error_mm(pair.T_init, T_gt), rotation_error_rad(pair.T_init, T_gt)
            h = np.concatenate(coarse) if coarse else np.array([np.nan])
            h = h[np.isfinite(h)] if np.isfinite(h).any() else np.array([np.nan])
            rows.append((pair.level, float(sc[0]), float(np.nanmin(sc)), bool(worse_than_initial(t, r, t0, r0)),
                         bool(t <= 1.0 and r <= 0.05), float(np.median(h)), float(np.min(h))))
    finally:
        Verifier.decide, Verifier.score = decide, score
    return rows


def _load(path: Path) -> tuple[np.ndarray, ...]:
    """(s0, s_best, worse, precise, level, h_median) arrays of a rows file (h_median NaN in rows files
    written before it was logged)."""
    lines = path.read_text().splitlines()[1:]
    cols = list(zip(*(line.split("\t") for line in lines)))
    h_median = np.array(cols[5], float) if len(cols) > 5 else np.full(len(lines), np.nan)
    return (np.array(cols[1], float), np.array(cols[2], float), np.array(cols[3]) == "True",
            np.array(cols[4]) == "True", np.array(cols[0]), h_median)


def table(names: list[str]) -> list[str]:
    """The gate sweep: per gate and dataset, worse % (all pairs; worst level), precise %, kept %."""
    data = {name: _load(REPO / f"benchmarks/results/gate_rows_{name}.tsv") for name in names}
    gates = [("none", lambda s0, sb, hm: np.zeros(len(sb), bool))]
    gates += [(f"s_best > {t:g}", lambda s0, sb, hm, t=t: sb > t)
              for t in (0.001, 0.0015, 0.002, 0.003, 0.004, 0.005, 0.0075, 0.01, 0.02)]
    gates += [(f"gain/s0 < {r:g}", lambda s0, sb, hm, r=r: (s0 - sb) / s0 < r) for r in (0.8, 0.9, 0.95, 0.97)]
    gates += [("s_best > 0.005 or gain/s0 < 0.9", lambda s0, sb, hm: (sb > 0.005) | ((s0 - sb) / s0 < 0.9))]
    # relative to the frame: the median coarse score of its hypotheses (the frame's own score scale)
    gates += [(f"s_best > {a:g} h_median", lambda s0, sb, hm, a=a: sb > a * hm) for a in (0.05, 0.1, 0.15, 0.2, 0.3)]
    lines = ["| gate (keep T_init if) | " + " | ".join(f"{n}: worse % (worst level) / precise % / kept %"
                                                       for n in names) + " |",
             "|---|" + "---|" * len(names)]
    for label, keep in gates:
        cells = []
        for s0, sb, worse, precise, level, hm in data.values():
            move = ~keep(s0, sb, hm)
            lvl = max(100 * (worse & move)[level == lv].mean() for lv in LEVELS)
            cells.append(f"{100 * (worse & move).mean():.1f} ({lvl:.1f}) / {100 * (precise & move).mean():.1f} / "
                         f"{100 * (~move).mean():.1f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def summarise(results: list[Path]) -> list[str]:
    """Per `evaluate` results folder: trans mm / rot rad / worse % / precise % per level (all pairs)."""
    lines = ["| results | " + " | ".join(LEVELS + ("all",)) + " |", "|---|" + "---|" * 4]
    for r in results:
        levels = json.loads((r / "summary.json").read_text())["levels"]
        cells = [f"{lv['all_pairs']['trans_err_mm']['mean']:.2f} / {lv['all_pairs']['rot_err_rad']['mean']:.3f} / "
                 f"{100 * lv['worse_rate']:.1f} / {100 * lv['precise_rate']:.1f}"
                 for lv in (levels[k] for k in LEVELS + ("all",))]
        lines.append(f"| {r.name} | " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("datasets", type=Path, nargs="+")
    p.add_argument("--pairs", type=int, default=120)
    p.add_argument("--table-only", action="store_true", help="only the sweep, from existing rows files")
    p.add_argument("--depth-net", type=Path, help="a depth_net.pt to run with (default: the shipped one)")
    p.add_argument("--tag", default="", help="suffix of the rows files (gate_rows_<dataset><tag>.tsv)")
    p.add_argument("--summarise", action="store_true", help="the arguments are `evaluate` results folders: "
                   "print their per-level matrix (the final measurement) to benchmarks/results/gate.txt")
    args = p.parse_args()
    if args.summarise:
        lines = machine_lines() + ["trans mm / rot rad / worse % / precise % (<= 1 mm & <= 0.05 rad), all pairs", ""]
        lines += summarise(args.datasets)
        print("\n".join(lines))
        with open(REPO / "benchmarks/results/gate.txt", "a") as f:
            f.write("\n".join(lines) + "\n\n")
        return
    torch.set_num_threads(1)
    out = REPO / "benchmarks/results"
    for ds in [] if args.table_only else args.datasets:
        rows = rows_for(ds, args.pairs, args.depth_net)
        with open(out / f"gate_rows_{ds.name}{args.tag}.tsv", "w") as f:
            f.write("level\ts0\ts_best\tworse\tprecise\th_median\th_min\n")
            for row in rows:
                f.write("\t".join(str(x) for x in row) + "\n")
        print(ds.name, "done", flush=True)
    lines = machine_lines() + ["diffrend-best with the gate off; each gate is simulated on the logged scores", ""]
    lines += table([d.name + args.tag for d in args.datasets])
    print("\n".join(lines))
    with open(out / "gate.txt", "a") as f:
        f.write("\n".join(lines) + "\n\n")


if __name__ == "__main__":
    main()
