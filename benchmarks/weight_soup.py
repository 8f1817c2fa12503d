"""A weight-space interpolation of two depth networks, one fine-tuned from the other (issue 11).

    .venv/bin/python benchmarks/weight_soup.py BASE TUNED --alpha 0.25 --out FILE

Writes `(1 - alpha) * BASE + alpha * TUNED` (`models.checkpoint.interpolate_weights`, WiSE-FT) as a
depth-network checkpoint. Session 8's candidates were
`weight_soup.py benchmarks/weights/depth_net_s5_ct3.pt benchmarks/weights/depth_net_s7_ctn.pt --alpha A`
(BENCHMARKS.md "Session 8"; none is shipped). It trains nothing and reads no evaluation case. Bad input: one sentence,
exit 2, nothing written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bronchopt.errors import InputError
from bronchopt.models.checkpoint import interpolate_weights, load_checkpoint_file, save_checkpoint
from bronchopt.models.depth_net import CHECKPOINT_FORMAT, DepthNet, DepthNetConfig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base", type=Path)
    ap.add_argument("tuned", type=Path)
    ap.add_argument("--alpha", type=float, required=True, help="weight of TUNED, in [0, 1]")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    try:
        base, tuned = (load_checkpoint_file(p, CHECKPOINT_FORMAT, "depth-network", "bronchopt train depth")
                       for p in (args.base, args.tuned))
        net = DepthNet(DepthNetConfig(**base["config"]))
        net.load_state_dict(interpolate_weights(base, tuned, args.alpha))
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    meta = {"soup": {"base": str(args.base), "tuned": str(args.tuned), "alpha": args.alpha,
                     "base_meta": {k: v for k, v in base["meta"].items() if k != "epochs"},
                     "tuned_meta": {k: v for k, v in tuned["meta"].items() if k != "epochs"}},
            "parameters": base["meta"].get("parameters")}
    save_checkpoint(net, args.out, CHECKPOINT_FORMAT, base["config"], meta)
    print(f"wrote {args.out} = {1 - args.alpha:g} x {args.base.name} + {args.alpha:g} x {args.tuned.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
