"""The shipped depth estimator: speed, size, and accuracy on the real airway (ATM_001) benchmark.

    .venv/bin/python benchmarks/bench_depth_net.py [--bench out/train/atm_bench] [--train-data out/train/depth]

(a) inference per frame at 128x128 (batch 1, the network alone and the `DepthEstimator` call with a
    200x200 frame, which adds the resizing), with 1 and 2 torch threads; parameter count, checkpoint
    size, and the training time recorded in bronchopt/weights/depth_net.json;
(b) SI (Eigen, lambda 1; DESIGN §6) and DS of the estimate against the true depth of every frame of
    the ATM_001 benchmark dataset (the net never saw ATM_001: it was trained on phantoms only), per
    level of the frame's pair and overall, mean ± std and median; next to baselines that need no
    training: a constant depth (its SI is the spread of the true log-depth; its DS is undefined),
    "depth = 1/brightness" and "depth = 1/sqrt(brightness)" (the inverse-square falloff of the light at
    the lens, on the luminance), and the mean relative log-depth map of the phantom training frames.

The benchmark dataset is built with

    bronchopt make-dataset out/cases/ATM_001 --out out/train/atm_bench --mode benchmark --seed 0

The table is printed and written to benchmarks/results/depth_net.txt with the date, the machine and
the command.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import LEVELS
from bronchopt.eval.metrics import depth_similarity, scale_invariant_log
from bronchopt.models.depth_net import SHIPPED_CHECKPOINT, load_depth_estimator, parameter_count

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, median_ms, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _rgb_tensor(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a).permute(2, 0, 1)[None].float() / 255.0


def _luminance(rgb: np.ndarray) -> np.ndarray:
    return (rgb.astype(np.float64) / 255.0) @ np.array([0.299, 0.587, 0.114])


def prior_map(train_root: Path, shape: tuple[int, int], max_frames: int = 2000) -> np.ndarray | None:
    """Geometric-mean relative depth of the phantom training frames (ground-truth views), `shape`."""
    roots = sorted(p for p in train_root.glob("*") if (p / "dataset.json").is_file()) if train_root.is_dir() else []
    if not roots:
        return None
    acc, n = np.zeros(shape), np.zeros(shape)
    per_root = max(1, max_frames // len(roots))
    for root in roots:
        ds = load_dataset(root)
        for case in ds.cases.values():
            for frame_id in list(case.poses)[:per_root]:
                d = case.depth(frame_id)
                if d.shape != shape:
                    continue
                v = d > 0
                z = np.log(np.where(v, d, 1.0))
                acc += np.where(v, z - z[v].mean(), 0.0)
                n += v
    return np.exp(acc / np.maximum(n, 1))


def stats(values: list[float]) -> str:
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    if not len(a):
        return f"{'n/a':>22}"
    return f"{a.mean():7.4f} ± {a.std():6.4f} {np.median(a):7.4f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bench", type=Path, default=REPO / "out" / "train" / "atm_bench", help="ATM benchmark dataset")
    ap.add_argument("--train-data", type=Path, default=REPO / "out" / "train" / "depth",
                    help="folder of the phantom training datasets (for the mean-map baseline)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "depth_net.txt")
    args = ap.parse_args()

    torch.set_num_threads(1)
    est = load_depth_estimator()
    meta = json.loads(SHIPPED_CHECKPOINT.with_suffix(".json").read_text())
    ds = load_dataset(args.bench)

    # (b) accuracy over every frame of every pair
    methods = ("net", "constant", "1/brightness", "1/sqrt(brightness)", "mean map")
    rows: list[tuple[str, str, float, float]] = []  # level, method, SI, DS
    frames = []
    prior = None
    for pair in ds.pairs():
        case = ds.cases[pair.case]
        rgb, d_g = case.image(pair.frame_id), case.depth(pair.frame_id)
        if prior is None:
            prior = prior_map(args.train_data, d_g.shape)
        frames.append(rgb)
        lum = np.clip(_luminance(rgb), 1.0 / 255.0, None)
        guesses = {
            "net": est(_rgb_tensor(rgb))[0].numpy(),
            "constant": np.ones_like(d_g),
            "1/brightness": 1.0 / lum,
            "1/sqrt(brightness)": 1.0 / np.sqrt(lum),
        }
        if prior is not None:
            guesses["mean map"] = prior
        for name, d_p in guesses.items():
            rows.append((pair.level, name, scale_invariant_log(d_p, d_g), depth_similarity(d_p, d_g)))

    # (a) speed
    x128 = [_rgb_tensor(f)[:, :, 36:164, 36:164].contiguous() for f in frames[:40]]
    x200 = [_rgb_tensor(f) for f in frames[:40]]
    timing = {}
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    with torch.no_grad():
        for threads in (1, 2):
            torch.set_num_threads(threads)
            timing[("net 128x128", threads)] = median_ms(lambda x: est.net(x), x128, repeat=3)
            timing[("estimator 200x200", threads)] = median_ms(est, x200, repeat=3)
    torch.set_num_threads(1)

    counts = {lv: sum(p.level == lv for p in ds.pairs()) for lv in LEVELS}
    best = meta["best"]
    lines = machine_lines() + [
        f"checkpoint: {SHIPPED_CHECKPOINT.relative_to(REPO)}, {SHIPPED_CHECKPOINT.stat().st_size / 1e6:.2f} MB "
        f"(float16 weights), {parameter_count(est.net)} parameters",
        f"training:   {meta['train_seconds'] / 60:.1f} min on {meta['threads']} thread(s), "
        f"{len(meta['epochs'])} epochs, {meta['config']['views']['train']} training views of "
        f"{sum(len(d['cases']) for d in meta['config']['data'])} phantoms, best epoch {meta['best_epoch']}: "
        f"val SI {best['val_si']:.4f} (held-out phantom {', '.join(c for d in meta['config']['val'] for c in d['cases'])})",
        "data:       " + "; ".join(f"{', '.join(d['cases'])} (seed {d['seed']}, appearance seed {d['appearance_seed']})"
                               for d in meta["config"]["data"]) + " -- train-mode views at the true and the initial poses",
        f"benchmark:  {ds.root} ({len(ds.pairs())} pairs: easy {counts['easy']}, medium {counts['medium']}, "
        f"hard {counts['hard']}; each pair's frame at its true pose, {frames[0].shape[1]}x{frames[0].shape[0]})",
        "",
        f"(a) speed (load average {load} just before; the 2 cores are shared)   1 thread     2 threads",
    ]
    for what in ("net 128x128", "estimator 200x200"):
        lines.append(f"    {what + ', batch 1, ms/frame':<66}{timing[(what, 1)]:8.2f}    {timing[(what, 2)]:8.2f}")
    lines += ["", "(b) depth vs the true depth on ATM_001      SI mean ± std  median     DS mean ± std  median"]
    for level in (*LEVELS, "all"):
        lines.append(f"  {level}")
        for name in methods:
            sel = [r for r in rows if r[1] == name and (level == "all" or r[0] == level)]
            if not sel:
                continue
            lines.append(f"    {name:<38}{stats([r[2] for r in sel])}    {stats([r[3] for r in sel])}")
    lines += ["", "SI: lower is better (0 = same relief up to scale); DS: higher is better (1 = same relief). "
              "The constant guess has no DS (m(x) is undefined for a constant map)."]
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
