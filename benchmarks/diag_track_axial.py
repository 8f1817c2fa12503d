"""Which registered frames' steps along the airway's axis are right (issue 10, session 6; exploration).

    .venv/bin/python benchmarks/diag_track_axial.py --work out/track_prior --sequences ph100:11:15 \
        [--depth-noise 0 0.01] [--noise-grid 2] [--out benchmarks/results/track_axial_diag.txt]

Tracks each sequence with the default loop and records, on every registered non-anchored frame, what the
axial gate (`gate_correction`) saw: the verifier's score of the result (the frame's residual, `s0`), the
score without the step along the axis (`s_without`), the step's length along the axis, and whether the
step moved the camera centre towards the true one along the axis (from `gt.txt`, read here, after the
loop, never by the method). Rows: per residual band, the share of right steps and their mean signed
gain along the axis (mm, > 0 = towards the truth), so that a gate on the evidence can be judged against
the one-sided test. ATM_001 is never used here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_track_prior import _parse_sequence, run_variant  # noqa: E402
from common import machine_lines, write_results  # noqa: E402

import bronchopt.register.tracking as tracking  # noqa: E402
from bronchopt.sequence.io import read_sequence  # noqa: E402
from bronchopt.sequence.simulate import SequenceConfig, simulate_sequence  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--cases-root", type=Path, default=Path("out"))
    ap.add_argument("--sequences", nargs="+", required=True)
    ap.add_argument("--depth-noise", type=float, nargs="+", default=[0.0, 0.01])
    ap.add_argument("--noise-grid", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/track_axial_diag.txt"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    calls: list[dict] = []
    original = tracking.gate_correction

    def recording(T_reg, T_prior, judge, axis, rotation_gate, axial_gate, axial_probe_mm=None):
        if axis is not None:
            T = np.array(T_reg, dtype=np.float64)
            T[:3, :3] = T_prior[:3, :3]
            s = np.asarray(judge(np.stack([T, tracking.damp_axial(T, T_prior, axis, 0.0)])), dtype=np.float64)
            k = sys._getframe(1).f_locals["k"]  # the frame index of `track_frames`' loop (a diagnosis hook)
            calls.append(dict(k=k, reg=T.copy(), prior=np.array(T_prior), axis=np.array(axis), s0=s[0], s1=s[1]))
        return original(T_reg, T_prior, judge, axis, rotation_gate, axial_gate, axial_probe_mm)

    tracking.gate_correction = recording
    lines = machine_lines() + [""]
    for spec in args.sequences:
        case_name, seed, fps, div = _parse_sequence(spec)
        seq_dir = args.work / (f"{case_name} s{seed} {fps:g} fps" + (f" div {div:g}" if div else "")).replace(" ", "_")
        if not (seq_dir / "sequence.json").is_file():
            simulate_sequence(args.cases_root / case_name, seq_dir, SequenceConfig(
                seed=seed, seconds=10.0, fps=fps, divergence_mm=div), progress=False)
        seq = read_sequence(seq_dir)
        case = seq.case()
        centres = seq.gt[:, :3, 3]
        for noise in args.depth_noise:
            calls.clear()
            run_variant(seq, case, tracking.DEFAULT_METHOD, {}, noise, seed, None, args.noise_grid)
            gains, s0, rel, sdf = [], [], [], []
            for c in calls:
                ki = c["k"]
                a = c["axis"]
                step = float((c["reg"][:3, 3] - c["prior"][:3, 3]) @ a)
                err_before = float((c["prior"][:3, 3] - centres[ki]) @ a)
                gains.append(abs(err_before) - abs(err_before + step))
                s0.append(c["s0"])
                rel.append((c["s1"] - c["s0"]) / max(c["s0"], 1e-12))
                sdf.append(float(case.sdf.sample(centres[ki])))
            gains, s0, rel, sdf = map(np.asarray, (gains, s0, rel, sdf))
            lines.append(f"## {spec} depth noise {noise:g} (grid {args.noise_grid}): {len(gains)} gated frames, "
                         f"residual median {np.median(s0):.4f}")
            lines.append("| residual band | frames | right % | mean gain mm | kept by the one-sided test % | "
                         "right among kept % | gain of kept mm | wide (sdf < -5 mm) % |")
            lines.append("|---|---|---|---|---|---|---|---|")
            edges = [0, 0.001, 0.002, 0.003, 0.005, 1.0]
            for lo, hi in zip(edges[:-1], edges[1:]):
                m = (s0 >= lo) & (s0 < hi)
                if not m.any():
                    continue
                kept = m & (rel > 0)
                lines.append(f"| {lo:.3f}-{hi:.3f} | {m.sum()} | {100 * np.mean(gains[m] > 0):.0f} | {gains[m].mean():+.3f} | "
                             f"{100 * kept.sum() / m.sum():.0f} | {100 * np.mean(gains[kept] > 0) if kept.any() else float('nan'):.0f} | "
                             f"{gains[kept].sum() / max(kept.sum(), 1):+.3f} | {100 * np.mean(sdf[m] < -5):.0f} |")
            lines.append("")
            print("\n".join(lines[-9:]), flush=True)
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
