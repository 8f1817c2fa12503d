"""Training data shared by every task: loading dataset folders, the validation split, the data
summary recorded in each run's config.json, and the cached views of the depth and encoder tasks."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from torch.utils.data import Dataset

from bronchopt.dataset.reader import BenchmarkDataset, load_dataset
from bronchopt.errors import InputError
from bronchopt.images import resize_depth, resize_frame, uint8_to_float

__all__ = ["load_datasets", "split_train_val", "data_summary", "dataset_jsons", "DepthViews"]


def load_datasets(dirs: Sequence[str | Path], what: str) -> list[BenchmarkDataset]:
    """Load finished dataset folders; `what` names them in the error ("training dataset").

    Raises:
        InputError: a folder that is missing or not a finished dataset, or one rendered from a case that
            `dataset.json` records as real anatomy (`"phantom": false`): training uses procedural
            phantoms only, so that real cases stay evaluation cases.
    """
    out = []
    for d in dirs:
        if not Path(d).is_dir():
            raise InputError(f"{d}: no such {what} folder.")
        ds = load_dataset(d)
        real = [c.get("name", "?") for c in ds.meta.get("cases", []) if isinstance(c, dict) and c.get("phantom") is False]
        if real:
            raise InputError(f"{d}: the {what} was rendered from real anatomy ({', '.join(real)}); bronchopt trains "
                             "on procedural phantoms only, so that real cases stay for evaluation.")
        out.append(ds)
    return out


def split_train_val(data: Sequence[str | Path], val: Sequence[str | Path] | None
                    ) -> tuple[list[BenchmarkDataset], list[Sequence[str] | None], list[BenchmarkDataset],
                               list[Sequence[str] | None]]:
    """Load the training (and validation) dataset folders: `(train_sets, train_cases, val_sets,
    val_cases)`, the case lists per set (None = all its cases).

    Without `val`, the last case of the last `data` folder is held out for validation when the data
    have at least two cases (a one-case folder moves to validation whole); else there is no
    validation.

    Raises:
        InputError: no data folder, or a folder that is not a finished dataset.
    """
    if not data:
        raise InputError("Give at least one training dataset folder with --data.")
    train_sets = load_datasets(data, "training dataset")
    train_cases: list[Sequence[str] | None] = [None] * len(train_sets)
    if val:
        return train_sets, train_cases, load_datasets(val, "validation dataset"), [None] * len(val)
    if sum(len(ds.cases) for ds in train_sets) < 2:
        return train_sets, train_cases, [], []
    last = train_sets[-1]
    held = list(last.cases)[-1]
    if len(last.cases) == 1:
        return train_sets[:-1], train_cases[:-1], [last], [None]
    train_cases[-1] = [c for c in last.cases if c != held]
    return train_sets, train_cases, [last], [[held]]


def data_summary(datasets: Sequence[BenchmarkDataset], cases: Sequence[Sequence[str] | None]) -> list[dict]:
    """Per dataset: its folder, mode, the cases used, its seed and texture seed (for config.json)."""
    return [{"root": str(Path(ds.root).resolve()), "mode": ds.mode,
             "cases": [c for c in ds.cases if keep is None or c in keep],
             "seed": ds.meta.get("seed"),
             "appearance_seed": ds.meta.get("generator", {}).get("appearance", {}).get("texture_seed")}
            for ds, keep in zip(datasets, cases)]


def views_run_config(task: str, train: dict, settings: dict, init: Path | None,
                     train_sets: Sequence[BenchmarkDataset], train_cases: Sequence[Sequence[str] | None],
                     val_sets: Sequence[BenchmarkDataset], val_cases: Sequence[Sequence[str] | None],
                     views: tuple[int, int]) -> dict:
    """config.json's content for a run on dataset views (the depth and encoder tasks): the task, the
    loop's settings `train`, the task's `settings` (under the task's name), the initial weights, the
    data used and the (train, val) view counts."""
    return {"task": task, "train": train, task: settings, "init": None if init is None else str(init),
            "data": data_summary(train_sets, train_cases), "val": data_summary(val_sets, val_cases),
            "views": {"train": views[0], "val": views[1]}}


def dataset_jsons(*groups: Sequence[BenchmarkDataset]) -> list[Path]:
    """The `dataset.json` of every dataset in `groups` (training, validation), for the run's provenance."""
    return [Path(ds.root) / "dataset.json" for group in groups for ds in group]


class DepthViews(Dataset):
    """Every view (RGB + true depth) of some dataset folders, resized to `size`, cached in memory
    (uint8 RGB, float16 depth; `images.resize_frame`, `images.resize_depth`): the data of the depth and
    encoder tasks.

    Each item: rgb (3, S, S) float32 in [0, 1]; depth (S, S) float32 mm, 0 = no surface.

    Args:
        datasets: loaded dataset folders.
        size: output side in px.
        init_views: include the initial-pose views of train-mode datasets.
        cases: per dataset, the case names to use (None = all).
    """

    def __init__(self, datasets: Sequence[BenchmarkDataset], size: int, init_views: bool = True,
                 cases: Sequence[Sequence[str] | None] | None = None) -> None:
        self.size = size
        self.views: list[tuple[BenchmarkDataset, str, str, int]] = []
        for i, ds in enumerate(datasets):
            keep = None if cases is None else cases[i]
            for name, case in ds.cases.items():
                if keep is not None and name not in keep:
                    continue
                self.views += [(ds, name, "frame", f) for f in case.poses]
                if init_views and ds.mode == "train":
                    self.views += [(ds, name, "init", p.pair_id) for p in case.pairs]
        self._cache: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def __len__(self) -> int:
        return len(self.views)

    def _load(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        ds, name, kind, key = self.views[index]
        case = ds.cases[name]
        rgb = case.image(key) if kind == "frame" else case.init_image(key)
        depth = case.depth(key) if kind == "frame" else case.init_depth(key)
        return resize_frame(rgb, self.size), resize_depth(torch.from_numpy(depth), self.size).half()

    def __getitem__(self, index: int) -> dict:
        if index not in self._cache:
            self._cache[index] = self._load(index)
        rgb, depth = self._cache[index]
        return {"rgb": uint8_to_float(rgb), "depth": depth.float()}
