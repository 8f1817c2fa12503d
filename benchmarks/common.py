"""What every benchmark script shares: the machine description at the head of its results, timing, and
the depth networks kept for reproducing earlier sessions' figures."""

from __future__ import annotations

import os
import platform
import shlex
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np

WEIGHTS = Path(__file__).resolve().parent / "weights"
CT3 = WEIGHTS / "depth_net_s5_ct3.pt"  # session 5's ct3: the shipped depth_net.pt until session 10
CTN = WEIGHTS / "depth_net_s7_ctn.pt"  # session 7's ctn: an ensemble member in session 9 only


def machine_lines() -> list[str]:
    """date, machine (platform, CPU model, cores, load), Python/torch and the command, one line each."""
    import torch

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    return [
        f"date:     {datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"machine:  {platform.platform()}; CPU {cpu}; nproc {os.cpu_count()}; load average {load}",
        f"python:   {sys.version.split()[0]}, torch {torch.__version__} ({torch.get_num_threads()} thread(s))",
        f"command:  {shlex.join([Path(sys.executable).name] + sys.argv)}",
    ]


def median_ms(fn, items, repeat: int = 1) -> float:
    """Median wall time (ms) of `fn(item)` over the items (each run `repeat` times); one warm-up call."""
    fn(items[0])
    times = []
    for item in items:
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn(item)
            times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def write_results(text: str, path: Path) -> None:
    """Print a results table and write it to `path` (benchmarks/results/...)."""
    print(text, end="")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print(f"written to {path}")


def stage_ms(records) -> tuple[float, dict[str, float]]:
    """Mean ms per frame and mean ms per stage of tracked frames (`TrackRecord`s, the first frame left
    out: it pays the case set-up)."""
    rest = records[1:]
    ms = float(np.mean([r.ms for r in rest]))
    stages: dict[str, float] = {}
    for r in rest:
        for key, v in r.timings.items():
            stages[key] = stages.get(key, 0.0) + 1000.0 * v / len(rest)
    return ms, stages
