"""What the shipped depth network and encoder do with frames that do not look like the training shader.

    .venv/bin/python benchmarks/bench_real_frames.py [--work out/atm] [--frames 96]

Inputs: ATM_001 benchmark frames (seed 13) under the training look (`bench_default`), the same frames
under the held-out looks of `benchmarks/looks.py` (`bench_two_led`, `bench_fiberscope`, made by
`bench_appearance.py`), and the training-look frames with the perturbations a real video brings:
sensor noise, colour casts, a desaturated image, blur, JPEG blocking, under- and over-exposure.

For each variant, over `--frames` frames spread evenly over the benchmark:
- depth: the shipped depth network's mean SI (and DS) against the true depth;
- encoder, same view: mean cosine between the shipped encoder's CLS descriptor of the variant and of
  the clean frame (1 = the look is ignored);
- encoder, cross-modal: RGB -> depth top-1 retrieval in groups of 32 (the encoder's own validation
  measure: does the frame's descriptor pick its own rendered depth among 32?), chance 1/32.

Written to benchmarks/results/real_frames.txt.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageFilter

from bronchopt.dataset.reader import load_dataset
from bronchopt.eval.metrics import depth_similarity, scale_invariant_log
from bronchopt.images import depth_to_input, resize_depth, resize_rgb, rgb_to_input, rgb_to_tensor
from bronchopt.models.depth_net import load_depth_estimator
from bronchopt.models.encoder import load_encoder

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ENCODER_SIZE = 128
GROUP = 32


def _jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))


def perturbations(rng: np.random.Generator) -> dict:
    """name -> f(uint8 (H, W, 3)) -> uint8 (H, W, 3)."""
    def clip(x):
        return np.clip(np.round(x), 0, 255).astype(np.uint8)

    def noise(s):
        return lambda a: clip(a + rng.normal(0, 255 * s, a.shape))

    def gains(g):
        return lambda a: clip(a * np.array(g))

    def grey(a):
        y = a @ np.array([0.299, 0.587, 0.114])
        return clip(0.3 * a + 0.7 * y[..., None])

    def blur(a):
        return np.asarray(Image.fromarray(a).filter(ImageFilter.GaussianBlur(2.0)))

    return {
        "noise 0.03": noise(0.03), "noise 0.08": noise(0.08),
        "warm cast (1.15, 0.9, 0.75)": gains((1.15, 0.9, 0.75)), "cool cast (0.8, 1.0, 1.2)": gains((0.8, 1.0, 1.2)),
        "desaturated 70 %": grey, "blur 2 px": blur, "jpeg q15": lambda a: _jpeg(a, 15),
        "under-exposed x0.5": gains((0.5, 0.5, 0.5)), "over-exposed x1.8": gains((1.8, 1.8, 1.8)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=REPO / "out" / "atm")
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "real_frames.txt")
    args = ap.parse_args()
    torch.set_num_threads(1)
    est, enc = load_depth_estimator(), load_encoder().eval()

    clean = load_dataset(args.work / "bench_default")
    pairs = clean.pairs()
    pick = np.linspace(0, len(pairs) - 1, args.frames).round().astype(int)
    pairs = [pairs[i] for i in pick]
    case = clean.cases[pairs[0].case]
    depths = [case.depth(p.frame_id) for p in pairs]
    variants: dict[str, list[np.ndarray]] = {"training look (clean)": [case.image(p.frame_id) for p in pairs]}
    for look in ("two_led", "fiberscope"):
        root = args.work / f"bench_{look}"
        if (root / "dataset.json").is_file():
            c = load_dataset(root).cases[pairs[0].case]
            variants[f"held-out look {look}"] = [c.image(p.frame_id) for p in pairs]
    rng = np.random.default_rng(0)
    for name, f in perturbations(rng).items():
        variants[name] = [f(a) for a in variants["training look (clean)"]]

    @torch.no_grad()
    def descriptors(images: list[torch.Tensor]) -> torch.Tensor:
        x = torch.cat([resize_rgb(im[None], ENCODER_SIZE) for im in images])
        return torch.nn.functional.normalize(enc(rgb_to_input(x)).cls_token, dim=-1)

    with torch.no_grad():
        small = torch.stack([resize_depth(torch.from_numpy(d), ENCODER_SIZE) for d in depths])
        depth_desc = torch.nn.functional.normalize(enc(depth_to_input(small)).cls_token, dim=-1)
    ref = descriptors([rgb_to_tensor(a) for a in variants["training look (clean)"]])
    rows = []
    for name, imgs in variants.items():
        si, ds = [], []
        tensors = [rgb_to_tensor(a) for a in imgs]
        with torch.no_grad():
            for x, d_g in zip(tensors, depths):
                d_p = est(x[None])[0].numpy()
                si.append(scale_invariant_log(d_p, d_g))
                ds.append(depth_similarity(d_p, d_g))
        desc = descriptors(tensors)
        same = float((desc * ref).sum(-1).mean())
        hits, n = 0, 0
        for s in range(0, len(desc) - GROUP + 1, GROUP):
            sim = desc[s:s + GROUP] @ depth_desc[s:s + GROUP].T
            hits += int((sim.argmax(1) == torch.arange(GROUP)).sum())
            n += GROUP
        rows.append((name, float(np.nanmean(si)), float(np.nanmean(ds)), same, hits / max(n, 1)))

    lines = machine_lines() + [
        f"frames: {len(pairs)} of {args.work / 'bench_default'} (ATM_001, seed 13), spread evenly; encoder at "
        f"{ENCODER_SIZE} px, retrieval in groups of {GROUP} (chance {1 / GROUP:.3f})", "",
        f"    {'variant':<32}{'depth SI':>10}{'depth DS':>10}{'enc cos to clean':>18}{'RGB->depth top-1':>18}",
    ]
    lines += [f"    {n:<32}{si:10.4f}{ds:10.3f}{same:18.3f}{top1:18.3f}" for n, si, ds, same, top1 in rows]
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
