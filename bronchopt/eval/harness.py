"""`bronchopt evaluate`: run a registration method on every pair of a dataset and score it (DESIGN §6).

For each pair the method gets the frame's RGB image (uniform grey with `blank`), the case's anatomy and
the initial pose; the harness times its `register` call, renders depth at the estimated pose (`d_p`) and
compares it with the stored ground-truth depth (`d_g`, from `depths/`), and checks the estimated camera
centre against the SDF. Results (all written atomically, `summary.json` last):

    <out>/pairs.csv          case, pair_id, level, trans_err_mm, rot_err_rad, ds, nc, si, in_lumen, ms,
                             init_trans_err_mm, init_rot_err_rad (the same pair before correction),
                             confidence (the method's own, NaN when it does not judge itself),
                             score (the verifier's score of the estimate, lower is better; NaN when the
                             method does not judge itself),
                             status (ok | failed), error (failed pairs: the exception, one line)
    <out>/poses/<case>.txt   estimated T_world_cam per pair (TUM; the id is the pair id)
    <out>/summary.json       per level and overall: counts (failed too), rates (worse than initial,
                             precise), mean/std/median over all pairs and over in-lumen pairs, next to
                             the initial errors (see `report.py`); the options and the provenance
    <out>/summary.md         the same as a table shaped like the paper's Table 2
    <out>/figures/           sample pairs (contours, depth-error maps), error histograms, and error
                             against confidence when the method reports one

A bad method does not lose the run: a pair whose `register` raises, returns None, or returns a pose that
`check_result` rejects (non-finite, not rigid) is recorded as `failed`, with the estimate set to the
initial pose so that every metric of the pair is the initial pose's. Files of the dataset that turn out
unreadable are not the method's fault: they stop the run with an `InputError` naming the file.

Resumption: while a run is going, every scored pair is appended to `<out>/.partial/pairs.jsonl` (exact
values) beside `.partial/settings.json`; `resume=True` skips those pairs, so an interrupted run finishes
with the results of an uninterrupted one (only the `ms` timings differ). A finished folder with the same
settings is left as it is. Without `resume`, a folder holding earlier `evaluate` results has everything
`evaluate` writes removed first (stale figures included); a non-empty folder holding no results is
refused, so a user's own files are never mixed into or removed with results.

Pairs run in a process pool (`workers`, see `bronchopt.parallel`); every worker builds its own method
instance and Embree scenes. Methods run with one torch thread, in the pool's workers and in this process
alike (restored afterwards): per-pair work is small, so more threads gain little, and next to other
jobs on a small machine they oversubscribe it (a 2-thread training run beside an in-process
evaluation on 2 threads slowed 15-fold). Timings are comparable between `workers = 1` and more.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
from tqdm import tqdm

from bronchopt.dataset.reader import BenchmarkDataset, Pair, load_dataset
from bronchopt.dataset.sampling import spread_evenly
from bronchopt.errors import InputError
from bronchopt.eval.metrics import pair_metrics, rotation_error_rad, translation_error_mm
from bronchopt.eval.report import build_summary, summary_markdown
from bronchopt.fileio import ensure_writable_dir, read_json_dict, write_json, write_text
from bronchopt.parallel import pool_context, quiet_pool, raise_init_error
from bronchopt.geometry.tum import write_tum
from bronchopt.register.base import Frame, check_result, make_method
from bronchopt.render.raycast import Raycaster

CSV_COLUMNS = ("case", "pair_id", "level", "trans_err_mm", "rot_err_rad", "ds", "nc", "si", "in_lumen", "ms",
               "init_trans_err_mm", "init_rot_err_rad", "confidence", "score", "status", "error")
# Grey level of every pixel of a `blank` frame (RGB).
BLANK_GREY = 128
PARTIAL = ".partial"
# What `evaluate` writes in a results folder; exactly these are replaced by a new run.
OUTPUTS = ("pairs.csv", "summary.json", "summary.md", "poses", "figures", PARTIAL)
_ERROR_CHARS = 300


@dataclass(frozen=True)
class PairResult:
    """One evaluated pair: the metrics of DESIGN §6, the method's time, the estimate, the initial errors.

    A failed pair (`status == "failed"`) has `pose` = the initial pose and the metrics of that pose;
    `error` names the exception in one line (empty for `ok`).
    """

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
    confidence: float = math.nan
    score: float = math.nan
    status: str = "ok"
    error: str = ""

    @property
    def failed(self) -> bool:
        return self.status == "failed"

    def row(self) -> dict:
        return {k: getattr(self, k) for k in CSV_COLUMNS}

    def to_json(self) -> dict:
        """Exact (float repr) JSON form, for the resume state."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["pose"] = np.asarray(self.pose, dtype=np.float64).reshape(-1).tolist()
        return d

    @classmethod
    def from_json(cls, d: dict) -> "PairResult":
        d = dict(d)
        d["pose"] = np.array(d["pose"], dtype=np.float64).reshape(4, 4)
        return cls(**d)


def one_line(e: BaseException) -> str:
    """`Type: first line of the message`, at most a few hundred characters (the `error` column)."""
    text = str(e).strip().splitlines()
    msg = f"{type(e).__name__}: {text[0]}" if text else type(e).__name__
    return msg if len(msg) <= _ERROR_CHARS else msg[:_ERROR_CHARS - 3] + "..."


class _PairScorer:
    """Per-process state: the dataset, one method instance, one Embree scene per case."""

    def __init__(self, dataset: BenchmarkDataset, method_name: str, blank: bool = False) -> None:
        self.dataset = dataset
        self.method_name = method_name
        self.blank = blank
        self.method = make_method(method_name)
        self._raycasters: dict[str, Raycaster] = {}

    def raycaster(self, case: str) -> Raycaster:
        if case not in self._raycasters:
            self._raycasters[case] = Raycaster.from_mesh(self.dataset.cases[case].anatomy().mesh)
        return self._raycasters[case]

    def __call__(self, pair: Pair) -> PairResult:
        # Everything read from the dataset is read before the method runs: a bad file is an InputError
        # of the dataset (the run stops), not a failure of the method.
        case = self.dataset.cases[pair.case]
        anatomy = case.anatomy()
        d_g = case.depth(pair.frame_id)
        rgb = case.image(pair.frame_id)
        if self.blank:
            rgb = np.full_like(rgb, BLANK_GREY)
        oracle = bool(getattr(self.method, "needs_true_depth", False))
        frame = Frame(case=pair.case, frame_id=pair.frame_id, rgb=rgb, true_depth=d_g.copy() if oracle else None)
        T_init = pair.T_init.copy()
        raycaster = self.raycaster(pair.case)
        status, error, pose, confidence = "ok", "", np.array(pair.T_init, dtype=np.float64), math.nan
        score = math.nan
        t0 = time.perf_counter()
        try:
            result = self.method.register(frame, anatomy, T_init, case.camera)
            if result is None:
                raise ValueError(f"method {self.method_name!r} returned None instead of a RegistrationResult")
            result = check_result(result, self.method_name)
            pose, confidence, score = result.pose, result.confidence, result.score
        except Exception as e:  # any failure of the method is recorded for its pair, the run goes on
            status, error = "failed", one_line(e)
        ms = 1000.0 * (time.perf_counter() - t0)
        T_gt = case.poses[pair.frame_id]
        d_p = raycaster.cast(pose, case.camera).depth[0].numpy()
        m = pair_metrics(pose, T_gt, d_p, d_g, case.camera, sdf_grid=anatomy.sdf)
        return PairResult(
            case=pair.case, pair_id=pair.pair_id, level=pair.level,
            trans_err_mm=float(m["trans_err_mm"]), rot_err_rad=float(m["rot_err_rad"]),
            ds=float(m["ds"]), nc=float(m["nc"]), si=float(m["si"]), in_lumen=bool(m["in_lumen"]), ms=ms,
            init_trans_err_mm=float(translation_error_mm(pair.T_init, T_gt)),
            init_rot_err_rad=float(rotation_error_rad(pair.T_init, T_gt)),
            pose=pose, confidence=float(confidence), score=float(score), status=status, error=error,
        )


_WORKER: _PairScorer | None = None


def _init_worker(root: str, method_name: str, blank: bool) -> None:
    global _WORKER
    import torch

    torch.set_num_threads(1)
    _WORKER = _PairScorer(load_dataset(root), method_name, blank)


def _score(pair: Pair) -> PairResult:
    raise_init_error()
    assert _WORKER is not None
    return _WORKER(pair)


def _fmt_float(x: float) -> str:
    return "nan" if math.isnan(x) else f"{x:.6g}"


def csv_text(results: Sequence[PairResult]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for r in results:
        row = r.row()
        for k in ("trans_err_mm", "rot_err_rad", "ds", "nc", "si", "init_trans_err_mm", "init_rot_err_rad",
                  "confidence", "score"):
            row[k] = _fmt_float(row[k])
        row["ms"] = f"{row['ms']:.3f}"
        row["in_lumen"] = int(row["in_lumen"])
        writer.writerow(row)
    return buf.getvalue()


def iter_pairs(dataset: BenchmarkDataset, method_name: str, pairs: list[Pair], workers: int = 1,
               progress: bool = True, blank: bool = False, done: int = 0) -> Iterator[PairResult]:
    """Score `pairs` with the method, yielding each result in order. `workers > 1` uses a process pool
    whose workers ignore SIGINT (the pool is terminated when this generator is closed or interrupted).
    `done` pairs already scored are shown on the progress bar."""
    bar = dict(total=len(pairs) + done, initial=done, desc=f"evaluate {method_name}", unit="pair",
               disable=not progress, dynamic_ncols=True)
    # The bar is closed (its line ended) before an error propagates, so the error prints on its own line.
    with tqdm(**bar) as progress_bar:
        if workers <= 1 or len(pairs) < 2 * workers:
            import torch

            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                scorer = _PairScorer(dataset, method_name, blank)
                for p in pairs:
                    yield scorer(p)
                    progress_bar.update(1)
                return
            finally:
                torch.set_num_threads(threads)
        chunk = max(1, min(32, len(pairs) // (8 * workers)))
        with quiet_pool(pool_context(preload=[__name__]), workers, _init_worker,
                        (str(dataset.root), method_name, blank)) as pool:
            for r in pool.imap(_score, pairs, chunksize=chunk):
                yield r
                progress_bar.update(1)


def run_pairs(dataset: BenchmarkDataset, method_name: str, pairs: list[Pair], workers: int = 1,
              progress: bool = True, blank: bool = False) -> list[PairResult]:
    """Score `pairs` with the method, in order. `workers > 1` uses a process pool."""
    return list(iter_pairs(dataset, method_name, pairs, workers=workers, progress=progress, blank=blank))


# --- the results folder ----------------------------------------------------------------------------

def _describe(method) -> tuple[dict | None, list[str]]:
    """The method's `describe()` config and weight files, or (None, []) when it offers none."""
    describe = getattr(method, "describe", None)
    if not callable(describe):
        return None, []
    try:
        d = describe() or {}
        config = d.get("config")
        config = None if config is None else json.loads(json.dumps(config, default=str))
        weights = [str(w) for w in d.get("weights") or ()]
    except Exception as e:
        raise InputError(f"The method's describe() failed ({one_line(e)}), so its provenance cannot be "
                         f"recorded.") from None
    return config, [w for w in weights if Path(w).is_file()]  # a weight file it did not load is not hashed


def _settings(dataset: BenchmarkDataset, method_name: str, options: dict) -> dict:
    """What a resumed run must share with the interrupted one (JSON form)."""
    from bronchopt.provenance import sha256_file

    meta = dataset.root / "dataset.json"
    return {"method": method_name, "dataset": str(dataset.root.resolve()), "dataset_sha256": sha256_file(meta),
            "options": options}


def _is_results_folder(out: Path) -> bool:
    return (out / "summary.json").is_file() or (out / PARTIAL / "settings.json").is_file() or \
        (out / "pairs.csv").is_file()


def _clear_outputs(out: Path) -> None:
    for name in OUTPUTS:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def _load_state(out: Path) -> dict[tuple[str, int], PairResult]:
    """The pairs scored by an interrupted run; a line cut short by a kill is dropped (that pair reruns)."""
    path = out / PARTIAL / "pairs.jsonl"
    done: dict[tuple[str, int], PairResult] = {}
    if not path.is_file():
        return done
    for line in path.read_text().splitlines(keepends=True):
        if not line.endswith("\n"):
            break
        try:
            r = PairResult.from_json(json.loads(line))
        except (ValueError, TypeError, KeyError):
            break
        done[(r.case, r.pair_id)] = r
    return done


def _prepare_out(out: Path, settings: dict, resume: bool) -> tuple[str, dict]:
    """Check and set up the results folder. Returns ("finished", {}) when `resume` finds this run
    finished already, else ("run", results of an interrupted run to keep)."""
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: the results folder is a file.")
    if out.is_dir() and any(out.iterdir()):
        if not _is_results_folder(out):
            raise InputError(f"{out}: the folder is not empty and holds no `bronchopt evaluate` results; choose "
                             f"a new or empty --out.")
        if resume:
            state = read_json_dict(out / PARTIAL / "settings.json")
            if state is not None:
                if state != settings:
                    raise InputError(f"{out}: the interrupted run there used another method, dataset or options; "
                                     f"resume it with the same ones, or leave out --resume to start over.")
                return "run", _load_state(out)
            summary = read_json_dict(out / "summary.json")
            if summary is not None and summary.get("run") == settings:
                return "finished", {}
            raise InputError(f"{out}: nothing to resume there with this method, dataset and options; leave out "
                             f"--resume to replace the results.")
    ensure_writable_dir(out, "results folder")
    _clear_outputs(out)
    write_json(out / PARTIAL / "settings.json", settings)
    return "run", {}


def evaluate(dataset_root: str | Path, method_name: str, out: str | Path, workers: int = 1,
             max_pairs: int | None = None, figures: int = 6, progress: bool = True, blank: bool = False,
             resume: bool = False) -> dict:
    """Evaluate a method on a dataset and write the results folder; returns the summary dict.

    Args:
        dataset_root: a folder written by `bronchopt make-dataset`.
        method_name: a registered method name (see `register.base.available_methods`) or `module:factory`.
        out: results folder: new, empty, or holding earlier results (which are replaced, see the module
            docstring); with `resume`, an interrupted run's folder.
        workers: processes scoring pairs in parallel.
        max_pairs: evaluate at most this many pairs, spread evenly over the dataset.
        figures: number of sample pairs drawn in `figures/pairs.png` (0 = no figures).
        progress: show a progress bar on stderr.
        blank: replace every frame by uniform grey (RGB 128): the method runs with no image evidence.
        resume: skip the pairs an interrupted run in `out` scored (same method, dataset and options).

    Returns:
        The summary (`summary.json`); `summary["levels"]["all"]["failed"]` counts failed pairs.
    """
    out = Path(out)
    if workers < 1 or (max_pairs is not None and max_pairs < 1) or figures < 0:
        raise InputError("--workers and --pairs must be at least 1 and --figures at least 0.")
    dataset = load_dataset(dataset_root)
    method = make_method(method_name)  # an unknown name fails before any work
    pairs = spread_evenly(dataset.pairs(), max_pairs)
    if not pairs:
        raise InputError(f"{dataset.root}: the dataset has no pairs to evaluate.")
    options = {"pairs": max_pairs, "figures": figures, "blank": bool(blank)}
    settings = _settings(dataset, method_name, options)
    created = not out.exists()
    state, kept = _prepare_out(out, settings, resume)
    if state == "finished":
        return json.loads((out / "summary.json").read_text())
    config, weights = _describe(method)
    del method

    wanted = {(p.case, p.pair_id) for p in pairs}
    kept = {k: r for k, r in kept.items() if k in wanted}
    todo = [p for p in pairs if (p.case, p.pair_id) not in kept]
    try:
        with open(out / PARTIAL / "pairs.jsonl", "a") as log:
            for r in iter_pairs(dataset, method_name, todo, workers=workers, progress=progress, blank=blank,
                                done=len(kept)):
                kept[(r.case, r.pair_id)] = r
                log.write(json.dumps(r.to_json()) + "\n")
                log.flush()
    except BaseException:
        if not kept:  # nothing to resume: leave no state behind
            _clear_outputs(out)
            if created and not any(out.iterdir()):
                out.rmdir()
        raise
    results = [kept[(p.case, p.pair_id)] for p in pairs]

    write_text(out / "pairs.csv", csv_text(results))
    for case in dict.fromkeys(r.case for r in results):
        rows = [r for r in results if r.case == case]
        write_tum(out / "poses" / f"{case}.txt", [r.pair_id for r in rows], np.stack([r.pose for r in rows]),
                  comment=f"bronchopt evaluate --method {method_name}: estimated T_world_cam per pair id")
    from bronchopt.provenance import provenance

    summary = build_summary(results, method=method_name, dataset=str(dataset.root), blank=bool(blank))
    summary["options"] = {**options, "workers": workers}
    summary["run"] = settings
    summary["provenance"] = provenance(config, weights, dataset.root / "dataset.json")
    write_text(out / "summary.md", summary_markdown(summary))
    if figures > 0:
        from bronchopt.eval.figures import write_figures

        write_figures(dataset, results, out / "figures", n_pairs=figures)
    write_json(out / "summary.json", summary)
    shutil.rmtree(out / PARTIAL, ignore_errors=True)
    return summary


def rerun(results_dir: str | Path, out: str | Path, workers: int = 1, progress: bool = True) -> dict:
    """Evaluate again what made `results_dir` (method, dataset, options from its summary.json) into `out`."""
    from bronchopt.eval.report import load_summary

    summary = load_summary(results_dir)
    run = summary.get("run")
    path = Path(results_dir) / "summary.json"
    if not isinstance(run, dict) or not {"method", "dataset", "options"} <= set(run):
        raise InputError(f"{path}: holds no run settings (written by an older bronchopt); rerun it by hand.")
    if Path(out).resolve() == Path(results_dir).resolve():
        raise InputError(f"{out}: --out must differ from the results folder being rerun.")
    o = run["options"]
    dataset_json = Path(run["dataset"]) / "dataset.json"
    if dataset_json.is_file():
        from bronchopt.provenance import sha256_file

        if sha256_file(dataset_json) != run.get("dataset_sha256"):
            raise InputError(f"{dataset_json}: the dataset changed since {path} was written (its sha256 differs).")
    return evaluate(run["dataset"], run["method"], out, workers=workers, max_pairs=o.get("pairs"),
                    figures=int(o.get("figures", 6)), progress=progress, blank=bool(o.get("blank", False)))
