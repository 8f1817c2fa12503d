"""Where the depth estimate is wrong: per-frame SI grouped by how wide the view is (issue 11, diagnosis).

    .venv/bin/python benchmarks/diag_depth_views.py SET [SET ...] [--depth-net FILE] [--tta 4]
        [--out benchmarks/results/depth_views.txt] [--save-worst DIR]

Each `SET` is a benchmark dataset (`make-dataset --mode benchmark`). Every frame that a pair uses is
estimated once (each pair's frame at its true pose, as `bench_depth_net.py`), and its SI (Eigen,
lambda 1; DESIGN §6) against the true depth is grouped by the frame's p95 true depth: narrow (< 10 mm),
mid (10-20), wide (20-40) and deep (> 40), and by whether a wall is within 1 mm (p5 < 1 mm). A
diagnosis, not a selection: it chooses nothing. `--save-worst DIR` writes the eight worst frames of each
set as PNG panels (frame | true log-depth | estimate | SI error map) for a person to look at.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.eval.metrics import scale_invariant_log
from bronchopt.models.depth_net import DEFAULT_TTA, SHIPPED_CHECKPOINT, load_depth_estimator

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

BANDS = (("narrow < 10 mm", 0.0, 10.0), ("mid 10-20", 10.0, 20.0), ("wide 20-40", 20.0, 40.0),
         ("deep > 40", 40.0, np.inf))


def frame_rows(root: Path, est, keep_arrays: bool = False) -> list[dict]:
    """One dict per distinct frame a pair uses: SI, p5 / p95 true depth (mm); with `keep_arrays` also
    the frame, the true and the estimated depth (for panels: ~0.8 MB a frame, so only when asked)."""
    ds = load_dataset(root)
    seen, rows = set(), []
    for pair in ds.pairs():
        key = (pair.case, pair.frame_id)
        if key in seen:
            continue
        seen.add(key)
        case = ds.cases[pair.case]
        rgb, d_g = case.image(pair.frame_id), case.depth(pair.frame_id)
        with torch.no_grad():
            d_p = est(torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0)[0].numpy()
        valid = np.isfinite(d_g) & (d_g > 0)
        row = {"si": scale_invariant_log(d_p, d_g), "p5": float(np.percentile(d_g[valid], 5)),
               "p95": float(np.percentile(d_g[valid], 95)), "name": f"{pair.case}_{pair.frame_id}"}
        if keep_arrays:
            row.update(rgb=rgb, d_g=d_g, d_p=d_p)
        rows.append(row)
    return rows


def _stats(si: list[float]) -> str:
    return f"{len(si):4d} | {np.mean(si):.4f} | {np.median(si):.4f}" if si else "   0 | - | -"


def save_worst(rows: list[dict], out: Path, k: int = 8) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bronchopt.eval.figures import si_error_map
    out.mkdir(parents=True, exist_ok=True)
    for r in sorted(rows, key=lambda r: -r["si"])[:k]:
        fig, ax = plt.subplots(1, 4, figsize=(12, 3.2))
        lg, lp = np.log(r["d_g"]), np.log(r["d_p"])
        lp = lp - lp.mean() + lg.mean()
        ax[0].imshow(r["rgb"]); ax[0].set_title(f"SI {r['si']:.3f}, p95 {r['p95']:.0f} mm")
        ax[1].imshow(lg, cmap="viridis"); ax[1].set_title("true log-depth")
        ax[2].imshow(lp, cmap="viridis", vmin=lg.min(), vmax=lg.max()); ax[2].set_title("estimate (shifted)")
        ax[3].imshow(si_error_map(r["d_p"], r["d_g"]), cmap="coolwarm"); ax[3].set_title("SI error map")
        for a in ax:
            a.axis("off")
        fig.tight_layout()
        fig.savefig(out / f"{r['name']}.png", dpi=80)
        plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sets", type=Path, nargs="+")
    ap.add_argument("--depth-net", type=Path, default=SHIPPED_CHECKPOINT)
    ap.add_argument("--tta", type=int, default=DEFAULT_TTA)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/depth_views.txt"))
    ap.add_argument("--save-worst", type=Path, default=None)
    ap.add_argument("--ensemble", default=None, metavar="SPEC",
                    help="instead of --depth-net / --tta, a DepthEnsemble `PATH:K,K+PATH:K,K` (candidates.py)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.ensemble:
        from candidates import ensemble_from_spec

        est = ensemble_from_spec(args.ensemble)
    else:
        est = load_depth_estimator(args.depth_net, tta=args.tta)
    source = f"ensemble {args.ensemble}" if args.ensemble else f"depth net {args.depth_net}, tta {args.tta}"
    lines = machine_lines() + [source, "",
                               "| set | view | frames | mean SI | median SI |", "|---|---|---|---|---|"]
    for root in args.sets:
        rows = frame_rows(root, est, keep_arrays=args.save_worst is not None)
        lines.append(f"| {root} | all | {_stats([r['si'] for r in rows])} |")
        for name, lo, hi in BANDS:
            lines.append(f"| | {name} | {_stats([r['si'] for r in rows if lo <= r['p95'] < hi])} |")
        lines.append(f"| | wall < 1 mm | {_stats([r['si'] for r in rows if r['p5'] < 1.0])} |")
        print("\n".join(lines[-6:]), flush=True)
        if args.save_worst is not None:
            save_worst(rows, args.save_worst / root.name)
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
