"""CycleGAN step time at 128 px and the projected length of `train cyclegan --preset cpu` (issue 11).

    .venv/bin/python benchmarks/bench_cyclegan.py [--steps 3]

Times one alternating step (`CycleGANTask.step`: both generators, then both discriminators, Adam,
through the loop's `StepContext`) on random 128x128 uint8 batches, for the `cpu` and `paper` presets,
with 1 and 2 torch threads and with and without bf16 autocast (best of `--steps` after a warm-up).
Projects a `--preset cpu` run on 2,000 + 2,000 frames: epochs x 2,000 / batch steps. Written to
benchmarks/results/cyclegan.txt; the machine's load average is in the header (the projection scales
with it).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

from bronchopt.models.checkpoint import parameter_count
from bronchopt.train.cyclegan import PRESETS, CycleGANTask, build_models
from bronchopt.train.loop import StepContext, TrainConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def step_seconds(name: str, threads: int, amp: bool, steps: int) -> float:
    cfg = PRESETS[name]
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    models, task = build_models(cfg), CycleGANTask(cfg)
    opt = task.optimisers(models, TrainConfig(lr=cfg.lr))
    ctx = StepContext(TrainConfig(amp=amp, grad_clip=None), torch.device("cpu"), torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    B, s = cfg.batch_size, cfg.size
    batch = {k: torch.randint(0, 256, (B, 3, s, s), generator=g, dtype=torch.uint8) for k in ("source", "target")}
    task.step(models, batch, opt, ctx)
    best = float("inf")
    for _ in range(steps):
        t0 = time.perf_counter()
        task.step(models, batch, opt, ctx)
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--frames", type=int, default=2000, help="frames per domain of the projected run")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "cyclegan.txt")
    args = ap.parse_args()
    lines = machine_lines() + ["", f"    {'preset':<8}{'G params':>10}{'D params':>10}{'batch':>7}{'threads':>9}"
                                   f"{'amp':>6}{'s/step':>9}{'s/image':>9}{'projected run':>16}"]
    for name in ("cpu", "paper"):
        cfg = PRESETS[name]
        models = build_models(cfg)
        for threads in (1, 2):
            for amp in (False, True):
                load = os.getloadavg()[0]
                sec = step_seconds(name, threads, amp, args.steps)
                steps = cfg.total_epochs * args.frames // cfg.batch_size
                lines.append(f"    {name:<8}{parameter_count(models['g_ab']):>10}{parameter_count(models['d_a']):>10}"
                             f"{cfg.batch_size:>7}{threads:>9}{str(amp):>6}{sec:9.2f}{sec / cfg.batch_size:9.3f}"
                             f"{steps * sec / 3600:13.2f} h   (load {load:.1f})")
                print(lines[-1], flush=True)
    lines += ["", f"projected run = {{epochs + decay epochs}} x {args.frames} / batch steps x s/step "
              f"({', '.join(f'{n}: {PRESETS[n].total_epochs} epochs' for n in ('cpu', 'paper'))})"]
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
