"""Tracking throughput per stage (issue 10, session 2), on a phantom sequence, one torch thread.

    .venv/bin/python benchmarks/bench_track_speed.py --sequence SEQ [--methods default steps-2-2 ...] [--frames 60]
        [--loop VARIANT]

The default track loop (or `--loop`: the `TrackingConfig` of a `bench_track_prior.VARIANTS` entry, e.g.
`session2`) is run once on the sequence (its frames' priors are recorded, and its own
per-frame time and loop overhead are reported); then every frame's registration is repeated from that
frame's recorded prior by each method variant (`bench_track_prior.VARIANTS` method entries, and
`diffrend-best`), the variants interleaved frame by frame so that the machine's load weighs on all of
them alike. Rows: median ms per stage and end to end (frame read + registration + the loop's own
work), and the frames/s that gives. Raw results: benchmarks/results/track_speed.txt.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_track_prior import VARIANTS  # noqa: E402
from common import machine_lines, write_results  # noqa: E402

from bronchopt.register.base import Frame, make_method  # noqa: E402
from bronchopt.register.tracking import DEFAULT_METHOD, TrackingConfig, track_frames  # noqa: E402
from bronchopt.sequence.io import read_sequence  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequence", type=Path, required=True, help="a simulated phantom sequence folder")
    ap.add_argument("--methods", nargs="+", default=["default", "steps-2-3", "steps-2-2", "sizes-24-48"])
    ap.add_argument("--frames", type=int, default=60, help="frames timed per method (after the first)")
    ap.add_argument("--loop", default="default", help="the VARIANTS entry whose TrackingConfig the loop runs")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/track_speed.txt"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    seq = read_sequence(args.sequence)
    case = seq.case()
    records = track_frames(seq.rgb, seq.times, seq.tracker, case, seq.camera, make_method(DEFAULT_METHOD),
                           DEFAULT_METHOD, TrackingConfig(**VARIANTS[args.loop][1]))
    loop_ms = [r.ms - 1000.0 * (r.timings["read_s"] + r.timings["register_s"]) for r in records[1:]]
    read_ms = [1000.0 * r.timings["read_s"] for r in records[1:]]
    methods = {}
    for name in args.methods:
        factory = VARIANTS[name][0]
        methods[name] = factory() if callable(factory) else make_method(factory)
    frames = np.linspace(1, len(seq) - 1, min(args.frames, len(seq) - 1)).astype(int)
    times: dict[str, list[dict]] = {name: [] for name in methods}
    for name, m in methods.items():  # warm up: case parts, the depth network
        m.register(Frame(case=case.name, frame_id=0, rgb=seq.rgb(0)), case, records[0].prior, seq.camera)
    for k in frames:
        rgb = seq.rgb(int(k))
        for name, m in methods.items():
            t0 = time.perf_counter()
            result = m.register(Frame(case=case.name, frame_id=int(k), rgb=rgb), case, records[k].prior, seq.camera)
            times[name].append({**{s: 1000.0 * v for s, v in result.timings.items()},
                                "register": 1000.0 * (time.perf_counter() - t0)})
    lines = machine_lines() + [
        "", f"sequence {args.sequence.name}: {len(frames)} frames; the {args.loop} loop's own work per frame (prior, "
            f"gates incl. the verifier's axial gate, lumen projection, smoothing) median {np.median(loop_ms):.2f} ms, frame read {np.median(read_ms):.1f} ms",
        "", "| method | depth ms | refine ms (cast / optimise / select) | verify ms | register ms | end to end ms | fps |",
        "|---|---|---|---|---|---|---|"]
    for name, rows in times.items():
        med = {key: float(np.median([r.get(key, 0.0) for r in rows])) for key in rows[0]}
        total = med["register"] + np.median(read_ms) + np.median(loop_ms)
        lines.append(f"| {name} | {med.get('depth_s', 0):.1f} | {med.get('refine_s', 0):.1f} ({med.get('cast_s', 0):.1f} / "
                     f"{med.get('optimise_s', 0):.1f} / {med.get('select_s', 0):.1f}) | {med.get('verify_s', 0):.1f} | "
                     f"{med['register']:.1f} | {total:.1f} | {1000.0 / total:.1f} |")
        print(lines[-1], flush=True)
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
