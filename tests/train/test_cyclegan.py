"""CycleGAN task: presets, the alternating step updates both sides, data folders, translation."""

import json

import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny networks: one thread is faster than two (and far faster on a loaded machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)

from bronchopt.errors import InputError
from bronchopt.images import read_rgb_array, write_rgb_png
from bronchopt.models.cyclegan import save_generator
from bronchopt.config import from_dict
from bronchopt.train.cyclegan import (PRESETS, CycleGANConfig, CycleGANTask, UnpairedFrames, build_models,
                                      frame_files, load_frames, preset)
from bronchopt.train.loop import StepContext, TrainConfig

CTX_CONFIG = TrainConfig(amp=False, grad_clip=None)


def _ctx(seed: int = 0) -> StepContext:
    return StepContext(CTX_CONFIG, torch.device("cpu"), torch.Generator().manual_seed(seed))


def _folder(path, n: int, colour, size: int = 40):
    """n frames of a bright blob on a background of `colour`."""
    path.mkdir(parents=True)
    v, u = np.mgrid[:size, :size]
    for i in range(n):
        img = np.empty((size, size, 3), dtype=np.uint8)
        img[:] = colour
        blob = (u - 10 - 2 * i) ** 2 + (v - 20) ** 2 < 40
        img[blob] = 255
        write_rgb_png(path / f"{i:06d}.png", img)
    return path


def test_presets():
    assert PRESETS["paper"].generator.blocks == 6 and PRESETS["paper"].size == 128
    assert PRESETS["paper"].generator.ngf == 64 and PRESETS["paper"].pool == 50
    assert PRESETS["paper"].total_epochs == 200
    for c in PRESETS.values():
        assert from_dict(CycleGANConfig, c.to_dict()) == c
    with pytest.raises(InputError):
        preset("huge")
    with pytest.raises(InputError):
        preset("tiny", size=30)


def test_one_step_updates_generators_and_discriminators(tmp_path):
    torch.manual_seed(0)
    cfg = PRESETS["tiny"]
    src = load_frames([_folder(tmp_path / "a", 4, (200, 80, 60))], cfg.size)
    tgt = load_frames([_folder(tmp_path / "b", 3, (90, 90, 200))], cfg.size)
    data = UnpairedFrames(src, tgt)
    assert len(data) == 4 and data[3]["target"].shape == (3, 32, 32) and data[3]["target"].dtype == torch.uint8
    models = build_models(cfg)
    task = CycleGANTask(cfg)
    opt = task.optimisers(models, TrainConfig(lr=cfg.lr))
    batch = torch.utils.data.default_collate([data[0], data[1]])
    before = {n: [p.detach().clone() for p in m.parameters()] for n, m in models.items()}
    out = task.step(models, batch, opt, _ctx())
    assert set(out.metrics) == {"g_adv", "g_cycle", "g_identity", "g_structure", "d"}
    assert np.isfinite(float(out.loss)) and all(np.isfinite(v) for v in out.metrics.values())
    for name, m in models.items():
        assert any(not torch.equal(p, q) for p, q in zip(m.parameters(), before[name])), name
        assert all(p.requires_grad for p in m.parameters())  # the discriminators are unfrozen again
    assert len(task.pool_b.images) == 2
    val = task.loss(models, batch, None)
    assert val.loss.shape == () and "d" in val.metrics


def test_tiny_preset_learns_the_colour_mapping(tmp_path):
    """A few dozen steps on tiny images move translated source frames towards the target colour."""
    torch.manual_seed(0)
    cfg = preset("tiny", structure=1.0)
    src = load_frames([_folder(tmp_path / "a", 6, (200, 80, 60))], cfg.size)
    tgt = load_frames([_folder(tmp_path / "b", 6, (60, 90, 200))], cfg.size)
    models, task = build_models(cfg), CycleGANTask(cfg)
    opt = task.optimisers(models, TrainConfig(lr=cfg.lr))
    ctx = _ctx()
    data = UnpairedFrames(src, tgt)
    for step in range(30):
        idx = torch.randperm(len(data), generator=ctx.generator)[:2].tolist()
        task.step(models, torch.utils.data.default_collate([data[i] for i in idx]), opt, ctx)
    with torch.no_grad():
        fake = (models["g_ab"](src.float() / 127.5 - 1) + 1) / 2
    blue_minus_red = (fake[:, 2] - fake[:, 0]).mean()
    assert blue_minus_red > 0.0  # the source is red (-0.55 in these units), the target blue (+0.55)


def test_frame_folders(tmp_path):
    _folder(tmp_path / "ds" / "case1" / "images", 2, (0, 0, 0))
    (tmp_path / "ds" / "dataset.json").write_text("{}")
    assert len(frame_files(tmp_path / "ds")) == 2
    _folder(tmp_path / "seq" / "frames", 3, (0, 0, 0))
    assert len(frame_files(tmp_path / "seq")) == 3
    assert len(frame_files(tmp_path / "seq" / "frames")) == 3
    (tmp_path / "empty").mkdir()
    for bad in (tmp_path / "empty", tmp_path / "none"):
        with pytest.raises(InputError):
            frame_files(bad)
    assert load_frames([tmp_path / "seq"], 16, limit=2).shape == (2, 3, 16, 16)


def test_translate_command(tmp_path, capsys):
    from bronchopt.cli import main
    from bronchopt.render.style import translate_folder

    torch.manual_seed(0)
    cfg = PRESETS["tiny"]
    save_generator(build_models(cfg)["g_ab"], tmp_path / "generator.pt", meta={"size": cfg.size})
    frames = _folder(tmp_path / "in", 3, (150, 60, 50), size=40)
    assert main(["translate", str(tmp_path / "generator.pt"), str(frames), str(tmp_path / "out")]) == 0
    assert "translated 3 frame(s)" in capsys.readouterr().out
    out = read_rgb_array(tmp_path / "out" / "000000.png")
    assert out.shape == (40, 40, 3) and not np.array_equal(out, read_rgb_array(frames / "000000.png"))
    assert main(["translate", str(tmp_path / "nothing.pt"), str(frames), str(tmp_path / "o2")]) == 2
    assert main(["translate", str(tmp_path / "generator.pt"), str(tmp_path / "none"), str(tmp_path / "o3")]) == 2
    assert not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()
    with pytest.raises(InputError):
        translate_folder(tmp_path / "generator.pt", frames, frames)


def test_train_cyclegan_tiny_end_to_end(tmp_path, capsys):
    """`bronchopt train cyclegan --preset tiny` through the one trainer loop, then translate with its generator."""
    from bronchopt.cli import main

    src = _folder(tmp_path / "render", 4, (200, 80, 60))
    tgt = _folder(tmp_path / "real", 4, (60, 90, 200))
    run = tmp_path / "run"
    argv = ["train", "cyclegan", "--source", str(src), "--target", str(tgt), "--out", str(run), "--preset", "tiny",
            "--threads", "1", "--no-amp"]
    assert main(argv) == 0
    assert "generator.pt" in capsys.readouterr().out
    for name in ("generator.pt", "generator_inverse.pt", "checkpoint.pt", "history.json", "config.json"):
        assert (run / name).is_file(), name
    history = json.loads((run / "history.json").read_text())
    assert len(history["epochs"]) == PRESETS["tiny"].total_epochs and "train_d" in history["epochs"][0]
    from bronchopt.train.loop import load_checkpoint

    pools = load_checkpoint(run)["task"]
    assert set(pools) == {"pool_a", "pool_b"} and len(pools["pool_b"]["images"]) > 0
    lrs = [e["lr"] for e in history["epochs"]]
    assert lrs[-1] < lrs[0]  # held, then the linear decay
    assert main(["translate", str(run / "generator.pt"), str(src), str(tmp_path / "out")]) == 0
    assert len(list((tmp_path / "out").glob("*.png"))) == 4
    from bronchopt.models.cyclegan import load_generator

    g_ab, ab = load_generator(run / "generator.pt")
    g_ba, ba = load_generator(run / "generator_inverse.pt")
    assert (ab["meta"]["direction"], ba["meta"]["direction"]) == ("rendered -> real", "real -> rendered")
    assert any(not torch.equal(p, q) for p, q in zip(g_ab.state_dict().values(), g_ba.state_dict().values()))
    assert main(["translate", str(run / "generator_inverse.pt"), str(tgt), str(tmp_path / "back")]) == 0
    assert len(list((tmp_path / "back").glob("*.png"))) == 4
    assert main(["train", "cyclegan", "--source", str(tmp_path / "none"), "--target", str(tgt), "--out",
                 str(tmp_path / "r2"), "--preset", "tiny"]) == 2


def test_image_pool_state_round_trip():
    """The pools go into the checkpoint: a restored pool holds the same images and draws the same."""
    from bronchopt.models.cyclegan import ImagePool

    g = torch.Generator().manual_seed(0)
    pool = ImagePool(3, seed=5)
    for _ in range(3):
        pool.query(torch.rand(2, 3, 4, 4, generator=g))
    state = pool.state_dict()
    other = ImagePool(3, seed=99)
    other.load_state_dict(state)
    assert len(other.images) == 3 and all(torch.equal(a, b) for a, b in zip(pool.images, other.images))
    batch = torch.rand(4, 3, 4, 4, generator=g)
    assert torch.equal(pool.query(batch), other.query(batch))
    empty = ImagePool(3)
    empty.load_state_dict(ImagePool(3).state_dict())
    assert empty.images == []
