"""Depth networks side by side (issue 11 retraining): SI / DS of each net on each dataset's views.

    .venv/bin/python benchmarks/bench_weights_depth.py \
        --nets shipped=bronchopt/weights/depth_net.pt new=out/train_rand/runs/depth/depth_net.pt \
        --data p107_default=out/val_default/p107 p107_randomized=out/train_rand/data/p107 \
               atm_default=out/atm/bench_default atm_two_led=out/atm/bench_two_led \
               atm_fiberscope=out/atm/bench_fiberscope [--fov fiberscope=0.78]

Every view of a dataset: the frames, and for a train-mode dataset also the views at the initial poses
(the validation views of `train depth`). Mean SI and DS against the true depth (DESIGN §6), per level
for benchmark-mode datasets. `--fov LABEL_PART=RADIUS` adds the SI inside a circular field-of-view mask
(`render/sensor.fov_mask`, pixels with mask 1) for the datasets whose label contains LABEL_PART: the
black outside a scope's mask has a valid true depth but carries no picture. Phantom datasets choose;
ATM_001 datasets only measure. Results: benchmarks/results/weights_depth.txt / .json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import LEVELS
from bronchopt.eval.metrics import depth_similarity, scale_invariant_log
from bronchopt.images import rgb_to_tensor
from bronchopt.models.depth_net import DepthFallback, DepthRouter, load_depth_estimator
from bronchopt.render.sensor import fov_mask

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def views(root: Path):
    """(level, rgb (H, W, 3) uint8, true depth (H, W) mm, camera) of every view of a dataset."""
    ds = load_dataset(root)
    for pair in ds.pairs():
        case = ds.cases[pair.case]
        yield pair.level, case.image(pair.frame_id), case.depth(pair.frame_id), case.camera
        if ds.mode == "train":
            yield pair.level, case.init_image(pair.pair_id), case.init_depth(pair.pair_id), case.camera


def scores(est, root: Path, fov: float | None) -> dict[str, list[float]]:
    """Per level and "all": [mean SI, mean DS, mean SI inside the fov mask (NaN without `fov`), views]."""
    rows = []
    with torch.no_grad():
        for level, rgb, d_g, camera in views(root):
            d_p = est(rgb_to_tensor(rgb)[None])[0].numpy()
            si_in = (scale_invariant_log(d_p, d_g, fov_mask(camera, fov).numpy() >= 1.0) if fov else float("nan"))
            rows.append((level, scale_invariant_log(d_p, d_g), depth_similarity(d_p, d_g), si_in))
    out = {}
    for level in (*LEVELS, "all"):
        sel = [r for r in rows if level == "all" or r[0] == level]
        if sel:
            out[level] = [float(np.nanmean([r[k] for r in sel])) if not all(np.isnan([r[k] for r in sel]))
                          else float("nan") for k in (1, 2, 3)] + [len(sel)]
    return out


def estimator_of(spec: str):
    """A depth network file (four turns, the shipped TTA), `fallback:PRIMARY:FALLBACK:TAU`
    (`models.depth_net.DepthFallback` of two such networks; session 13) or `route:PRIMARY:SECONDARY:TAU`
    (`models.depth_net.DepthRouter`; session 20)."""
    if spec.startswith("route:"):
        _, primary, secondary, tau = spec.split(":")
        return DepthRouter(load_depth_estimator(primary), load_depth_estimator(secondary), float(tau))
    if spec.startswith("fallback:"):
        _, primary, fallback, tau = spec.split(":")
        return DepthFallback(load_depth_estimator(primary), load_depth_estimator(fallback), float(tau))
    return load_depth_estimator(spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nets", nargs="+", required=True, metavar="NAME=FILE",
                    help="FILE: a depth_net.pt, fallback:PRIMARY.pt:FALLBACK.pt:TAU or route:PRIMARY.pt:SECONDARY.pt:TAU")
    ap.add_argument("--data", nargs="+", required=True, metavar="LABEL=FOLDER")
    ap.add_argument("--fov", nargs="*", default=["fiberscope=0.78"], metavar="LABEL_PART=RADIUS")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "weights_depth.txt")
    args = ap.parse_args()
    torch.set_num_threads(1)
    nets = dict(s.split("=", 1) for s in args.nets)
    data = dict(s.split("=", 1) for s in args.data)
    fovs = {k: float(v) for k, v in (s.split("=", 1) for s in args.fov)}
    res: dict[str, dict[str, dict]] = {}
    for name, path in nets.items():
        est = estimator_of(path)
        res[name] = {}
        for label, folder in data.items():
            fov = next((r for part, r in fovs.items() if part in label), None)
            res[name][label] = scores(est, Path(folder), fov)
            print(name, label, res[name][label]["all"], flush=True)
    lines = machine_lines() + ["nets: " + ", ".join(f"{k} = {v}" for k, v in nets.items()),
                               "data: " + ", ".join(f"{k} = {v}" for k, v in data.items()), "",
                               "mean SI / mean DS over every view [SI inside the fov mask]; per level, then all"]
    for label in data:
        for name in nets:
            t = res[name][label]
            cells = []
            for lv in (*LEVELS, "all"):
                if lv in t:
                    si, ds, si_in, n = t[lv]
                    cells.append(f"{lv} {si:.4f} / {ds:.3f}" + ("" if np.isnan(si_in) else f" [{si_in:.4f}]")
                                 + f" (n {n})")
            lines.append(f"    {label:<18}{name:<10}" + "; ".join(cells))
    write_results("\n".join(lines) + "\n", args.out)
    args.out.with_suffix(".json").write_text(json.dumps({"nets": nets, "data": data, "scores": res}, indent=1))


if __name__ == "__main__":
    main()
