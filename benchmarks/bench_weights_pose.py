"""Does a pose head's step help, and does it stand still at the truth? (issue 9 deliverable 5)

    .venv/bin/python benchmarks/bench_weights_pose.py --data DS [DS ...] \
        --heads shipped=bronchopt/weights new=out/train_rand/weights [--pairs 120]

For every pair of each phantom benchmark dataset (never ATM_001: this measures and chooses), the
head's own steps (as in one round of the pipeline, without the refiner and the verifier: the depth
cast at the start pose, its features, `iterate_features`) from four kinds of start:

    init       the pair's T_init (per level: does the step lower the error?)
    truth      T_gt itself (a head that has learnt to stand still moves it by ~0)
    refined    T_gt moved by 0.5 mm and 0.02 rad in random directions (a good refiner's output)
    refined1   T_gt moved by 1.0 mm and 0.05 rad

Each HEADS entry is a weights folder with encoder.pt and pose_net.pt (the tuned PoseOpt head; `--head
mlp` reads pose_mlp.pt). Reported per start: mean translation / rotation error before and after the
step, and the share of pairs the step made worse (> +1 mm or > +0.05 rad for init; for the near-truth
starts > +0.25 mm or > +0.01 rad, since there the error before is small). Results:
benchmarks/results/weights_pose.txt / .json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import LEVELS, apply_perturbation
from bronchopt.geometry.se3 import rotation_angle, translation_distance
from bronchopt.images import depth_to_input, resize_rgb, rgb_to_input, rgb_to_tensor
from bronchopt.models.encoder import load_encoder
from bronchopt.models.pose_head import load_pose_head
from bronchopt.render.raycast import Raycaster

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NEAR = {"refined": (0.5, 0.02), "refined1": (1.0, 0.05)}  # start offsets from the truth: mm, rad


def _errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    a, b = torch.from_numpy(T), torch.from_numpy(T_gt)
    return float(translation_distance(a, b)), float(rotation_angle(a[:3, :3], b[:3, :3]))


def _near(T_gt: np.ndarray, mm: float, rad: float, rng: np.random.Generator) -> np.ndarray:
    """T_gt turned by `rad` and shifted by `mm` in random camera-frame directions."""
    u, w = rng.normal(size=3), rng.normal(size=3)
    return apply_perturbation(T_gt, rad * w / np.linalg.norm(w), mm * u / np.linalg.norm(u))


@torch.no_grad()
def step(encoder, head, size: int, rc: Raycaster, rgb: np.ndarray, T: np.ndarray, camera) -> np.ndarray:
    """The head's last pose from start `T` (4, 4): one pipeline round without refiner or verifier."""
    cam = camera.resized(size, size)
    F_I = encoder(rgb_to_input(resize_rgb(rgb_to_tensor(rgb)[None], size))).features
    d = rc.cast(T, cam).depth.to(torch.float64)
    F_d = encoder(depth_to_input(d)).features
    it = head.iterate_features(F_I, F_d, d, torch.from_numpy(T)[None], cam)
    return it.poses[-1][0].numpy()


def run(weights: Path, head_name: str, data: list[Path], max_pairs: int, seed: int) -> list[dict]:
    encoder = load_encoder(weights / "encoder.pt").eval()
    head, size = load_pose_head(weights / ("pose_mlp.pt" if head_name == "mlp" else "pose_net.pt"))
    head.eval()
    rows = []
    for root in data:
        ds = load_dataset(root)
        rng = np.random.default_rng(seed)
        casters = {}
        for pair in ds.pairs()[:max_pairs]:
            case = ds.cases[pair.case]
            if pair.case not in casters:
                casters[pair.case] = Raycaster.from_mesh(case.anatomy().mesh)
            T_gt = np.array(case.poses[pair.frame_id], dtype=np.float64)
            rgb = case.image(pair.frame_id)
            starts = {"init": np.array(pair.T_init, dtype=np.float64), "truth": T_gt}
            starts.update({k: _near(T_gt, mm, rad, rng) for k, (mm, rad) in NEAR.items()})
            for kind, T0 in starts.items():
                T1 = step(encoder, head, size, casters[pair.case], rgb, T0, case.camera)
                rows.append({"data": root.name, "level": pair.level, "start": kind,
                             "before": _errors(T0, T_gt), "after": _errors(T1, T_gt)})
    return rows


def summarise(rows: list[dict]) -> dict:
    out = {}
    groups = [("init", lv) for lv in (*LEVELS, "all")] + [(k, "all") for k in ("truth", *NEAR)]
    for start, level in groups:
        sel = [r for r in rows if r["start"] == start and (level == "all" or r["level"] == level)]
        if not sel:
            continue
        b, a = np.array([r["before"] for r in sel]), np.array([r["after"] for r in sel])
        tol = (1.0, 0.05) if start == "init" else (0.25, 0.01)
        worse = (a[:, 0] > b[:, 0] + tol[0]) | (a[:, 1] > b[:, 1] + tol[1])
        out[f"{start}/{level}"] = {"n": len(sel), "before": b.mean(0).tolist(), "after": a.mean(0).tolist(),
                                   "after_median": np.median(a, 0).tolist(), "worse": float(worse.mean())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", type=Path, required=True, help="phantom benchmark datasets")
    ap.add_argument("--heads", nargs="+", required=True, metavar="NAME=WEIGHTS_DIR")
    ap.add_argument("--head", choices=("poseopt", "mlp"), default="poseopt")
    ap.add_argument("--pairs", type=int, default=120, help="pairs per dataset (first N)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "weights_pose.txt")
    args = ap.parse_args()
    torch.set_num_threads(1)
    res = {}
    for spec in args.heads:
        name, folder = spec.split("=", 1)
        res[name] = summarise(run(Path(folder), args.head, args.data, args.pairs, args.seed))
    lines = machine_lines() + [f"data: {', '.join(map(str, args.data))}; head {args.head}; "
                               + ", ".join(args.heads), "",
                               "start/level: n, mean trans mm / rot rad before -> after the head's steps "
                               "(median after), share made worse"]
    for key in next(iter(res.values())):
        for name, s in res.items():
            r = s[key]
            lines.append(f"    {key:<16}{name:<10}n {r['n']:>3}  {r['before'][0]:.3f} / {r['before'][1]:.4f} -> "
                         f"{r['after'][0]:.3f} / {r['after'][1]:.4f}  (median {r['after_median'][0]:.3f} / "
                         f"{r['after_median'][1]:.4f})  worse {100 * r['worse']:.1f} %")
    write_results("\n".join(lines) + "\n", args.out)
    args.out.with_suffix(".json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
