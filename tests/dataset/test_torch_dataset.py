"""TrainPairs: tensors, shapes, units, and batching."""

import numpy as np
import torch
from torch.utils.data import DataLoader

from bronchopt.dataset.torch_dataset import TrainPairs


def test_items_and_batches(bench_root):
    data = TrainPairs(bench_root)
    assert len(data) == len(data.dataset.pairs())
    item = data[0]
    assert item["rgb"].shape == (3, 128, 128) and item["rgb"].dtype == torch.float32
    assert 0.0 <= item["rgb"].min() and item["rgb"].max() <= 1.0
    assert item["depth"].shape == (1, 128, 128) and item["depth"].min() > 0  # mm
    assert item["T_gt"].shape == item["T_init"].shape == (4, 4) and item["K"].shape == (3, 3)
    pair = data.pairs[0]
    case = data.dataset.cases[pair.case]
    assert np.allclose(item["T_init"].numpy(), pair.T_init, atol=1e-4)
    assert np.allclose(item["depth"][0].numpy(), case.depth(pair.frame_id))
    assert torch.allclose(item["K"], case.camera.K.float())
    assert "rgb_init" not in item
    batch = next(iter(DataLoader(data, batch_size=4)))
    assert batch["rgb"].shape == (4, 3, 128, 128) and batch["T_gt"].shape == (4, 4, 4) and len(batch["case"]) == 4
    hard = TrainPairs(bench_root, levels=["hard"], pose_dtype=torch.float64)
    assert 0 < len(hard) < len(data) and all(p.level == "hard" for p in hard.pairs)
    assert hard[0]["T_gt"].dtype == torch.float64


def test_train_mode_items_carry_the_initial_view(phantom_case, tmp_path):
    from bronchopt.dataset.writer import make_dataset
    from bronchopt.geometry.camera import DEFAULT_CAMERA

    make_dataset([phantom_case], tmp_path / "t", mode="train", camera=DEFAULT_CAMERA.resized(32, 32),
                 pairs_per_case=4, progress=False, workers=1)
    item = TrainPairs(tmp_path / "t")[1]
    assert item["rgb_init"].shape == (3, 32, 32) and item["depth_init"].shape == (1, 32, 32)
    assert not torch.equal(item["depth_init"], item["depth"])
