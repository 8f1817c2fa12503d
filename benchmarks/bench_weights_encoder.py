"""Encoders side by side (issue 11 retraining): RGB <-> depth retrieval of the CLS descriptor.

    .venv/bin/python benchmarks/bench_weights_encoder.py \
        --encoders shipped=bronchopt/weights/encoder.pt new=out/train_rand/runs/encoder/encoder.pt \
        --data p107_default=out/val_default/p107 p107_randomized=out/train_rand/data/p107 [atm_...=...]

Each dataset's frames (at most `--frames`, spread evenly) in consecutive groups of 32: the share of
frames whose CLS descriptor's most similar depth descriptor (the true depth at the same pose) is its
own, and the reverse (`losses.infonce.retrieval_accuracy`; chance 1/32), at 128 px. Phantom datasets
choose, ATM_001 datasets only measure. Results: benchmarks/results/weights_encoder.txt / .json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from bronchopt.dataset.reader import load_dataset
from bronchopt.images import depth_to_input, resize_depth, resize_rgb, rgb_to_input, rgb_to_tensor
from bronchopt.losses.infonce import retrieval_accuracy
from bronchopt.models.encoder import load_encoder

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SIZE, GROUP = 128, 32


@torch.no_grad()
def top1(encoder, root: Path, frames: int) -> float:
    """Mean RGB<->depth top-1 retrieval over groups of GROUP frames of a dataset."""
    ds = load_dataset(root)
    pairs = ds.pairs()
    pairs = [pairs[i] for i in np.linspace(0, len(pairs) - 1, min(frames, len(pairs))).round().astype(int)]
    accs = []
    for s in range(0, len(pairs) - GROUP + 1, GROUP):
        group = pairs[s:s + GROUP]
        rgb = torch.cat([resize_rgb(rgb_to_tensor(ds.cases[p.case].image(p.frame_id))[None], SIZE) for p in group])
        depth = torch.stack([resize_depth(torch.from_numpy(ds.cases[p.case].depth(p.frame_id)), SIZE) for p in group])
        a = F.normalize(encoder(rgb_to_input(rgb)).cls_token, dim=-1)
        b = F.normalize(encoder(depth_to_input(depth)).cls_token, dim=-1)
        accs.append(retrieval_accuracy(a, b))
    return float(np.mean(accs))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--encoders", nargs="+", required=True, metavar="NAME=FILE")
    ap.add_argument("--data", nargs="+", required=True, metavar="LABEL=FOLDER")
    ap.add_argument("--frames", type=int, default=288)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "weights_encoder.txt")
    args = ap.parse_args()
    torch.set_num_threads(1)
    encs = dict(s.split("=", 1) for s in args.encoders)
    data = dict(s.split("=", 1) for s in args.data)
    res = {n: {lb: top1(load_encoder(f).eval(), Path(d), args.frames) for lb, d in data.items()}
           for n, f in encs.items()}
    lines = machine_lines() + ["encoders: " + ", ".join(f"{k} = {v}" for k, v in encs.items()),
                               f"RGB<->depth top-1 of the CLS descriptor, groups of {GROUP} (chance "
                               f"{1 / GROUP:.3f}), at most {args.frames} frames per dataset", "",
                               f"    {'data':<20}" + "".join(f"{n:>12}" for n in encs)]
    lines += [f"    {lb:<20}" + "".join(f"{res[n][lb]:12.3f}" for n in encs) for lb in data]
    write_results("\n".join(lines) + "\n", args.out)
    args.out.with_suffix(".json").write_text(json.dumps({"encoders": encs, "data": data, "top1": res}, indent=1))


if __name__ == "__main__":
    main()
