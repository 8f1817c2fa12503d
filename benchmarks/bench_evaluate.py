"""Overhead of `bronchopt evaluate` per pair (metrics + I/O), measured with the `init` method.

    .venv/bin/python benchmarks/bench_evaluate.py [--case out/cases/ATM_001] [--dataset DIR]

Builds (or reuses, with --dataset) a benchmark on the case, then measures in one run:
(a) the per-pair stages on one core: RGB and depth PNG reads, the Embree depth at the estimate, the
    metrics (DS, NC, SI, pose errors, in-lumen);
(b) `evaluate(..., "init")` end to end with 1 and 2 workers, without figures: wall time per pair
    (the method itself takes ~0 ms, so this is the harness's overhead); and the figures' cost.
Target: <= 5 ms per pair. Results go to benchmarks/results/evaluate.txt.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.writer import make_dataset
from bronchopt.eval.harness import evaluate
from bronchopt.eval.metrics import pair_metrics
from bronchopt.render.raycast import Raycaster

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, median_ms, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TARGET_MS = 5.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--case", type=Path, default=REPO / "out" / "cases" / "ATM_001")
    parser.add_argument("--dataset", type=Path, help="an existing benchmark dataset (default: build one)")
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks" / "results" / "evaluate.txt")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        dataset = args.dataset
        if dataset is None:
            if not (args.case / "case.json").is_file():
                print(f"{args.case} is not a prepared case; run `bronchopt prepare` first", file=sys.stderr)
                return 2
            dataset = tmp / "bench"
            make_dataset([args.case], dataset, mode="benchmark", seed=0, workers=2, progress=False)
        ds = load_dataset(dataset)
        pairs = ds.pairs()
        case = ds.cases[pairs[0].case]
        anatomy = case.anatomy()
        rc = Raycaster.from_mesh(anatomy.mesh)
        sample = pairs[:: max(1, len(pairs) // 100)]
        depth_at = {p.pair_id: rc.cast(p.T_init, case.camera).depth[0].numpy() for p in sample}

        rows = [
            ("(a) read RGB PNG", median_ms(lambda p: case.image(p.frame_id), sample), ""),
            ("    read depth PNG", median_ms(lambda p: case.depth(p.frame_id), sample), ""),
            ("    Embree depth at the estimate", median_ms(lambda p: rc.cast(p.T_init, case.camera), sample), ""),
            ("    metrics (pose errors, DS, NC, SI, in-lumen)", median_ms(
                lambda p: pair_metrics(p.T_init, case.poses[p.frame_id], depth_at[p.pair_id],
                                       case.depth(p.frame_id), case.camera, sdf_grid=anatomy.sdf), sample), ""),
        ]
        for workers in (1, 2):
            t0 = time.perf_counter()
            evaluate(dataset, "init", tmp / f"r{workers}", workers=workers, figures=0, progress=False)
            wall = time.perf_counter() - t0
            ms = 1e3 * wall / len(pairs)
            rows.append((f"(b) evaluate init, {workers} worker(s), per pair", ms,
                         f"<= {TARGET_MS:g} ({'met' if ms <= TARGET_MS else 'MISSED'}); {len(pairs)} pairs in {wall:.1f} s"))
        t0 = time.perf_counter()
        evaluate(dataset, "init", tmp / "fig", workers=2, figures=6, progress=False)
        rows.append(("    with figures (6 pairs + histograms), per pair", 1e3 * (time.perf_counter() - t0) / len(pairs), ""))

    lines = machine_lines() + [f"dataset:  {dataset} ({len(pairs)} pairs)", "",
                               f"{'measure':<58}{'ms':>8}  notes", "-" * 100]
    lines += [f"{name:<58}{value:8.2f}  {note}" for name, value, note in rows]
    text = "\n".join(lines) + "\n"
    write_results(text, args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
