"""A depth router between a network of our shading and a network of many looks (session 20).

    .venv/bin/python benchmarks/bench_depth_route.py --secondary benchmarks/weights/depth_net_s13_ctrl.pt \
        --calibrate out/ct/ph_default_s8 ... [--data LABEL=FOLDER ...] [--tau T] \
        [--out benchmarks/results/depth_route.txt]

For every frame (the view at the true pose) of each dataset: the shipped network's estimate (its four
turns), the secondary's probe (its first element) and their distance (`models.depth_net.log_depth_distance`),
and the SI against the true depth of the primary, the secondary (four turns) and the router
(`models.depth_net.DepthRouter`). With `--calibrate`, TAU is the largest distance over the frames of the
calibration datasets (default-look phantom frames, so that a frame like them keeps today's estimate);
otherwise `--tau`. Phantom datasets choose; ATM_001's frames only measure.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from bronchopt.models.depth_net import DepthNetEstimator, DepthRouter, load_depth_net

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_depth_select import si_of, views  # noqa: E402
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def frame_rows(router: DepthRouter, root: Path, distances_only: bool = False) -> np.ndarray:
    """(N, 4) per frame: distance, SI primary, SI secondary (four turns), SI router (at `router.max_distance`);
    with `distances_only`, (N, 1): the distance alone (the primary and the probe, five passes a frame)."""
    rows = []
    with torch.no_grad():
        for rgb, d_g in views(root):
            za, _, dist = router.distance(rgb)
            if distances_only:
                rows.append([float(dist[0])])
                continue
            zb = router.secondary.element_log_depths(rgb)
            zr, _ = router.route(rgb)
            rows.append([float(dist[0]), si_of(za[0], d_g), si_of(zb.mean(0)[0], d_g), si_of(zr[0], d_g)])
    return np.array(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--secondary", required=True, type=Path)
    ap.add_argument("--calibrate", nargs="*", default=[], type=Path, metavar="FOLDER")
    ap.add_argument("--tau", type=float)
    ap.add_argument("--data", nargs="*", default=[], metavar="LABEL=FOLDER")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "depth_route.txt")
    args = ap.parse_args()
    if (args.tau is None) == (not args.calibrate):
        ap.error("give --calibrate FOLDER... or --tau T")
    torch.set_num_threads(1)
    router = DepthRouter(DepthNetEstimator(load_depth_net(None), 4),
                         DepthNetEstimator(load_depth_net(args.secondary), 4), float("inf"))
    lines = machine_lines() + ["", f"secondary: {args.secondary}", ""]
    results: dict = {}
    if args.calibrate:
        per = {}
        for root in args.calibrate:
            r = frame_rows(router, root, distances_only=True)
            per[root.name] = r
            print(f"{root.name}: {len(r)} frames, largest distance {r[:, 0].max():.5f}", flush=True)
        allr = np.concatenate(list(per.values()))
        args.tau = float(allr[:, 0].max())
        lines += [f"calibration: {len(allr)} frames of {len(per)} datasets; distance quantiles 50/90/99/100 % "
                  + " / ".join(f"{q:.5f}" for q in np.quantile(allr[:, 0], [0.5, 0.9, 0.99, 1.0])),
                  f"TAU = {args.tau!r}", ""]
        results["calibration"] = {k: v.tolist() for k, v in per.items()}
    results["tau"] = args.tau
    router.max_distance = args.tau
    lines += [f"mean SI over frames (router at TAU {args.tau:.5f}):", "",
              "| data | frames | primary | secondary | router | routed % |", "|---|---|---|---|---|---|"]
    for label, folder in (s.split("=", 1) for s in args.data):
        r = frame_rows(router, Path(folder))
        results[label] = r.tolist()
        lines.append(f"| {label} | {len(r)} | {r[:, 1].mean():.4f} | {r[:, 2].mean():.4f} | {r[:, 3].mean():.4f} | "
                     f"{100 * (r[:, 0] > args.tau).mean():.1f} |")
        print(lines[-1], flush=True)
    write_results("\n".join(lines) + "\n", args.out)
    args.out.with_suffix(".json").write_text(json.dumps(results))


if __name__ == "__main__":
    main()
