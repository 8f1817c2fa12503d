"""Diagnostic (phantoms only): why the track loop lost accuracy with the merged verifier's confidence.

    .venv/bin/python benchmarks/diag_track_confidence.py --case out/ph/ph100 [--seeds 1 7] [--min-confidence 0.5 0]

For each phantom sequence (10 s at 15 fps) and each `TrackingConfig.min_confidence`, the default
`track-refiner` loop is run and the frames' accept/reject reasons, the distribution of the method's
confidence and the trajectory metrics are printed. A diagnostic, not a setting: ATM_001 is not used.
Raw results: benchmarks/results/track_confidence.txt.
"""

from __future__ import annotations

import argparse
import collections
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

from bronchopt.eval.sequence_metrics import trajectory_metrics  # noqa: E402
from bronchopt.register.base import make_method  # noqa: E402
from bronchopt.register.tracking import DEFAULT_METHOD, TrackingConfig, track_frames  # noqa: E402
from bronchopt.sequence.io import read_sequence  # noqa: E402
from bronchopt.sequence.simulate import SequenceConfig, simulate_sequence  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", type=Path, required=True, help="prepared phantom case")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 7])
    ap.add_argument("--min-confidence", type=float, nargs="+", default=[TrackingConfig().min_confidence, 0.1])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/track_confidence.txt"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    lines = machine_lines() + [""]
    with tempfile.TemporaryDirectory(prefix="diag_track.") as tmp:
        for seed in args.seeds:
            d = Path(tmp) / f"s{seed}"
            simulate_sequence(args.case, d, SequenceConfig(seed=seed, seconds=10, fps=15), progress=False)
            seq = read_sequence(d)
            case = seq.case()
            for mc in args.min_confidence:
                rec = track_frames(seq.rgb, seq.times, seq.tracker, case, seq.camera, make_method(DEFAULT_METHOD),
                                   DEFAULT_METHOD, TrackingConfig(min_confidence=mc))
                reasons = collections.Counter(r.reason or "accepted" for r in rec)
                c = np.array([r.confidence for r in rec])
                m = trajectory_metrics(np.stack([r.pose for r in rec]), seq.gt, seq.times, case.sdf, case.tree,
                                       seq.target)
                lines.append(f"{args.case.name} s{seed} min_confidence {mc:g}: ATE {m['ate_mm']['rmse']:.2f} mm, "
                             f"max {m['ate_mm']['max']:.2f} mm, rot {m['rot_rad']['mean']:.3f} rad, in-lumen "
                             f"{100 * m['in_lumen']:.1f} %, branch {100 * m['branch_rate']:.1f} %; frames "
                             f"{dict(reasons)}; confidence median {np.nanmedian(c):.3f}, NaN {int(np.isnan(c).sum())}")
                print(lines[-1], flush=True)
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
