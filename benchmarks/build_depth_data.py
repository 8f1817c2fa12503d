"""Train-mode depth data of chosen phantom copies, as `train all` builds them (for a depth fine-tune).

    .venv/bin/python benchmarks/build_depth_data.py --out RUN --seeds 100 101 ... --group ctn
        [--pairs 500] [--val-seed 107 --val-pairs 300] [--workers 2]

`--group`: `p` (the phantom at 0.5 mm), `ct` (`ct_resample` at `ct_spacing_for(S)`) or `ctn` (the same
with `ct_noise_for(S)` segmentation noise): `RUN/cases/pS<group>/` and `RUN/data/pS<group>/` exactly as
`train all`'s data stage names and builds them (default look, `--seed S --appearance-seed S`, the
cpu preset's 200 px camera), so `bronchopt train depth RUN/data/... --init ...` can fine-tune on any
mix. Phantoms only (procedural seeds); never a real case.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bronchopt.anatomy.phantom import PhantomConfig, ct_noise_for, ct_resample, ct_spacing_for, generate_phantom, write_phantom
from bronchopt.case import prepare_case
from bronchopt.dataset.writer import make_dataset
from bronchopt.geometry.camera import DEFAULT_CAMERA


def build(out: Path, seed: int, group: str, pairs: int, workers: int) -> Path:
    name = f"p{seed}" + ("" if group == "p" else group)
    case, ds = out / "cases" / name, out / "data" / name
    if not (case / "case.json").is_file():
        phantom = generate_phantom(seed, PhantomConfig())
        if group != "p":
            phantom = ct_resample(phantom, ct_spacing_for(seed), ct_noise_for(seed) if group == "ctn" else 0.0, seed)
        nifti, _ = write_phantom(phantom, out / "phantoms" / f"{name}.nii.gz")
        prepare_case(nifti, case, log=lambda _: None, overwrite=True)
    if not (ds / "dataset.json").is_file():
        make_dataset([case], ds, mode="train", seed=seed, appearance_seed=seed,
                     camera=DEFAULT_CAMERA.resized(200, 200), pairs_per_case=pairs, workers=workers,
                     resume=ds.exists(), progress=False, look="default")
    print(f"{ds}: done", flush=True)
    return ds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--group", choices=("p", "ct", "ctn"), required=True)
    ap.add_argument("--pairs", type=int, default=500)
    ap.add_argument("--val-seed", type=int, default=None)
    ap.add_argument("--val-pairs", type=int, default=300)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    for seed in args.seeds:
        build(args.out, seed, args.group, args.pairs, args.workers)
    if args.val_seed is not None:
        build(args.out, args.val_seed, args.group, args.val_pairs, args.workers)


if __name__ == "__main__":
    main()
