"""Peak memory of `bronchopt prepare` (issue 12): ATM'22 case 001, a phantom, and hostile inputs, each
as the command a user types, in a child process under a 4 GiB address-space limit (RLIMIT_AS).

    .venv/bin/python benchmarks/bench_prepare_memory.py [--atm PATH] [--seed 0]

Peak resident memory is the child's `ru_maxrss` (read through a wrapper process per run, so runs do
not mix); the exit code and the first line of stderr are reported. Results go to
benchmarks/results/prepare_memory.txt with the date, the machine and the command.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_prepare import ATM, ATM_SPACING, REPO, bronchopt_command  # noqa: E402
from common import machine_lines, write_results  # noqa: E402

LIMIT = 4 * 2**30

_WRAPPER = """
import json, resource, subprocess, sys, time
def limit():
    resource.setrlimit(resource.RLIMIT_AS, ({limit}, {limit}))
t = time.perf_counter()
r = subprocess.run(json.loads(sys.argv[1]), capture_output=True, text=True, preexec_fn=limit)
print(json.dumps({{"rc": r.returncode, "wall_s": time.perf_counter() - t,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
                  "stderr": r.stderr.strip().splitlines()[-1:] , "stdout": r.stdout.strip().splitlines()[-1:]}}))
"""


def measure(cmd: list[str]) -> dict:
    done = subprocess.run([sys.executable, "-c", _WRAPPER.format(limit=LIMIT), json.dumps(cmd)],
                          capture_output=True, text=True, check=True)
    return json.loads(done.stdout)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--atm", type=Path, default=ATM)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "prepare_memory.txt")
    args = parser.parse_args(argv)
    from bronchopt.anatomy.phantom import generate_phantom, write_phantom
    sys.path.insert(0, str(REPO))
    from tests.conftest import write_nifti, y_tube_mask
    from tests.faults.test_prepare_faults import _grid_bomb

    prep = bronchopt_command() + ["prepare"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        nifti, _ = write_phantom(generate_phantom(args.seed), tmp / f"phantom{args.seed}.nii.gz")
        m80 = np.zeros((80, 80, 160), np.uint8)
        m80[10:70, 20:60, 25:135] = y_tube_mask(1.0)[0]
        write_nifti(tmp / "m80.nii.gz", m80, np.eye(4))
        runs = []
        if args.atm.is_file():
            runs.append(("ATM_001 --spacing 0.5 0.8203125 0.8203125",
                         prep + [str(args.atm), "--out", str(tmp / "atm"), "--spacing", *ATM_SPACING]))
        runs += [
            (f"phantom seed {args.seed} (default config, 0.5 mm)", prep + [str(nifti), "--out", str(tmp / "ph")]),
            ("80x80x160 mask --spacing 50 50 50", prep + [str(tmp / "m80.nii.gz"), "--out", str(tmp / "a"),
                                                        "--spacing", "50", "50", "50"]),
            ("80x80x160 mask --spacing 5 5 5", prep + [str(tmp / "m80.nii.gz"), "--out", str(tmp / "b"),
                                                     "--spacing", "5", "5", "5"]),
            ("staircase across 512x512x300", prep + [str(_grid_bomb(tmp / "stair.nii.gz", depth=300)), "--out",
                                                     str(tmp / "c")]),
            ("staircase across 512x512x1024 (volume bound)",
             prep + [str(_grid_bomb(tmp / "stair1024.nii.gz", depth=1024)), "--out", str(tmp / "d")]),
        ]
        for title, cmd in runs:
            r = measure(cmd)
            rows.append((title, r))
            print(f"{title}: exit {r['rc']}, peak RSS {r['peak_rss_mb']:.0f} MB, {r['wall_s']:.1f} s; "
                  f"{(r['stderr'] or r['stdout'] or [''])[0][:160]}", flush=True)
    lines = machine_lines() + [f"limit:    RLIMIT_AS {LIMIT / 2**30:.0f} GiB per run", ""]
    lines += [f"{t:<48} exit {r['rc']}  peak RSS {r['peak_rss_mb']:7.0f} MB  {r['wall_s']:6.1f} s  "
              f"{(r['stderr'] or r['stdout'] or [''])[0][:200]}" for t, r in rows]
    write_results("\n".join(lines) + "\n", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
