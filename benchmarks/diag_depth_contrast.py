"""Is the depth estimate a power law of the truth? (issue 10, session 11; a diagnosis, chooses nothing)

    .venv/bin/python benchmarks/diag_depth_contrast.py SEQ [SEQ ...] [--every 20] [--frames 300]

On every `--every`-th frame of a simulated sequence, the shipped estimate against the frame's true
depth: its scale-invariant error (SI), the slope `a` of `log d_e ~ a log d_true` (least squares over
the pixels with a surface; `a` = 1: no power law), and the mean residual `log d_e - log d_true` (mean
removed) in each decile of the true depth, nearest first. Session 11's rows (ATM_001 seed 5 and the
phantom sequences deep207rlg_s5, deep206ctn_s5) are quoted in BENCHMARKS.md "Session 11".
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from bronchopt.images import resize_map, rgb_to_tensor
from bronchopt.models.depth_net import load_depth_estimator
from bronchopt.sequence.io import read_sequence


def frame_contrast(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float, list[float]]:
    """(SI, slope a, the ten deciles' mean residual) of an estimate (H, W) against the true depth (H, W)."""
    m = truth > 0
    t, e = np.log(truth[m]), np.log(estimate[m])
    r = e - t
    r -= r.mean()
    slope = float(np.polyfit(t - t.mean(), e, 1)[0])
    edges = np.quantile(truth[m], np.linspace(0, 1, 11))
    deciles = [float(r[(truth[m] >= lo) & (truth[m] <= hi)].mean()) for lo, hi in zip(edges[:-1], edges[1:])]
    return float((r ** 2).mean()), slope, deciles


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequences", nargs="+")
    ap.add_argument("--every", type=int, default=20)
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    torch.set_num_threads(2)
    net = load_depth_estimator()
    for seq_dir in args.sequences:
        seq = read_sequence(seq_dir)
        print(seq_dir)
        for k in range(0, min(args.frames, len(seq)), args.every):
            truth = seq.true_depth(k).astype(np.float64)
            est = resize_map(net(rgb_to_tensor(seq.rgb(k))[None]), truth.shape)[0].double().numpy()
            si, slope, deciles = frame_contrast(est, truth)
            print(f"  k {k:3d} si {si:.4f} exp {slope:.3f} | " + " ".join(f"{v:+.3f}" for v in deciles), flush=True)


if __name__ == "__main__":
    main()
