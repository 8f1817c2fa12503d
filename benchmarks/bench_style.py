"""A CycleGAN generator on ATM_001 frames: does it move our renders towards a target look, and does it
keep the anatomy? (issue 11)

    .venv/bin/python benchmarks/bench_style.py --generator out/gan/run/generator.pt \
        [--bench out/atm/bench_default] [--target out/atm/bench_two_led] [--frames 96] [--inverse]

The generator was trained on procedural phantoms only (source: default-look renders, target: renders
of a held-out look); here it translates ATM_001 benchmark frames under the training look. With
`--inverse` the generator is `generator_inverse.pt` (real -> rendered) and it translates the
target-look frames back towards the training look; the KID is then to the training-look frames. For
the clean, the translated and the target-look frames of the same poses:
- the shipped depth network's mean SI / DS against the true depth (structure kept = SI not worse);
- the structure term `losses.gan.structure_loss` to the clean frame (0 = the same edges);
- KID (kernel inception distance with the shipped encoder's CLS descriptor in place of Inception
  features, which are not available offline: unbiased MMD^2 with the cubic polynomial kernel) to the
  target-look frames, x 100; lower = closer to the target look.

Written to benchmarks/results/style.txt.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.eval.metrics import depth_similarity, scale_invariant_log
from bronchopt.images import resize_rgb, rgb_to_input, rgb_to_tensor
from bronchopt.losses.gan import structure_loss
from bronchopt.models.depth_net import load_depth_estimator
from bronchopt.models.encoder import load_encoder
from bronchopt.render.style import load_style, translate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def kid(x: torch.Tensor, y: torch.Tensor) -> float:
    """Unbiased MMD^2 between feature sets (N, D) and (M, D) with k(a, b) = (a.b / D + 1)^3."""
    d = x.shape[1]
    k = lambda a, b: (a @ b.T / d + 1.0) ** 3  # noqa: E731
    kxx, kyy, kxy = k(x, x), k(y, y), k(x, y)
    n, m = len(x), len(y)
    return float((kxx.sum() - kxx.diag().sum()) / (n * (n - 1)) + (kyy.sum() - kyy.diag().sum()) / (m * (m - 1))
                 - 2 * kxy.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--generator", type=Path, required=True)
    ap.add_argument("--bench", type=Path, default=REPO / "out" / "atm" / "bench_default")
    ap.add_argument("--target", type=Path, default=REPO / "out" / "atm" / "bench_two_led")
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--inverse", action="store_true",
                    help="translate the target-look frames with generator_inverse.pt (KID to the training look)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "style.txt")
    args = ap.parse_args()
    torch.set_num_threads(1)
    est, enc = load_depth_estimator(), load_encoder().eval()
    generator, size = load_style(args.generator)
    clean_ds, target_ds = load_dataset(args.bench), load_dataset(args.target)
    pairs = clean_ds.pairs()
    pairs = [pairs[i] for i in np.linspace(0, len(pairs) - 1, args.frames).round().astype(int)]
    case, tcase = clean_ds.cases[pairs[0].case], target_ds.cases[pairs[0].case]
    translated = "target look translated back" if args.inverse else "translated"
    sets = {"clean (training look)": [], translated: [], "target look": []}
    reference = "clean (training look)" if args.inverse else "target look"
    depths = []
    with torch.no_grad():
        for p in pairs:
            x = rgb_to_tensor(case.image(p.frame_id))[None]
            y = rgb_to_tensor(tcase.image(p.frame_id))[None]
            sets["clean (training look)"].append(x)
            sets[translated].append(translate(generator, y if args.inverse else x, size))
            sets["target look"].append(y)
            depths.append(case.depth(p.frame_id))
        feats = {n: torch.nn.functional.normalize(enc(rgb_to_input(resize_rgb(torch.cat(v), 128))).cls_token, dim=-1)
                 for n, v in sets.items()}
        rows = []
        for name, images in sets.items():
            si = [scale_invariant_log(est(x)[0].numpy(), d) for x, d in zip(images, depths)]
            ds = [depth_similarity(est(x)[0].numpy(), d) for x, d in zip(images, depths)]
            st = float(structure_loss(torch.cat(sets["clean (training look)"]), torch.cat(images)))
            rows.append((name, float(np.nanmean(si)), float(np.nanmean(ds)), st,
                         100 * kid(feats[name], feats[reference])))
    lines = machine_lines() + [
        f"generator: {args.generator}; frames: {len(pairs)} of {args.bench} and the same poses of {args.target}", "",
        f"    {'frames':<30}{'depth SI':>10}{'depth DS':>10}{'structure':>11}{'KID x100 to ' + reference:>36}",
    ]
    lines += [f"    {n:<30}{si:10.4f}{ds:10.3f}{st:11.4f}{k:36.3f}" for n, si, ds, st, k in rows]
    lines += ["", f"KID to the {reference} of those frames themselves is ~0 by construction (the same set); "
              "structure = losses.gan.structure_loss to the clean training-look frame."]
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
