"""The sequence sub-commands: `simulate-sequence`, `import-sequence` and `track` (with `track --compare`).

`track_sequence` is the whole `bronchopt track`: read the sequence, run the track loop
(`register/tracking.py`) with the method, then evaluate and write the outputs (`eval/sequence_report.py`)
into a staged folder renamed into place when complete.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from bronchopt import fileio
from bronchopt.errors import InputError


def track_sequence(seq_dir: str | Path, method_name: str, out: str | Path, config=None, overlay_stride: int = 1,
                   progress: bool = True, threads: int | None = 1) -> dict:
    """`bronchopt track SEQ --method M --out OUT`; returns summary.json's content.

    Args:
        seq_dir: a sequence folder (`simulate-sequence` or `import-sequence`).
        method_name: a registration method (`--method` as in `evaluate`).
        out: results folder to write (new or empty).
        config: `TrackingConfig` (default settings when None).
        overlay_stride: render the overlay video and the DS/NC/SI check on every n-th frame.
        threads: torch threads during the run (restored after); None keeps the current number.
    """
    from tqdm import tqdm

    from bronchopt.eval.sequence_report import (build_summary, depth_pass, frames_table, summary_markdown,
                                                write_figures)
    from bronchopt.geometry.tum import write_tum
    from bronchopt.provenance import provenance
    from bronchopt.register.base import make_method
    from bronchopt.register.tracking import TrackingConfig, track_frames
    from bronchopt.sequence.io import read_sequence, staged_folder
    from bronchopt.sequence.slicer import write_markups_curve

    config = config or TrackingConfig()
    if overlay_stride < 1:
        raise InputError(f"--overlay-stride must be at least 1, got {overlay_stride}.")
    seq = read_sequence(seq_dir)
    case = seq.case()
    method = make_method(method_name)
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        with staged_folder(out) as tmp:
            t0 = time.perf_counter()
            with tqdm(total=len(seq), disable=not progress, unit="frame", desc="track") as bar:
                records = track_frames(seq.rgb, seq.times, seq.tracker, case, seq.camera, method, method_name,
                                       config, progress=lambda k: bar.update(1))
            wall = time.perf_counter() - t0
            P = np.stack([r.pose for r in records])
            write_tum(tmp / "poses.txt", [f"{t:.6f}" for t in seq.times], P,
                      comment=f"bronchopt track, method {method_name}: corrected T_world_cam (t s, mm)")
            with tqdm(total=len(seq), disable=not progress, unit="frame", desc="overlay") as bar:
                depth = depth_pass(seq, seq.tracker, P, case, stride=overlay_stride, video_path=tmp / "overlay.mp4",
                                   progress=bar.update)
            describe = getattr(method, "describe", None)
            info = describe() if callable(describe) else {"config": None, "weights": []}
            summary = build_summary(seq, case, records, method_name, info.get("config"), asdict(config), depth, wall)
            summary["provenance"] = provenance({"tracking": asdict(config), "method": method_name,
                                                "method_config": info.get("config")},
                                               weights=info.get("weights", []), dataset_json=seq.root / "sequence.json")
            fileio.write_text(tmp / "frames.csv", frames_table(records, seq, case, depth))
            write_figures(tmp, seq, records, case)
            write_markups_curve(tmp / "corrected.mrk.json", P[:, :3, 3], seq.times, "corrected", (0.2, 0.9, 0.3))
            write_markups_curve(tmp / "tracker.mrk.json", seq.tracker[:, :3, 3], seq.times, "tracker", (0.9, 0.2, 0.2))
            if seq.gt is not None:
                write_markups_curve(tmp / "gt.mrk.json", seq.gt[:, :3, 3], seq.times, "ground truth", (0.1, 0.1, 0.1))
            fileio.write_json(tmp / "summary.json", summary)
            fileio.write_text(tmp / "summary.md", summary_markdown(summary))
    finally:
        torch.set_num_threads(old_threads)
    return summary


def _run_track(args: argparse.Namespace) -> None:
    from bronchopt.eval.sequence_report import compare_markdown, load_track_summary
    from bronchopt.register.tracking import DEFAULT_METHOD, TrackingConfig

    if args.compare:
        if args.sequence is not None:
            raise InputError("--compare takes tracking output folders only; leave out SEQ.")
        text = compare_markdown([load_track_summary(d) for d in args.compare])
        if args.out is not None:
            fileio.write_text(args.out, text)
            print(f"comparison table: {args.out}")
        print(text)
        return
    if args.sequence is None or args.out is None:
        raise InputError("track needs SEQ and --out OUT (or --compare OUT...).")
    try:
        given = {"smoothing": args.smoothing, "min_confidence": args.min_confidence,
                 "reanchor_after": args.reanchor_after, "register_hz": args.register_hz}
        given = {k: v for k, v in given.items() if v is not None}
        if given.get("register_hz") == 0:
            given["register_hz"] = None  # every frame
        config = TrackingConfig(**given)
    except ValueError as e:
        raise InputError(f"Bad tracking setting: {e}.") from None
    s = track_sequence(args.sequence, args.method or DEFAULT_METHOD, args.out, config,
                       overlay_stride=args.overlay_stride)
    line = f"tracked {s['frames']} frames at {s['timing']['fps']:.1f} frames/s"
    if "corrected" in s:
        line += (f"; ATE tracker {s['tracker']['ate_mm']['rmse']:.2f} mm -> corrected "
                 f"{s['corrected']['ate_mm']['rmse']:.2f} mm (max {s['corrected']['ate_mm']['max']:.2f} mm)")
    print(line)
    print(f"results: {args.out}/summary.md, poses.txt, frames.csv, overlay.mp4, trajectory.png, errors.png, "
          f"*.mrk.json (3D Slicer curves, RAS)")


def _run_import(args: argparse.Namespace) -> None:
    from bronchopt.sequence.importer import import_sequence

    meta = import_sequence(args.source, args.calibration, args.tracker, args.out,
                           size=None if args.size is None else tuple(args.size), case_dir=args.case,
                           fps=args.fps)
    print(f"sequence {args.out}: {meta['frames']} frames at {meta['fps']:.3g} fps, "
          f"{meta['camera']['width']}x{meta['camera']['height']}")


def add_sequence_parsers(subparsers) -> None:
    """Register simulate-sequence, import-sequence and track on an argparse subparsers object."""
    from bronchopt.register.tracking import TrackingConfig
    from bronchopt.sequence.simulate import add_simulate_sequence_parser

    add_simulate_sequence_parser(subparsers)

    p = subparsers.add_parser("import-sequence", help="real video (mp4/avi or an image folder) + calibration "
                              "+ tracker file -> sequence folder")
    p.add_argument("source", type=Path, metavar="VIDEO|FRAMES_DIR", help="a video file or a folder of images")
    p.add_argument("--calibration", type=Path, required=True,
                   help="JSON: width, height, fx, fy, cx, cy of the video [, fov_radius_px, fov_cx, fov_cy]")
    p.add_argument("--tracker", type=Path, required=True,
                   help="TUM (t tx ty tz qx qy qz qw) or CSV with columns t,tx,ty,tz and qx,qy,qz,qw or "
                        "rx_deg,ry_deg,rz_deg (mm, s)")
    p.add_argument("--case", type=Path, required=True, help="prepared case of the patient (CT airway)")
    p.add_argument("--out", type=Path, required=True, help="sequence folder to write (new)")
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"),
                   help="working size (default: 200 px on the longer side)")
    p.add_argument("--fps", type=float, help="frame rate of an image folder (default 30)")
    p.set_defaults(func=_run_import)

    p = subparsers.add_parser("track", help="correct a sequence's tracker poses frame by frame (or --compare outputs)")
    p.add_argument("sequence", type=Path, nargs="?", metavar="SEQ", help="sequence folder")
    p.add_argument("--method", help="registration method (default track-refiner; as in evaluate)")
    p.add_argument("--out", type=Path, help="results folder (with --compare: optional markdown file)")
    defaults = TrackingConfig()
    p.add_argument("--smoothing", choices=("none", "blend"),
                   help=f"SE(3) smoothing of each accepted pose towards its prior (default {defaults.smoothing})")
    p.add_argument("--min-confidence", type=float,
                   help=f"confidence below which a frame keeps its prior (default {defaults.min_confidence:g})")
    p.add_argument("--reanchor-after", type=int,
                   help=f"rejected frames in a row before re-anchoring (default {defaults.reanchor_after})")
    p.add_argument("--register-hz", type=float,
                   help=f"register at most this often per second of video, other frames keep their prior "
                        f"(default {defaults.register_hz:g}; 0: every frame)")
    p.add_argument("--overlay-stride", type=int, default=1, help="overlay and DS/NC/SI on every n-th frame")
    p.add_argument("--compare", type=Path, nargs="+", metavar="OUT", help="tracking outputs to put side by side")
    p.set_defaults(func=_run_track)
