"""CycleGAN losses (Zhu et al. 2017; Mao et al. 2017 for the least-squares GAN), pure functions.

Images are `(B, 3, H, W)` in the generators' [-1, 1]; discriminator outputs are `(B, 1, h, w)` patch
logits. With generators G: A -> B, F: B -> A and discriminators D_A, D_B:

    D loss          0.5 [ (D(real) - 1)^2 + D(fake)^2 ]           (`discriminator_loss`, LSGAN)
    G adversarial   (D(G(a)) - 1)^2                               (`generator_adversarial_loss`)
    cycle           |F(G(a)) - a|_1                               (`l1`)
    identity        |G(b) - b|_1                                  (`l1`; keeps colours of in-domain input)
    structure       1 - cos( grad lum(a), grad lum(G(a)) )        (`structure_loss`)

The structure term keeps the anatomy where the renderer put it: the luminance gradients of the
rendered input and of its translation must point the same way at the same pixels. It is invariant to
a global gain of either image (cosine), is zero for an image and any positive rescaling of it, and
grows as the translation moves or invents edges.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

_LUMA = (0.299, 0.587, 0.114)


def lsgan_loss(logits: torch.Tensor, real: bool) -> torch.Tensor:
    """Mean `(logits - 1)^2` when `real`, else mean `logits^2`."""
    target = torch.ones_like(logits) if real else torch.zeros_like(logits)
    return F.mse_loss(logits, target)


def discriminator_loss(real_logits: torch.Tensor, fake_logits: torch.Tensor) -> torch.Tensor:
    """LSGAN discriminator loss, halved as in the anchor so D learns at half G's rate."""
    return 0.5 * (lsgan_loss(real_logits, True) + lsgan_loss(fake_logits, False))


def generator_adversarial_loss(fake_logits: torch.Tensor) -> torch.Tensor:
    """LSGAN generator loss: the discriminator should call the fakes real."""
    return lsgan_loss(fake_logits, True)


def l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference (cycle and identity losses)."""
    return (a - b).abs().mean()


def luminance_gradients(images: torch.Tensor) -> torch.Tensor:
    """(B, 2, H, W) Sobel x and y derivatives of the luminance of `(B, 3, H, W)` images (replicate padding)."""
    luma = (images * torch.tensor(_LUMA, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)).sum(1, True)
    kx = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]], dtype=images.dtype,
                      device=images.device) / 8.0
    kernels = torch.stack([kx, kx.T])[:, None]  # (2, 1, 3, 3)
    return F.conv2d(F.pad(luma, (1, 1, 1, 1), mode="replicate"), kernels)


def structure_loss(source: torch.Tensor, translated: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Mean over the batch of `1 - cos` between the flattened luminance-gradient fields of the two images.

    Args:
        source: (B, 3, H, W) the rendered input.
        translated: (B, 3, H, W) its translation.
    Returns:
        scalar in [0, 2]; 0 when `translated` is `source` times any positive gain (plus any offset).
    """
    g_s = luminance_gradients(source).flatten(1)
    g_t = luminance_gradients(translated).flatten(1)
    cos = (g_s * g_t).sum(1) / (g_s.norm(dim=1) * g_t.norm(dim=1) + eps)
    return (1.0 - cos).mean()
