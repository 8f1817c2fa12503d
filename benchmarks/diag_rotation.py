"""Where a method's rotation error lies: roll about the optical axis, or the axis's own tilt (issue 9,
session 14, measurement only; nothing is chosen here).

    .venv/bin/python benchmarks/diag_rotation.py DATASET=RESULTS [DATASET=RESULTS ...] [--label NAME]

Each `RESULTS` is an `evaluate` folder of that `DATASET` (its `poses/<case>.txt`, TUM per pair id).
Per pair, the error rotation `R_true^T R_est` (in the true camera's frame) is split by swing-twist
about the camera's z axis: the twist is the roll error, and the swing is the tilt of the optical axis,
`acos(z_true . z_est)`. Printed per level and over all pairs: the mean rotation error, the mean roll
and tilt, and the share of pairs whose error is mostly roll (|roll| > tilt). The same for `T_init`,
for scale. Rows from several folders are pooled pair by pair.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines  # noqa: E402

from bronchopt.dataset.reader import load_dataset  # noqa: E402
from bronchopt.geometry.se3 import matrix_to_quat, rotation_angle  # noqa: E402
from bronchopt.geometry.tum import read_tum  # noqa: E402


def roll_tilt(R_true: np.ndarray, R_est: np.ndarray) -> tuple[float, float, float]:
    """(total, |roll|, tilt) rad of the error rotation `E = R_true^T R_est`: its geodesic angle, the
    magnitude of its twist about the camera's z axis (`2 atan2(q_z, q_w)` of its quaternion), and the
    angle between the two optical axes (its swing, `acos(E_22)`)."""
    Rt, Re = torch.tensor(R_true, dtype=torch.float64), torch.tensor(R_est, dtype=torch.float64)
    E = Rt.T @ Re
    qx, qy, qz, qw = matrix_to_quat(E).tolist()
    roll = abs(2.0 * math.atan2(qz, qw))
    roll = min(roll, 2.0 * math.pi - roll)  # the twist's angle in [0, pi]
    tilt = math.acos(max(-1.0, min(1.0, float(E[2, 2]))))  # z_true . z_est, both in the true frame
    return float(rotation_angle(Rt, Re)), roll, tilt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="DATASET=RESULTS")
    ap.add_argument("--label", default="")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "diag_rotation.txt")
    args = ap.parse_args()
    rows: dict[str, dict[str, list]] = {"est": defaultdict(list), "init": defaultdict(list)}
    for spec in args.runs:
        data, _, res = spec.partition("=")
        ds = load_dataset(Path(data))
        for name, case in ds.cases.items():
            ids, P = read_tum(Path(res) / "poses" / f"{name}.txt")
            est = {int(i): P[j].numpy() for j, i in enumerate(ids)}
            for pair in case.pairs:
                if pair.pair_id not in est:
                    continue
                R_true = case.poses[pair.frame_id][:3, :3]
                for kind, R in (("est", est[pair.pair_id][:3, :3]), ("init", pair.T_init[:3, :3])):
                    r = roll_tilt(R_true, R)
                    rows[kind][pair.level].append(r)
                    rows[kind]["all"].append(r)
    lines = machine_lines() + [f"runs: {' '.join(args.runs)}", f"label: {args.label}",
                               "kind  level   n     rot rad  |roll| rad  tilt rad  mostly roll %"]
    for kind in ("init", "est"):
        for level in ("easy", "medium", "hard", "all"):
            a = np.array(rows[kind][level])
            if len(a) == 0:
                continue
            lines.append(f"{kind:5s} {level:6s} {len(a):5d}  {a[:, 0].mean():.4f}   {a[:, 1].mean():.4f}     "
                         f"{a[:, 2].mean():.4f}    {100 * (a[:, 1] > a[:, 2]).mean():.1f}")
    print("\n".join(lines))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "a") as f:
        f.write("\n".join(lines) + "\n\n")


if __name__ == "__main__":
    main()
