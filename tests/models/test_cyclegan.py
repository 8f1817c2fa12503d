"""CycleGAN networks: shapes, the 70x70 receptive field, the image pool, checkpoints."""

import pytest
import torch

from bronchopt.errors import InputError
from bronchopt.models.cyclegan import (DiscriminatorConfig, GeneratorConfig, ImagePool, PatchDiscriminator,
                                       ResnetGenerator, from_gan, load_generator, save_generator, to_gan)


def test_generator_keeps_the_shape_and_range():
    torch.manual_seed(0)
    g = ResnetGenerator(GeneratorConfig(ngf=8, blocks=2))
    x = torch.rand(2, 3, 32, 48) * 2 - 1
    y = g(x)
    assert y.shape == x.shape and y.abs().max() <= 1.0
    with pytest.raises(ValueError):
        g(torch.zeros(1, 3, 30, 32))


def test_default_generator_has_six_blocks_and_the_anchor_size():
    g = ResnetGenerator()
    blocks = [m for m in g.net if type(m).__name__ == "_ResnetBlock"]
    assert len(blocks) == 6
    # The anchor's resnet_6blocks with ngf 64 has 7.84 M parameters.
    assert abs(sum(p.numel() for p in g.parameters()) - 7.84e6) < 0.02e6


def test_patch_discriminator_sees_70_pixel_patches():
    d = PatchDiscriminator(DiscriminatorConfig(ndf=8))
    assert d.receptive_field == 70
    out = d(torch.zeros(1, 3, 128, 128))
    assert out.shape == (1, 1, 14, 14)
    # One output logit changes only when its 70x70 input window does (instance norm, which pools over
    # the whole image, is taken out to see the convolutions' reach).
    for i, m in enumerate(d.net):
        if isinstance(m, torch.nn.InstanceNorm2d):
            d.net[i] = torch.nn.Identity()
    x = torch.randn(1, 3, 128, 128)
    base = d(x)
    x2 = x.clone()
    x2[..., 100:, 100:] += 1.0
    changed = (d(x2) - base).abs()[0, 0] > 1e-7
    assert not changed[0, 0] and changed[-1, -1]


def test_image_pool_fills_then_mixes_and_is_seeded():
    pool = ImagePool(size=3, seed=1)
    first = torch.arange(3.0).view(3, 1, 1, 1).expand(3, 3, 2, 2)
    assert torch.equal(pool.query(first), first)  # filling: the new images come back
    new = torch.full((20, 3, 2, 2), 9.0)
    out = pool.query(new)
    old = (out[:, 0, 0, 0] < 9).sum()
    assert 0 < old < 20  # about half swapped for stored ones
    again = ImagePool(size=3, seed=1)
    again.query(first)
    assert torch.equal(again.query(new), out)
    assert torch.equal(ImagePool(size=0).query(new), new)


def test_range_conversions_and_checkpoint_round_trip(tmp_path):
    x = torch.rand(1, 3, 8, 8)
    assert torch.allclose(from_gan(to_gan(x)), x)
    g = ResnetGenerator(GeneratorConfig(ngf=4, blocks=1))
    save_generator(g, tmp_path / "g.pt", meta={"size": 32})
    g2, payload = load_generator(tmp_path / "g.pt")
    assert payload["meta"]["size"] == 32 and g2.config == g.config
    x = torch.rand(1, 3, 16, 16)
    assert (g2(x) - g(x)).abs().max() < 1e-2  # float16 weights
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError):
        load_generator(tmp_path / "bad.pt")
