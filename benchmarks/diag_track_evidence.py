"""Does a trachea frame's evidence support the true pose? (issue 10, session 9; a diagnosis, chooses nothing)

    .venv/bin/python benchmarks/diag_track_evidence.py tangent|grid|search SEQ [SEQ ...]

On every tenth of a simulated sequence's first 100 frames (the trachea), the verifier's score (the
tracking refiner's settings) under the true depth, ct3's estimate (`benchmarks/weights/depth_net_s5_ct3.pt` with TTA 4, the
shipped estimator until session 9) and the noise-trained ctn alone (`benchmarks/weights/depth_net_s7_ctn.pt`, a member of
the shipped ensemble since session 9):
- `tangent`: the true pose shifted along the centerline tangent, -10 ... +10 mm; each frame's best shift;
- `grid`: camera centres on a grid around the truth (camera x, y -6 ... 6 mm, z -10 ... 4 mm), with the
  true and with the tracker's rotation; the lowest point and its score against the truth's;
- `search`: `track-refiner` and `diffrend-best` from the tracker pose (ctn's estimate), their errors
  and scores against the truth's.
Raw output of session 9: benchmarks/results/track_evidence_s9.txt.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from bronchopt.eval.metrics import rotation_error_rad, translation_error_mm
from bronchopt.images import rgb_to_tensor
from bronchopt.models.depth_net import load_depth_estimator
from bronchopt.register.base import Frame
from bronchopt.register.diffrend import VARIANTS, CaseParts, DiffRendMethod
from bronchopt.register.refiner import RefinerConfig
from bronchopt.register.tracking import TRACK_REFINER, CenterlineAxes, track_refiner
from bronchopt.register.verify import Evidence, VerifierConfig
from bronchopt.sequence.io import read_sequence

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CT3, CTN  # noqa: E402



def _depth(seq, k: int, estimator) -> np.ndarray:
    return seq.true_depth(k) if estimator is None else estimator(rgb_to_tensor(seq.rgb(k))[None])[0].numpy()


def tangent(seq, parts, estimators: dict) -> None:
    axes, S = CenterlineAxes(seq.case().tree), np.arange(-10.0, 10.1, 1.0)
    best = {n: [] for n in estimators}
    for k in range(5, 100, 10):
        G = seq.gt[k]
        a = axes.tangent(G[:3, 3])
        a = a * np.sign(a @ G[:3, 2])
        C = np.repeat(G[None], len(S), 0)
        C[:, :3, 3] += S[:, None] * a
        for n, e in estimators.items():
            best[n].append(float(S[np.argmin(parts.verifier.score(C, Evidence(_depth(seq, k, e), G), seq.camera))]))
    for n, v in best.items():
        print(f"  {n:<8} best shift along the tangent per frame (mm) {v}")


def grid(seq, parts, estimators: dict) -> None:
    L, A = np.arange(-6, 6.1, 1.5), np.arange(-10, 4.1, 2.0)
    off = np.array([[x, y, z] for x in L for y in L for z in A])
    i0 = int(np.argmin(np.abs(off).sum(1)))
    for k in range(10, 100, 20):
        G = seq.gt[k]
        for label, R in (("true R", G[:3, :3]), ("tracker R", seq.tracker[k][:3, :3])):
            C = np.repeat(G[None], len(off), 0)
            C[:, :3, :3] = R
            C[:, :3, 3] += off @ G[:3, :3].T  # offsets in the true camera frame
            line = [f"k={k:3d} {label:<9}"]
            for n, e in estimators.items():
                ev = Evidence(_depth(seq, k, e), G)
                s = np.concatenate([parts.verifier.score(C[i:i + 200], ev, seq.camera) for i in range(0, len(C), 200)])
                b = int(np.argmin(s))
                line.append(f"{n}: lowest at x{off[b, 0]:+.1f} y{off[b, 1]:+.1f} z{off[b, 2]:+.0f} "
                            f"({1000 * s[b]:.1f} vs truth's centre {1000 * s[i0]:.1f})")
            print("  " + "  ".join(line))


def search(seq, estimator) -> None:
    case = seq.case()
    methods = {"track-refiner": track_refiner(estimator=estimator),
               "diffrend-best": DiffRendMethod(**VARIANTS["diffrend-best"], estimator=estimator)}
    errors = {n: [] for n in methods}
    for k in range(5, 100, 10):
        G, E = seq.gt[k], seq.tracker[k]
        line = [f"k={k:3d} tracker {translation_error_mm(E, G):.2f} mm"]
        for n, m in methods.items():
            r = m.register(Frame(case=case.name, frame_id=k, rgb=seq.rgb(k)), case, E, seq.camera)
            judge = m.judge()
            s = judge(np.stack([r.pose, G])) if judge else [np.nan, np.nan]
            errors[n].append(translation_error_mm(r.pose, G))
            line.append(f"{n} {errors[n][-1]:.2f} mm / {rotation_error_rad(r.pose, G):.3f} rad, "
                        f"score {1000 * s[0]:.1f} vs truth {1000 * s[1]:.1f}")
        print("  " + "  ".join(line))
    print("  mean error (mm):", {n: round(float(np.mean(v)), 2) for n, v in errors.items()})


def main(argv: list[str]) -> None:
    if len(argv) < 2 or argv[0] not in ("tangent", "grid", "search"):
        print(__doc__)
        raise SystemExit(2)
    torch.set_num_threads(2)
    ctn = load_depth_estimator(CTN)
    estimators = {"true": None, "ct3": load_depth_estimator(CT3, tta=4), "ctn": ctn}
    for seq_dir in argv[1:]:
        seq = read_sequence(seq_dir)
        print(f"{seq_dir} ({argv[0]})")
        if argv[0] == "search":
            search(seq, ctn)
            continue
        parts = CaseParts.build(seq.case(), RefinerConfig(**TRACK_REFINER), VerifierConfig(), None)
        (tangent if argv[0] == "tangent" else grid)(seq, parts, estimators)


if __name__ == "__main__":
    main(sys.argv[1:])
