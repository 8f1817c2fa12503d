"""CycleGAN networks (Zhu et al. 2017; layout of junyanz/pytorch-CycleGAN-and-pix2pix): ResNet generator,
70x70 PatchGAN discriminator, and the image pool of past fakes.

Images are `(B, 3, H, W)` in [-1, 1] inside the networks (`to_gan` / `from_gan` convert from and to the
project's [0, 1]); H and W must be multiples of 4 for the generator (two stride-2 stages).

Generator (`ResnetGenerator`): reflect-pad 3, 7x7 conv to `ngf`, two stride-2 3x3 convs (x2 channels
each), `blocks` residual blocks (reflect-pad, 3x3, norm, ReLU, reflect-pad, 3x3, norm; plus the input),
two stride-2 transposed convs back, reflect-pad 3, 7x7 conv to 3 channels, tanh. Instance norm without
affine parameters or running statistics, as the anchor's default; 6 blocks at 128 px, 9 at 256.

Discriminator (`PatchDiscriminator`, the anchor's `NLayerDiscriminator` with 3 layers): 4x4 convs
(stride 2, 2, 2, then 1, 1) with channels ndf, 2ndf, 4ndf, 8ndf, 1 and LeakyReLU 0.2, instance norm
after all but the first and last; each output logit sees a 70x70 input patch (`receptive_field`).
"""

from __future__ import annotations

import random
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from bronchopt.config import from_dict
from bronchopt.models.checkpoint import build_from_checkpoint, save_checkpoint

GENERATOR_FORMAT = "bronchopt-cyclegan-generator/1"


@dataclass(frozen=True)
class GeneratorConfig:
    """ResNet generator.

    Attributes:
        ngf: channels of the first layer (x2 after each of the two downsamplings).
        blocks: residual blocks at 1/4 resolution (6 at 128 px, 9 at 256 px in the anchors).
    """

    ngf: int = 64
    blocks: int = 6

    def __post_init__(self) -> None:
        if self.ngf < 1 or self.blocks < 0:
            raise ValueError("ngf must be >= 1 and blocks >= 0")


@dataclass(frozen=True)
class DiscriminatorConfig:
    """PatchGAN discriminator.

    Attributes:
        ndf: channels of the first layer.
        layers: stride-2 layers (3 = the 70x70 PatchGAN).
    """

    ndf: int = 64
    layers: int = 3

    def __post_init__(self) -> None:
        if self.ndf < 1 or self.layers < 1:
            raise ValueError("ndf and layers must be >= 1")


def _norm(channels: int) -> nn.Module:
    return nn.InstanceNorm2d(channels, affine=False, track_running_stats=False)


class _ResnetBlock(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.ReflectionPad2d(1), nn.Conv2d(dim, dim, 3), _norm(dim), nn.ReLU(True),
            nn.ReflectionPad2d(1), nn.Conv2d(dim, dim, 3), _norm(dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class ResnetGenerator(nn.Module):
    """`(B, 3, H, W)` in [-1, 1] -> `(B, 3, H, W)` in [-1, 1]; H, W multiples of 4."""

    def __init__(self, config: GeneratorConfig = GeneratorConfig()) -> None:
        super().__init__()
        self.config = config
        c = config.ngf
        layers: list[nn.Module] = [nn.ReflectionPad2d(3), nn.Conv2d(3, c, 7), _norm(c), nn.ReLU(True)]
        for _ in range(2):
            layers += [nn.Conv2d(c, 2 * c, 3, stride=2, padding=1), _norm(2 * c), nn.ReLU(True)]
            c *= 2
        layers += [_ResnetBlock(c) for _ in range(config.blocks)]
        for _ in range(2):
            layers += [nn.ConvTranspose2d(c, c // 2, 3, stride=2, padding=1, output_padding=1), _norm(c // 2),
                       nn.ReLU(True)]
            c //= 2
        layers += [nn.ReflectionPad2d(3), nn.Conv2d(c, 3, 7), nn.Tanh()]
        self.net = nn.Sequential(*layers)
        init_weights(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] % 4 or x.shape[-2] % 4:
            raise ValueError(f"the generator needs H and W divisible by 4, got {tuple(x.shape[-2:])}")
        return self.net(x)


class PatchDiscriminator(nn.Module):
    """`(B, 3, H, W)` in [-1, 1] -> `(B, 1, H', W')` real/fake logits, one per overlapping patch."""

    def __init__(self, config: DiscriminatorConfig = DiscriminatorConfig()) -> None:
        super().__init__()
        self.config = config
        c = config.ndf
        layers: list[nn.Module] = [nn.Conv2d(3, c, 4, stride=2, padding=1), nn.LeakyReLU(0.2, True)]
        for n in range(1, config.layers + 1):
            out = config.ndf * min(2**n, 8)
            stride = 2 if n < config.layers else 1
            layers += [nn.Conv2d(c, out, 4, stride=stride, padding=1), _norm(out), nn.LeakyReLU(0.2, True)]
            c = out
        layers += [nn.Conv2d(c, 1, 4, stride=1, padding=1)]
        self.net = nn.Sequential(*layers)
        init_weights(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)

    @property
    def receptive_field(self) -> int:
        """Input patch size (px) one output logit sees (70 for 3 layers)."""
        rf = 1
        for m in reversed([m for m in self.net if isinstance(m, nn.Conv2d)]):
            rf = (rf - 1) * m.stride[0] + m.kernel_size[0]
        return rf


def init_weights(module: nn.Module, gain: float = 0.02) -> None:
    """The anchors' init: conv weights ~ N(0, gain), biases 0."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.normal_(m.weight, 0.0, gain)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class ImagePool:
    """A buffer of up to `size` past generated images (Shrivastava et al. 2017): the discriminator is
    shown a mix of the newest and older fakes, which steadies GAN training.

    `query(images (B, 3, H, W))` returns a batch of the same shape: while the pool fills, the new images;
    then each image is, with probability 1/2, swapped for a random stored one (which it replaces).
    Seeded by `seed`; `size=0` returns the input.
    """

    def __init__(self, size: int = 50, seed: int = 0) -> None:
        self.size = size
        self.images: list[torch.Tensor] = []
        self._rng = random.Random(seed)

    def query(self, images: torch.Tensor) -> torch.Tensor:
        if self.size == 0:
            return images
        out = []
        for image in images.detach():
            if len(self.images) < self.size:
                self.images.append(image.clone())
                out.append(image)
            elif self._rng.random() < 0.5:
                k = self._rng.randrange(self.size)
                out.append(self.images[k].clone())
                self.images[k] = image.clone()
            else:
                out.append(image)
        return torch.stack(out)

    def state_dict(self) -> dict:
        """The stored images (K, 3, H, W) and the random state, so a resumed run draws the same."""
        images = torch.stack(self.images) if self.images else torch.zeros(0)
        return {"images": images, "rng": self._rng.getstate()}

    def load_state_dict(self, state: dict) -> None:
        self.images = [im.clone() for im in state["images"]] if state["images"].numel() else []
        self._rng.setstate(state["rng"])


def to_gan(images: torch.Tensor) -> torch.Tensor:
    """[0, 1] -> the networks' [-1, 1]."""
    return images * 2.0 - 1.0


def from_gan(images: torch.Tensor) -> torch.Tensor:
    """The networks' [-1, 1] -> [0, 1] (clipped)."""
    return ((images + 1.0) * 0.5).clamp(0.0, 1.0)


def save_generator(generator: ResnetGenerator, path: str | Path, meta: dict | None = None) -> None:
    """Write the generator as an inference checkpoint (float16 weights)."""
    save_checkpoint(generator, path, GENERATOR_FORMAT, asdict(generator.config), meta)


def load_generator(path: str | Path) -> tuple[ResnetGenerator, dict]:
    """(generator in eval mode, payload with "config" and "meta"); InputError for a bad file."""
    return build_from_checkpoint(path, GENERATOR_FORMAT, "CycleGAN generator", "bronchopt train cyclegan",
                                 lambda cfg: ResnetGenerator(from_dict(GeneratorConfig, cfg)))
