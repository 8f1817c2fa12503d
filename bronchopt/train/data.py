"""Training data shared by every task: loading dataset folders, the validation split, and the data
summary recorded in each run's config.json."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from bronchopt.dataset.reader import BenchmarkDataset, load_dataset
from bronchopt.errors import InputError

__all__ = ["load_datasets", "split_train_val", "data_summary"]


def load_datasets(dirs: Sequence[str | Path], what: str) -> list[BenchmarkDataset]:
    """Load finished dataset folders; `what` names them in the error ("training dataset")."""
    out = []
    for d in dirs:
        if not Path(d).is_dir():
            raise InputError(f"{d}: no such {what} folder.")
        out.append(load_dataset(d))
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
