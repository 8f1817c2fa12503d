"""A `torch.utils.data.Dataset` over the pairs of a dataset folder (benchmark or train mode)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from bronchopt.dataset.reader import BenchmarkDataset, Pair, load_dataset
from bronchopt.dataset.sampling import LEVELS
from bronchopt.images import rgb_to_tensor


class TrainPairs(Dataset):
    """Pairs as dicts of tensors, for training and for batched evaluation.

    Each item:
        rgb: (3, H, W) float32 in [0, 1], the frame at the ground-truth pose.
        depth: (1, H, W) float32 mm (0 = no surface), at the ground-truth pose.
        T_gt, T_init: (4, 4) `pose_dtype`, `T_world_cam` mm.
        K: (3, 3) `pose_dtype` intrinsics.
        level: int64 index into `LEVELS`; pose_distance: float32 D; pair_id, frame_id: int64;
        case: str (collated into a list).
        train mode only: rgb_init (3, H, W), depth_init (1, H, W) at the initial pose.

    Args:
        root: dataset folder, or an already loaded `BenchmarkDataset`.
        cases: restrict to these case names (default all).
        levels: restrict to these levels (default all).
        pose_dtype: dtype of T_gt, T_init and K.
    """

    def __init__(self, root: str | Path | BenchmarkDataset, cases: Sequence[str] | None = None,
                 levels: Sequence[str] | None = None, pose_dtype: torch.dtype = torch.float32) -> None:
        self.dataset = root if isinstance(root, BenchmarkDataset) else load_dataset(root)
        unknown = set(cases or ()) - set(self.dataset.cases)
        if unknown:
            raise KeyError(f"no case(s) {sorted(unknown)} in {self.dataset.root}")
        self.pairs: list[Pair] = [p for p in self.dataset.pairs()
                                  if (cases is None or p.case in cases) and (levels is None or p.level in levels)]
        self.pose_dtype = pose_dtype
        self.with_init = self.dataset.mode == "train"

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict:
        pair = self.pairs[index]
        case = self.dataset.cases[pair.case]
        item = {
            "rgb": rgb_to_tensor(case.image(pair.frame_id)),
            "depth": torch.from_numpy(case.depth(pair.frame_id))[None],
            "T_gt": torch.as_tensor(np.array(case.poses[pair.frame_id]), dtype=self.pose_dtype),
            "T_init": torch.as_tensor(np.array(pair.T_init), dtype=self.pose_dtype),
            "K": case.camera.K.to(self.pose_dtype),
            "level": torch.tensor(LEVELS.index(pair.level)),
            "pose_distance": torch.tensor(pair.pose_distance, dtype=torch.float32),
            "pair_id": torch.tensor(pair.pair_id),
            "frame_id": torch.tensor(pair.frame_id),
            "case": pair.case,
        }
        if self.with_init:
            item["rgb_init"] = rgb_to_tensor(case.init_image(pair.pair_id))
            item["depth_init"] = torch.from_numpy(case.init_depth(pair.pair_id))[None]
        return item
