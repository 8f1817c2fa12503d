"""Tracking variants on whole sequences, one line each (issue 10, session 9; phantoms choose).

    .venv/bin/python benchmarks/bench_track_fusion.py --sequences SEQ [SEQ ...] [--frames N]
        [--net shipped|ct3|ctn|ens:SPEC] [--ramp SI] --variants VARIANT [VARIANT ...]

A VARIANT is `base` or comma-separated `key=JSON` overrides (a JSON list may hold commas): `T.<field>` a `TrackingConfig` field
(e.g. `T.fusion_sigma_mm=2.0`), `H.<field>` a `HypothesisConfig` field (`H.on=1` for the defaults)
that turns the centerline hypotheses on, anything else a `RefinerConfig` field of `track-refiner`
(e.g. `prior_rot=1000,prior_levels="all"`). `--net`: the package's estimator (`shipped`), `depth_net.pt`
alone (`ct3`, the shipped estimator until session 9, which the session-9 screen used) or the
noise-trained `benchmarks/weights/depth_net_s7_ctn.pt` (`ctn`); `--ramp SI`: the estimate under session 6's
ramp-shaped `NoisyDepth` (grid 2, seed 0). One torch thread. Per line: ATE RMSE (the tracker's),
max, mean rotation error, branch rate, mean axial error along the true optical axis, the RMSE of the
three thirds of the frames, seconds. Session 9's raw rows are quoted in BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CT3, CTN  # noqa: E402
from noisy_depth import NoisyDepth  # noqa: E402

from bronchopt.eval.sequence_metrics import trajectory_metrics  # noqa: E402
from bronchopt.models.depth_net import load_depth_estimator  # noqa: E402
from bronchopt.register.hypotheses import HypothesisConfig  # noqa: E402
from bronchopt.register.tracking import TrackingConfig, track_frames, track_refiner  # noqa: E402
from bronchopt.sequence.io import read_sequence  # noqa: E402



def parse_variant(text: str) -> tuple[dict, dict, dict | None]:
    """`base` or `key=JSON,...` -> (RefinerConfig, TrackingConfig, HypothesisConfig or None) overrides."""
    refiner, tracking, hypotheses = {}, {}, None
    for item in ([] if text == "base" else re.split(r",(?=[A-Za-z_.]+=)", text)):
        key, value = item.split("=", 1)
        if key.startswith("H."):
            hypotheses = hypotheses or {}
            if key != "H.on":
                v = json.loads(value)
                hypotheses[key[2:]] = tuple(v) if isinstance(v, list) else v
        elif key.startswith("T."):
            tracking[key[2:]] = json.loads(value)
        else:
            v = json.loads(value)
            refiner[key] = tuple(v) if isinstance(v, list) else v
    return refiner, tracking, hypotheses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", nargs="+", required=True)
    ap.add_argument("--variants", nargs="+", required=True)
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--net", default="shipped",
                    help="shipped: the package's estimator; ct3: session 5's network "
                         "(benchmarks/weights/depth_net_s5_ct3.pt) with TTA 4 (the shipped estimator until session 9); ctn: the noise-trained network; "
                         "ens:SPEC: an ensemble as candidates.py's BRONCHOPT_DEPTH_ENSEMBLE writes it")
    ap.add_argument("--ramp", type=float, default=0.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    nets = {"shipped": lambda: load_depth_estimator(), "ct3": lambda: load_depth_estimator(CT3, tta=4),
            "ctn": lambda: load_depth_estimator(CTN)}
    if args.net.startswith("ens:"):
        from candidates import ensemble_from_spec

        base = ensemble_from_spec(args.net[4:])
    elif args.net in nets:
        base = nets[args.net]()
    else:
        ap.error(f"--net: shipped, ct3, ctn or ens:SPEC, got {args.net!r}")
    for seq_dir in args.sequences:
        seq = read_sequence(seq_dir)
        case = seq.case()
        n = len(seq) if args.frames is None else min(args.frames, len(seq))
        G, times = seq.gt[:n], seq.times[:n]
        tracker = trajectory_metrics(seq.tracker[:n], G, times, case.sdf, case.tree)
        for variant in args.variants:
            refiner, tracking, hypotheses = parse_variant(variant)
            estimator = NoisyDepth(base, args.ramp, seed=0, grid=2) if args.ramp > 0 else base
            method = track_refiner(estimator=estimator, **refiner)
            if hypotheses is not None:
                method.hypotheses = HypothesisConfig(**hypotheses)
            t0 = time.perf_counter()
            records = track_frames(seq.rgb, times, seq.tracker[:n], case, seq.camera, method, "track-refiner",
                                   TrackingConfig(**tracking))
            P = np.stack([r.pose for r in records])
            m = trajectory_metrics(P, G, times, case.sdf, case.tree)
            d = P[:, :3, 3] - G[:, :3, 3]
            axial = np.einsum("ni,ni->n", d, G[:, :3, 2])
            thirds = [float(np.sqrt(np.mean(np.sum(p ** 2, 1)))) for p in np.array_split(d, 3)]
            print(f"{Path(seq_dir).name} net {args.net} ramp {args.ramp} | {variant} | ATE {m['ate_mm']['rmse']:.2f} "
                  f"(tracker {tracker['ate_mm']['rmse']:.2f}) max {m['ate_mm']['max']:.2f} rot {m['rot_rad']['mean']:.3f} "
                  f"(tracker {tracker['rot_rad']['mean']:.3f}) branch {m['branch_rate']:.3f} axial mean {axial.mean():+.2f} "
                  f"thirds {' / '.join(f'{t:.2f}' for t in thirds)} | {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
