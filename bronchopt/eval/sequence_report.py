"""Outputs of `bronchopt track` (DESIGN §4 "Tracking output") and `bronchopt track --compare`.

    poses.txt        TUM `t tx ty tz qx qy qz qw`, the corrected trajectory (what `evo` reads)
    frames.csv       per frame: t, confidence, accepted, anchored, reason, ms; with ground truth also the
                     errors of the corrected and the tracked pose, in-lumen and branch correctness; the
                     DS/SI of both poses against the frame's estimated depth where it was computed
    summary.json     metrics of the corrected and the tracked trajectory (`sequence_metrics`), rates,
                     timings per stage, settings and provenance
    summary.md       the same as a short table
    overlay.mp4      per frame: the image with iso-depth contours of the airway rendered at the tracker
                     pose (red) and at the corrected pose (green), beside the scale-invariant error map
                     `g - mean(g)`, `g = log d(corrected) - log d_est` (blue: rendered too near, red: too
                     far), as in the paper's qualitative figure; a legend names the contour colours
    trajectory.png   the centerline tree with the ground truth (if known), tracker and corrected paths
    errors.png       translation and rotation error over time (with ground truth), else the confidence
    corrected.mrk.json, tracker.mrk.json, gt.mrk.json   the trajectories as 3D Slicer curves (RAS,
                     `sequence/slicer.py`)

`d_est` is the frame's depth from the packaged monocular estimator (relative depth: DS, NC and SI are
invariant to its scale), used only here, to judge the trajectories without ground truth.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence as Seq

import numpy as np
import torch

from bronchopt import fileio
from bronchopt.errors import InputError
from bronchopt.eval.figures import _CONTOUR_QUANTILES, si_error_map
from bronchopt.eval.metrics import in_lumen, rotation_error_rad, translation_error_mm
from bronchopt.eval.sequence_metrics import (depth_agreement, depth_agreement_frame, nearest_branch,
                                             trajectory_metrics)
from bronchopt.geometry.camera import Camera
from bronchopt.images import rgb_to_tensor

_RED, _GREEN = np.array([255, 60, 40], np.uint8), np.array([60, 255, 90], np.uint8)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# --- per-frame pictures ----------------------------------------------------------------------------

def contour_mask(depth: np.ndarray, levels: Seq[float]) -> np.ndarray:
    """(H, W) bool: pixels where the depth map `(H, W)` mm crosses one of `levels` (mm) towards its right
    or lower neighbour, or where a surface meets a miss."""
    d = np.where(depth > 0, depth, np.inf)
    out = np.zeros(depth.shape, dtype=bool)
    for level in levels:
        above = d > level
        out[:, :-1] |= above[:, :-1] != above[:, 1:]
        out[:-1, :] |= above[:-1, :] != above[1:, :]
    return out


def error_map_rgb(g: np.ndarray, limit: float = 0.5) -> np.ndarray:
    """(H, W, 3) uint8 of a signed log-depth error map (NaN grey): blue negative, red positive."""
    plt = _pyplot()
    x = np.clip(np.nan_to_num(g, nan=0.0) / (2 * limit) + 0.5, 0, 1)
    rgb = (plt.get_cmap("coolwarm")(x)[..., :3] * 255).astype(np.uint8)
    rgb[np.isnan(g)] = 90
    return rgb


_LEGEND_MIN_WIDTH = 120
"""frames narrower than this (px) get no legend (it would hide the picture)."""


def draw_legend(img: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 `img` with a small legend in its top-left corner, on a dark box: a red swatch
    "tracker" and a green one "corrected" (the contour colours). Unchanged below `_LEGEND_MIN_WIDTH`."""
    from PIL import Image, ImageDraw, ImageFont

    if img.shape[1] < _LEGEND_MIN_WIDTH:
        return img
    pil = Image.fromarray(np.ascontiguousarray(img))
    draw = ImageDraw.Draw(pil)
    font = ImageFont.load_default()
    rows = (("tracker", _RED), ("corrected", _GREEN))
    line = 11
    width = 14 + max(int(draw.textlength(text, font=font)) for text, _ in rows) + 4
    draw.rectangle((1, 1, 1 + width, 3 + line * len(rows)), fill=(0, 0, 0))
    for i, (text, colour) in enumerate(rows):
        y = 3 + i * line
        draw.rectangle((4, y + 3, 12, y + 5), fill=tuple(int(c) for c in colour))
        draw.text((15, y - 1), text, fill=tuple(int(c) for c in colour), font=font)
    return np.asarray(pil)


def overlay_frame(rgb: np.ndarray, d_tracker: np.ndarray, d_corrected: np.ndarray, d_est: np.ndarray) -> np.ndarray:
    """(H, 2W, 3) uint8: the frame with the tracker (red) and corrected (green) contours and their
    legend (`draw_legend`) | the SI error map."""
    valid = d_corrected[d_corrected > 0]
    levels = np.quantile(valid, _CONTOUR_QUANTILES) if valid.size else []
    left = rgb.copy()
    left[contour_mask(d_tracker, levels)] = _RED
    left[contour_mask(d_corrected, levels)] = _GREEN
    return np.concatenate([draw_legend(left), error_map_rgb(si_error_map(d_corrected, d_est))], axis=1)


# --- the report pass -------------------------------------------------------------------------------

def depth_pass(seq, tracker: np.ndarray, corrected: np.ndarray, case, stride: int = 1,
               video_path: Path | None = None, estimator=None, progress=None) -> dict:
    """Render both trajectories every `stride` frames, compare with the estimated depth (DS/NC/SI) and
    write the overlay video (DS/NC/SI on every second pixel); returns `{"tracker": [per-frame dict], "corrected": [...], "frames": [k]}`."""
    from bronchopt.render.raycast import Raycaster
    from bronchopt.sequence.io import VideoWriter

    if estimator is None:
        from bronchopt.models.depth_net import load_depth_estimator

        estimator = load_depth_estimator()
    raycaster = Raycaster.from_mesh(case.mesh, robust=False)
    cam = seq.camera
    # DS/NC/SI on every second pixel (4x cheaper; the subsampled grid keeps its exact intrinsics).
    sub = Camera(width=(cam.width + 1) // 2, height=(cam.height + 1) // 2, fx=cam.fx / 2, fy=cam.fy / 2,
                 cx=cam.cx / 2, cy=cam.cy / 2)
    out = {"tracker": [], "corrected": [], "frames": []}
    writer = VideoWriter(video_path, fps=seq.meta.get("fps", 30.0) / stride) if video_path is not None else None
    try:
        for k in range(0, len(seq), stride):
            rgb = seq.rgb(k)
            with torch.no_grad():
                d_est = estimator(rgb_to_tensor(rgb)[None])[0].float()
            if d_est.shape != (cam.height, cam.width):
                d_est = torch.nn.functional.interpolate(d_est[None, None], size=(cam.height, cam.width),
                                                        mode="bilinear", align_corners=False)[0, 0]
            d_est = d_est.numpy()
            depth = raycaster.cast(np.stack([tracker[k], corrected[k]]), cam).depth.numpy()
            out["tracker"].append(depth_agreement_frame(depth[0, ::2, ::2], d_est[::2, ::2], sub))
            out["corrected"].append(depth_agreement_frame(depth[1, ::2, ::2], d_est[::2, ::2], sub))
            out["frames"].append(k)
            if writer is not None:
                writer.write(overlay_frame(rgb, depth[0], depth[1], d_est))
            if progress is not None:
                progress(stride)
    finally:
        if writer is not None:
            writer.close()
    return out


# --- tables and figures ----------------------------------------------------------------------------

def frames_table(records, seq, case, depth: dict | None) -> str:
    """frames.csv content (module docstring)."""
    gt = seq.gt
    cols = ["frame", "t", "confidence", "accepted", "anchored", "reason", "ms"]
    if gt is not None:
        cols += ["trans_err_mm", "rot_err_rad", "tracker_trans_err_mm", "tracker_rot_err_rad", "in_lumen",
                 "branch_correct"]
        P = np.stack([r.pose for r in records])
        e_t, e_r = translation_error_mm(P, gt), rotation_error_rad(P, gt)
        k_t, k_r = translation_error_mm(seq.tracker, gt), rotation_error_rad(seq.tracker, gt)
        lumen = in_lumen(case.sdf, P[:, :3, 3])
        branch = nearest_branch(case.tree, P[:, :3, 3]) == nearest_branch(case.tree, gt[:, :3, 3])
    cols += ["ds", "si", "tracker_ds", "tracker_si"]
    by_frame = {} if depth is None else {k: i for i, k in enumerate(depth["frames"])}
    lines = [",".join(cols)]
    for k, r in enumerate(records):
        row = [str(k), f"{r.t:.6f}", f"{r.confidence:.4f}", str(int(r.accepted)), str(int(r.anchored)),
               r.reason.replace(" ", "_"), f"{r.ms:.2f}"]
        if gt is not None:
            row += [f"{e_t[k]:.4f}", f"{e_r[k]:.5f}", f"{k_t[k]:.4f}", f"{k_r[k]:.5f}", str(int(lumen[k])),
                    str(int(branch[k]))]
        if k in by_frame:
            c, t = depth["corrected"][by_frame[k]], depth["tracker"][by_frame[k]]
            row += [f"{c['ds']:.4f}", f"{c['si']:.4f}", f"{t['ds']:.4f}", f"{t['si']:.4f}"]
        else:
            row += ["", "", "", ""]
        lines.append(",".join(row))
    return "\n".join(lines) + "\n"


def _fmt(x, digits: int = 2, pct: bool = False) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{100 * x:.1f} %" if pct else f"{x:.{digits}f}"


def summary_markdown(summary: dict) -> str:
    s = summary
    lines = [f"# Tracking: `{s['method']}` on {s['sequence']}", "",
             f"{s['frames']} frames at {s['fps']:g} fps; {_fmt(s.get('registered_rate', 1.0), pct=True)} registered, "
             f"{_fmt(s['accepted_rate'], pct=True)} accepted, "
             f"{s['reanchors']} re-anchor(s); {s['timing']['fps']:.1f} frames/s end to end "
             f"({s['timing']['ms_per_frame']:.1f} ms per frame).", ""]
    if "corrected" in s:
        lines += ["| trajectory | ATE RMSE mm | ATE mean mm | max mm | rot mean rad | RPE 1 s mm | RPE rad | "
                  "<2 mm & 0.1 rad | <5 mm & 0.2 rad | in-lumen | branch | target mm |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for name in ("tracker", "corrected"):
            m = s[name]
            lines.append(f"| {name} | {_fmt(m['ate_mm']['rmse'])} | {_fmt(m['ate_mm']['mean'])} | "
                         f"{_fmt(m['ate_mm']['max'])} | {_fmt(m['rot_rad']['mean'], 3)} | "
                         f"{_fmt(m['rpe']['trans_rmse_mm'])} | {_fmt(m['rpe']['rot_mean_rad'], 3)} | "
                         f"{_fmt(m['acc_2mm_0.1rad'], pct=True)} | {_fmt(m['acc_5mm_0.2rad'], pct=True)} | "
                         f"{_fmt(m['in_lumen'], pct=True)} | {_fmt(m['branch_rate'], pct=True)} | "
                         f"{_fmt(m.get('target_distance_mm'))} |")
        lines.append("")
    if "depth_agreement" in s:
        lines += ["Rendered depth against the frame's estimated depth (no ground truth needed):", "",
                  "| trajectory | DS ↑ | NC ↑ | SI ↓ | frames |", "|---|---|---|---|---|"]
        for name in ("tracker", "corrected"):
            d = s["depth_agreement"][name]
            lines.append(f"| {name} | {_fmt(d['ds'], 3)} | {_fmt(d['nc'], 3)} | {_fmt(d['si'], 3)} | {d['frames']} |")
        lines.append("")
    lines += ["Per stage (ms per frame, mean): " + ", ".join(f"{k} {v:.1f}" for k, v in s["timing"]["stages_ms"].items()),
              ""]
    return "\n".join(lines)


def write_figures(out: Path, seq, records, case) -> None:
    plt = _pyplot()
    P = np.stack([r.pose for r in records])[:, :3, 3]
    E = seq.tracker[:, :3, 3]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5))
    for ax, (a, b, la, lb) in zip(axes, ((0, 2, "x", "z"), (1, 2, "y", "z"))):
        for br in case.tree.branches:
            ax.plot(br.points[:, a], br.points[:, b], color="0.8", lw=0.8)
        if seq.gt is not None:
            ax.plot(seq.gt[:, a, 3], seq.gt[:, b, 3], color="k", lw=1.5, label="ground truth")
        ax.plot(E[:, a], E[:, b], color="tab:red", lw=1, label="tracker")
        ax.plot(P[:, a], P[:, b], color="tab:green", lw=1, label="corrected")
        if seq.target is not None:
            ax.plot(seq.target[a], seq.target[b], "*", color="tab:orange", ms=12, label="target")
        ax.set_xlabel(f"{la} (mm)")
        ax.set_ylabel(f"{lb} (mm)")
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle("Trajectories over the centerline tree (CT frame)")
    fig.tight_layout()
    with fileio.atomic_path(out / "trajectory.png") as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)

    t = np.array([r.t for r in records])
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    if seq.gt is not None:
        Ps = np.stack([r.pose for r in records])
        axes[0].plot(t, translation_error_mm(seq.tracker, seq.gt), color="tab:red", label="tracker")
        axes[0].plot(t, translation_error_mm(Ps, seq.gt), color="tab:green", label="corrected")
        axes[1].plot(t, rotation_error_rad(seq.tracker, seq.gt), color="tab:red")
        axes[1].plot(t, rotation_error_rad(Ps, seq.gt), color="tab:green")
        axes[0].set_ylabel("translation error (mm)")
        axes[1].set_ylabel("rotation error (rad)")
    rejected = [r.t for r in records if not r.accepted]
    anchors = [r.t for r in records if r.anchored]
    for ax in axes:
        for x in rejected:
            ax.axvline(x, color="0.85", lw=0.6, zorder=0)
        for x in anchors:
            ax.axvline(x, color="tab:blue", lw=0.8, ls="--")
    if seq.gt is None:
        axes[0].plot(t, [r.confidence for r in records], color="tab:green")
        axes[0].set_ylabel("confidence")
        axes[1].set_ylabel("–")
    axes[0].legend(loc="upper left", fontsize=8)
    axes[1].set_xlabel("time (s); grey: rejected frames, blue dashed: anchored to the tracker")
    fig.tight_layout()
    with fileio.atomic_path(out / "errors.png") as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def build_summary(seq, case, records, method_name: str, method_info: dict, config: dict, depth: dict | None,
                  wall_s: float) -> dict:
    P = np.stack([r.pose for r in records])
    stages: dict[str, float] = {}
    for r in records[1:] or records:
        for k, v in r.timings.items():
            stages[k] = stages.get(k, 0.0) + v
    n_t = max(len(records) - 1, 1)
    ms = float(np.mean([r.ms for r in records[1:] or records]))
    s = {"format": "bronchopt-track/1", "sequence": str(seq.root), "method": method_name, "frames": len(records),
         "fps": float(seq.meta.get("fps", math.nan)), "config": config, "method_info": method_info,
         "accepted_rate": float(np.mean([r.accepted for r in records])),
         "registered_rate": float(np.mean([r.reason != "not registered" for r in records])),
         "reanchors": int(sum(r.anchored for r in records[1:])),
         "rejected_reasons": {k: sum(r.reason == k for r in records) for k in sorted({r.reason for r in records} - {""})},
         "timing": {"ms_per_frame": ms, "fps": 1000.0 / ms if ms > 0 else math.nan, "wall_s": wall_s,
                    "stages_ms": {k: 1000.0 * v / n_t for k, v in stages.items()},
                    "note": "per frame after the first (the first builds the case's state)"}}
    if seq.gt is not None:
        s["tracker"] = trajectory_metrics(seq.tracker, seq.gt, seq.times, case.sdf, case.tree, seq.target)
        s["corrected"] = trajectory_metrics(P, seq.gt, seq.times, case.sdf, case.tree, seq.target)
    elif seq.target is not None:
        s["corrected_target_distance_mm"] = float(np.linalg.norm(P[-1, :3, 3] - seq.target))
    if depth is not None:
        s["depth_agreement"] = {"tracker": depth_agreement(depth["tracker"]),
                                "corrected": depth_agreement(depth["corrected"])}
    return s


# --- compare ---------------------------------------------------------------------------------------

def load_track_summary(folder: str | Path) -> dict:
    path = Path(folder) / "summary.json"
    try:
        s = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{folder}: not a `bronchopt track` output (summary.json is missing).") from None
    except ValueError as e:
        raise InputError(f"{path}: not valid JSON ({e}).") from None
    if s.get("format") != "bronchopt-track/1":
        raise InputError(f"{path}: not a `bronchopt track` summary.")
    s["_folder"] = str(folder)
    return s


def compare_markdown(summaries: list[dict]) -> str:
    """One row per tracking output: tracker vs corrected ATE, rotation, RPE, rates, DS/SI, speed."""
    lines = ["| output | method | frames | tracker ATE mm | ATE RMSE mm | ATE max mm | rot rad | RPE 1 s mm | "
             "<2 mm & 0.1 rad | in-lumen | branch | DS tracker → corrected | SI tracker → corrected | fps |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        c, k = s.get("corrected"), s.get("tracker")
        d = s.get("depth_agreement")
        ds = f"{_fmt(d['tracker']['ds'], 3)} → {_fmt(d['corrected']['ds'], 3)}" if d else "–"
        si = f"{_fmt(d['tracker']['si'], 3)} → {_fmt(d['corrected']['si'], 3)}" if d else "–"
        if c is not None:
            cells = [_fmt(k["ate_mm"]["rmse"]), _fmt(c["ate_mm"]["rmse"]), _fmt(c["ate_mm"]["max"]),
                     _fmt(c["rot_rad"]["mean"], 3), _fmt(c["rpe"]["trans_rmse_mm"]),
                     _fmt(c["acc_2mm_0.1rad"], pct=True), _fmt(c["in_lumen"], pct=True),
                     _fmt(c["branch_rate"], pct=True)]
        else:
            cells = ["–"] * 8
        lines.append(f"| {s['_folder']} | {s['method']} | {s['frames']} | " + " | ".join(cells)
                     + f" | {ds} | {si} | {s['timing']['fps']:.1f} |")
    return "\n".join(lines) + "\n"
