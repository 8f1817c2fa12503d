"""CycleGAN training task: rendered frames (domain A, "source") <-> real frames (domain B, "target").

Unpaired: the source is a folder of rendered frames (a dataset root, a case folder's `images/`, or any
folder of PNGs), the target a folder of real frames (e.g. an imported sequence's `frames/`). Both are
resized once to `size` px and held in memory as uint8.

One training step (`CycleGANTask.step`, the anchor's `optimize_parameters`) alternates the two
optimisers: first the generators G: A -> B and F: B -> A with the discriminators frozen, on

    L_G = LSGAN(D_B(G(a))) + LSGAN(D_A(F(b)))
          + cycle * (|F(G(a)) - a| + |G(F(b)) - b|)
          + identity * cycle * (|G(b) - b| + |F(a) - a|)
          + structure * S(a, G(a))

(S: `losses.gan.structure_loss`, which keeps the rendered anatomy in place), then the discriminators on
real images against fakes drawn from an `ImagePool` of past generator outputs. Adam (lr 2e-4,
betas 0.5/0.999) for both; the learning rate is constant for `epochs` then decays linearly to zero
over `decay_epochs` (`lr_factor`).

Presets (`PRESETS`): `tiny` for tests (32 px, ngf 8, 1 block), `cpu` (128 px, 6 blocks, ngf 16 /
ndf 32, batch 4: a 2,000 + 2,000 frame run within the hour on 2 cores, see BENCHMARKS.md), and
`paper` (the anchors' 128 px setting: ngf = ndf = 64, 6 blocks, batch 1, 100 + 100 epochs, pool 50).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset

from bronchopt.errors import InputError
from bronchopt.images import read_rgb_array
from bronchopt.losses.gan import discriminator_loss, generator_adversarial_loss, l1, structure_loss
from bronchopt.models.cyclegan import (DiscriminatorConfig, GeneratorConfig, ImagePool, PatchDiscriminator,
                                       ResnetGenerator, to_gan)
from bronchopt.models.depth_net import resize_frame


@dataclass(frozen=True)
class CycleGANConfig:
    """Everything the CycleGAN task decides (the loop's settings aside).

    Attributes:
        size: training image size (px, square, a multiple of 4).
        generator: both generators' architecture.
        discriminator: both discriminators' architecture.
        cycle: weight of each cycle-consistency L1 term (the anchor's lambda_A = lambda_B).
        identity: weight of the identity terms, as a fraction of `cycle` (the anchor's lambda_identity).
        structure: weight of the structure term on the rendered input and its translation.
        pool: size of each image pool (0 = none).
        lr: Adam learning rate of both optimisers.
        betas: Adam betas.
        epochs: epochs at the full learning rate.
        decay_epochs: epochs of linear decay to zero after them.
        batch_size: image pairs per step.
        flip: random horizontal flips of both domains.
    """

    size: int = 128
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    discriminator: DiscriminatorConfig = field(default_factory=DiscriminatorConfig)
    cycle: float = 10.0
    identity: float = 0.5
    structure: float = 1.0
    pool: int = 50
    lr: float = 2e-4
    betas: tuple[float, float] = (0.5, 0.999)
    epochs: int = 1
    decay_epochs: int = 1
    batch_size: int = 1
    flip: bool = True

    def __post_init__(self) -> None:
        if self.size < 16 or self.size % 4:
            raise InputError(f"The CycleGAN image size must be a multiple of 4 and at least 16, got {self.size}.")
        if min(self.cycle, self.identity, self.structure, self.pool) < 0 or self.lr <= 0:
            raise InputError("CycleGAN loss weights and the pool size must be >= 0 and the learning rate > 0.")
        if self.epochs < 1 or self.decay_epochs < 0 or self.batch_size < 1:
            raise InputError("CycleGAN epochs and batch size must be at least 1 (decay epochs at least 0).")

    @property
    def total_epochs(self) -> int:
        return self.epochs + self.decay_epochs

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CycleGANConfig":
        d = dict(d)
        d["generator"] = GeneratorConfig(**d.get("generator", {}))
        d["discriminator"] = DiscriminatorConfig(**d.get("discriminator", {}))
        if "betas" in d:
            d["betas"] = tuple(d["betas"])
        return cls(**d)


PRESETS: dict[str, CycleGANConfig] = {
    "tiny": CycleGANConfig(size=32, generator=GeneratorConfig(ngf=8, blocks=1), discriminator=DiscriminatorConfig(ndf=8),
                           pool=4, epochs=1, decay_epochs=1, batch_size=2),
    "cpu": CycleGANConfig(size=128, generator=GeneratorConfig(ngf=16, blocks=6), discriminator=DiscriminatorConfig(ndf=32),
                          pool=50, epochs=2, decay_epochs=1, batch_size=4),
    "paper": CycleGANConfig(size=128, generator=GeneratorConfig(ngf=64, blocks=6), discriminator=DiscriminatorConfig(ndf=64),
                            pool=50, epochs=100, decay_epochs=100, batch_size=1),
}


def lr_factor(config: CycleGANConfig, epoch: int) -> float:
    """Learning-rate multiplier of (0-based) `epoch`: 1 for the first `epochs`, then linear to 0 (the
    anchor's `1 - max(0, epoch - epochs) / (decay_epochs + 1)`)."""
    return 1.0 - max(0, epoch + 1 - config.epochs) / float(config.decay_epochs + 1)


class CycleGAN(nn.Module):
    """The four networks: `g_ab` (rendered -> real, the one shipped as generator.pt), `g_ba`, `d_a`, `d_b`."""

    def __init__(self, config: CycleGANConfig) -> None:
        super().__init__()
        self.config = config
        self.g_ab = ResnetGenerator(config.generator)
        self.g_ba = ResnetGenerator(config.generator)
        self.d_a = PatchDiscriminator(config.discriminator)
        self.d_b = PatchDiscriminator(config.discriminator)

    def generator_parameters(self) -> list[nn.Parameter]:
        return [*self.g_ab.parameters(), *self.g_ba.parameters()]

    def discriminator_parameters(self) -> list[nn.Parameter]:
        return [*self.d_a.parameters(), *self.d_b.parameters()]


def make_optimisers(model: CycleGAN) -> dict[str, torch.optim.Optimizer]:
    """{"generator": Adam over both generators, "discriminator": Adam over both discriminators}."""
    c = model.config
    return {"generator": torch.optim.Adam(model.generator_parameters(), lr=c.lr, betas=c.betas),
            "discriminator": torch.optim.Adam(model.discriminator_parameters(), lr=c.lr, betas=c.betas)}


@dataclass
class CycleGANTask:
    """The alternating generator / discriminator step; holds the two image pools (state of the run)."""

    config: CycleGANConfig
    seed: int = 0

    def __post_init__(self) -> None:
        self.pool_a = ImagePool(self.config.pool, seed=self.seed)
        self.pool_b = ImagePool(self.config.pool, seed=self.seed + 1)

    def _inputs(self, batch: dict, generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        a, b = (to_gan(batch[k].to(torch.float32) / 255.0) for k in ("source", "target"))
        if self.config.flip and generator is not None:
            a = _random_flip(a, generator)
            b = _random_flip(b, generator)
        return a, b

    def generator_losses(self, model: CycleGAN, a: torch.Tensor, b: torch.Tensor) -> dict[str, torch.Tensor]:
        """The generator terms on `a` (B, 3, H, W) and `b` in [-1, 1] (and the fakes for the D step)."""
        c = self.config
        fake_b, fake_a = model.g_ab(a), model.g_ba(b)
        terms = {
            "adv": generator_adversarial_loss(model.d_b(fake_b)) + generator_adversarial_loss(model.d_a(fake_a)),
            "cycle": l1(model.g_ba(fake_b), a) + l1(model.g_ab(fake_a), b),
        }
        if c.identity > 0:
            terms["identity"] = l1(model.g_ab(b), b) + l1(model.g_ba(a), a)
        if c.structure > 0:
            terms["structure"] = structure_loss(a, fake_b)
        terms["total"] = (terms["adv"] + c.cycle * terms["cycle"] + c.identity * c.cycle * terms.get("identity", 0.0)
                          + c.structure * terms.get("structure", 0.0))
        terms["fake_a"], terms["fake_b"] = fake_a, fake_b
        return terms

    def discriminator_losses(self, model: CycleGAN, a: torch.Tensor, b: torch.Tensor, fake_a: torch.Tensor,
                             fake_b: torch.Tensor) -> torch.Tensor:
        """LSGAN loss of both discriminators, the fakes drawn through the pools."""
        fb, fa = self.pool_b.query(fake_b.detach()), self.pool_a.query(fake_a.detach())
        return discriminator_loss(model.d_b(b), model.d_b(fb)) + discriminator_loss(model.d_a(a), model.d_a(fa))

    def step(self, model: CycleGAN, batch: dict, optimisers: dict[str, torch.optim.Optimizer],
             generator: torch.Generator | None = None) -> dict[str, float]:
        """One alternating step: generators (discriminators frozen), then discriminators. Returns the
        losses as floats ("g_total", "g_adv", "g_cycle", "g_identity", "g_structure", "d")."""
        a, b = self._inputs(batch, generator)
        discriminators = model.discriminator_parameters()
        for p in discriminators:
            p.requires_grad_(False)
        terms = self.generator_losses(model, a, b)
        optimisers["generator"].zero_grad(set_to_none=True)
        terms["total"].backward()
        optimisers["generator"].step()
        for p in discriminators:
            p.requires_grad_(True)
        loss_d = self.discriminator_losses(model, a, b, terms["fake_a"], terms["fake_b"])
        optimisers["discriminator"].zero_grad(set_to_none=True)
        loss_d.backward()
        optimisers["discriminator"].step()
        out = {f"g_{k}": float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in terms.items()
               if k not in ("fake_a", "fake_b")}
        out["d"] = float(loss_d.detach())
        return out

    @torch.no_grad()
    def evaluate(self, model: CycleGAN, batch: dict) -> dict[str, float]:
        """Generator and discriminator losses on a batch without any update (validation)."""
        a, b = self._inputs(batch, None)
        terms = self.generator_losses(model, a, b)
        d = discriminator_loss(model.d_b(b), model.d_b(terms["fake_b"])) + \
            discriminator_loss(model.d_a(a), model.d_a(terms["fake_a"]))
        out = {f"g_{k}": float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in terms.items()
               if k not in ("fake_a", "fake_b")}
        out["d"] = float(d)
        return out


def _random_flip(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    flip = torch.rand(x.shape[0], generator=generator) < 0.5
    return torch.where(flip.view(-1, 1, 1, 1).to(x.device), x.flip(-1), x)


# --- data ----------------------------------------------------------------------------------------------

def frame_files(folder: str | Path) -> list[Path]:
    """The PNG frames a `--source` / `--target` folder stands for, sorted.

    A dataset root (dataset.json): every case's `images/`; a case or sequence folder: its `images/` or
    `frames/`; else the folder's own `*.png`. Raises InputError when there is no frame.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder of frames.")
    if (folder / "dataset.json").is_file():
        files = sorted(folder.glob("*/images/*.png"))
    elif (folder / "images").is_dir():
        files = sorted((folder / "images").glob("*.png"))
    elif (folder / "frames").is_dir():
        files = sorted((folder / "frames").glob("*.png"))
    else:
        files = sorted(folder.glob("*.png"))
    if not files:
        raise InputError(f"{folder}: holds no PNG frames (nor images/ or frames/ with any).")
    return files


def load_frames(folders: list[str | Path], size: int, limit: int | None = None) -> torch.Tensor:
    """(N, 3, size, size) uint8 frames of the folders (`frame_files`), at most `limit`, spread evenly."""
    files = [f for d in folders for f in frame_files(d)]
    if limit is not None and len(files) > limit:
        idx = torch.linspace(0, len(files) - 1, limit).round().long().tolist()
        files = [files[i] for i in idx]
    return torch.stack([resize_frame(read_rgb_array(f), size) for f in files])


class UnpairedFrames(Dataset):
    """Item i: {"source": source[i % Ns], "target": target[i % Nt]} (3, H, W) uint8; length max(Ns, Nt).

    The pairing carries no meaning (CycleGAN is unpaired); the loop's shuffled batches mix them.
    """

    def __init__(self, source: torch.Tensor, target: torch.Tensor) -> None:
        if len(source) == 0 or len(target) == 0:
            raise InputError("CycleGAN training needs at least one source and one target frame.")
        self.source, self.target = source, target

    def __len__(self) -> int:
        return max(len(self.source), len(self.target))

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {"source": self.source[i % len(self.source)], "target": self.target[i % len(self.target)]}


def preset(name: str, **overrides) -> CycleGANConfig:
    """A preset's config with some fields replaced; InputError for an unknown preset."""
    if name not in PRESETS:
        raise InputError(f"Unknown CycleGAN preset {name!r}: use one of {', '.join(PRESETS)}.")
    return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})
