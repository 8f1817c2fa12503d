"""GAN losses: LSGAN targets, L1, and the structure term (zero for the same structure, grows with a shift)."""

import torch

from bronchopt.losses.gan import (discriminator_loss, generator_adversarial_loss, l1, lsgan_loss,
                                  luminance_gradients, structure_loss)


def _scene(shift: int = 0) -> torch.Tensor:
    """A bright disc on a dark background, moved right by `shift` px, (1, 3, 48, 48)."""
    v, u = torch.meshgrid(torch.arange(48.0), torch.arange(48.0), indexing="ij")
    disc = (((u - 24 - shift) ** 2 + (v - 24) ** 2) < 100).float()
    return torch.stack([0.2 + 0.6 * disc, 0.1 + 0.3 * disc, 0.1 + 0.2 * disc])[None]


def test_lsgan_targets():
    ones, zeros = torch.ones(2, 1, 4, 4), torch.zeros(2, 1, 4, 4)
    assert lsgan_loss(ones, True) == 0 and lsgan_loss(zeros, False) == 0
    assert lsgan_loss(zeros, True) == 1 and lsgan_loss(ones, False) == 1
    assert discriminator_loss(ones, zeros) == 0 and discriminator_loss(zeros, ones) == 1
    assert generator_adversarial_loss(ones) == 0
    assert l1(ones, zeros) == 1


def test_structure_is_zero_for_the_same_structure_and_grows_with_a_shift():
    a = _scene()
    assert structure_loss(a, a) < 1e-6
    assert structure_loss(a, 0.5 * a + 0.1) < 1e-6  # another exposure, the same anatomy
    losses = [float(structure_loss(a, _scene(s))) for s in (0, 1, 2, 4, 8)]
    assert all(x < y for x, y in zip(losses, losses[1:]))
    assert losses[-1] > 0.5


def test_structure_has_gradients_and_luminance_gradients_see_edges():
    a = _scene()
    g = luminance_gradients(a)
    assert g.shape == (1, 2, 48, 48) and g[0, 0, 24, 14] > 0 and g[0, 0, 24, 34] < 0  # the disc's left/right edges
    b = _scene(3).requires_grad_(True)
    structure_loss(a, b).backward()
    assert b.grad is not None and b.grad.abs().sum() > 0
