"""`bronchopt evaluate`: run a registration method on every pair of a dataset and score it (DESIGN §6).

For each pair the method gets the frame's RGB image, the case's anatomy and the initial pose; the
harness times its `register` call, renders depth at the estimated pose (`d_p`) and compares it with the
stored ground-truth depth (`d_g`, from `depths/`), and checks the estimated camera centre against the
SDF. Results (all written atomically, `summary.json` last):

    <out>/pairs.csv          case, pair_id, level, trans_err_mm, rot_err_rad, ds, nc, si, in_lumen, ms,
                             then init_trans_err_mm, init_rot_err_rad (the same pair before correction)
    <out>/poses/<case>.txt   estimated T_world_cam per pair (TUM; the id is the pair id)
    <out>/summary.json       per level and overall: counts, rates, mean/std/median over all pairs and
                             over in-lumen pairs, next to the initial errors (see `report.py`)
    <out>/summary.md         the same as a table shaped like the paper's Table 2
    <out>/figures/           sample pairs (contours, depth-error maps) and error histograms

Pairs run in a process pool (`workers`, see `bronchopt.parallel`); every worker builds its own method
instance and Embree scenes. Methods run with one torch thread, in the pool's workers and in this process
alike (restored afterwards): per-pair work is small, so more threads gain little, and next to other
jobs on a small machine they oversubscribe it (a 2-thread training run beside an in-process
evaluation on 2 threads slowed 15-fold). Timings are comparable between `workers = 1` and more.
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bronchopt.dataset.reader import BenchmarkDataset, Pair, load_dataset
from bronchopt.dataset.sampling import spread_evenly
from bronchopt.errors import InputError
from bronchopt.eval.metrics import pair_metrics, rotation_error_rad, translation_error_mm
from bronchopt.eval.report import build_summary, summary_markdown
from bronchopt.fileio import ensure_writable_dir, write_json, write_text
from bronchopt.parallel import pool_context
from bronchopt.geometry.tum import write_tum
from bronchopt.register.base import Frame, check_result, make_method
from bronchopt.render.raycast import Raycaster

CSV_COLUMNS = ("case", "pair_id", "level", "trans_err_mm", "rot_err_rad", "ds", "nc", "si", "in_lumen", "ms",
               "init_trans_err_mm", "init_rot_err_rad")


@dataclass(frozen=True)
class PairResult:
    """One evaluated pair: the metrics of DESIGN §6, the method's time, the estimate, the initial errors."""

    case: str
    pair_id: int
    level: str
    trans_err_mm: float
    rot_err_rad: float
    ds: float
    nc: float
    si: float
    in_lumen: bool
    ms: float
    init_trans_err_mm: float
    init_rot_err_rad: float
    pose: np.ndarray  # (4, 4) float64 estimate

    def row(self) -> dict:
        return {k: getattr(self, k) for k in CSV_COLUMNS}


class _PairScorer:
    """Per-process state: the dataset, one method instance, one Embree scene per case."""

    def __init__(self, dataset: BenchmarkDataset, method_name: str) -> None:
        self.dataset = dataset
        self.method_name = method_name
        self.method = make_method(method_name)
        self._raycasters: dict[str, Raycaster] = {}

    def raycaster(self, case: str) -> Raycaster:
        if case not in self._raycasters:
            self._raycasters[case] = Raycaster.from_mesh(self.dataset.cases[case].anatomy().mesh)
        return self._raycasters[case]

    def __call__(self, pair: Pair) -> PairResult:
        case = self.dataset.cases[pair.case]
        anatomy = case.anatomy()
        oracle = bool(getattr(self.method, "needs_true_depth", False))
        frame = Frame(case=pair.case, frame_id=pair.frame_id, rgb=case.image(pair.frame_id),
                      true_depth=case.depth(pair.frame_id) if oracle else None)
        T_init = pair.T_init.copy()
        t0 = time.perf_counter()
        result = self.method.register(frame, anatomy, T_init, case.camera)
        ms = 1000.0 * (time.perf_counter() - t0)
        result = check_result(result, self.method_name)
        T_gt = case.poses[pair.frame_id]
        d_p = self.raycaster(pair.case).cast(result.pose, case.camera).depth[0].numpy()
        m = pair_metrics(result.pose, T_gt, d_p, case.depth(pair.frame_id), case.camera, sdf_grid=anatomy.sdf)
        return PairResult(
            case=pair.case, pair_id=pair.pair_id, level=pair.level,
            trans_err_mm=float(m["trans_err_mm"]), rot_err_rad=float(m["rot_err_rad"]),
            ds=float(m["ds"]), nc=float(m["nc"]), si=float(m["si"]), in_lumen=bool(m["in_lumen"]), ms=ms,
            init_trans_err_mm=float(translation_error_mm(pair.T_init, T_gt)),
            init_rot_err_rad=float(rotation_error_rad(pair.T_init, T_gt)),
            pose=result.pose,
        )


_WORKER: _PairScorer | None = None


def _init_worker(root: str, method_name: str) -> None:
    global _WORKER
    import torch

    torch.set_num_threads(1)
    _WORKER = _PairScorer(load_dataset(root), method_name)


def _score(pair: Pair) -> PairResult:
    assert _WORKER is not None
    return _WORKER(pair)



def csv_text(results: list[PairResult]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for r in results:
        row = r.row()
        for k in ("trans_err_mm", "rot_err_rad", "ds", "nc", "si", "init_trans_err_mm", "init_rot_err_rad"):
            row[k] = "nan" if math.isnan(row[k]) else f"{row[k]:.6g}"
        row["ms"] = f"{row['ms']:.3f}"
        row["in_lumen"] = int(row["in_lumen"])
        writer.writerow(row)
    return buf.getvalue()


def run_pairs(dataset: BenchmarkDataset, method_name: str, pairs: list[Pair], workers: int = 1,
              progress: bool = True) -> list[PairResult]:
    """Score `pairs` with the method, in order. `workers > 1` uses a process pool."""
    bar = dict(total=len(pairs), desc=f"evaluate {method_name}", unit="pair", disable=not progress,
               dynamic_ncols=True)
    # The bar is closed (its line ended) before an error propagates, so the error prints on its own line.
    with tqdm(**bar) as progress_bar:
        if workers <= 1 or len(pairs) < 2 * workers:
            import torch

            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                scorer = _PairScorer(dataset, method_name)
                results = []
                for p in pairs:
                    results.append(scorer(p))
                    progress_bar.update(1)
                return results
            finally:
                torch.set_num_threads(threads)
        ctx = pool_context(preload=[__name__])
        chunk = max(1, min(32, len(pairs) // (8 * workers)))
        with ctx.Pool(workers, initializer=_init_worker, initargs=(str(dataset.root), method_name)) as pool:
            results = []
            for r in pool.imap(_score, pairs, chunksize=chunk):
                results.append(r)
                progress_bar.update(1)
            return results


def evaluate(dataset_root: str | Path, method_name: str, out: str | Path, workers: int = 1,
             max_pairs: int | None = None, figures: int = 6, progress: bool = True) -> dict:
    """Evaluate a method on a dataset and write the results folder; returns the summary dict.

    Args:
        dataset_root: a folder written by `bronchopt make-dataset`.
        method_name: a registered method name (see `register.base.available_methods`) or `module:factory`.
        out: results folder (created; files in it are replaced).
        workers: processes scoring pairs in parallel.
        max_pairs: evaluate at most this many pairs, spread evenly over the dataset.
        figures: number of sample pairs drawn in `figures/pairs.png` (0 = no figures).
    """
    out = Path(out)
    if workers < 1 or (max_pairs is not None and max_pairs < 1) or figures < 0:
        raise InputError("--workers and --pairs must be at least 1 and --figures at least 0.")
    dataset = load_dataset(dataset_root)
    make_method(method_name)  # an unknown name fails before any work
    ensure_writable_dir(out, "results folder")
    pairs = spread_evenly(dataset.pairs(), max_pairs)
    if not pairs:
        raise InputError(f"{dataset.root}: the dataset has no pairs to evaluate.")

    results = run_pairs(dataset, method_name, pairs, workers=workers, progress=progress)

    write_text(out / "pairs.csv", csv_text(results))
    for case in dict.fromkeys(r.case for r in results):
        rows = [r for r in results if r.case == case]
        write_tum(out / "poses" / f"{case}.txt", [r.pair_id for r in rows], np.stack([r.pose for r in rows]),
                  comment=f"bronchopt evaluate --method {method_name}: estimated T_world_cam per pair id")
    summary = build_summary(results, method=method_name, dataset=str(dataset.root))
    write_text(out / "summary.md", summary_markdown(summary))
    if figures > 0:
        from bronchopt.eval.figures import write_figures

        write_figures(dataset, results, out / "figures", n_pairs=figures)
    write_json(out / "summary.json", summary)
    return summary
