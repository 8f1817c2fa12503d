"""Train the OffsetNet baseline (`bronchopt train offsetnet`; network in `models/offsetnet.py`).

Data: train-mode dataset folders written by `bronchopt make-dataset --mode train` (a benchmark-mode
folder has no views at the initial poses and is refused). Each pair gives the frame at the true pose
(images/), the view rendered at the initial pose (depths_init/, or images_init/ for `view="rgb"`),
`T_gt` and `T_init`. Train on procedural phantoms only: a real case used for evaluation must never be
in the training data. Every image is resized once to `size x size` (`images.resize_frame`: RGB bilinear with
antialiasing, then 8-bit; depth by `images.resize_depth`) and kept in memory with the poses
(float32): about 48 KB per pair at 128 px with a depth view, 64 KB with an RGB view.

Loss: the pose network's `L_pose` (`losses/pose.py`, `PoseLossConfig` weights) of the one-shot
prediction `T_hat = T_init exp(delta)`, batch mean:

    L = lambda_t angle(t_hat, t) + lambda_rot ||log(R_hat^T R)|| + lambda_tm | |t_hat| - |t| |

with `t_hat, t` the predicted and true camera centres in the initial camera's frame (mm). There is no
render term (`lambda_r` is unused): the network makes a single step and is not trained through a
renderer. Logged per batch: the terms (`direction` rad, `rotation` rad, `magnitude` mm) and the
errors of the prediction against `T_gt`, `trans_mm` (camera centre distance) and `rot_rad`.

Augmentation (training batches only, per frame, from the loop's generator): brightness gain, gamma,
per-channel gain, gaussian sensor noise on the frame; the rendered view is left as rendered, as it
is at inference. No flips or turns: they would change the pose offset too.

Run folder (see `train/loop.py`) plus `offsetnet.pt` (the best epoch's weights in float16, the file
`load_offsetnet(path)` reads; copy it to `bronchopt/weights/` to ship it) and `offsetnet.json` (how
it was made: data, settings, epochs, losses, training time, parameter count).

The CLI's default recipe is sized for a CPU: 20 epochs, batch 32, peak lr 1e-3 (100 warm-up steps,
cosine decay), bf16 autocast, one thread. A step at 128 px with the default widths takes about 0.37 s
on one thread of a Xeon with bf16 (0.75 s in float32), so about 4 min per 1000 training pairs.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from bronchopt import fileio
from bronchopt.dataset.reader import BenchmarkDataset
from bronchopt.errors import InputError
from bronchopt.geometry.se3 import rotation_angle, translation_distance

from bronchopt.images import resize_depth, resize_frame, uint8_to_float
from bronchopt.models.offsetnet import DEFAULT_SIZE, OffsetNet, OffsetNetConfig, save_offsetnet
from bronchopt.train.cli import add_data_arguments, add_loop_arguments, loop_config
from bronchopt.train.data import data_summary, dataset_jsons, split_train_val
from bronchopt.train.loop import StepOutput, Task, TrainConfig, best_export_meta, distributed, fit, on_main
from bronchopt.losses.pose import PoseLossConfig, pose_loss

__all__ = [
    "OffsetTaskConfig",
    "OffsetPairs",
    "OffsetTask",
    "train_offsetnet",
    "add_train_offsetnet_parser",
    "run_train_offsetnet",
    "DEFAULT_SIZE",
    "DEFAULT_EPOCHS",
]

EXPORT = "offsetnet.pt"
# The CLI's default recipe (see the module docstring for what it costs).
DEFAULT_EPOCHS = 20
DEFAULT_BATCH = 32


@dataclass(frozen=True)
class OffsetTaskConfig:
    """Settings of the OffsetNet task (saved in config.json with the loop's `TrainConfig`).

    Attributes:
        net: architecture (`net.view` picks the rendered depth or RGB at the initial pose).
        size: side in px the frame and the view are resized to.
        loss: pose-loss weights (`lambda_r` and `gamma` are unused: one step, no render term).
        augment: photometric jitter of the frame on training batches.
        gain_range, gamma_range, channel_gain_range: jitter factors, drawn log-uniformly per frame.
        noise_sigma_max: gaussian noise sigma drawn uniformly in [0, this] per frame.
    """

    net: OffsetNetConfig = field(default_factory=OffsetNetConfig)
    size: int = DEFAULT_SIZE
    loss: PoseLossConfig = field(default_factory=PoseLossConfig)
    augment: bool = True
    gain_range: tuple[float, float] = (0.7, 1.3)
    gamma_range: tuple[float, float] = (0.75, 1.33)
    channel_gain_range: tuple[float, float] = (0.9, 1.1)
    noise_sigma_max: float = 0.02

    def __post_init__(self) -> None:
        # Each branch stage halves the side; below one pixel after the last, the pooling sees padding.
        if self.size < 2 ** len(self.net.widths):
            raise ValueError(f"size must be at least {2 ** len(self.net.widths)} px for {len(self.net.widths)} "
                             f"stages, got {self.size}")
        for name in ("gain_range", "gamma_range", "channel_gain_range"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be (lo, hi) with 0 < lo <= hi, got {(lo, hi)}")
        if self.noise_sigma_max < 0:
            raise ValueError(f"noise_sigma_max must be >= 0, got {self.noise_sigma_max}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["net"] = self.net.to_dict()
        d["loss"] = asdict(self.loss)
        return d



# --- data ------------------------------------------------------------------------------------------

class OffsetPairs(Dataset):
    """The pairs of some train-mode dataset folders, resized to `size`, cached in memory.

    Each item:
        rgb: (3, S, S) float32 in [0, 1], the frame at the true pose.
        view: what was rendered at `T_init`: depth (S, S) float32 mm (0 = no surface) for
            `view="depth"`, RGB (3, S, S) float32 in [0, 1] for `view="rgb"`.
        T_gt, T_init: (4, 4) float32 `T_world_cam` mm.

    Args:
        datasets: loaded dataset folders, all train mode.
        size: output side in px.
        view: which rendering at the initial pose to give.
        cases: per dataset, the case names to use (None = all).
    Raises:
        InputError: a benchmark-mode dataset.
    """

    def __init__(self, datasets: Sequence[BenchmarkDataset], size: int, view: Literal["depth", "rgb"] = "depth",
                 cases: Sequence[Sequence[str] | None] | None = None) -> None:
        if view not in ("depth", "rgb"):
            raise ValueError(f"view must be 'depth' or 'rgb', got {view!r}")
        for ds in datasets:
            if ds.mode != "train":
                raise InputError(f"{ds.root}: a {ds.mode}-mode dataset has no views at the initial poses; make "
                                 "the training data with `bronchopt make-dataset --mode train`.")
        self.size = size
        self.view = view
        self.pairs = [(ds, p) for i, ds in enumerate(datasets) for p in ds.pairs()
                      if cases is None or cases[i] is None or p.case in cases[i]]
        self._cache: dict[int, tuple[torch.Tensor, ...]] = {}

    def __len__(self) -> int:
        return len(self.pairs)

    def _load(self, index: int) -> tuple[torch.Tensor, ...]:
        ds, pair = self.pairs[index]
        case = ds.cases[pair.case]
        rgb = resize_frame(case.image(pair.frame_id), self.size)
        if self.view == "depth":
            view = resize_depth(torch.from_numpy(case.init_depth(pair.pair_id)), self.size).half()
        else:
            view = resize_frame(case.init_image(pair.pair_id), self.size)
        T_gt = torch.as_tensor(np.array(case.poses[pair.frame_id]), dtype=torch.float32)
        T_init = torch.as_tensor(np.array(pair.T_init), dtype=torch.float32)
        return rgb, view, T_gt, T_init

    def __getitem__(self, index: int) -> dict:
        if index not in self._cache:
            self._cache[index] = self._load(index)
        rgb, view, T_gt, T_init = self._cache[index]
        view = view.float() if self.view == "depth" else uint8_to_float(view)
        return {"rgb": uint8_to_float(rgb), "view": view, "T_gt": T_gt.clone(), "T_init": T_init.clone()}


# --- the task --------------------------------------------------------------------------------------

class OffsetTask(Task):
    """Loss of OffsetNet on a batch {rgb (B, 3, S, S), view (B, S, S) or (B, 3, S, S), T_gt, T_init (B, 4, 4)}."""

    def __init__(self, config: OffsetTaskConfig) -> None:
        self.config = config

    def loss(self, model: nn.Module, batch: dict, generator: torch.Generator | None) -> StepOutput:
        rgb, T_gt, T_init = batch["rgb"], batch["T_gt"], batch["T_init"]
        if generator is not None and self.config.augment:
            rgb = self.augment(rgb, generator)
        T_hat = model(rgb, batch["view"], T_init).pose
        total, direction, rotation, magnitude = pose_loss(T_hat, T_gt, T_init, self.config.loss)
        with torch.no_grad():
            T_hat64, T_gt64 = T_hat.double(), T_gt.double()
            metrics = {"direction": direction.mean(), "rotation": rotation.mean(), "magnitude": magnitude.mean(),
                       "trans_mm": translation_distance(T_hat64, T_gt64).mean(),
                       "rot_rad": rotation_angle(T_hat64, T_gt64).mean()}
        return StepOutput(loss=total.mean(), metrics={k: float(v) for k, v in metrics.items()})

    def augment(self, rgb: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """A new (B, 3, S, S) tensor: per-frame gain, per-channel gain, gamma and noise, clipped to [0, 1]."""
        c = self.config
        B = rgb.shape[0]

        def log_uniform(lo: float, hi: float, *shape: int) -> torch.Tensor:
            u = torch.rand(*shape, generator=generator)
            return torch.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))).to(rgb.device)

        gain = log_uniform(*c.gain_range, B, 1, 1, 1)
        gamma = log_uniform(*c.gamma_range, B, 1, 1, 1)
        channel = log_uniform(*c.channel_gain_range, B, 3, 1, 1)
        sigma = (torch.rand(B, 1, 1, 1, generator=generator) * c.noise_sigma_max).to(rgb.device)
        noise = torch.randn(rgb.shape, generator=generator).to(rgb.device)
        x = (rgb * gain * channel).clamp(0.0, 1.0) ** gamma + sigma * noise
        return x.clamp(0.0, 1.0)


# --- the run ---------------------------------------------------------------------------------------

def train_offsetnet(
    data: Sequence[str | Path],
    out: str | Path,
    val: Sequence[str | Path] | None = None,
    train_config: TrainConfig = TrainConfig(batch_size=DEFAULT_BATCH),
    task_config: OffsetTaskConfig = OffsetTaskConfig(),
    resume: bool = False,
    progress: bool = True,
    stop_after_steps: int | None = None,
) -> dict:
    """Train an `OffsetNet`; write the run folder and `<out>/offsetnet.pt`; return offsetnet.json's content.

    Args:
        data: training dataset folders (`bronchopt make-dataset --mode train`, phantoms only).
        out: run folder (new or empty, unless `resume`).
        val: validation dataset folders (train mode); None = hold out the last case of the last `data`
            folder when the data have at least two cases, else no validation (the last epoch is exported).
        train_config, task_config: the loop's and the task's settings.
        resume: continue the run in `out` (same settings and data).
        progress: progress bar.
        stop_after_steps: stop after this many steps in this call (see `fit`); returns {} and exports
            nothing until the last epoch has finished.
    Raises:
        InputError: a folder that is not a finished train-mode dataset, fewer pairs than one batch, or
            a run folder that holds another run.
    """
    train_sets, train_cases, val_sets, val_cases = split_train_val(data, val)
    size, view = task_config.size, task_config.net.view
    train_pairs = OffsetPairs(train_sets, size, view, train_cases)
    val_pairs = OffsetPairs(val_sets, size, view, val_cases) if val_sets else None
    if not len(train_pairs):
        raise InputError("The training datasets hold no pair.")
    config = {"task": "offsetnet", "train": asdict(train_config), "offsetnet": task_config.to_dict(),
              "data": data_summary(train_sets, train_cases), "val": data_summary(val_sets, val_cases),
              "pairs": {"train": len(train_pairs), "val": len(val_pairs) if val_pairs else 0}}
    torch.manual_seed(train_config.seed)
    net = OffsetNet(task_config.net)
    history = fit(net, OffsetTask(task_config), train_pairs, val_pairs, train_config, out, config,
                  resume=resume, progress=progress, stop_after_steps=stop_after_steps, desc="train offsetnet",
                  datasets=dataset_jsons(train_sets, val_sets))
    if len(history.epochs) < train_config.epochs:
        return {}
    meta = best_export_meta(net, out, history, train_config, config, "bronchopt-offsetnet-meta/1", size=size)

    def export() -> None:
        save_offsetnet(net.cpu(), Path(out) / EXPORT,
                       meta={k: meta[k] for k in ("size", "parameters", "best_epoch", "train_seconds")})
        fileio.write_json(Path(out) / "offsetnet.json", meta)

    on_main(export)
    return meta


# --- command line ----------------------------------------------------------------------------------

def add_train_offsetnet_parser(subparsers) -> argparse.ArgumentParser:
    """Register `offsetnet` on the subparsers of `bronchopt train`."""
    p = subparsers.add_parser("offsetnet", help="OffsetNet baseline (one-shot pose offset regression)",
                              description="Train the OffsetNet baseline on train-mode phantom datasets; writes "
                                          "RUN_DIR with checkpoint.pt (resumable), config.json, loss.png and "
                                          "offsetnet.pt.")
    add_data_arguments(p)
    add_loop_arguments(p, TrainConfig(epochs=DEFAULT_EPOCHS, batch_size=DEFAULT_BATCH), "pairs")
    p.add_argument("--size", type=int, default=DEFAULT_SIZE,
                   help=f"side the network works at, px (default {DEFAULT_SIZE})")
    p.add_argument("--view", choices=("depth", "rgb"), default="depth",
                   help="what the second branch sees at the initial pose (default depth)")
    p.set_defaults(func=run_train_offsetnet)
    return p


def run_train_offsetnet(args: argparse.Namespace) -> None:
    """`bronchopt train offsetnet`: train, then print one summary line."""
    try:
        task = OffsetTaskConfig(net=OffsetNetConfig(view=args.view), size=args.size)
    except ValueError as e:
        raise InputError(f"Bad --size or --view: {e}.") from None
    train_config = loop_config(args)
    meta = train_offsetnet(args.data, args.out, val=args.val, train_config=train_config, task_config=task,
                           resume=args.resume)
    if distributed()[0] != 0:  # rank 0 reports
        return
    best = meta["best"]
    val = (f", validation loss {best['val_loss']:.4f} ({best['val_trans_mm']:.2f} mm, {best['val_rot_rad']:.3f} rad)"
           if best.get("val_loss") is not None else "")
    print(f"trained {meta['parameters']} parameters in {meta['train_seconds']:.0f} s; best epoch "
          f"{meta['best_epoch']}{val} -> {Path(args.out) / EXPORT} (config.json, loss.png beside it)")
