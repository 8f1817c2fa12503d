"""Hostile-input costs of datasets (issue 12): make-dataset's peak memory, and copies vs hard links.

(a) `bronchopt make-dataset` on the default phantom (seed 0, 6 generations, 0.5 mm), benchmark mode,
    200 x 200, 60 pairs, 1 and 2 workers: wall time and maximum resident set size under
    `/usr/bin/time -v` (the largest single process it waited for), and the peak of the summed resident
    memory of all its processes sampled from /proc (each worker holds its own case and Embree scene).
(b) writing a case's files into a dataset as copies (the policy now) vs hard links (before): time per
    case (median of 5) and bytes, next to the time of the whole dataset.
Results go to benchmarks/results/dataset_faults.txt.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import machine_lines

from bronchopt.case import CASE_FILES

RESULTS = Path(__file__).resolve().parent / "results" / "dataset_faults.txt"


def _time_v(args: list[str]) -> tuple[float, float, str]:
    """(wall s, max RSS MiB, stderr) of `bronchopt ARGS` under /usr/bin/time -v (children included)."""
    t0 = time.perf_counter()
    r = subprocess.run(["/usr/bin/time", "-v", sys.executable, "-m", "bronchopt.cli", *args], capture_output=True,
                       text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(r.stderr[-2000:])
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", r.stderr).group(1))
    return wall, rss_kb / 1024, r.stderr


def _tree_rss_mib(root: int) -> float:
    """Summed VmRSS (MiB) of `root` and every descendant, from /proc."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            parents[int(stat.parent.name)] = int(fields[1])
        except (OSError, IndexError, ValueError):
            continue
    tree, frontier = {root}, [root]
    while frontier:
        kids = [p for p, pp in parents.items() if pp in frontier and p not in tree]
        tree.update(kids)
        frontier = kids
    total = 0
    for pid in tree:
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            continue
    return total / 1024


def _tree_peak(args: list[str]) -> float:
    """Peak of the summed resident memory (MiB) of the command and all its processes (workers, the
    forkserver), sampled every 0.2 s."""
    proc = subprocess.Popen([sys.executable, "-m", "bronchopt.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    peak = 0.0
    while proc.poll() is None:
        peak = max(peak, _tree_rss_mib(proc.pid))
        time.sleep(0.2)
    if proc.returncode != 0:
        raise SystemExit(f"make-dataset failed ({proc.returncode})")
    return peak


def main() -> None:
    lines = machine_lines()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        nifti = tmp / "p0.nii.gz"
        subprocess.run([sys.executable, "-m", "bronchopt.cli", "phantom", "--seed", "0", "--out", str(nifti)],
                       check=True, capture_output=True)
        subprocess.run([sys.executable, "-m", "bronchopt.cli", "prepare", str(nifti), "--out", str(tmp / "p0")],
                       check=True, capture_output=True)
        sizes = {n: (tmp / "p0" / n).stat().st_size for n in CASE_FILES}
        rows = []
        for workers in (1, 2):
            out = tmp / f"bench{workers}"
            args = ["make-dataset", str(tmp / "p0"), "--out", str(out), "--pairs", "60", "--workers", str(workers)]
            wall, rss, _ = _time_v(args)
            shutil.rmtree(out)
            tree = _tree_peak(args)
            shutil.rmtree(out)
            rows.append((workers, wall, rss, tree))
        copy_ms, link_ms = [], []
        for _ in range(5):
            for how, acc in (("copy", copy_ms), ("link", link_ms)):
                dst = tmp / f"{how}_case"
                dst.mkdir()
                t0 = time.perf_counter()
                for n in CASE_FILES:
                    if how == "copy":
                        shutil.copyfile(tmp / "p0" / n, dst / n)
                    else:
                        os.link(tmp / "p0" / n, dst / n)
                acc.append(1e3 * (time.perf_counter() - t0))
                shutil.rmtree(dst)
    med = lambda v: sorted(v)[len(v) // 2]
    lines += ["", "(a) make-dataset, default phantom seed 0 (6 generations, 0.5 mm), benchmark, 200x200, 60 pairs",
              f"{'workers':>8}{'wall s':>9}{'time -v max RSS MiB':>22}{'peak summed RSS of all processes MiB':>40}"]
    for w, wall, rss, tree in rows:
        lines.append(f"{w:>8}{wall:>9.1f}{rss:>22.0f}{tree:>40.0f}")
    total = sum(sizes.values())
    lines += ["", "(b) case files into a dataset: " + ", ".join(f"{n} {s / 1e6:.2f} MB" for n, s in sizes.items())
              + f" (total {total / 1e6:.2f} MB)",
              f"    copies {med(copy_ms):.1f} ms per case, hard links {med(link_ms):.2f} ms per case (median of 5); "
              f"the 60-pair dataset with 1 worker took {rows[0][1]:.1f} s"]
    RESULTS.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
