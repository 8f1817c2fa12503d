"""Train the monocular depth estimator (`bronchopt train depth`; network in `models/depth_net.py`).

Data: dataset folders written by `bronchopt make-dataset` (train mode gives two views per pair, the
frame at the ground-truth pose, images/ + depths/, and the view at the initial pose, images_init/ +
depths_init/; both are used; a benchmark-mode folder gives its frames). Train on procedural phantoms
only: a real case used for evaluation must never be in the training data. Every view is resized once
to `size x size` (RGB bilinear with antialiasing, then 8-bit; depth by averaging log-depth over the
valid pixels under each output pixel, 0 where fewer than half are valid) and kept in memory
(about 80 KB per view at 128 px).

Loss (`losses/depth.py`), on `g = z - log d` over the pixels with a surface (`z`: predicted log-depth, `d`: true depth):

    L = SI + w_grad * GM
    SI = mean(g^2) - mean(g)^2                          per image (Eigen et al. 2014, lambda = 1)
    GM = 1/S sum_s mean(|dg/dx| + |dg/dy|)  at scales s = 1, 2, 4, ... (MiDaS's gradient matching)

Both terms are unchanged when the prediction or the target is multiplied by a positive factor (a
shift of `z` or of `log d`), so the network learns depth up to scale, which is all the refiner needs.

Augmentation (training batches only, per image, from the loop's generator): one of the 8 flips and
quarter turns (the camera rolls freely in the airway, and the principal point is near the centre),
brightness gain, gamma, per-channel gain, gaussian sensor noise.

Run folder (see `train/loop.py`) plus `depth_net.pt` (the best epoch's weights in float16, the file
`load_depth_estimator(path)` reads; copy it to `bronchopt/weights/` to ship it) and `depth_net.json`
(how it was made: data, settings, epochs, losses, training time, parameter count).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import torch
from torch import nn

from bronchopt import fileio
from bronchopt.errors import InputError
from bronchopt.losses.depth import gradient_matching_loss, si_log_loss
from bronchopt.models.depth_net import DepthNet, DepthNetConfig, load_depth_net, save_depth_net
from bronchopt.train.cli import add_data_arguments, add_loop_arguments, loop_config
from bronchopt.train.data import DepthViews, dataset_jsons, split_train_val, views_run_config
from bronchopt.train.loop import StepOutput, Task, TrainConfig, best_export_meta, distributed, fit, on_main

__all__ = [
    "DepthTaskConfig",
    "DepthTask",
    "train_depth",
    "add_train_depth_parser",
]

EXPORT = "depth_net.pt"
# The shipped network's recipe (about 25 min on one CPU thread for ~14k views); the CLI's default.
DEFAULT_EPOCHS = 6


@dataclass(frozen=True)
class DepthTaskConfig:
    """Settings of the depth task (saved in config.json with the loop's `TrainConfig`).

    Attributes:
        net: architecture; `net.size` is the side the views are resized to.
        grad_weight: weight of the gradient-matching term (0 = SI only).
        grad_scales: number of scales of the gradient-matching term (1, 1/2, 1/4, ...).
        init_views: also train on the views at the initial poses of train-mode datasets.
        augment: flips / quarter turns and photometric jitter on training batches.
        gain_range, gamma_range, channel_gain_range: photometric jitter, drawn log-uniformly per image.
        noise_sigma_max: gaussian noise sigma drawn uniformly in [0, this] per image.
    """

    net: DepthNetConfig = field(default_factory=DepthNetConfig)
    grad_weight: float = 0.5
    grad_scales: int = 4
    init_views: bool = True
    augment: bool = True
    gain_range: tuple[float, float] = (0.7, 1.3)
    gamma_range: tuple[float, float] = (0.75, 1.33)
    channel_gain_range: tuple[float, float] = (0.9, 1.1)
    noise_sigma_max: float = 0.02

    def to_dict(self) -> dict:
        d = asdict(self)
        d["net"] = asdict(self.net)
        return d


# --- the task --------------------------------------------------------------------------------------

class DepthTask(Task):
    """Loss of the depth network on a batch {rgb (B, 3, S, S), depth (B, S, S) mm}."""

    def __init__(self, config: DepthTaskConfig) -> None:
        self.config = config

    def loss(self, model: nn.Module, batch: dict, generator: torch.Generator | None) -> StepOutput:
        rgb, depth = batch["rgb"], batch["depth"]
        if generator is not None and self.config.augment:
            rgb, depth = self.augment(rgb, depth, generator)
        log_pred = model(rgb).log_depth.float()
        si = si_log_loss(log_pred, depth)
        gm = gradient_matching_loss(log_pred, depth, self.config.grad_scales)
        loss = si + self.config.grad_weight * gm
        return StepOutput(loss=loss, metrics={"si": float(si.detach()), "grad": float(gm.detach())})

    def augment(self, rgb: torch.Tensor, depth: torch.Tensor,
                generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """New tensors: a random flip / quarter turn per image (both maps), photometric jitter (RGB)."""
        c = self.config
        B = rgb.shape[0]

        def log_uniform(lo: float, hi: float, *shape: int) -> torch.Tensor:
            u = torch.rand(*shape, generator=generator)
            return torch.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))).to(rgb.device)

        turns = torch.randint(0, 4, (B,), generator=generator).tolist()
        flips = torch.randint(0, 2, (B,), generator=generator).tolist()
        gain = log_uniform(*c.gain_range, B, 1, 1, 1)
        gamma = log_uniform(*c.gamma_range, B, 1, 1, 1)
        channel = log_uniform(*c.channel_gain_range, B, 3, 1, 1)
        sigma = (torch.rand(B, 1, 1, 1, generator=generator) * c.noise_sigma_max).to(rgb.device)
        noise = torch.randn(rgb.shape, generator=generator).to(rgb.device)
        out_rgb, out_depth = [], []
        for i in range(B):
            x, d = rgb[i], depth[i]
            if flips[i]:
                x, d = x.flip(-1), d.flip(-1)
            out_rgb.append(torch.rot90(x, turns[i], dims=(-2, -1)))
            out_depth.append(torch.rot90(d, turns[i], dims=(-2, -1)))
        x = torch.stack(out_rgb)
        x = (x * gain * channel).clamp(0.0, 1.0) ** gamma + sigma * noise
        return x.clamp(0.0, 1.0).contiguous(), torch.stack(out_depth).contiguous()


# --- the run ---------------------------------------------------------------------------------------

def train_depth(
    data: Sequence[str | Path],
    out: str | Path,
    val: Sequence[str | Path] | None = None,
    train_config: TrainConfig = TrainConfig(),
    task_config: DepthTaskConfig = DepthTaskConfig(),
    init: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    stop_after_steps: int | None = None,
) -> dict:
    """Train a `DepthNet`; write the run folder and `<out>/depth_net.pt`; return depth_net.json's content.

    Args:
        data: training dataset folders (`bronchopt make-dataset`, phantoms only).
        out: run folder (new or empty, unless `resume`).
        val: validation dataset folders; None = hold out the last case of the last `data` folder when
            the data have at least two cases, else no validation (the last epoch is exported).
        train_config, task_config: the loop's and the task's settings.
        init: initial weights, a `depth_net.pt` of the same architecture (fine-tuning); None = from
            scratch. Not read on resume (the checkpoint has the weights).
        resume: continue the run in `out` (same settings, data and init).
        progress: progress bar.
        stop_after_steps: stop after this many steps in this call (see `fit`); nothing is exported
            until the last epoch has finished.
    Raises:
        InputError: a folder that is not a finished dataset, no training view, a bad setting, initial
            weights that are missing or of another architecture, or a run folder that holds another run.
    """
    train_sets, train_cases, val_sets, val_cases = split_train_val(data, val)
    size = task_config.net.size
    train_views = DepthViews(train_sets, size, task_config.init_views, train_cases)
    val_views = DepthViews(val_sets, size, task_config.init_views, val_cases) if val_sets else None
    if not len(train_views):
        raise InputError("The training datasets hold no frame.")
    init_path = None if init is None else Path(init).resolve()
    config = views_run_config("depth", asdict(train_config), task_config.to_dict(), init_path, train_sets,
                              train_cases, val_sets, val_cases, (len(train_views), len(val_views) if val_views else 0))
    torch.manual_seed(train_config.seed)
    net = DepthNet(task_config.net)
    if init_path is not None and not resume:
        start = load_depth_net(init_path)
        if start.config != net.config:
            raise InputError(f"{init_path}: that depth network's architecture ({asdict(start.config)}) is not "
                             f"the one being trained ({asdict(net.config)}); pass the matching --size.")
        net.load_state_dict(start.state_dict())
    history = fit(net, DepthTask(task_config), train_views, val_views, train_config, out, config,
                  resume=resume, progress=progress, stop_after_steps=stop_after_steps, desc="train depth",
                  weights=[] if init_path is None else [init_path], datasets=dataset_jsons(train_sets, val_sets))
    if len(history.epochs) < train_config.epochs:
        return {}
    meta = best_export_meta(net, out, history, train_config, config, "bronchopt-depth-net-meta/1")

    def export() -> None:
        save_depth_net(net.cpu(), Path(out) / EXPORT,
                       meta={k: meta[k] for k in ("parameters", "best_epoch", "train_seconds")})
        fileio.write_json(Path(out) / "depth_net.json", meta)

    on_main(export)
    return meta


# --- command line ----------------------------------------------------------------------------------

def add_train_depth_parser(subparsers) -> argparse.ArgumentParser:
    """Register `depth` on the subparsers of `bronchopt train`."""
    p = subparsers.add_parser("depth", help="monocular relative-depth network (scale-invariant loss)",
                              description="Train the depth estimator on phantom datasets; writes RUN_DIR with "
                                          "checkpoint.pt (resumable), config.json, loss.png and depth_net.pt.")
    add_data_arguments(p)
    add_loop_arguments(p, TrainConfig(epochs=DEFAULT_EPOCHS), "views")
    p.add_argument("--init", type=Path, metavar="FILE",
                   help="initial weights: a depth_net.pt of the same architecture, to fine-tune (default: "
                        "from scratch)")
    p.add_argument("--size", type=int, default=DepthNetConfig().size,
                   help=f"side the network works at, a multiple of 32 (default {DepthNetConfig().size})")
    p.set_defaults(func=run_train_depth)
    return p


def run_train_depth(args: argparse.Namespace) -> None:
    try:
        net = DepthNetConfig(size=args.size)
    except ValueError as e:
        raise InputError(f"Bad --size: {e}.") from None
    train_config = loop_config(args)
    meta = train_depth(args.data, args.out, val=args.val, train_config=train_config,
                       task_config=DepthTaskConfig(net=net), init=args.init, resume=args.resume)
    if distributed()[0] != 0:  # rank 0 reports
        return
    best = meta["best"]
    val = f", validation loss {best['val_loss']:.4f} (SI {best['val_si']:.4f})" if best.get("val_loss") is not None else ""
    print(f"trained {meta['parameters']} parameters in {meta['train_seconds']:.0f} s; best epoch "
          f"{meta['best_epoch']}{val} -> {Path(args.out) / EXPORT} (config.json, loss.png beside it)")

