"""Does the frame's depth pin the axial position in the trachea? (issue 10, a diagnosis; chooses nothing)

    .venv/bin/python benchmarks/diag_track_trachea.py SEQ [SEQ ...]

For every tenth of a simulated sequence's first 100 frames (the trachea), the verifier's score (with
the tracking refiner's settings) of the true pose shifted along its own optical axis by -6 ... +6 mm,
with the true depth, the shipped network's estimate and the noise-trained
`benchmarks/weights/depth_net_s7_ctn.pt` (not shipped). Printed per depth source: each frame's best
shift (mm), and the mean over the frames of the score minus the score at the truth (x 1000).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from bronchopt.images import rgb_to_tensor
from bronchopt.models.depth_net import load_depth_estimator
from bronchopt.register.diffrend import CaseParts
from bronchopt.register.refiner import RefinerConfig
from bronchopt.register.tracking import TRACK_REFINER
from bronchopt.register.verify import Evidence, VerifierConfig
from bronchopt.sequence.io import read_sequence

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CT3, CTN  # noqa: E402

SHIFTS_MM = np.arange(-6.0, 6.1, 1.0)


def axial_scores(seq_dir: Path, estimators: dict) -> dict[str, np.ndarray]:
    """{depth source: (frames, shifts) verifier scores of the true pose shifted along its optical axis}."""
    seq = read_sequence(seq_dir)
    parts = CaseParts.build(seq.case(), RefinerConfig(**TRACK_REFINER), VerifierConfig(), None)
    out = {name: [] for name in estimators}
    for k in range(5, min(100, len(seq)), 10):
        G = seq.gt[k]
        C = np.repeat(G[None], len(SHIFTS_MM), 0)
        C[:, :3, 3] += SHIFTS_MM[:, None] * G[:3, 2]
        for name, est in estimators.items():
            depth = seq.true_depth(k) if est is None else est(rgb_to_tensor(seq.rgb(k))[None])[0].numpy()
            out[name].append(parts.verifier.score(C, Evidence(depth, G), seq.camera))
    return {name: np.array(v) for name, v in out.items()}


def main(argv: list[str]) -> None:
    torch.set_num_threads(2)
    # "shipped" is ct3, the shipped network when this ran (session 8), so that its raw file reproduces
    estimators = {"true depth": None, "shipped": load_depth_estimator(CT3, tta=4), "ctn": load_depth_estimator(CTN)}
    zero = int(np.argmin(np.abs(SHIFTS_MM)))
    for seq_dir in argv:
        print(seq_dir, "- shifts", SHIFTS_MM.tolist())
        for name, scores in axial_scores(Path(seq_dir), estimators).items():
            best = SHIFTS_MM[np.argmin(scores, axis=1)].tolist()
            rel = np.round(1000 * (scores - scores[:, [zero]]).mean(0), 2).tolist()
            print(f"  {name:<11} best shift per frame {best}\n  {'':<11} mean score - at truth (x1000) {rel}")


if __name__ == "__main__":
    main(sys.argv[1:])
