"""CycleGAN task: presets, the alternating step updates both sides, data folders, translation."""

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
from bronchopt.train.cyclegan import (PRESETS, CycleGAN, CycleGANTask, UnpairedFrames, frame_files, load_frames,
                                      lr_factor, make_optimisers, preset)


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


def test_presets_and_schedule():
    assert PRESETS["paper"].generator.blocks == 6 and PRESETS["paper"].size == 128
    assert PRESETS["paper"].generator.ngf == 64 and PRESETS["paper"].pool == 50
    c = PRESETS["paper"]
    assert lr_factor(c, 0) == 1 and lr_factor(c, 99) == 1 and 0 < lr_factor(c, 150) < 1
    assert lr_factor(c, 199) == pytest.approx(1 / 101)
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
    model = CycleGAN(cfg)
    opt = make_optimisers(model)
    task = CycleGANTask(cfg)
    batch = torch.utils.data.default_collate([data[0], data[1]])
    before = {k: v.clone() for k, v in model.state_dict().items()}
    out = task.step(model, batch, opt, torch.Generator().manual_seed(0))
    assert set(out) == {"g_adv", "g_cycle", "g_identity", "g_structure", "g_total", "d"}
    assert all(np.isfinite(v) for v in out.values())
    for name in ("g_ab", "g_ba", "d_a", "d_b"):
        moved = [not torch.equal(v, before[k]) for k, v in model.state_dict().items() if k.startswith(name)]
        assert any(moved), name
    assert all(p.requires_grad for p in model.parameters())  # the discriminators are unfrozen again
    assert len(task.pool_b.images) == 2


def test_tiny_preset_learns_the_colour_mapping(tmp_path):
    """A few dozen steps on tiny images move translated source frames towards the target colour."""
    torch.manual_seed(0)
    cfg = preset("tiny", structure=1.0)
    src = load_frames([_folder(tmp_path / "a", 6, (200, 80, 60))], cfg.size)
    tgt = load_frames([_folder(tmp_path / "b", 6, (60, 90, 200))], cfg.size)
    model, task = CycleGAN(cfg), CycleGANTask(cfg)
    opt = make_optimisers(model)
    g = torch.Generator().manual_seed(0)
    data = UnpairedFrames(src, tgt)
    for step in range(40):
        idx = torch.randperm(len(data), generator=g)[:2].tolist()
        task.step(model, torch.utils.data.default_collate([data[i] for i in idx]), opt, g)
    with torch.no_grad():
        fake = (model.g_ab(src.float() / 127.5 - 1) + 1) / 2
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
    model = CycleGAN(cfg)
    save_generator(model.g_ab, tmp_path / "generator.pt", meta={"size": cfg.size})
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
