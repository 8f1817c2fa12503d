"""The depth task: scale-invariant losses, data, augmentation, one step, an end-to-end run, the CLI."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch

from bronchopt.errors import InputError
from bronchopt.eval.metrics import depth_similarity, scale_invariant_log
from bronchopt.models.depth_net import DepthNet, DepthNetConfig, load_depth_estimator, load_depth_net
from bronchopt.train.cli import add_train_parser
from bronchopt.images import resize_depth
from bronchopt.losses.depth import gradient_matching_loss, si_log_loss
from bronchopt.train.data import DepthViews
from bronchopt.train.depth import DepthTask, DepthTaskConfig, train_depth
from bronchopt.train.loop import TrainConfig

SMALL = DepthNetConfig(size=32, channels=(8, 16, 16), head_channels=4)


def _maps(seed: int = 0, B: int = 3, S: int = 24) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    depth = torch.rand(B, S, S, generator=g, dtype=torch.float64) * 40 + 2
    depth[0, :3, :5] = 0.0  # no surface there
    log_pred = torch.randn(B, S, S, generator=g, dtype=torch.float64)
    return log_pred, depth


def test_losses_are_scale_invariant():
    z, d = _maps()
    for loss in (si_log_loss, gradient_matching_loss):
        ref = loss(z, d)
        assert ref > 0
        scaled = loss(z + math.log(7.5), d * 0.013)  # prediction x 7.5, target x 0.013
        assert torch.allclose(scaled, ref, rtol=1e-5), loss.__name__
    assert si_log_loss(torch.log(3.0 * d.clamp_min(1e-3)), d) < 1e-10
    assert gradient_matching_loss(torch.log(3.0 * d.clamp_min(1e-3)), d) < 1e-10


def test_si_loss_is_the_metric_and_ignores_pixels_without_surface():
    z, d = _maps()
    expected = np.mean([scale_invariant_log(np.exp(z[i].numpy()), d[i].numpy()) for i in range(3)])
    assert si_log_loss(z, d).item() == pytest.approx(expected, rel=1e-5)
    z2 = z.clone()
    z2[0, :3, :5] = 100.0  # where depth is 0
    assert torch.equal(si_log_loss(z2, d), si_log_loss(z, d))
    assert torch.equal(gradient_matching_loss(z2, d), gradient_matching_loss(z, d))


def test_resize_depth():
    d = torch.full((200, 200), 12.5)
    d[:40] = 0.0
    r = resize_depth(d, 128)
    assert r.shape == (128, 128)
    assert torch.allclose(r[30:], torch.full_like(r[30:], 12.5), rtol=1e-5)
    assert (r[:20] == 0).all()


def test_augmentation_moves_rgb_and_depth_together():
    cfg = DepthTaskConfig(net=SMALL, gain_range=(1.0, 1.0), gamma_range=(1.0, 1.0), channel_gain_range=(1.0, 1.0),
                          noise_sigma_max=0.0)
    depth = torch.rand(8, 32, 32) * 10 + 1
    rgb = (depth / 11.0)[:, None].repeat(1, 3, 1, 1)
    x, d = DepthTask(cfg).augment(rgb, depth, torch.Generator().manual_seed(0))
    assert torch.allclose(x[:, 0], d / 11.0, atol=1e-6)
    assert not torch.equal(d, depth)  # something was turned or flipped
    assert torch.equal(rgb[:, 0], depth / 11.0)  # inputs untouched
    x2, _ = DepthTask(DepthTaskConfig(net=SMALL)).augment(rgb, depth, torch.Generator().manual_seed(0))
    assert 0.0 <= x2.min() and x2.max() <= 1.0


def test_one_step_decreases_the_loss(tiny_depth_data):
    from bronchopt.dataset.reader import load_dataset

    views = DepthViews([load_dataset(tiny_depth_data)], size=32)
    assert len(views) == 48
    batch = {k: torch.stack([views[i][k] for i in range(8)]) for k in ("rgb", "depth")}
    torch.manual_seed(0)
    net = DepthNet(SMALL)
    task = DepthTask(DepthTaskConfig(net=SMALL))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net.train()
    before = task.loss(net, batch, None).loss
    opt.zero_grad()
    before.backward()
    opt.step()
    after = task.loss(net, batch, None).loss
    assert after < before


def test_end_to_end_run_and_export(tiny_depth_data, tmp_path):
    out = tmp_path / "run"
    cfg = TrainConfig(epochs=2, batch_size=8, seed=3, amp=False, warmup_steps=2)
    meta = train_depth([tiny_depth_data], out, val=[tiny_depth_data], train_config=cfg,
                       task_config=DepthTaskConfig(net=SMALL), progress=False)
    for name in ("config.json", "checkpoint.pt", "best.pt", "loss.png", "depth_net.pt", "depth_net.json"):
        assert (out / name).is_file(), name
    config = json.loads((out / "config.json").read_text())
    assert config["depth"]["net"]["size"] == 32 and config["train"]["seed"] == 3
    assert config["views"] == {"train": 48, "val": 48}
    assert len(meta["epochs"]) == 2 and meta["train_seconds"] > 0
    est = load_depth_estimator(out / "depth_net.pt")
    d = est(torch.rand(2, 3, 64, 64))
    assert d.shape == (2, 64, 64) and (d > 0).all()


def test_fine_tuning_starts_from_the_given_weights(tiny_depth_data, tmp_path):
    first = tmp_path / "first"
    cfg = TrainConfig(epochs=1, batch_size=8, seed=3, amp=False, warmup_steps=2)
    train_depth([tiny_depth_data], first, val=[tiny_depth_data], train_config=cfg,
                task_config=DepthTaskConfig(net=SMALL), progress=False)
    start = load_depth_net(first / "depth_net.pt").state_dict()
    # a learning rate of ~0 keeps the weights where they started: the init's, not a fresh draw (seed 4)
    still = TrainConfig(epochs=1, batch_size=8, seed=4, amp=False, warmup_steps=2, lr=1e-12)
    tuned = tmp_path / "tuned"
    train_depth([tiny_depth_data], tuned, val=[tiny_depth_data], train_config=still,
                task_config=DepthTaskConfig(net=SMALL), init=first / "depth_net.pt", progress=False)
    fresh = tmp_path / "fresh"
    train_depth([tiny_depth_data], fresh, val=[tiny_depth_data], train_config=still,
                task_config=DepthTaskConfig(net=SMALL), progress=False)
    after, scratch = load_depth_net(tuned / "depth_net.pt").state_dict(), load_depth_net(fresh / "depth_net.pt").state_dict()
    conv = next(k for k, v in start.items() if v.ndim == 4)
    assert torch.allclose(after[conv], start[conv], atol=2e-3)  # float16 export
    assert not torch.allclose(scratch[conv], start[conv], atol=2e-3)
    assert json.loads((tuned / "config.json").read_text())["init"] == str((first / "depth_net.pt").resolve())
    other = DepthTaskConfig(net=DepthNetConfig(size=32, channels=(8, 16, 32), head_channels=4))
    with pytest.raises(InputError, match="architecture"):
        train_depth([tiny_depth_data], tmp_path / "bad", train_config=still, task_config=other,
                    init=first / "depth_net.pt", progress=False)
    with pytest.raises(InputError, match="no such|missing|not"):
        train_depth([tiny_depth_data], tmp_path / "bad2", train_config=still, task_config=DepthTaskConfig(net=SMALL),
                    init=tmp_path / "none.pt", progress=False)


def test_bad_data_folders(tmp_path, tiny_depth_data):
    with pytest.raises(InputError, match="no such"):
        train_depth([tmp_path / "missing"], tmp_path / "run", progress=False)
    (tmp_path / "notdata").mkdir()
    with pytest.raises(InputError, match="dataset.json"):
        train_depth([tmp_path / "notdata"], tmp_path / "run", progress=False)
    parser = argparse.ArgumentParser()
    add_train_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train", "depth", "--data", str(tmp_path / "notdata"), "--out", str(tmp_path / "r")])
    with pytest.raises(InputError):
        args.func(args)
    args = parser.parse_args(["train", "depth", "--data", str(tiny_depth_data), "--out", str(tmp_path / "r"),
                              "--size", "100"])
    with pytest.raises(InputError, match="size"):
        args.func(args)


def test_shipped_net_sees_relief_on_an_unseen_phantom(tiny_depth_data):
    """The shipped network on a phantom it was not trained on (seed 0, other texture) beats a flat guess."""
    from bronchopt.dataset.reader import load_dataset

    ds = load_dataset(tiny_depth_data)
    case = next(iter(ds.cases.values()))
    est = load_depth_estimator()
    ids = list(case.poses)[:12]
    rgb = torch.stack([torch.from_numpy(case.image(i)).permute(2, 0, 1).float() / 255 for i in ids])
    pred = est(rgb)
    si = [scale_invariant_log(pred[k], case.depth(i)) for k, i in enumerate(ids)]
    ds_ = [depth_similarity(pred[k], case.depth(i)) for k, i in enumerate(ids)]
    flat = [scale_invariant_log(np.ones((64, 64)), case.depth(i)) for i in ids]
    assert np.mean(si) < 0.5 * np.mean(flat)
    assert np.mean(ds_) > 0.8


def test_training_refuses_a_dataset_of_real_anatomy(tmp_path, tiny_depth_data, capsys):
    import json
    import shutil

    from bronchopt.cli import main

    data = tmp_path / "real"
    shutil.copytree(tiny_depth_data, data)
    meta = json.loads((data / "dataset.json").read_text())
    assert meta["cases"] and all(c["phantom"] is True for c in meta["cases"])
    for c in meta["cases"]:
        c["phantom"] = False
    (data / "dataset.json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(["train", "depth", "--data", str(data), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "real anatomy" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "run").exists()
