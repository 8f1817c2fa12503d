"""Does a fixed-lag SE(3) smoother pay on top of the track loop? Phantom sequences only (issue 10, session 2).

    .venv/bin/python benchmarks/bench_track_smoother.py --work out/track_prior [--variant default] [--lags 0 1 2 3 5 8]

Reads the corrected trajectories `bench_track_prior.py` saved (`<sequence>__<variant>.npy`) and smooths
each with `fixed_lag_smooth` (every pose the SE(3) mean of its neighbours within `lag` frames,
moved to it by the tracker's relative motion; a live system would output it `lag` frames late). Rows:
ATE RMSE / mean, max, rotation, in-lumen, branch rate. Raw results: benchmarks/results/track_smoother.txt.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

from bronchopt.eval.sequence_metrics import trajectory_metrics  # noqa: E402
from bronchopt.geometry.se3 import compose, inverse, se3_exp, se3_log  # noqa: E402
from bronchopt.sequence.io import read_sequence  # noqa: E402


def fixed_lag_smooth(P: np.ndarray, E: np.ndarray, lag: int) -> np.ndarray:
    """(N, 4, 4) the corrected trajectory `P (N, 4, 4)` smoothed over a window of `lag` frames each side:
    pose k is the SE(3) mean (one Gauss-Newton step about `P_k`) of the poses `P_j · (E_j^-1 · E_k)`,
    |j - k| <= lag, i.e. each neighbour moved to frame k by the tracker's relative motion `E (N, 4, 4)`.
    A live system would output pose k `lag` frames late. lag 0: P itself."""
    P, E = (torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in (P, E))
    n = len(P)
    out = P.clone()
    for k in range(n):
        j = torch.arange(max(0, k - lag), min(n, k + lag + 1))
        Q = compose(P[j], compose(inverse(E[j]), E[k].expand(len(j), 4, 4)))
        out[k] = compose(P[k], se3_exp(se3_log(compose(inverse(P[k]).expand(len(j), 4, 4), Q)).mean(0)))
    return out.numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--variant", default="default")
    ap.add_argument("--lags", type=int, nargs="+", default=[0, 1, 2, 3, 5, 8])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/track_smoother.txt"))
    args = ap.parse_args()
    lines = machine_lines() + ["", "| sequence | lag frames | ATE RMSE / mean mm | max mm | rot rad | in-lumen % | branch % |",
                               "|---|---|---|---|---|---|---|"]
    for f in sorted(args.work.glob(f"*__{args.variant}.npy")):
        seq = read_sequence(args.work / f.name.split("__")[0])
        case = seq.case()
        P = np.load(f)
        for lag in args.lags:
            m = trajectory_metrics(fixed_lag_smooth(P, seq.tracker, lag), seq.gt, seq.times, case.sdf, case.tree)
            lines.append(f"| {f.name.split('__')[0]} | {lag} | {m['ate_mm']['rmse']:.2f} / {m['ate_mm']['mean']:.2f} | "
                         f"{m['ate_mm']['max']:.2f} | {m['rot_rad']['mean']:.3f} | {100 * m['in_lumen']:.1f} | "
                         f"{100 * m['branch_rate']:.1f} |")
            print(lines[-1], flush=True)
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
