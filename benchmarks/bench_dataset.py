"""Dataset generation speed on a prepared case (`make_dataset`), against the bare Embree depth rate.

    .venv/bin/python benchmarks/bench_dataset.py [--case out/cases/ATM_001] [--mode benchmark]
        [--pairs N] [--step-mm 5] [--workers 2] [--out DIR (kept; default a temporary folder)]

Measures, in one run on one machine:
(a) the bare Embree rate: `Raycaster.cast` of 200x200 depth maps in this process (one core), median
    over 100 ground-truth poses of the benchmark sampler;
(b) the per-frame stages of the writer in this process (one core): the ground-truth cast, the RGB
    `Shader`, the initial-pose sampling (SDF + co-visibility rays + quantisation), the PNG encoding;
(c) `make_dataset` end to end with the given workers (default: benchmark mode, every 5 mm, all
    pairs): wall time, and the steady rate (N - 3) / (t_N - t_3), where t_3 is a run of 3 pairs that
    measures the fixed cost (pool start-up, case loading, pose sampling, case files); the very first
    run of a process also starts the forkserver, which is timed separately;
(d) the pairs per level and the mean initial translation/rotation errors per level, beside the
    paper's (Table 2 caption: easy 1.94 mm / 0.14 rad, medium 4.29 / 0.34, hard 6.96 / 0.49).
The target is 10,000 pairs at 200x200 with RGB + depth PNGs in <= 60 s on 2 cores, i.e. >= 167
pairs/s. Results go to benchmarks/results/dataset.txt with the date, machine, load and command.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bronchopt.case import load_case
from bronchopt.dataset.sampling import (SamplingConfig, centerline_poses, grid_surface_points, quantize_pose,
                                        sample_initial_pose, spread_evenly)
from bronchopt.dataset.writer import make_dataset
from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.images import depth_to_uint16, encode_png, rgb_to_uint8
from bronchopt.render.appearance import Shader
from bronchopt.render.raycast import Raycaster

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, median_ms  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TARGET_PAIRS_PER_S = 10_000 / 60.0
PAPER = {"easy": (1.94, 0.14), "medium": (4.29, 0.34), "hard": (6.96, 0.49)}






def stage_times(case_dir: Path, n: int) -> tuple[list[tuple[str, float]], float]:
    """(stage, median ms) on one core, and the bare Embree 200x200 ms per map."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        case = load_case(case_dir)
        raycaster = Raycaster.from_mesh(case.mesh)
        shader = Shader(raycaster)
        cam = DEFAULT_CAMERA
        cfg = SamplingConfig.for_mode("benchmark")
        samples = spread_evenly(centerline_poses(case.tree, cfg, np.random.default_rng(0), sdf=case.sdf), n)
        poses = [quantize_pose(s.T_world_cam)[0] for s in samples]
        embree = median_ms(lambda T: raycaster.cast(T, cam), poses)
        hits = [raycaster.cast(T, cam) for T in poses]
        idx = list(range(len(poses)))
        rgb = [rgb_to_uint8(shader(hits[i], torch.as_tensor(poses[i]), cam)[0]) for i in idx]
        stages = [
            ("ground-truth cast 200x200 (Embree)", embree),
            ("RGB Shader 200x200", median_ms(lambda i: shader(hits[i], torch.as_tensor(poses[i]), cam), idx)),
            ("initial pose: SDF + co-visibility + quantise", median_ms(
                lambda i: sample_initial_pose(poses[i], grid_surface_points(hits[i].depth[0].numpy(), poses[i], cam,
                                                                            cfg.covis_grid),
                                              raycaster, case.sdf, cam, cfg, np.random.default_rng(i)), idx)),
            ("PNG encode RGB (zlib 1, Up filter)", median_ms(lambda i: encode_png(rgb[i]), idx)),
            ("PNG encode depth", median_ms(lambda i: encode_png(depth_to_uint16(hits[i].depth[0])), idx)),
        ]
        return stages, embree
    finally:
        torch.set_num_threads(threads)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--case", type=Path, default=REPO / "out" / "cases" / "ATM_001")
    parser.add_argument("--mode", choices=("benchmark", "train"), default="benchmark")
    parser.add_argument("--pairs", type=int, help="pairs per case (default: all; train: length / step)")
    parser.add_argument("--step-mm", type=float, default=5.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="keep the dataset here (default: a temporary folder, deleted)")
    parser.add_argument("--results", type=Path, default=REPO / "benchmarks" / "results" / "dataset.txt")
    args = parser.parse_args(argv)

    lines = machine_lines()
    stages, embree_ms = stage_times(args.case, 100)
    embree_rate = 1e3 / embree_ms
    tmp = Path(tempfile.mkdtemp(prefix="bench_dataset_"))
    out = args.out or tmp / "ds"
    try:
        kw = dict(mode=args.mode, seed=args.seed, workers=args.workers, step_mm=args.step_mm, progress=False)
        t0 = time.perf_counter()
        make_dataset([args.case], tmp / "cold", pairs_per_case=3, **kw)  # also starts the forkserver
        cold_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        make_dataset([args.case], tmp / "warm", pairs_per_case=3, **kw)
        fixed_s = time.perf_counter() - t0
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        meta = make_dataset([args.case], out, pairs_per_case=args.pairs, **kw)
        total_s = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n = meta["counts"]["total"]
    case = meta["cases"][0]
    rate = n / total_s
    steady = (n - 3) / max(total_s - fixed_s, 1e-9)

    def row(name: str, value: float, unit: str, digits: int = 2) -> str:
        return f"{name:<52}{value:>10.{digits}f}  {unit}"

    lines += [
        f"case:     {args.case} ({case['frames_sampled']} frames sampled, {case['frames_dropped']} dropped, "
        f"{n} pairs; mode {args.mode}, step {args.step_mm} mm, seed {args.seed})",
        f"workers:  {args.workers}; load average {load:.2f} just before (c)",
        "",
        f"{'measure':<52}{'value':>10}  unit",
        "-" * 76,
        row("(a) bare Embree 200x200 depth, one core", embree_rate, f"maps/s ({embree_ms:.2f} ms/map)", 1),
    ]
    lines += [row(f"(b) {name}", ms, "ms") for name, ms in stages]
    verdict = "met" if steady >= TARGET_PAIRS_PER_S else "MISSED"
    lines += [
        row("    sum of the stages above", sum(ms for _, ms in stages), "ms per frame, one core"),
        row(f"(c) make_dataset wall time, {n} pairs", total_s, "s"),
        row("    fixed cost: 3-pair run, first in the process", cold_s, "s"),
        row("    fixed cost: 3-pair run, forkserver running", fixed_s, "s"),
        row("    overall rate", rate, "pairs/s", 1),
        row("    steady rate", steady, f"pairs/s (target >= {TARGET_PAIRS_PER_S:.0f}: {verdict})", 1),
        row("    steady rate / bare Embree rate (one core)", steady / embree_rate, ""),
        row("    projected 10,000 pairs (first fixed + 10,000 / steady)", 10_000 / steady + cold_s,
            "s (target <= 60)", 1),
        "",
        f"(d) {'level':<8}{'pairs':>7}{'init trans mm':>22}{'init rot rad':>20}{'paper mm / rad':>18}",
    ]
    for lv in ("easy", "medium", "hard"):
        e = case["initial_error"].get(lv)
        if e:
            lines.append(f"    {lv:<8}{case['counts'][lv]:>7}{e['trans_mm_mean']:>12.2f} ± {e['trans_mm_std']:<6.2f}"
                         f"{e['rot_rad_mean']:>10.3f} ± {e['rot_rad_std']:<6.3f}"
                         f"{PAPER[lv][0]:>10.2f} / {PAPER[lv][1]:.2f}")
        else:
            lines.append(f"    {lv:<8}{0:>7}")
    lines.append(f"    mean co-visible fraction {case['covisible_mean']}")
    text = "\n".join(lines) + "\n"
    print(text, end="")
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(text)
    if args.out:
        print(f"dataset kept in {args.out} ({json.dumps(meta['counts'])})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
