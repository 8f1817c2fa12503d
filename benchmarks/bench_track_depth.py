"""How far off the depth estimate is on a sequence's frames (issue 10, session 4): the shipped depth
network's mean scale-invariant log error (SI) and depth similarity (DS) against the true depth, over
every `--every`-th frame, for each sequence folder given.

    .venv/bin/python benchmarks/bench_track_depth.py SEQ [SEQ ...] [--every 5] [--out FILE]

It tells which phantom sequences make the track loop work with a depth estimate as poor as on real
anatomy (ATM_001 benchmark frames: SI 0.061 with the shipped network, BENCHMARKS.md "Retraining on the
randomised look"), so that tracking settings can be chosen on phantoms that resemble it. True depth is
read here only to measure; no method reads it.
Raw results: benchmarks/results/track_depth.txt.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

from bronchopt.eval.metrics import depth_similarity, scale_invariant_log  # noqa: E402
from bronchopt.images import rgb_to_tensor  # noqa: E402
from bronchopt.models.depth_net import load_depth_estimator  # noqa: E402
from bronchopt.sequence.io import read_sequence  # noqa: E402


def sequence_depth_error(seq_dir: Path, every: int, est) -> tuple[int, float, float, float]:
    """(frames measured, mean SI, median SI, mean DS) of the estimate over every `every`-th frame."""
    seq = read_sequence(seq_dir)
    si, ds = [], []
    with torch.no_grad():
        for k in range(0, len(seq), every):
            d_g = seq.true_depth(k)
            d_p = est(rgb_to_tensor(seq.rgb(k))[None])[0].numpy()
            si.append(scale_invariant_log(d_p, d_g))
            ds.append(depth_similarity(d_p, d_g))
    return len(si), float(np.nanmean(si)), float(np.nanmedian(si)), float(np.nanmean(ds))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequences", type=Path, nargs="+")
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/track_depth.txt"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    est = load_depth_estimator()
    lines = machine_lines() + ["", "| sequence | frames | SI mean | SI median | DS mean |", "|---|---|---|---|---|"]
    for seq_dir in args.sequences:
        n, si, si_med, ds = sequence_depth_error(seq_dir, args.every, est)
        lines.append(f"| {seq_dir.name} | {n} | {si:.4f} | {si_med:.4f} | {ds:.3f} |")
        print(lines[-1], flush=True)
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
