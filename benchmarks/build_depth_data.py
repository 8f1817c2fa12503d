"""Train-mode depth data of chosen phantom copies, as `train all` builds them (for a depth fine-tune).

    .venv/bin/python benchmarks/build_depth_data.py --out RUN --seeds 100 101 ... --group ctn
        [--pairs 500] [--val-seed 107 --val-pairs 300] [--workers 2] [--rings] [--look randomized]

`--group`: `p` (the phantom at 0.5 mm), `ct` (`ct_resample` at `ct_spacing_for(S)`) or `ctn` (the same
with `ct_noise_for(S)` segmentation noise): `RUN/cases/pS<group>/` and `RUN/data/pS<group>/` exactly as
`train all`'s data stage names and builds them (`train.all.build_phantom_data`) (the default look unless `--look`, `--seed S --appearance-seed S`, the
cpu preset's 200 px camera), so `bronchopt train depth RUN/data/... --init ...` can fine-tune on any
mix. Phantoms only (procedural seeds); never a real case.

`--look randomized`: every view draws its look from the randomised training family (`render/looks.py`)
instead of the default shading (`make-dataset --appearance randomized`). A finished case is reused, so
a run into a new `--out` whose `cases/` links to a default-look run's renders the same cases and poses
under the other look.

`--rings`: large-airway phantoms with real-looking walls (`RINGED`: generations 0-3 only, so about half
the views are of the trachea and the main bronchi; cartilage rings of height U(0.5, 1) x 1 mm; oval
cross-sections, second and third harmonics U(0.5, 1) x 0.08). Write them to their own `--out`: the
case names are the same as the round phantoms'.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bronchopt.anatomy.phantom import PhantomConfig
from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.train.all import build_phantom_data


RINGED = PhantomConfig(generations=3, cartilage_ring_mm=1.0, large_airway_ovality=0.08)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--group", choices=("p", "ct", "ctn"), required=True)
    ap.add_argument("--pairs", type=int, default=500)
    ap.add_argument("--val-seed", type=int, default=None)
    ap.add_argument("--val-pairs", type=int, default=300)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--rings", action="store_true", help="large-airway phantoms with rings and oval sections")
    ap.add_argument("--look", choices=("default", "randomized"), default="default", help="the views' look")
    args = ap.parse_args()
    copy = "" if args.group == "p" else args.group
    camera = DEFAULT_CAMERA.resized(200, 200)  # the cpu preset's image size
    jobs = [(s, args.pairs) for s in args.seeds] + ([(args.val_seed, args.val_pairs)] if args.val_seed is not None else [])
    for seed, pairs in jobs:
        ds, _ = build_phantom_data(args.out, seed, copy, pairs, camera, workers=args.workers, progress=False,
                                   phantom_config=RINGED if args.rings else None, look=args.look)
        print(f"{ds}: done", flush=True)


if __name__ == "__main__":
    main()
