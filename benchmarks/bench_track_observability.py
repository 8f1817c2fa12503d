"""Tracking, session 3 (issue 10): does the verifier observe a frame's rotation and axial step?

    .venv/bin/python benchmarks/bench_track_observability.py --work out/track_prior [--sequences ...]

On each phantom sequence (as in `bench_track_prior.py`, simulated there) the loop runs with the
rotation held at the tracker's (`rotation_gate=inf`, session-2 settings otherwise); for every
registered frame, the method's raw result R (from the prior P) is scored by the method's own verifier
(`judge()`) with and without its rotation correction and its step along the centerline axis. Rows:
for a relative score gain g / s(R) above each threshold, how many frames pass and in what share of
them the part is right (R's rotation error below P's; R's axial error below P's), and the sum of the
improvements; then the rotation error of the tracker, of the frames' own rotations, and of the running
mean of the frames' rotation measurements applied to the tracker (what `rotation_mean` does). Uses
the ground truth for the evaluation only. ATM_001 is never used here.
Raw results: benchmarks/results/track_observability.txt.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_track_prior import SESSION2  # noqa: E402
from common import machine_lines, write_results  # noqa: E402

from bronchopt.eval.metrics import rotation_error_rad  # noqa: E402
from bronchopt.register.tracking import (  # noqa: E402
    CenterlineAxes, TrackingConfig, damp_axial, track_frames, track_refiner)
from bronchopt.sequence.io import read_sequence  # noqa: E402

THRESHOLDS = (0.0, 0.1, 0.25, 0.5, 1.0)


def probe(seq_dir: Path) -> dict:
    seq = read_sequence(seq_dir)
    case = seq.case()
    method = track_refiner()
    rows, register = [], method.register
    axes = CenterlineAxes(case.tree)

    def spy(frame, case_, T_init, camera):
        r = register(frame, case_, T_init, camera)
        judge = method.judge()
        if judge is not None and not np.array_equal(r.pose, T_init):
            P, R = np.asarray(T_init), r.pose
            axis = axes.tangent(P[:3, 3])
            Rr = R.copy()
            Rr[:3, :3] = P[:3, :3]
            s = judge(np.stack([R, Rr, damp_axial(R, P, axis, 0.0)]))
            rows.append((frame.frame_id, P, R.copy(), s, axis))
        return r

    method.register = spy
    track_frames(seq.rgb, seq.times, seq.tracker, case, seq.camera, method, "track-refiner",
                 TrackingConfig(**{**SESSION2, "rotation_gate": float("inf")}))
    G, E = seq.gt, seq.tracker
    k = np.array([r[0] for r in rows])
    s = np.stack([r[3] for r in rows])
    rel_rot, rel_ax = (s[:, 1] - s[:, 0]) / s[:, 0], (s[:, 2] - s[:, 0]) / s[:, 0]
    rot_P = np.array([rotation_error_rad(r[1], G[i]) for r, i in zip(rows, k)])
    rot_R = np.array([rotation_error_rad(r[2], G[i]) for r, i in zip(rows, k)])
    ax_P = np.array([abs((r[1][:3, 3] - G[i][:3, 3]) @ r[4]) for r, i in zip(rows, k)])
    ax_R = np.array([abs((r[2][:3, 3] - G[i][:3, 3]) @ r[4]) for r, i in zip(rows, k)])
    # the running mean of the measured world rotation offsets R E^-1, applied to the tracker
    z = np.array([Rotation.from_matrix(r[2][:3, :3] @ E[i][:3, :3].T).as_rotvec() for r, i in zip(rows, k)])
    mean = np.cumsum(z, 0) / np.arange(1, len(z) + 1)[:, None]
    rot_mean = np.array([rotation_error_rad(Rotation.from_rotvec(m).as_matrix() @ E[i][:3, :3], G[i][:3, :3])
                         for m, i in zip(mean, k)])
    return dict(n=len(rows), rel_rot=rel_rot, rel_ax=rel_ax, rot_P=rot_P, rot_R=rot_R, ax_P=ax_P, ax_R=ax_R,
                rot_mean=rot_mean, rot_E=np.array([rotation_error_rad(E[i], G[i]) for i in k]))


def cells(rel, err_without, err_with) -> str:
    out = []
    for q in THRESHOLDS:
        sel = rel > q
        right = np.mean(err_with[sel] < err_without[sel]) if sel.any() else np.nan
        out.append(f"{sel.sum()}, {100 * right:.0f} %, {np.sum((err_without - err_with)[sel]):+.2f}")
    return " | ".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="folder of the simulated sequences")
    ap.add_argument("--sequences", nargs="+", default=["phantom0_s0_10_fps", "ph100_s1_15_fps", "ph100_s7_15_fps",
                                                      "ph100_s5_30_fps", "phantom0_s5_30_fps_div_3"])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/track_observability.txt"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    head = " | ".join(f"g/s > {q:g}: n, right, sum" for q in THRESHOLDS)
    rot_lines = ["", "Rotation correction (right: R's rotation error below P's; sum of the improvements, rad):", "",
                 f"| sequence (registered frames) | {head} |", "|---|" + "---|" * len(THRESHOLDS)]
    ax_lines = ["", "Axial step (right: R's axial error below P's; sum of the improvements, mm):", "",
                f"| sequence | {head} |", "|---|" + "---|" * len(THRESHOLDS)]
    mean_lines = ["", "Mean rotation error, rad: the tracker's, the frames' own (R), the running mean of the frames' "
                      "measurements applied to the tracker:", "",
                  "| sequence | tracker | frames' own | running mean |", "|---|---|---|---|"]
    for name in args.sequences:
        d = probe(args.work / name)
        rot_lines.append(f"| {name} ({d['n']}) | {cells(d['rel_rot'], d['rot_P'], d['rot_R'])} |")
        ax_lines.append(f"| {name} | {cells(d['rel_ax'], d['ax_P'], d['ax_R'])} |")
        mean_lines.append(f"| {name} | {d['rot_E'].mean():.4f} | {d['rot_R'].mean():.4f} | {d['rot_mean'].mean():.4f} |")
        print(rot_lines[-1], ax_lines[-1], mean_lines[-1], sep="\n", flush=True)
    write_results("\n".join(machine_lines() + rot_lines + ax_lines + mean_lines) + "\n", args.out)


if __name__ == "__main__":
    main()
