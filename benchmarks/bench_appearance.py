"""Registration and depth under the training look and under held-out looks, on ATM_001 (issue 11).

    .venv/bin/python benchmarks/bench_appearance.py --case out/atm/ATM_001 --work out/atm \
        [--looks default two_led fiberscope] [--methods init diffrend-best bronchopt] [--pairs 240] [--workers 1]

For each look: the ATM_001 benchmark (`make-dataset --mode benchmark --seed 13`, the same poses and
pairs for every look, only the pictures differ; `default` is the look every shipped network was
trained on, the others come from `benchmarks/looks.py` and no training set uses them), `evaluate
--pairs N` of each method, and the shipped depth network's SI and DS against the true depth over every
frame of the benchmark. Datasets and results folders already in `--work` are reused (delete them to
redo). Per level and overall: mean translation (mm) and rotation (rad) error over all pairs, and the
share of pairs made worse than the initial pose (DESIGN §6: more than 1 mm or 0.05 rad worse).
Also (a) the cost of each shader per 200x200 ATM frame (ray cast excluded, 1 thread).

The table is printed and written to benchmarks/results/appearance.txt with the machine and command.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import LEVELS
from bronchopt.eval.metrics import depth_similarity, scale_invariant_log
from bronchopt.images import rgb_to_tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LOOKS_FILE = Path(__file__).resolve().parent / "looks.py"


def appearance_of(look: str) -> str:
    """The `--appearance` value of a look name ("default" or a factory in benchmarks/looks.py)."""
    return look if look in ("default", "randomized") else f"{LOOKS_FILE}:{look}"


def level_table(pairs_csv: Path) -> dict[str, tuple[int, float, float, float]]:
    """Per level and "all": (n, mean trans mm, mean rot rad, share worse than init) from a pairs.csv."""
    with open(pairs_csv) as f:
        rows = list(csv.DictReader(f))
    out = {}
    for level in (*LEVELS, "all"):
        sel = [r for r in rows if level == "all" or r["level"] == level]
        if not sel:
            continue
        t = np.array([float(r["trans_err_mm"]) for r in sel])
        r_ = np.array([float(r["rot_err_rad"]) for r in sel])
        t0 = np.array([float(r["init_trans_err_mm"]) for r in sel])
        r0 = np.array([float(r["init_rot_err_rad"]) for r in sel])
        worse = (t > t0 + 1.0) | (r_ > r0 + 0.05)
        out[level] = (len(sel), float(t.mean()), float(r_.mean()), float(worse.mean()))
    return out


def depth_scores(root: Path) -> tuple[dict[str, tuple[float, float]], dict[str, float] | None]:
    """Per level and "all": (mean SI, mean DS) of the shipped depth network over every benchmark frame,
    and the mean SI inside each frame's field of view (`images.detect_fov_mask`; the whole frame where it
    finds none), or None when no frame of the look has a mask. Outside the mask the frame is black: no
    network reads depth there, and the whole-frame SI counts those pixels too."""
    from bronchopt.images import detect_fov_mask
    from bronchopt.models.depth_net import load_depth_estimator

    est = load_depth_estimator()
    ds = load_dataset(root)
    rows, masked = [], False
    with torch.no_grad():
        for pair in ds.pairs():
            case = ds.cases[pair.case]
            d_g = case.depth(pair.frame_id)
            rgb = case.image(pair.frame_id)
            d_p = est(rgb_to_tensor(rgb)[None])[0].numpy()
            fov = detect_fov_mask(rgb)
            masked |= fov is not None
            rows.append((pair.level, scale_invariant_log(d_p, d_g), depth_similarity(d_p, d_g),
                         scale_invariant_log(d_p, d_g, fov)))
    out, inside = {}, {}
    for level in (*LEVELS, "all"):
        sel = [r for r in rows if level == "all" or r[0] == level]
        if sel:
            out[level] = (float(np.nanmean([r[1] for r in sel])), float(np.nanmean([r[2] for r in sel])))
            inside[level] = float(np.nanmean([r[3] for r in sel]))
    return out, (inside if masked else None)


def shader_costs(case_dir: Path, looks: list[str], frames: int = 30) -> dict[str, float]:
    """Median ms per 200x200 ATM frame of each look's shader (the cast excluded), 1 thread."""
    from bronchopt.case import load_case
    from bronchopt.geometry.camera import DEFAULT_CAMERA
    from bronchopt.geometry.tum import read_tum
    from bronchopt.render.appearance import AppearanceConfig, make_shader
    from bronchopt.render.raycast import Raycaster

    case = load_case(case_dir)
    rc = Raycaster.from_mesh(case.mesh)
    _, poses = read_tum(case_dir.parent / "bench_default" / case_dir.name / "poses.txt")
    casts = [(poses[i], rc.cast(poses[i], DEFAULT_CAMERA)) for i in np.linspace(0, len(poses) - 1, frames).astype(int)]
    out = {}
    for look in looks:
        shader = make_shader(rc, AppearanceConfig(), appearance_of(look))
        shader(casts[0][1], casts[0][0], DEFAULT_CAMERA)
        times = []
        for k, (T, hits) in enumerate(casts):
            t0 = time.perf_counter()
            shader(hits, T, DEFAULT_CAMERA, seed=k, look_seed=k)
            times.append(time.perf_counter() - t0)
        out[look] = 1e3 * float(np.median(times))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", type=Path, default=REPO / "out" / "atm" / "ATM_001", help="prepared ATM_001 case")
    ap.add_argument("--work", type=Path, default=REPO / "out" / "atm", help="folder of the datasets and results")
    ap.add_argument("--looks", nargs="+", default=["default", "two_led", "fiberscope"])
    ap.add_argument("--methods", nargs="+", default=["init", "diffrend-best", "bronchopt"])
    ap.add_argument("--pairs", type=int, default=240)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--seed", type=int, default=13)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "appearance.txt")
    args = ap.parse_args()

    from bronchopt.dataset.writer import make_dataset
    from bronchopt.eval.harness import evaluate

    torch.set_num_threads(1)
    tables, depth, inside, took = {}, {}, {}, {}
    for look in args.looks:
        bench = args.work / f"bench_{look}"
        if not (bench / "dataset.json").is_file():
            make_dataset([args.case], bench, mode="benchmark", seed=args.seed, look=appearance_of(look),
                         workers=args.workers)
        for method in args.methods:
            res = args.work / "res" / f"{look}_{method}"
            if not (res / "summary.json").is_file():
                t0 = time.perf_counter()
                evaluate(bench, method, res, workers=args.workers, max_pairs=args.pairs, figures=0)
                took[(look, method)] = time.perf_counter() - t0
            tables[(look, method)] = level_table(res / "pairs.csv")
        depth[look], inside[look] = depth_scores(bench)
    costs = shader_costs(args.case, ["default", "randomized", *[lk for lk in args.looks if lk != "default"]])

    lines = machine_lines() + [
        f"benchmark: {args.case} (make-dataset --mode benchmark --seed {args.seed}), evaluate --pairs {args.pairs} "
        f"--workers {args.workers}; looks: {', '.join(args.looks)} (default = the training look)",
        "",
        "(a) shader cost per 200x200 ATM frame, ms (median of 30 frames, ray cast excluded, 1 thread)",
    ]
    lines += [f"    {look:<14}{ms:8.1f}" for look, ms in costs.items()]
    lines += ["", "(b) registration: mean trans mm / rot rad over all pairs, share of pairs worse than init "
              "(> +1 mm or > +0.05 rad)"]
    header = f"    {'look':<12}{'method':<16}" + "".join(f"{lv:>26}" for lv in (*LEVELS, "all"))
    lines.append(header)
    for look in args.looks:
        for method in args.methods:
            t = tables[(look, method)]
            cells = "".join(f"{f'{t[lv][1]:.2f} / {t[lv][2]:.3f} ({100 * t[lv][3]:.0f} %)':>26}" if lv in t
                            else f"{'-':>26}" for lv in (*LEVELS, "all"))
            lines.append(f"    {look:<12}{method:<16}{cells}")
    n = tables[(args.looks[0], args.methods[0])]
    lines.append("    pairs per level: " + ", ".join(f"{lv} {n[lv][0]}" for lv in (*LEVELS, "all") if lv in n))
    lines += ["", "(c) shipped depth network vs the true depth, every benchmark frame: mean SI / mean DS"]
    lines.append(f"    {'look':<12}" + "".join(f"{lv:>18}" for lv in (*LEVELS, "all")))
    for look in args.looks:
        lines.append(f"    {look:<12}" + "".join(f"{f'{depth[look][lv][0]:.4f} / {depth[look][lv][1]:.3f}':>18}"
                                               for lv in (*LEVELS, "all") if lv in depth[look]))
    fov_looks = [look for look in args.looks if inside[look] is not None]
    if fov_looks:
        lines += ["", "(c') the same network, mean SI inside each frame's detected field of view "
                  "(images.detect_fov_mask), on the looks with one"]
        lines.append(f"    {'look':<12}" + "".join(f"{lv:>18}" for lv in (*LEVELS, "all")))
        for look in fov_looks:
            lines.append(f"    {look:<12}" + "".join(f"{inside[look][lv]:>18.4f}" for lv in (*LEVELS, "all")
                                                   if lv in inside[look]))
    if took:
        lines += ["", "evaluation wall time this run: " + ", ".join(f"{lk}/{m} {s / 60:.1f} min"
                                                                  for (lk, m), s in took.items())]
    write_results("\n".join(lines) + "\n", args.out)
    (args.out.with_suffix(".json")).write_text(json.dumps(
        {"registration": {f"{lk}/{m}": t for (lk, m), t in tables.items()}, "depth": depth,
         "depth_si_inside_fov": {lk: v for lk, v in inside.items() if v is not None}, "shader_ms": costs},
        indent=1))


if __name__ == "__main__":
    main()
