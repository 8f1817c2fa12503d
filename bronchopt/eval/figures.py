"""Pictures of an evaluation, for people who would rather look than read.

`figures/pairs.png`: one row per sample pair (spread over the levels): the RGB frame with the contours of
the depth rendered at the initial pose (cyan) and at the estimated pose (yellow, dashed) over it — the closer
the yellow lines hug the anatomy in the image, the better — and the scale-invariant depth error
`g − mean(g)`, `g = log d − log d_true`, at the initial and at the estimated pose (blue: too near,
red: too far; grey where either depth is missing).

`figures/errors.png`: per-level histograms of translation and rotation error, initial vs estimated.

`figures/confidence.png` (only when some pair has a finite confidence): final translation and rotation
error against the method's confidence, one colour per level; a method that judges itself well puts its
large errors at low confidence. Failed pairs are drawn as crosses.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from bronchopt.dataset.reader import BenchmarkDataset
from bronchopt.dataset.sampling import LEVELS, spread_evenly
from bronchopt.fileio import atomic_path
from bronchopt.render.raycast import Raycaster

_CONTOUR_QUANTILES = (0.3, 0.6, 0.9)  # of the true depth, so every view gets a few lines
_LEVEL_COLOURS = {"easy": "tab:green", "medium": "tab:orange", "hard": "tab:red"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def si_error_map(d: np.ndarray, d_true: np.ndarray) -> np.ndarray:
    """`g − mean(g)` with `g = log d − log d_true` where both depths are positive, NaN elsewhere (H, W)."""
    valid = (d > 0) & (d_true > 0)
    g = np.full(d.shape, np.nan)
    g[valid] = np.log(d[valid]) - np.log(d_true[valid])
    if valid.any():
        g[valid] -= g[valid].mean()
    return g


def sample_pairs(results: Sequence, n: int) -> list:
    """About `n` results spread evenly within each level, easy first."""
    per_level = max(1, n // len(LEVELS))
    picked = []
    for lvl in LEVELS:
        picked += spread_evenly([r for r in results if r.level == lvl], per_level)
    return picked[:n] if len(picked) > n else picked


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")


def write_figures(dataset: BenchmarkDataset, results: Sequence, out_dir: Path, n_pairs: int = 6) -> list[Path]:
    """Write `pairs.png`, `errors.png` (and `confidence.png`) under `out_dir`; returns their paths."""
    plt = _pyplot()
    out_dir = Path(out_dir)
    written = []
    pairs = {(p.case, p.pair_id): p for p in dataset.pairs()}
    sample = sample_pairs(results, n_pairs)
    if sample:
        raycasters: dict[str, Raycaster] = {}
        fig, axes = plt.subplots(len(sample), 3, figsize=(9.0, 3.0 * len(sample)), squeeze=False)
        cmap = plt.get_cmap("coolwarm").with_extremes(bad="0.6")
        for row, r in zip(axes, sample):
            case = dataset.cases[r.case]
            pair = pairs[(r.case, r.pair_id)]
            if r.case not in raycasters:
                raycasters[r.case] = Raycaster.from_mesh(case.anatomy().mesh)
            depth = raycasters[r.case].cast(np.stack([pair.T_init, r.pose]), case.camera).depth.numpy()
            d_true = case.depth(pair.frame_id)
            row[0].imshow(case.image(pair.frame_id))
            levels = np.unique(np.round(np.quantile(d_true[d_true > 0], _CONTOUR_QUANTILES), 1)) \
                if (d_true > 0).any() else np.array([5.0])
            for d, colour, style in ((depth[0], "cyan", "solid"), (depth[1], "yellow", "dashed")):
                if (d > 0).any():
                    row[0].contour(np.where(d > 0, d, np.nan), levels=levels, colors=colour,
                                   linewidths=0.9, linestyles=style)
            row[0].set_title(f"{r.case} pair {r.pair_id} ({r.level}{', METHOD FAILED' if r.failed else ''}), "
                             f"depth contours\n"
                             f"{', '.join(f'{c:g}' for c in levels)} mm: cyan initial, yellow dashed estimate",
                             fontsize=7)
            for ax, d, label, t, rot in ((row[1], depth[0], "initial", r.init_trans_err_mm, r.init_rot_err_rad),
                                         (row[2], depth[1], "estimate", r.trans_err_mm, r.rot_err_rad)):
                im = ax.imshow(si_error_map(d, d_true), cmap=cmap, vmin=-0.5, vmax=0.5)
                ax.set_title(f"log-depth error, {label}\n{t:.2f} mm, {rot:.3f} rad", fontsize=8)
            fig.colorbar(im, ax=row[2], fraction=0.046, pad=0.04)
            for ax in row:
                ax.set_xticks([])
                ax.set_yticks([])
        fig.tight_layout()
        _save(fig, out_dir / "pairs.png")
        plt.close(fig)
        written.append(out_dir / "pairs.png")

    fig, axes = plt.subplots(2, len(LEVELS), figsize=(4.0 * len(LEVELS), 6.0), squeeze=False)
    for j, lvl in enumerate(LEVELS):
        rs = [r for r in results if r.level == lvl]
        for i, (est, init, unit) in enumerate((("trans_err_mm", "init_trans_err_mm", "mm"),
                                               ("rot_err_rad", "init_rot_err_rad", "rad"))):
            ax = axes[i, j]
            a = np.array([getattr(r, init) for r in rs], dtype=float)
            b = np.array([getattr(r, est) for r in rs], dtype=float)
            both = np.concatenate([a, b])
            both = both[np.isfinite(both)]
            bins = np.linspace(0.0, float(both.max()) if both.size else 1.0, 25)
            ax.hist(a[np.isfinite(a)], bins=bins, alpha=0.5, label="initial")
            ax.hist(b[np.isfinite(b)], bins=bins, alpha=0.5, label="estimate")
            ax.set_xlabel(f"{'translation' if unit == 'mm' else 'rotation'} error ({unit})")
            ax.set_title(f"{lvl} (n = {len(rs)})", fontsize=9)
            ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, out_dir / "errors.png")
    plt.close(fig)
    written.append(out_dir / "errors.png")
    if any(np.isfinite(r.confidence) for r in results):
        written.append(_confidence_figure(plt, results, out_dir / "confidence.png"))
    return written


def _confidence_figure(plt, results: Sequence, path: Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.8))
    for ax, key, unit in ((axes[0], "trans_err_mm", "translation error (mm)"),
                          (axes[1], "rot_err_rad", "rotation error (rad)")):
        for lvl in LEVELS:
            rs = [r for r in results if r.level == lvl and np.isfinite(r.confidence)]
            for failed, marker in ((False, "o"), (True, "x")):
                sel = [r for r in rs if r.failed == failed]
                if sel:
                    ax.scatter([r.confidence for r in sel], [getattr(r, key) for r in sel], s=12, marker=marker,
                               color=_LEVEL_COLOURS[lvl], label=f"{lvl}{' (failed)' if failed else ''}")
        ax.set_xlabel("confidence")
        ax.set_ylabel(unit)
        ax.set_xlim(-0.02, 1.02)
        ax.legend(fontsize=7)
    n = sum(np.isfinite(r.confidence) for r in results)
    fig.suptitle(f"final error against confidence ({n} of {len(results)} pairs report one)", fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path
