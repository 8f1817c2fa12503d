"""A weight-space interpolation of two depth networks fine-tuned from one another (issue 11).

    .venv/bin/python benchmarks/weight_soup.py BASE TUNED --alpha 0.5 --out FILE

Writes `(1 - alpha) * BASE + alpha * TUNED`, every floating tensor of the state dict (BatchNorm's
running statistics included), as a depth-network checkpoint. This is WiSE-FT (Wortsman et al., "Robust
fine-tuning of zero-shot models", CVPR 2022): when TUNED was fine-tuned from BASE on a shifted
distribution, the interpolation tends to keep BASE's accuracy on its own distribution while keeping
much of TUNED's gain on the shift. Both checkpoints must have the same architecture. It trains nothing
and reads no evaluation case.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bronchopt.errors import InputError
from bronchopt.models.checkpoint import load_checkpoint_file, save_checkpoint
from bronchopt.models.depth_net import CHECKPOINT_FORMAT, DepthNet, DepthNetConfig

FMT = CHECKPOINT_FORMAT


def soup(base: dict, tuned: dict, alpha: float) -> dict:
    """The interpolated state dict of two payloads of one architecture (pure; integer tensors, e.g.
    BatchNorm's batch counter, are BASE's)."""
    if base["config"] != tuned["config"] or base["state_dict"].keys() != tuned["state_dict"].keys():
        raise InputError("the two checkpoints have different architectures.")
    out = {}
    for k, a in base["state_dict"].items():
        b = tuned["state_dict"][k]
        out[k] = (1.0 - alpha) * a + alpha * b if a.is_floating_point() else a.clone()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base", type=Path)
    ap.add_argument("tuned", type=Path)
    ap.add_argument("--alpha", type=float, required=True, help="weight of TUNED, in [0, 1]")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    try:
        if not 0.0 <= args.alpha <= 1.0:
            raise InputError("--alpha must be in [0, 1].")
        base = load_checkpoint_file(args.base, FMT, "depth-network", "bronchopt train depth")
        tuned = load_checkpoint_file(args.tuned, FMT, "depth-network", "bronchopt train depth")
        state = soup(base, tuned, args.alpha)
        net = DepthNet(DepthNetConfig(**base["config"]))
        net.load_state_dict(state)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    meta = {"soup": {"base": str(args.base), "tuned": str(args.tuned), "alpha": args.alpha,
                     "base_meta": {k: v for k, v in base["meta"].items() if k != "epochs"},
                     "tuned_meta": {k: v for k, v in tuned["meta"].items() if k != "epochs"}},
            "parameters": base["meta"].get("parameters")}
    save_checkpoint(net, args.out, FMT, base["config"], meta)
    print(f"wrote {args.out} = {1 - args.alpha:g} x {args.base.name} + {args.alpha:g} x {args.tuned.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
