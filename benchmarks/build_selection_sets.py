"""The phantom selection sets of sessions 5-11: four groups of the deep phantoms 206 and 207.

    .venv/bin/python benchmarks/build_selection_sets.py --out out/ct [--groups ph ct ctn rlg] \
        [--seeds 0 1 ...] [--workers 2] [--look randomized]

Every group is deep206 + deep207, `make-dataset --mode benchmark --seed S --pairs 60 --balanced` (120
pairs) into `OUT/<group>_default` (S = 0) and `OUT/<group>_default_sS`; no network trains on these
phantoms (training seeds are 100-107). The deep phantoms' settings are `generations=10,
min_diameter_mm=1.0, trachea_diameter_mm=(13, 16), wall_irregularity=0.08`.

- `ph`: the phantoms at their own 0.5 mm voxels (sessions 3 and 5), cases `OUT/deep20X`;
- `ct`: resampled at clinical spacings, (0.6, 0.85, 0.85) mm for 206 and (0.9, 0.75, 0.75) for 207
  (session 5), cases `OUT/deep20Xct`;
- `ctn`: the same with segmentation noise 0.2, seeded by the phantom's seed (session 7), `OUT/deep20Xctn`;
- `rlg`: ringed large airways (session 10): `generations=3`, `cartilage_ring_mm=1.0` and
  `large_airway_ovality=0.08`, resampled as `ctn`, `OUT/deep20Xrlg`.

`--look randomized` renders the same cases and poses with a look per frame drawn from the randomised
training family (`make-dataset --appearance randomized`) into `OUT/<group>_rand` and `OUT/<group>_rand_sS`
(session 13: a look the depth network may train on, to choose with; the held-out looks of
`benchmarks/looks.py` never choose).

Sessions 5-11 selected on `ph`, `ct`, `ctn` seeds 0-7 and `rlg` seeds 0-3 (28 sets, 3,360 pairs).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bronchopt.anatomy.phantom import PhantomConfig, ct_resample, generate_phantom, write_phantom
from bronchopt.case import prepare_case
from bronchopt.dataset.writer import make_dataset

SPACINGS = {206: (0.6, 0.85, 0.85), 207: (0.9, 0.75, 0.75)}
DEEP = PhantomConfig(generations=10, min_diameter_mm=1.0, trachea_diameter_mm=(13.0, 16.0), wall_irregularity=0.08)
RLG = PhantomConfig(generations=3, min_diameter_mm=1.0, trachea_diameter_mm=(13.0, 16.0), wall_irregularity=0.08,
                    cartilage_ring_mm=1.0, large_airway_ovality=0.08)
GROUPS = {  # group -> (case suffix, phantom settings, resampled, segmentation noise)
    "ph": ("", DEEP, False, 0.0),
    "ct": ("ct", DEEP, True, 0.0),
    "ctn": ("ctn", DEEP, True, 0.2),
    "rlg": ("rlg", RLG, True, 0.2),
}


def build_case(out: Path, group: str, seed: int) -> Path:
    """The prepared case `OUT/deep<seed><suffix>` of `group` (built on first use)."""
    suffix, config, resampled, noise = GROUPS[group]
    case = out / f"deep{seed}{suffix}"
    if not (case / "case.json").is_file():
        grid = generate_phantom(seed, config)
        if resampled:
            grid = ct_resample(grid, SPACINGS[seed], noise, seed)
        nifti, _ = write_phantom(grid, out / f"deep{seed}{suffix}.nii.gz")
        prepare_case(nifti, case, log=lambda _: None, overwrite=True)
    return case


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--groups", nargs="+", choices=sorted(GROUPS), default=["rlg"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--look", choices=("default", "randomized"), default="default")
    args = ap.parse_args()
    for group in args.groups:
        cases = [build_case(args.out, group, s) for s in SPACINGS]
        for seed in args.seeds:
            tag = "default" if args.look == "default" else "rand"
            out = args.out / (f"{group}_{tag}" if seed == 0 else f"{group}_{tag}_s{seed}")
            if not (out / "dataset.json").is_file():
                make_dataset(cases, out, mode="benchmark", seed=seed, pairs_per_case=60, balanced=True,
                             workers=args.workers, progress=False, look=args.look)
            print(f"{out}: done", flush=True)


if __name__ == "__main__":
    main()
