"""Video navigation benchmark (issue 10): simulation frames/s, tracking frames/s end to end and per stage
on one torch thread, and the accuracy of the track loop on phantom sequences.

    .venv/bin/python benchmarks/bench_tracking.py --cases CASE [CASE ...] [--seeds 1 7] [--seconds 10] [--fps 15]
        [--runs track-refiner:none track-refiner:blend diffrend-best:none] [--atm ATM_CASE]

For each case and seed a sequence is simulated (timed), then tracked with each METHOD:SMOOTHING run
(diffrend-best: the same refiner from 9 starts, to show whether a good prior makes one start enough;
timed per stage; the overlay/DS pass is reported separately since a live system would not run
it). `--atm` adds the acceptance runs on a prepared ATM_001 (seed 5, with and without `--divergence 3`),
which evaluate only: no setting is chosen on them. Raw results: benchmarks/results/tracking.txt (`--out`),
and the `track` reports of the ATM runs beside it (`<out stem>_atm_seed5[_div3].md`).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, stage_ms, write_results  # noqa: E402

from bronchopt.register.base import make_method  # noqa: E402
from bronchopt.register.tracking import TrackingConfig, track_frames  # noqa: E402
from bronchopt.eval.sequence_metrics import trajectory_metrics  # noqa: E402
from bronchopt.sequence.cli import track_sequence  # noqa: E402
from bronchopt.sequence.io import read_sequence  # noqa: E402
from bronchopt.sequence.simulate import SequenceConfig, simulate_sequence  # noqa: E402


def _row(label: str, seq, P: np.ndarray, case, fps: float, stages: dict) -> str:
    m = trajectory_metrics(P, seq.gt, seq.times, case.sdf, case.tree, seq.target)
    k = trajectory_metrics(seq.tracker, seq.gt, seq.times, case.sdf, case.tree, seq.target)
    st = ", ".join(f"{a} {b:.1f}" for a, b in stages.items())
    return (f"| {label} | {k['ate_mm']['rmse']:.2f} | {m['ate_mm']['rmse']:.2f} | {m['ate_mm']['max']:.2f} | "
            f"{m['rot_rad']['mean']:.3f} | {m['rpe']['trans_rmse_mm']:.2f} | {100 * m['acc_2mm_0.1rad']:.1f} | "
            f"{100 * m['in_lumen']:.1f} | {100 * m['branch_rate']:.1f} | {fps:.1f} | {st} |")


def track_once(seq_dir: Path, method_name: str, config: TrackingConfig) -> tuple[np.ndarray, float, dict]:
    seq = read_sequence(seq_dir)
    case = seq.case()
    method = make_method(method_name)
    records = track_frames(seq.rgb, seq.times, seq.tracker, case, seq.camera, method, method_name, config)
    ms, stages = stage_ms(records)
    return np.stack([r.pose for r in records]), 1000.0 / ms, stages


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=Path, nargs="+", required=True, help="prepared phantom cases")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 7])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--runs", nargs="+", default=["track-refiner:none", "track-refiner:blend", "diffrend-best:none"],
                    help="METHOD:SMOOTHING pairs tracked on every sequence")
    ap.add_argument("--atm", type=Path, help="prepared ATM_001 (acceptance runs, evaluation only)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/tracking.txt"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    lines = machine_lines() + ["", "| sequence / method / smoothing | tracker ATE mm | ATE RMSE mm | max mm | rot rad | "
                                   "RPE 1 s mm | <2 mm & 0.1 rad % | in-lumen % | branch % | fps | ms per stage |",
                               "|---|---|---|---|---|---|---|---|---|---|---|"]
    sim_lines = []
    with tempfile.TemporaryDirectory(prefix="bench_tracking.") as tmp:
        tmp = Path(tmp)
        for case_dir in args.cases:
            for seed in args.seeds:
                seq_dir = tmp / f"{case_dir.name}_s{seed}"
                t0 = time.perf_counter()
                meta = simulate_sequence(case_dir, seq_dir, SequenceConfig(seed=seed, seconds=args.seconds,
                                                                            fps=args.fps), progress=False)
                dt = time.perf_counter() - t0
                sim_lines.append(f"simulate {case_dir.name} seed {seed}: {meta['frames']} frames (200x200) in "
                                 f"{dt:.1f} s = {meta['frames'] / dt:.1f} frames/s (case load included)")
                seq = read_sequence(seq_dir)
                case = seq.case()
                for run in args.runs:
                    method, _, smoothing = run.partition(":")
                    P, fps, stages = track_once(seq_dir, method, TrackingConfig(smoothing=smoothing or "none"))
                    lines.append(_row(f"{case_dir.name} s{seed} / {method} / {smoothing}", seq, P, case, fps, stages))
                    print(lines[-1], flush=True)
        if args.atm is not None:
            for div in (0.0, 3.0):
                seq_dir = tmp / f"atm_div{div:g}"
                simulate_sequence(args.atm, seq_dir, SequenceConfig(seed=5, divergence_mm=div), progress=False)
                out = tmp / f"atm_track_div{div:g}"
                t0 = time.perf_counter()
                s = track_sequence(seq_dir, "track-refiner", out, progress=False)
                total = time.perf_counter() - t0
                c, k = s["corrected"], s["tracker"]
                md = out / "summary.md"
                if md.is_file():  # the `track` report of the default run, kept beside tracking.txt
                    name = f"{args.out.stem}_atm_seed5" + ("_div3" if div else "") + ".md"
                    (args.out.parent / name).write_text(md.read_text().replace(str(tmp), "<tmp>"))
                label = f"ATM_001 seed 5 divergence {div:g} / track-refiner / default ({TrackingConfig().smoothing})"
                lines.append(f"| {label} | {k['ate_mm']['rmse']:.2f} | "
                             f"{c['ate_mm']['rmse']:.2f} | {c['ate_mm']['max']:.2f} | {c['rot_rad']['mean']:.3f} | "
                             f"{c['rpe']['trans_rmse_mm']:.2f} | {100 * c['acc_2mm_0.1rad']:.1f} | "
                             f"{100 * c['in_lumen']:.1f} | {100 * c['branch_rate']:.1f} | {s['timing']['fps']:.1f} | "
                             f"{', '.join(f'{a} {b:.1f}' for a, b in s['timing']['stages_ms'].items())} |")
                sim_lines.append(f"ATM divergence {div:g}: whole `track` incl. overlay/DS pass {total:.1f} s; "
                                 f"summary {json.dumps({'tracker_ate': k['ate_mm'], 'corrected_ate': c['ate_mm']})}")
                print(lines[-1], flush=True)
    write_results("\n".join(lines + [""] + sim_lines) + "\n", args.out)


if __name__ == "__main__":
    main()
