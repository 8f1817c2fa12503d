"""One-run summary of the merged code: method x look x level matrix and the blank-frame check.

    .venv/bin/python benchmarks/final_summary.py --work out/atm [--blank BLANK_RESULTS ...]

Reads the results folders that `bench_appearance.py` left in `--work/res` (`LOOK_METHOD`, each an
`evaluate` results folder) and, for each `--blank` results folder (`evaluate --blank`), compares the
returned poses with the dataset's initial poses. Per level and overall: mean trans mm / rot rad over
all pairs, `worse_rate` and `precise_rate` (summary.json, DESIGN §6) and the in-lumen rate. Blank: the
share of pairs returned within 0.05 mm and 0.05 rad of T_init, and the mean distance to T_init.
Raw results: benchmarks/results/final_matrix.txt.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from bronchopt.dataset.sampling import LEVELS
from bronchopt.geometry.tum import read_tum

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

LOOK_ORDER = ["default", "two_led", "fiberscope"]
METHOD_ORDER = ["init", "offsetnet", "diffrend-best", "diffrend-oracle", "bronchopt"]


def _cell(lv: dict) -> str:
    a = lv["all_pairs"]
    return (f"{a['trans_err_mm']['mean']:.2f} / {a['rot_err_rad']['mean']:.3f} / "
            f"{100 * lv['worse_rate']:.1f} / {100 * lv['precise_rate']:.1f}")


def _pose_gap(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """Translation (mm) and rotation angle (rad) between two 4x4 poses."""
    dt = float(np.linalg.norm(A[:3, 3] - B[:3, 3]))
    c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1.0) / 2.0
    return dt, float(np.arccos(np.clip(c, -1.0, 1.0)))


def blank_lines(res: Path) -> list[str]:
    """Share of pairs returned at T_init (0.05 mm, 0.05 rad) and mean gap to T_init, per level."""
    s = json.loads((res / "summary.json").read_text())
    ds = Path(s["run"]["dataset"])
    out = [f"  {res} (method {s['method']}, dataset {ds})"]
    rows = []
    for poses_file in sorted((res / "poses").glob("*.txt")):
        case = poses_file.stem
        ids, P = read_tum(poses_file)
        P = P.numpy()
        init_ids, P0 = read_tum(ds / case / "init_poses.txt")
        init = {int(i): T for i, T in zip(init_ids, P0.numpy())}
        with open(ds / case / "pairs.csv") as f:
            level = {int(r["pair_id"]): r["level"] for r in csv.DictReader(f)}
        for i, T in zip(ids, P):
            rows.append((level[int(i)], *_pose_gap(T, init[int(i)])))
    for lv in (*LEVELS, "all"):
        sel = [r for r in rows if lv == "all" or r[0] == lv]
        if not sel:
            continue
        t = np.array([r[1] for r in sel])
        r_ = np.array([r[2] for r in sel])
        at_init = (t <= 0.05) & (r_ <= 0.05)
        out.append(f"    {lv:<8} n {len(sel):4d}  returned T_init {100 * at_init.mean():5.1f} %  "
                   f"mean gap to T_init {t.mean():.3f} mm / {r_.mean():.4f} rad  "
                   f"(max {t.max():.2f} mm / {r_.max():.3f} rad)")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("out/atm"))
    ap.add_argument("--blank", type=Path, nargs="*", default=[])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/final_matrix.txt"))
    args = ap.parse_args()
    lines = machine_lines() + ["", "matrix: trans mm / rot rad / worse % / precise % (<= 1 mm & <= 0.05 rad), "
                                   "all pairs; in-lumen % of all pairs", ""]
    lines.append(f"| look | method | {' | '.join(LEVELS)} | all | in-lumen % |")
    lines.append("|---|---|" + "---|" * (len(LEVELS) + 2))
    for look in LOOK_ORDER:
        for method in METHOD_ORDER:
            f = args.work / "res" / f"{look}_{method}" / "summary.json"
            if not f.is_file():
                continue
            lv = json.loads(f.read_text())["levels"]
            cells = " | ".join(_cell(lv[k]) if k in lv else "-" for k in (*LEVELS, "all"))
            lines.append(f"| {look} | {method} | {cells} | {100 * lv['all']['in_lumen_rate']:.1f} |")
    n = None
    for f in sorted((args.work / "res").glob("*/summary.json")):
        n = {k: v["n"] for k, v in json.loads(f.read_text())["levels"].items()}
        break
    if n:
        lines.append("pairs per level: " + ", ".join(f"{k} {v}" for k, v in n.items()))
    if args.blank:
        lines += ["", "blank frames (evaluate --blank): pairs returned within 0.05 mm and 0.05 rad of T_init"]
        for res in args.blank:
            lines += blank_lines(res)
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
