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
betas 0.5/0.999) for both, through the one trainer loop (`train/loop.py`: two optimisers, one
alternating `step`). The anchor keeps the rate for `epochs` and then decays it linearly to zero over
`decay_epochs`; the run uses the loop's "linear" schedule over `epochs + decay_epochs` in the same way
(no warm-up).

Presets (`PRESETS`): `tiny` for tests (32 px, ngf 8, 1 block), `cpu` (128 px, 6 blocks, ngf 16 /
ndf 32, batch 4: a 2,000 + 2,000 frame run within the hour on 2 cores, see BENCHMARKS.md), and
`paper` (the anchors' 128 px setting: ngf = ndf = 64, 6 blocks, batch 1, 100 + 100 epochs, pool 50).
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn
from torch.utils.data import Dataset

from bronchopt.errors import InputError
from bronchopt.images import read_rgb_array, resize_frame
from bronchopt.losses.gan import discriminator_loss, generator_adversarial_loss, l1, structure_loss
from bronchopt.models.cyclegan import (DiscriminatorConfig, GeneratorConfig, ImagePool, PatchDiscriminator,
                                       ResnetGenerator, save_generator, to_gan)
from bronchopt.train.loop import StepContext, StepOutput, Task, TrainConfig, fit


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
        epochs: epochs at the full learning rate (the anchor's n_epochs).
        decay_epochs: epochs of decay after them (the anchor's n_epochs_decay); the run lasts
            `epochs + decay_epochs`: the rate is held, then decays linearly towards zero.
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
        """The JSON form; `bronchopt.config.from_dict(CycleGANConfig, d)` reads it back."""
        return asdict(self)


PRESETS: dict[str, CycleGANConfig] = {
    "tiny": CycleGANConfig(size=32, generator=GeneratorConfig(ngf=8, blocks=1),
                           discriminator=DiscriminatorConfig(ndf=8), pool=4, epochs=1, decay_epochs=1, batch_size=2),
    "cpu": CycleGANConfig(size=128, generator=GeneratorConfig(ngf=16, blocks=6),
                          discriminator=DiscriminatorConfig(ndf=32), pool=50, epochs=2, decay_epochs=1, batch_size=4),
    "paper": CycleGANConfig(size=128, generator=GeneratorConfig(ngf=64, blocks=6),
                            discriminator=DiscriminatorConfig(ndf=64), pool=50, epochs=100, decay_epochs=100,
                            batch_size=1),
}


MODEL_NAMES = ("g_ab", "g_ba", "d_a", "d_b")


def build_models(config: CycleGANConfig) -> dict[str, nn.Module]:
    """The four networks: "g_ab" (rendered -> real, the one exported as generator.pt), "g_ba" (real ->
    rendered), "d_a" (is it rendered?), "d_b" (is it real?)."""
    g, d = config.generator, config.discriminator
    return {"g_ab": ResnetGenerator(g), "g_ba": ResnetGenerator(g), "d_a": PatchDiscriminator(d),
            "d_b": PatchDiscriminator(d)}


def _parameters(models: dict, names: tuple[str, ...]) -> list[nn.Parameter]:
    return [p for n in names for p in models[n].parameters()]


class CycleGANTask(Task):
    """The alternating generator / discriminator step for the trainer loop; holds the two image pools
    (saved in the checkpoint through `state_dict`, so a resumed run continues with the same pools)."""

    def __init__(self, config: CycleGANConfig, seed: int = 0) -> None:
        self.config = config
        self.pool_a = ImagePool(config.pool, seed=seed)
        self.pool_b = ImagePool(config.pool, seed=seed + 1)

    def optimisers(self, models: dict, config: TrainConfig) -> dict[str, torch.optim.Optimizer]:
        """{"generator": Adam over both generators, "discriminator": Adam over both discriminators},
        at the loop's learning rate with the CycleGAN betas."""
        b = self.config.betas
        return {"generator": torch.optim.Adam(_parameters(models, ("g_ab", "g_ba")), lr=config.lr, betas=b),
                "discriminator": torch.optim.Adam(_parameters(models, ("d_a", "d_b")), lr=config.lr, betas=b)}

    def state_dict(self) -> dict:
        return {"pool_a": self.pool_a.state_dict(), "pool_b": self.pool_b.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.pool_a.load_state_dict(state["pool_a"])
        self.pool_b.load_state_dict(state["pool_b"])

    def _inputs(self, batch: dict, generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        a, b = (to_gan(batch[k].to(torch.float32) / 255.0) for k in ("source", "target"))
        if self.config.flip and generator is not None:
            a = _random_flip(a, generator)
            b = _random_flip(b, generator)
        return a, b

    def generator_losses(self, models: dict, a: torch.Tensor, b: torch.Tensor) -> dict[str, torch.Tensor]:
        """The generator terms on `a` (B, 3, H, W) and `b` in [-1, 1] (and the fakes for the D step)."""
        c = self.config
        fake_b, fake_a = models["g_ab"](a), models["g_ba"](b)
        terms = {
            "adv": (generator_adversarial_loss(models["d_b"](fake_b))
                    + generator_adversarial_loss(models["d_a"](fake_a))),
            "cycle": l1(models["g_ba"](fake_b), a) + l1(models["g_ab"](fake_a), b),
        }
        if c.identity > 0:
            terms["identity"] = l1(models["g_ab"](b), b) + l1(models["g_ba"](a), a)
        if c.structure > 0:
            terms["structure"] = structure_loss(a, fake_b)
        terms["total"] = (terms["adv"] + c.cycle * terms["cycle"] + c.identity * c.cycle * terms.get("identity", 0.0)
                          + c.structure * terms.get("structure", 0.0))
        terms["fake_a"], terms["fake_b"] = fake_a, fake_b
        return terms

    def discriminator_loss(self, models: dict, a: torch.Tensor, b: torch.Tensor, fake_a: torch.Tensor,
                           fake_b: torch.Tensor, pooled: bool = True) -> torch.Tensor:
        """LSGAN loss of both discriminators on real images against (pooled) detached fakes."""
        fb, fa = fake_b.detach(), fake_a.detach()
        if pooled:
            fb, fa = self.pool_b.query(fb), self.pool_a.query(fa)
        return (discriminator_loss(models["d_b"](b), models["d_b"](fb))
                + discriminator_loss(models["d_a"](a), models["d_a"](fa)))

    def step(self, models: dict, batch: dict, optimisers: Mapping[str, torch.optim.Optimizer],
             ctx: StepContext) -> StepOutput:
        """Generators first (discriminators frozen), then discriminators; logs the generator total."""
        a, b = self._inputs(batch, ctx.generator)
        discriminators = _parameters(models, ("d_a", "d_b"))
        for p in discriminators:
            p.requires_grad_(False)
        with ctx.autocast():
            terms = self.generator_losses(models, a, b)
        ctx.update(terms["total"], optimisers["generator"])
        for p in discriminators:
            p.requires_grad_(True)
        with ctx.autocast():
            loss_d = self.discriminator_loss(models, a, b, terms["fake_a"], terms["fake_b"])
        ctx.update(loss_d, optimisers["discriminator"])
        return StepOutput(loss=terms["total"].detach(), metrics={**_floats(terms), "d": float(loss_d.detach())})

    def loss(self, models: dict, batch: dict, generator: torch.Generator | None) -> StepOutput:
        """Validation: the generator objective and the discriminators' loss, no update, no pool."""
        a, b = self._inputs(batch, generator)
        terms = self.generator_losses(models, a, b)
        loss_d = self.discriminator_loss(models, a, b, terms["fake_a"], terms["fake_b"], pooled=False)
        return StepOutput(loss=terms["total"], metrics={**_floats(terms), "d": float(loss_d.detach())})


def _floats(terms: dict) -> dict[str, float]:
    return {f"g_{k}": float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in terms.items()
            if k not in ("fake_a", "fake_b", "total")}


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


# --- the run and its command ---------------------------------------------------------------------------

GENERATOR_FILE = "generator.pt"
INVERSE_FILE = "generator_inverse.pt"
"""G real -> rendered: translates real frames into the look the shipped networks were trained on."""


def train_cyclegan(source: list[str | Path], target: list[str | Path], out: str | Path,
                   config: CycleGANConfig = PRESETS["cpu"], seed: int = 0, threads: int = 2, amp: bool = True,
                   max_frames: int | None = None, resume: bool = False, progress: bool = True,
                   device: str = "auto") -> dict:
    """Train a CycleGAN from rendered `source` to real `target` frames; write `out/` and `out/generator.pt`.

    Args:
        source, target: folders of frames (`frame_files`).
        out: the run folder (the loop's files, then generator.pt: G rendered -> real, with its size,
            and generator_inverse.pt: G real -> rendered).
        config: the task's settings (`PRESETS`).
        seed: seed of the weights, batch order, flips and pools.
        threads, amp, device: the loop's CPU threads, bf16 autocast and device.
        max_frames: at most this many frames per domain, spread evenly (None = all).
        resume: continue an interrupted run in `out`.
    Returns:
        A summary: frames per domain, steps, seconds, the last epoch's losses.
    Raises:
        InputError: missing or empty folders, bad settings, a run folder that holds another run.
    """
    out = Path(out)
    a = load_frames(list(source), config.size, max_frames)
    b = load_frames(list(target), config.size, max_frames)
    data = UnpairedFrames(a, b)
    if len(data) < config.batch_size:
        raise InputError(f"CycleGAN training needs at least {config.batch_size} frames per epoch, got {len(data)}.")
    loop = TrainConfig(epochs=config.total_epochs, batch_size=config.batch_size, lr=config.lr, weight_decay=0.0,
                       warmup_steps=0, schedule="linear", decay_from=config.epochs / config.total_epochs,
                       grad_clip=None, seed=seed, amp=amp, threads=threads, device=device)
    torch.manual_seed(seed)
    models = build_models(config)
    run_config = {"task": "cyclegan", "cyclegan": config.to_dict(), "train": asdict(loop),
                  "source": [str(s) for s in source], "target": [str(t) for t in target],
                  "frames": {"source": len(a), "target": len(b)}, "max_frames": max_frames}
    history = fit(models, CycleGANTask(config, seed=seed), data, None, loop, out, run_config, resume=resume,
                  progress=progress, desc="train cyclegan")
    summary = {"frames": run_config["frames"], "steps": len(history.step_loss), "seconds": round(history.seconds, 1),
               "last_epoch": history.epochs[-1] if history.epochs else None}
    for name, key, direction in ((GENERATOR_FILE, "g_ab", "rendered -> real"), (INVERSE_FILE, "g_ba", "real -> rendered")):
        save_generator(models[key], out / name,
                       meta={"size": config.size, "direction": direction, "cyclegan": config.to_dict(), **summary})
    return summary


def add_train_cyclegan_parser(tasks) -> argparse.ArgumentParser:
    """Register `bronchopt train cyclegan` on the train sub-command's subparsers."""
    p = tasks.add_parser("cyclegan", help="unpaired CycleGAN from rendered frames to real video frames")
    p.add_argument("--source", type=Path, nargs="+", required=True, metavar="DIR",
                   help="rendered frames: dataset folder(s), a case's images/, or folders of PNGs")
    p.add_argument("--target", type=Path, nargs="+", required=True, metavar="DIR",
                   help="real frames: folder(s) of PNGs, or an imported sequence (its frames/)")
    p.add_argument("--out", type=Path, required=True, metavar="RUN_DIR", help="run folder (RUN_DIR/generator.pt)")
    p.add_argument("--preset", choices=tuple(PRESETS), default="cpu", help="tiny (tests), cpu (default), paper")
    p.add_argument("--epochs", type=int, help="epochs at the full rate (default by preset)")
    p.add_argument("--decay-epochs", type=int, help="epochs of decay after them (default by preset)")
    p.add_argument("--batch", type=int, help="image pairs per step (default by preset)")
    p.add_argument("--structure", type=float, help="weight of the structure term (default 1)")
    p.add_argument("--max-frames", type=int, help="at most N frames per domain, spread evenly")
    p.add_argument("--seed", type=int, default=0, help="seed of weights, batch order, flips, pools (default 0)")
    p.add_argument("--threads", type=int, default=2,
                   help="torch CPU threads (default 2; 1 is faster on a loaded machine)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="default auto")
    p.add_argument("--no-amp", action="store_true", help="train in float32 (default: bfloat16 autocast)")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR from its checkpoint")
    p.set_defaults(func=_run_train_cyclegan)
    return p


def _run_train_cyclegan(args: argparse.Namespace) -> None:
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames must be at least 1, got {args.max_frames}.")
    config = preset(args.preset, epochs=args.epochs, decay_epochs=args.decay_epochs, batch_size=args.batch,
                    structure=args.structure)
    s = train_cyclegan(args.source, args.target, args.out, config, seed=args.seed, threads=args.threads,
                       amp=not args.no_amp, max_frames=args.max_frames, resume=args.resume, device=args.device)
    print(f"cyclegan {args.out}: {s['frames']['source']} source and {s['frames']['target']} target frames, "
          f"{s['steps']} steps in {s['seconds'] / 60:.1f} min -> {args.out / GENERATOR_FILE} "
          f"(and its inverse, real -> rendered, {args.out / INVERSE_FILE})")
