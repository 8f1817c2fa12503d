"""The OffsetNet task: data, augmentation, a few steps, an interrupted end-to-end run, the CLI, the method."""

from __future__ import annotations

import argparse
import json
import shutil

import numpy as np
import pytest
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.errors import InputError
from bronchopt.models.offsetnet import OffsetNet, OffsetNetConfig, load_offsetnet
from bronchopt.register.base import Frame, check_result
from bronchopt.register.offsetnet import OffsetNetMethod
from bronchopt.train.cli import add_train_parser
from bronchopt.images import resize_depth
from bronchopt.train.loop import BEST, TrainConfig, load_checkpoint
from bronchopt.train.offsetnet import OffsetPairs, OffsetTask, OffsetTaskConfig, train_offsetnet
from bronchopt.config import from_dict

torch.set_num_threads(1)

TINY = OffsetNetConfig(widths=(8, 16), fused=16, hidden=16, groups=4)
SIZE = 32


def tiny_task(**overrides) -> OffsetTaskConfig:
    return OffsetTaskConfig(net=TINY, size=SIZE, **overrides)


def batch_of(pairs: OffsetPairs, n: int) -> dict:
    items = [pairs[i] for i in range(n)]
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def test_pairs_hold_the_resized_views_and_the_poses(tiny_depth_data):
    ds = load_dataset(tiny_depth_data)
    case = next(iter(ds.cases.values()))
    pairs = OffsetPairs([ds], SIZE)
    assert len(pairs) == 24
    item = pairs[3]
    pair = case.pairs[3]
    assert item["rgb"].shape == (3, SIZE, SIZE) and item["view"].shape == (SIZE, SIZE)
    expected = resize_depth(torch.from_numpy(case.init_depth(pair.pair_id)), SIZE)
    assert torch.allclose(item["view"], expected, rtol=1e-3)
    assert torch.allclose(item["T_init"].double(), torch.tensor(pair.T_init), atol=1e-4)
    assert torch.allclose(item["T_gt"].double(), torch.tensor(case.poses[pair.frame_id]), atol=1e-4)
    rgb_view = OffsetPairs([ds], SIZE, view="rgb")[3]["view"]
    assert rgb_view.shape == (3, SIZE, SIZE) and 0 <= rgb_view.min() and rgb_view.max() <= 1
    assert not torch.equal(rgb_view, item["rgb"])  # the initial view, not the frame
    assert len(OffsetPairs([ds], SIZE, cases=[["nope"]])) == 0


def test_augmentation_jitters_only_the_frame_within_range(tiny_depth_data):
    batch = batch_of(OffsetPairs([load_dataset(tiny_depth_data)], SIZE), 4)
    task = OffsetTask(tiny_task())
    x = task.augment(batch["rgb"], torch.Generator().manual_seed(0))
    assert x.shape == batch["rgb"].shape and 0.0 <= x.min() and x.max() <= 1.0
    assert (x - batch["rgb"]).abs().mean() > 1e-3
    still = OffsetTask(tiny_task(gain_range=(1.0, 1.0), gamma_range=(1.0, 1.0), channel_gain_range=(1.0, 1.0),
                                 noise_sigma_max=0.0))
    assert torch.allclose(still.augment(batch["rgb"], torch.Generator()), batch["rgb"], atol=1e-6)


def test_a_few_steps_lower_the_loss(tiny_depth_data):
    batch = batch_of(OffsetPairs([load_dataset(tiny_depth_data)], SIZE), 8)
    torch.manual_seed(0)
    net = OffsetNet(TINY)
    task = OffsetTask(tiny_task())
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    first = task.loss(net, batch, None)
    assert set(first.metrics) == {"direction", "rotation", "magnitude", "trans_mm", "rot_rad"}
    # An untrained net returns about T_init, so its errors are the initial ones.
    init_mm = (batch["T_init"][:, :3, 3] - batch["T_gt"][:, :3, 3]).norm(dim=-1).mean()
    assert first.metrics["trans_mm"] == pytest.approx(float(init_mm), rel=0.05)
    for _ in range(10):
        out = task.loss(net, batch, torch.Generator().manual_seed(1))
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    assert task.loss(net, batch, None).loss < 0.8 * first.loss


def test_interrupted_run_exports_a_checkpoint_that_reads_back(tiny_depth_data, tmp_path):
    out = tmp_path / "run"
    cfg = TrainConfig(epochs=1, batch_size=8, seed=2, amp=False, warmup_steps=1)
    assert train_offsetnet([tiny_depth_data], out, train_config=cfg, task_config=tiny_task(), progress=False,
                           stop_after_steps=1) == {}
    assert not (out / "offsetnet.pt").exists()
    meta = train_offsetnet([tiny_depth_data], out, train_config=cfg, task_config=tiny_task(), progress=False,
                           resume=True)
    for name in ("config.json", "checkpoint.pt", "best.pt", "loss.png", "offsetnet.pt", "offsetnet.json"):
        assert (out / name).is_file(), name
    config = json.loads((out / "config.json").read_text())
    assert config["offsetnet"]["size"] == SIZE and config["pairs"] == {"train": 24, "val": 0}
    assert from_dict(OffsetTaskConfig, config["offsetnet"]) == tiny_task()
    assert meta["best_epoch"] == 1 and len(meta["epochs"]) == 1 and meta["size"] == SIZE
    assert json.loads((out / "offsetnet.json").read_text())["parameters"] == meta["parameters"]

    loaded = load_offsetnet(out / "offsetnet.pt")
    assert loaded.config == TINY and loaded.meta["size"] == SIZE
    ref = OffsetNet(TINY)
    ref.load_state_dict({k: v.half().float() for k, v in load_checkpoint(out, BEST)["models"]["model"].items()})
    batch = batch_of(OffsetPairs([load_dataset(tiny_depth_data)], SIZE), 4)
    with torch.no_grad():
        a = loaded(batch["rgb"], batch["view"], batch["T_init"]).delta
        b = ref.eval()(batch["rgb"], batch["view"], batch["T_init"]).delta
    assert torch.allclose(a, b, atol=1e-6) and a.abs().max() > 0


def test_checkpoint_errors(tmp_path):
    with pytest.raises(InputError, match="no such"):
        load_offsetnet(tmp_path / "missing.pt")
    torch.save({"format": "something-else/1", "state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="bronchopt-offsetnet/1"):
        load_offsetnet(tmp_path / "other.pt")


def test_benchmark_mode_and_bad_options_are_refused(tmp_path, tiny_depth_data):
    bench = tmp_path / "bench"
    shutil.copytree(tiny_depth_data, bench, symlinks=True)
    meta = json.loads((bench / "dataset.json").read_text())
    (bench / "dataset.json").write_text(json.dumps({**meta, "mode": "benchmark"}))
    with pytest.raises(InputError, match="--mode train"):
        train_offsetnet([bench], tmp_path / "run", task_config=tiny_task(), progress=False)
    with pytest.raises(ValueError, match="size"):
        OffsetTaskConfig(net=TINY, size=2)
    parser = argparse.ArgumentParser()
    add_train_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train", "offsetnet", "--data", str(tiny_depth_data), "--out", str(tmp_path / "r"),
                              "--size", "8"])
    with pytest.raises(InputError, match="size"):
        args.func(args)
    assert not (tmp_path / "r").exists()


def test_method_returns_a_proper_pose_from_the_initial_view(tiny_depth_data):
    ds = load_dataset(tiny_depth_data)
    case = next(iter(ds.cases.values()))
    pair = case.pairs[5]
    torch.manual_seed(0)
    method = OffsetNetMethod(OffsetNet(TINY), size=SIZE)
    anatomy = case.anatomy()
    T_init = pair.T_init.copy()
    frame = Frame(case=pair.case, frame_id=pair.frame_id, rgb=case.image(pair.frame_id))
    result = check_result(method.register(frame, anatomy, T_init, case.camera), "offsetnet")
    assert result.trajectory.shape == (2, 4, 4)
    assert np.array_equal(result.trajectory[0], T_init) and np.array_equal(result.trajectory[1], result.pose)
    assert 0 < np.abs(result.pose - T_init).max() < 1.0  # an untrained net moves a little
    assert set(result.timings) == {"setup_s", "render_s", "net_s"}
    # The rendered view is the training data's view at T_init, up to resampling.
    view = method.render_view(anatomy, T_init, case.camera)[0]
    cached = resize_depth(torch.from_numpy(case.init_depth(pair.pair_id)), SIZE)
    both = (view > 0) & (cached > 0)
    assert both.float().mean() > 0.9
    assert ((view[both] - cached[both]).abs() / cached[both]).median() < 0.02
