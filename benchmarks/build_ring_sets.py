"""Session 10's `rlg` selection sets: ringed large-airway copies of the deep phantoms 206 and 207.

    .venv/bin/python benchmarks/build_ring_sets.py --out out/ct --seeds 0 1 [--workers 2]

deep206 / deep207's settings (`generations=10, min_diameter_mm=1.0, trachea_diameter_mm=(13, 16),
wall_irregularity=0.08`) with `generations=3`, `cartilage_ring_mm=1.0` and `large_airway_ovality=0.08`,
resampled at `ctn_default`'s spacings ((0.6, 0.85, 0.85) and (0.9, 0.75, 0.75) mm) with segmentation
noise 0.2 (seeded by the phantom's seed), prepared as `OUT/deep20Xrlg`, and
`make-dataset --mode benchmark --seed S --pairs 60 --balanced` into `OUT/rlg_default` (S = 0) and
`OUT/rlg_default_sS`. No network trains on these phantoms (training seeds are 100-107).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bronchopt.anatomy.phantom import PhantomConfig, ct_resample, generate_phantom, write_phantom
from bronchopt.case import prepare_case
from bronchopt.dataset.writer import make_dataset

SPACINGS = {206: (0.6, 0.85, 0.85), 207: (0.9, 0.75, 0.75)}
RLG = PhantomConfig(generations=3, min_diameter_mm=1.0, trachea_diameter_mm=(13.0, 16.0), wall_irregularity=0.08,
                    cartilage_ring_mm=1.0, large_airway_ovality=0.08)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    cases = []
    for s, spacing in SPACINGS.items():
        case = args.out / f"deep{s}rlg"
        if not (case / "case.json").is_file():
            grid = ct_resample(generate_phantom(s, RLG), spacing, 0.2, s)
            nifti, _ = write_phantom(grid, args.out / f"deep{s}rlg.nii.gz")
            prepare_case(nifti, case, log=lambda _: None, overwrite=True)
        cases.append(case)
    for seed in args.seeds:
        out = args.out / ("rlg_default" if seed == 0 else f"rlg_default_s{seed}")
        if not (out / "dataset.json").is_file():
            make_dataset(cases, out, mode="benchmark", seed=seed, pairs_per_case=60, balanced=True,
                         workers=args.workers, progress=False)
        print(f"{out}: done", flush=True)


if __name__ == "__main__":
    main()
