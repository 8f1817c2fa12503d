"""Time `bronchopt prepare` on ATM'22 case 001 and on a generated phantom, stage by stage.

    .venv/bin/python benchmarks/bench_prepare.py [--atm PATH] [--seed 0]

1. `bronchopt prepare ATM_001_0000.nii.gz --spacing 0.5 0.8203125 0.8203125` (target <= 60 s);
2. `generate_phantom(seed)` + `write_phantom`, then `bronchopt prepare` of the written NIfTI (target
   <= 60 s for the three together).

`prepare` runs as the command a user types (a fresh interpreter, so imports count); its per-stage
timings are read back from the case.json it writes. Outputs go to a temporary folder. The table is
printed and written to benchmarks/results/prepare.txt with the date, the machine and the command.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bronchopt.anatomy.phantom import generate_phantom, write_phantom

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ATM = REPO.parent / "shared" / "data" / "airways" / "ATM_001_0000.nii.gz"
ATM_SPACING = ("0.5", "0.8203125", "0.8203125")
TARGET_S = 60.0




def bronchopt_command() -> list[str]:
    """The installed console script beside this interpreter, else the module."""
    script = Path(sys.executable).with_name("bronchopt")
    if script.is_file():
        return [str(script)]
    found = shutil.which("bronchopt")
    return [found] if found else [sys.executable, "-m", "bronchopt.cli"]


def timed_prepare(segmentation: Path, out: Path, extra: list[str]) -> tuple[float, dict]:
    """Wall time (s) of `bronchopt prepare` and the case.json it wrote."""
    cmd = bronchopt_command() + ["prepare", str(segmentation), "--out", str(out), *extra]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"{shlex.join(cmd)} failed ({done.returncode}): {done.stderr.strip()}")
    print(done.stdout.strip(), flush=True)
    return wall, json.loads((out / "case.json").read_text())


def stage_rows(title: str, wall: float, info: dict) -> list[tuple[str, float, str]]:
    timings = info["timings"]
    rows = [(f"    {name.removesuffix('_s')}", float(value), "") for name, value in timings.items()]
    rows.append(("    sum of stages (case.json)", float(sum(timings.values())), ""))
    c = info["counts"]
    rows.insert(0, (title, wall,
                    f"{c['mesh_faces']} faces, {c['branches']} branches, SDF {'x'.join(map(str, c['sdf_shape']))}"))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--atm", type=Path, default=ATM, help=f"ATM'22 case 001 segmentation (default {ATM})")
    parser.add_argument("--seed", type=int, default=0, help="phantom seed (default 0)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "prepare.txt")
    args = parser.parse_args(argv)

    rows: list[tuple[str, float, str]] = []
    verdicts: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.atm.is_file():
            wall, info = timed_prepare(args.atm, tmp / "ATM_001", ["--spacing", *ATM_SPACING])
            rows += stage_rows("ATM_001: bronchopt prepare --spacing, wall", wall, info)
            verdicts.append(f"ATM_001 prepare: {wall:.1f} s, target <= {TARGET_S:g} s "
                            f"({'met' if wall <= TARGET_S else 'MISSED'})")
        else:
            verdicts.append(f"ATM_001: skipped, {args.atm} is missing")

        t0 = time.perf_counter()
        phantom = generate_phantom(args.seed)
        t_generate = time.perf_counter() - t0
        t0 = time.perf_counter()
        nifti, _ = write_phantom(phantom, tmp / f"phantom{args.seed}.nii.gz")
        t_write = time.perf_counter() - t0
        wall, info = timed_prepare(nifti, tmp / f"phantom{args.seed}", [])
        total = t_generate + t_write + wall
        rows += [
            (f"phantom seed {args.seed}: generate_phantom", t_generate,
             f"{phantom.mask.shape} voxels, {len(phantom.tree.branches)} branches"),
            ("    write_phantom (NIfTI + centerline)", t_write, ""),
        ]
        rows += stage_rows("    bronchopt prepare of the phantom, wall", wall, info)
        rows.append(("    total: generate + write + prepare", total, ""))
        verdicts.append(f"phantom generate + write + prepare: {total:.1f} s, target <= {TARGET_S:g} s "
                        f"({'met' if total <= TARGET_S else 'MISSED'})")

    width = max(len(r[0]) for r in rows)
    lines = machine_lines() + [""]
    lines.append(f"{'measure':<{width}}  {'seconds':>8}  notes")
    lines.append("-" * (width + 50))
    lines += [f"{name:<{width}}  {value:>8.2f}  {note}" for name, value, note in rows]
    lines += [""] + verdicts
    lines.append("The wall times include starting the interpreter and importing bronchopt (~1-2 s); the machine "
                 "is shared, so repeat runs vary.")
    text = "\n".join(lines) + "\n"
    write_results(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
