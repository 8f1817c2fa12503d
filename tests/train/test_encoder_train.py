"""The encoder task: augmentations, InfoNCE, the views, a few steps, an end-to-end run, the checkpoint, the CLI."""

from __future__ import annotations

import argparse
import json

import pytest
import torch

from bronchopt.errors import InputError
from bronchopt.models.encoder import BronchoEncoder, EncoderConfig, load_encoder, save_encoder
from bronchopt.train import augment
from bronchopt.train.cli import add_train_parser
from bronchopt.train.encoder import ContrastiveEncoder, ContrastiveViews, EncoderTask, EncoderTaskConfig, train_encoder
from bronchopt.train.loop import TrainConfig
from bronchopt.config import from_dict

TINY = EncoderConfig(patch_size=8, dim=32, depth=1, heads=2, n_registers=1, layerscale_init=0.1)
TASK = EncoderTaskConfig(encoder=TINY, size=32, proj_dim=16, dense_samples=8)


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _g(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _images(B: int = 4, C: int = 3, S: int = 24) -> torch.Tensor:
    return torch.rand(B, C, S, S, generator=_g(5))


# --- augmentations ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name, strong, off", [
    ("photometric", lambda x, g: augment.photometric_jitter(x, g, (0.5, 2.0), (0.5, 2.0), (0.5, 2.0)),
     lambda x, g: augment.photometric_jitter(x, g, (1.0, 1.0), (1.0, 1.0), (1.0, 1.0))),
    ("blur", lambda x, g: augment.gaussian_blur(x, g, 2.0), lambda x, g: augment.gaussian_blur(x, g, 0.0)),
    ("elastic", lambda x, g: augment.elastic_deform(x, g, 3.0), lambda x, g: augment.elastic_deform(x, g, 0.0)),
    ("dropout", lambda x, g: augment.coarse_dropout(x, g, 4, (0.2, 0.4)),
     lambda x, g: augment.coarse_dropout(x, g, 0, (0.2, 0.4))),
])
def test_augmentations_keep_shape_are_seeded_and_identity_when_off(name, strong, off):
    x = _images()
    before = x.clone()
    y = strong(x, _g(1))
    assert y.shape == x.shape and torch.isfinite(y).all()
    assert torch.equal(y, strong(x, _g(1)))
    assert not torch.equal(y, strong(x, _g(2)))
    assert not torch.allclose(y, x, atol=1e-3)
    assert torch.allclose(off(x, _g(1)), x, atol=1e-5)
    assert torch.equal(x, before)  # input untouched


def test_photometric_stays_in_range_and_blur_keeps_constants():
    x = _images()
    y = augment.photometric_jitter(x, _g(0), (0.3, 3.0), (0.3, 3.0), (0.3, 3.0))
    assert 0.0 <= y.min() and y.max() <= 1.0
    flat = torch.full((2, 1, 16, 16), 0.7)
    assert torch.allclose(augment.gaussian_blur(flat, _g(0), 3.0), flat, atol=1e-6)
    blurred = augment.gaussian_blur(x, _g(0), 3.0)
    assert blurred.std() < x.std()  # smoothing lowers the variance of noise


def test_dropout_fills_rectangles_with_the_mean():
    x = _images(B=8)
    y = augment.coarse_dropout(x, _g(3), max_boxes=3, size=(0.3, 0.3), fill=0.5)
    changed = (y != x).any(dim=1)  # (B, H, W)
    assert changed.any()
    assert torch.all(y.permute(0, 2, 3, 1)[changed] == 0.5)
    rows = changed.any(dim=2)  # an image's changed rows form runs of whole boxes (side 0.3 * 24 ~ 7 px)
    assert rows.sum(dim=1).max() >= 7


def test_filter_depth_keeps_holes_and_values():
    d = torch.full((2, 20, 20), 30.0)
    d[:, :, :8] = 0.0  # no surface on the left
    out = augment.filter_depth(d, lambda t: augment.gaussian_blur(t, _g(0), 2.0))
    assert torch.equal(out == 0, d == 0)  # 0 never bleeds into the surface, nor the surface into the hole
    assert torch.allclose(out[d > 0], torch.full_like(out[d > 0], 30.0), rtol=1e-5)
    warped = augment.filter_depth(d, lambda t: augment.elastic_deform(t, _g(0), 1.0))
    assert not torch.equal(warped == 0, d == 0)  # the hole's edge moved
    assert (warped[:, :, :3] == 0).all() and (warped[:, :, 13:] > 0).all()  # by less than 5 px
    assert torch.allclose(warped[warped > 0], torch.full_like(warped[warped > 0], 30.0), rtol=1e-5)


def test_dihedral_group_and_pairs_move_together():
    x = torch.arange(16.0).reshape(1, 4, 4)
    images = {tuple(augment.dihedral(x, k).flatten().tolist()) for k in range(8)}
    assert len(images) == 8  # all eight symmetries differ
    assert torch.equal(augment.dihedral(augment.dihedral(x, 1), 3), x)
    a = _images(B=16, C=3, S=8)
    b = a[:, 0] * 2.0
    ta, tb = augment.random_dihedral(a, b, generator=_g(4))
    assert torch.equal(ta[:, 0] * 2.0, tb)
    assert not torch.equal(ta, a)
    with pytest.raises(ValueError):
        augment.random_dihedral(torch.zeros(2, 3, 4, 5), generator=_g(0))


# --- views and model ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_batch(tiny_depth_data) -> dict:
    from bronchopt.dataset.reader import load_dataset

    views = ContrastiveViews([load_dataset(tiny_depth_data)], size=32)
    assert len(views) == 48
    item = views[0]
    assert item["rgb"].shape == (3, 32, 32) and item["depth"].shape == (32, 32)
    assert 0.0 <= item["rgb"].min() and item["rgb"].max() <= 1.0 and (item["depth"] > 0).any()
    return {k: torch.stack([views[i][k] for i in range(0, 48, 6)]) for k in ("rgb", "depth")}


def test_views_pair_each_pose_and_mix_modalities(tiny_batch):
    task = EncoderTask(TASK)
    x = task.views(tiny_batch["rgb"], tiny_batch["depth"], _g(0))
    assert x.shape == (16, 3, 32, 32) and torch.isfinite(x).all()
    assert torch.equal(x, task.views(tiny_batch["rgb"], tiny_batch["depth"], _g(0)))

    def grey(x: torch.Tensor) -> torch.Tensor:  # (N,) the variant is a depth map (all channels equal)
        return (x[:, 0] * 0.229 + 0.485 - (x[:, 1] * 0.224 + 0.456)).abs().amax(dim=(1, 2)) < 1e-5

    assert 0 < grey(x).sum() < 16  # some variants are depth, some RGB
    only_rgb = EncoderTask(EncoderTaskConfig(encoder=TINY, size=32, p_depth=0.0))
    assert grey(only_rgb.views(tiny_batch["rgb"], tiny_batch["depth"], _g(0))).sum() == 0
    # rows i and 8 + i are pose i's two variants, with the same flip: their layouts correlate best
    corr = torch.stack([torch.corrcoef(torch.stack([x[i].mean(0).flatten(), x[8 + j].mean(0).flatten()]))[0, 1]
                        for i in range(8) for j in range(8)]).reshape(8, 8)
    assert corr.diagonal().mean() > corr.mean()


def test_a_few_steps_decrease_the_loss(tiny_batch):
    torch.manual_seed(0)
    model = ContrastiveEncoder(TINY, proj_dim=16)
    task = EncoderTask(TASK)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    model.train()
    out = task.loss(model, tiny_batch, None)
    before = out.loss.item()
    assert set(out.metrics) == {"global", "dense", "top1"} and 0.0 <= out.metrics["top1"] <= 1.0
    for step in range(10):
        opt.zero_grad()
        task.loss(model, tiny_batch, _g(step)).loss.backward()
        opt.step()
    after = task.loss(model, tiny_batch, None).loss.item()
    assert after < before


def test_model_output_shapes():
    model = ContrastiveEncoder(TINY, proj_dim=16)
    cells = torch.tensor([[0, 15, 3], [1, 2, 4]])
    out = model(torch.randn(2, 3, 32, 32), cells)
    assert out.features.shape == (2, 32, 4, 4)
    assert out.global_embedding.shape == (2, 16) and out.dense_embedding.shape == (2, 3, 16)
    tokens = out.features.flatten(2).transpose(1, 2)
    assert torch.allclose(out.dense_embedding[0, 1], model.dense_head(tokens[0, 15]), atol=1e-6)


def test_config_round_trip_and_bad_settings():
    back = from_dict(EncoderTaskConfig, json.loads(json.dumps(TASK.to_dict())))
    assert back == TASK
    with pytest.raises(InputError, match="patch size"):
        EncoderTaskConfig(size=100)
    with pytest.raises(ValueError, match="unknown"):
        from_dict(EncoderTaskConfig, {"sizes": 64})


# --- checkpoint file ------------------------------------------------------------------------------

def test_save_and_load_encoder(tmp_path):
    torch.manual_seed(1)
    enc = BronchoEncoder(TINY).eval()
    save_encoder(enc, tmp_path / "e.pt", meta={"note": 1})
    back = load_encoder(tmp_path / "e.pt")
    assert back.config == TINY and not back.training
    assert torch.equal(back.rope.periods, enc.rope.periods)  # kept in float32
    x = torch.randn(2, 3, 16, 24)
    with torch.no_grad():
        assert torch.allclose(back(x).features, enc(x).features, atol=2e-2)
    torch.save({"x": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a bronchopt-encoder/1"):
        load_encoder(tmp_path / "other.pt")
    with pytest.raises(InputError, match="no such"):
        load_encoder(tmp_path / "missing.pt")


# --- the run -------------------------------------------------------------------------------------

def test_end_to_end_with_stop_and_resume(tiny_depth_data, tmp_path):
    cfg = TrainConfig(epochs=1, batch_size=8, seed=2, amp=False, warmup_steps=1)
    whole = tmp_path / "whole"
    meta = train_encoder([tiny_depth_data], whole, val=[tiny_depth_data], train_config=cfg, task_config=TASK,
                         progress=False)
    out = tmp_path / "split"
    assert train_encoder([tiny_depth_data], out, val=[tiny_depth_data], train_config=cfg, task_config=TASK,
                         progress=False, stop_after_steps=2) == {}
    assert not (out / "encoder.pt").exists()
    resumed = train_encoder([tiny_depth_data], out, val=[tiny_depth_data], train_config=cfg, task_config=TASK,
                            progress=False, resume=True)
    for name in ("config.json", "checkpoint.pt", "best.pt", "loss.png", "encoder.pt", "encoder.json"):
        assert (out / name).is_file(), name
    steps = json.loads((whole / "history.json").read_text())["step_loss"]
    assert len(steps) == 6 and json.loads((out / "history.json").read_text())["step_loss"] == steps
    assert resumed["epochs"][0]["val_loss"] == meta["epochs"][0]["val_loss"]
    assert {"val_top1", "train_dense"} <= set(meta["epochs"][0])
    assert json.loads((out / "encoder.json").read_text())["config"]["encoder"]["size"] == 32
    enc = load_encoder(out / "encoder.pt")
    assert enc.config == TINY
    with torch.no_grad():
        assert enc(torch.randn(3, 3, 32, 32)).features.shape == (3, 32, 4, 4)
    init = tmp_path / "init"  # a trained encoder.pt is a valid --init of the same architecture
    train_encoder([tiny_depth_data], init, train_config=cfg, task_config=TASK, progress=False,
                  init=out / "encoder.pt", stop_after_steps=1)
    assert json.loads((init / "config.json").read_text())["init"] == str((out / "encoder.pt").resolve())
    with pytest.raises(InputError, match="architecture"):
        other = EncoderTaskConfig(encoder=EncoderConfig(patch_size=8, dim=16, depth=1, heads=1), size=32)
        train_encoder([tiny_depth_data], tmp_path / "bad", train_config=cfg, task_config=other, progress=False,
                      init=out / "encoder.pt")


def test_bad_input(tmp_path, tiny_depth_data):
    with pytest.raises(InputError, match="no such"):
        train_encoder([tmp_path / "missing"], tmp_path / "run", progress=False)
    with pytest.raises(InputError, match="at least 2"):
        train_encoder([tiny_depth_data], tmp_path / "run", train_config=TrainConfig(batch_size=1), progress=False)
    with pytest.raises(InputError, match="initial-weights"):
        train_encoder([tiny_depth_data], tmp_path / "run", task_config=TASK, init=tmp_path / "none.pth",
                      progress=False)
    (tmp_path / "junk.pth").write_text("not a checkpoint")
    with pytest.raises(InputError, match="DINOv3"):
        train_encoder([tiny_depth_data], tmp_path / "run", task_config=TASK, init=tmp_path / "junk.pth",
                      progress=False)
    parser = argparse.ArgumentParser()
    add_train_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train", "encoder", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r")])
    with pytest.raises(InputError):
        args.func(args)
    args = parser.parse_args(["train", "encoder", "--data", str(tiny_depth_data), "--out", str(tmp_path / "r"),
                              "--size", "100"])
    with pytest.raises(InputError, match="patch size"):
        args.func(args)
