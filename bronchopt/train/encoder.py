"""Fine-tune the Broncho Encoder with InfoNCE (`bronchopt train encoder`; network in `models/encoder.py`).

Data: dataset folders written by `bronchopt make-dataset`, the same views as the depth task
(`train.data.DepthViews`: the frame at every true pose and, for train-mode folders, the view at every
initial pose; each RGB frame with its rendered depth, resized once to `size x size` and cached, about
80 KB per view at 128 px). Train on procedural phantoms only.

Two views of one pose (DESIGN §5, paper Sec. 2.2). For pose `i` of a batch of B, a random flip /
quarter turn is applied to its RGB frame and its depth together; then each of two variants is, on its
own, the depth map (probability `p_depth`) or the RGB frame, with its own augmentation:

    RGB:    brightness / contrast / gamma -> gaussian blur -> elastic warp -> coarse dropout (mean fill)
            -> rgb_to_input
    depth:  random scale -> gaussian blur -> elastic warp (both as normalised convolution, holes kept)
            -> coarse dropout (0 = no surface) -> depth_to_input

(see `train/augment.py`). The shared flip keeps the two variants' patch grids aligned, up to the
elastic warp's few pixels, which is less than a patch. `depth_to_input` divides by a per-image
quantile of 1/d, so the depth scale does not change the input; it is drawn so that a future input
mapping that is not invariant would be trained for scale too. Both variants (2B images) go through the
shared encoder in one forward pass (the Siamese encoder is one network).

Loss, with `info_nce(a, b, T) = ½ [CE(S, I) + CE(Sᵀ, I)]`, `S_ij = cos(a_i, b_j) / T` (positives on
the diagonal, the other rows the negatives):

    L = info_nce(g(mean_p f_A), g(mean_p f_B), T) + dense_weight * info_nce(h(f_A[c]), h(f_B[c]), T)

`f_A, f_B`: (B, D, h, w) patch features of the two variants; `g`, `h`: projection heads
(Linear-GELU-Linear to `proj_dim`), used in training only; `c`: `dense_samples` random cells per pose,
the same cells in both variants, so the dense term's negatives are the other sampled cells of the same
image (its neighbours: it teaches where in the view a patch is) and of the other poses. The global
term pools the patch tokens rather than taking the CLS token, since the patch features are what the
pose network compares (`F_I` against `F_d`); pooling puts the cross-modal constraint on them, and
leaves a DINOv3 checkpoint's CLS token as it was. Reported metric: `top1`, the fraction of poses whose
nearest neighbour in the other variant's global embeddings is their own (mean of both directions;
chance is 1/B).

Validation batches (no generator) compare the plain RGB frame with the plain rendered depth, the
cross-modal match the pose network needs, with the dense cells drawn from a fixed seed; the best
epoch is the one with the lowest validation loss.

Recipe: the paper fine-tunes DINOv3 ViT-S/16 at 224 px with AdamW at 1e-4 and OneCycleLR for 300
epochs (`--preset vits16 --size 224 --init dinov3_vits16_pretrain_lvd1689m-*.pth --lr 1e-4 --epochs
300`; the loop's warm-up + cosine stands in for OneCycle). The CLI's default is a CPU preset from
scratch: the "cpu" encoder (1.8 M parameters, 16 x 16 patches at 128 px), batch 32, AdamW at 3e-4
(a small ViT from scratch tolerates a higher rate than fine-tuning), weight decay 0.05, 100 warm-up
steps, 5 epochs. One step (64 images through the encoder) takes about 1.7 s on one CPU thread with
bf16 autocast, 0.15 s of it augmentation, so an epoch of 14k views takes about 12 min.

Run folder (see `train/loop.py`) plus `encoder.pt` (the best epoch's encoder without the heads, in
float16, the file `models.encoder.load_encoder(path)` reads; copy it to `bronchopt/weights/` to ship
it) and `encoder.json` (how it was made: data, settings, initial weights, epochs, losses, training
time, parameter count).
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
from bronchopt.losses.infonce import info_nce, retrieval_accuracy
from bronchopt.images import depth_to_input, rgb_to_input
from bronchopt.models.encoder import ENCODER_PRESETS, BronchoEncoder, EncoderConfig, load_dinov3, load_encoder, save_encoder
from bronchopt.train import augment
from bronchopt.train.cli import add_data_arguments, add_loop_arguments, loop_config
from bronchopt.train.data import DepthViews, dataset_jsons, split_train_val, views_run_config
from bronchopt.train.loop import StepOutput, Task, TrainConfig, best_export_meta, distributed, fit, on_main

__all__ = [
    "EncoderTaskConfig",
    "ContrastiveViews",
    "ContrastiveOutput",
    "ContrastiveEncoder",
    "EncoderTask",
    "train_encoder",
    "add_train_encoder_parser",
    "DEFAULT_TRAIN",
]

EXPORT = "encoder.pt"
META = "encoder.json"
DEFAULT_EPOCHS = 5
# The CLI's default loop settings (the "cpu" preset from scratch; see the module docstring).
DEFAULT_TRAIN = TrainConfig(epochs=DEFAULT_EPOCHS, batch_size=32, lr=3e-4, weight_decay=0.05, warmup_steps=100)


@dataclass(frozen=True)
class EncoderTaskConfig:
    """Settings of the encoder task (saved in config.json with the loop's `TrainConfig`).

    Attributes:
        encoder: architecture of the encoder (`EncoderConfig.preset("cpu")` or `("vits16")`, or any other).
        size: side (px) the views are resized to; a multiple of the encoder's patch size.
        temperature: InfoNCE temperature T of both terms.
        proj_dim: output width of the projection heads.
        p_depth: probability that a variant is the depth map rather than the RGB frame.
        dense_weight: weight of the dense (per-cell) term; 0 = global term only.
        dense_samples: cells per pose in the dense term (all cells if the grid has fewer).
        init_views: also use the views at the initial poses of train-mode datasets.
        augment: augment training batches (the flip / turn and the per-variant augmentations).
        gain_range, contrast_range, gamma_range: RGB jitter, log-uniform per variant.
        blur_sigma_max: gaussian blur sigma (px at `size`) uniform in [0, this], RGB and depth.
        elastic_amplitude: elastic warp: displacement std (px at `size`) on a `elastic_grid` lattice.
        elastic_grid: lattice points per side of the elastic warp.
        dropout_boxes: coarse dropout: up to this many rectangles per variant.
        dropout_size: coarse dropout: rectangle side as a fraction of the image side, uniform.
        depth_scale_range: depth variants are multiplied by a log-uniform factor in this range.
    """

    encoder: EncoderConfig = field(default_factory=lambda: EncoderConfig.preset("cpu"))
    size: int = 128
    temperature: float = 0.1
    proj_dim: int = 128
    p_depth: float = 0.5
    dense_weight: float = 0.5
    dense_samples: int = 16
    init_views: bool = True
    augment: bool = True
    gain_range: tuple[float, float] = (0.7, 1.3)
    contrast_range: tuple[float, float] = (0.7, 1.3)
    gamma_range: tuple[float, float] = (0.75, 1.33)
    blur_sigma_max: float = 1.5
    elastic_amplitude: float = 2.0
    elastic_grid: int = 4
    dropout_boxes: int = 3
    dropout_size: tuple[float, float] = (0.1, 0.25)
    depth_scale_range: tuple[float, float] = (0.5, 2.0)

    def __post_init__(self) -> None:
        p = self.encoder.patch_size
        if self.size < p or self.size % p:
            raise InputError(f"The size must be a positive multiple of the encoder's patch size {p}, got {self.size}.")
        if not self.temperature > 0 or self.proj_dim < 1 or self.dense_samples < 1:
            raise InputError("The temperature must be positive, and proj_dim and dense_samples at least 1.")
        if not 0.0 <= self.p_depth <= 1.0 or self.dense_weight < 0:
            raise InputError(f"p_depth must be in [0, 1] and dense_weight not negative, got {self.p_depth} "
                             f"and {self.dense_weight}.")
        for name in ("gain_range", "contrast_range", "gamma_range", "depth_scale_range"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise InputError(f"{name} must be (lo, hi) with 0 < lo <= hi, got {(lo, hi)}.")
        if self.blur_sigma_max < 0 or self.elastic_amplitude < 0 or self.elastic_grid < 2 or self.dropout_boxes < 0:
            raise InputError("blur_sigma_max, elastic_amplitude and dropout_boxes must not be negative, and "
                             "elastic_grid must be at least 2.")
        if not 0 < self.dropout_size[0] <= self.dropout_size[1] <= 1:
            raise InputError(f"dropout_size must be (lo, hi) with 0 < lo <= hi <= 1, got {self.dropout_size}.")

    def to_dict(self) -> dict:
        return asdict(self)



# --- data ------------------------------------------------------------------------------------------

class ContrastiveViews(DepthViews):
    """Every pose's RGB frame and rendered depth of some dataset folders, resized to `size`, cached in
    memory (uint8 RGB, float16 depth): the views and the resizing of `train.data.DepthViews`.

    Each item: rgb (3, S, S) float32 in [0, 1]; depth (S, S) float32 mm, 0 = no surface.

    Args:
        datasets: loaded dataset folders.
        size: output side in px.
        init_views: include the initial-pose views of train-mode datasets.
        cases: per dataset, the case names to use (None = all).
    """


# --- the model -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ContrastiveOutput:
    """Result of `ContrastiveEncoder.forward` on N images.

    Attributes:
        features: (N, D, h, w) the encoder's patch features.
        global_embedding: (N, P) projection of the mean patch feature.
        dense_embedding: (N, K, P) projections of the patch features at the requested cells.
    """

    features: torch.Tensor
    global_embedding: torch.Tensor
    dense_embedding: torch.Tensor


def _projection(dim: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, out))


class ContrastiveEncoder(nn.Module):
    """A `BronchoEncoder` (`.encoder`, what is exported) with the global and dense projection heads
    that only training uses.

    Args:
        config: the encoder's architecture.
        proj_dim: output width P of both heads.
    """

    def __init__(self, config: EncoderConfig, proj_dim: int = 128) -> None:
        super().__init__()
        self.encoder = BronchoEncoder(config)
        self.head = _projection(config.dim, proj_dim)
        self.dense_head = _projection(config.dim, proj_dim)

    def forward(self, x: torch.Tensor, cells: torch.Tensor) -> ContrastiveOutput:
        """x: (N, 3, H, W) normalised input (`rgb_to_input` / `depth_to_input`); cells: (N, K) int64
        indices into the row-major (H/p) x (W/p) patch grid -> `ContrastiveOutput`."""
        features = self.encoder(x).features
        tokens = features.flatten(2).transpose(1, 2)  # (N, h*w, D)
        picked = torch.gather(tokens, 1, cells[..., None].expand(-1, -1, tokens.shape[-1]))
        return ContrastiveOutput(features=features, global_embedding=self.head(tokens.mean(dim=1)),
                                 dense_embedding=self.dense_head(picked))


# --- the task --------------------------------------------------------------------------------------

class EncoderTask(Task):
    """InfoNCE loss of a `ContrastiveEncoder` on a batch {rgb (B, 3, S, S), depth (B, S, S) mm}."""

    VAL_CELL_SEED = 0

    def __init__(self, config: EncoderTaskConfig) -> None:
        self.config = config

    def loss(self, model: nn.Module, batch: dict, generator: torch.Generator | None) -> StepOutput:
        c = self.config
        rgb, depth = batch["rgb"], batch["depth"]
        B, S = rgb.shape[0], rgb.shape[-1]
        with torch.autocast(rgb.device.type, enabled=False):
            if generator is None:
                x = torch.cat([rgb_to_input(rgb), depth_to_input(depth)])
            elif c.augment:
                x = self.views(rgb, depth, generator)
            else:
                x = self.plain_views(rgb, depth, generator)
        cells_gen = generator if generator is not None else torch.Generator().manual_seed(self.VAL_CELL_SEED)
        n_cells = (S // c.encoder.patch_size) ** 2
        k = min(c.dense_samples, n_cells)
        cells = torch.rand(B, n_cells, generator=cells_gen).argsort(dim=1)[:, :k].to(rgb.device)
        out = model(x, cells.repeat(2, 1))
        g_a, g_b = out.global_embedding.chunk(2)
        d_a, d_b = (e.reshape(B * k, -1) for e in out.dense_embedding.chunk(2))
        global_loss = info_nce(g_a, g_b, c.temperature)
        dense_loss = info_nce(d_a, d_b, c.temperature)
        loss = global_loss + c.dense_weight * dense_loss
        return StepOutput(loss=loss, metrics={"global": float(global_loss.detach()),
                                              "dense": float(dense_loss.detach()),
                                              "top1": retrieval_accuracy(g_a, g_b)})

    def _modalities(self, B: int, generator: torch.Generator) -> torch.Tensor:
        """(2B,) bool: variant j is a depth map (variants 0..B-1 are the first of each pose, B..2B-1 the second)."""
        return torch.rand(2 * B, generator=generator) < self.config.p_depth

    def plain_views(self, rgb: torch.Tensor, depth: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """The two variants of every pose without augmentation: (2B, 3, S, S) encoder input."""
        is_depth = self._modalities(rgb.shape[0], generator).to(rgb.device)[:, None, None, None]
        return torch.where(is_depth, depth_to_input(depth.repeat(2, 1, 1)), rgb_to_input(rgb.repeat(2, 1, 1, 1)))

    def views(self, rgb: torch.Tensor, depth: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """The two augmented variants of every pose: (2B, 3, S, S) encoder input, rows i and B + i being
        pose i's (see the module docstring). Draws from `generator`; the inputs are not edited."""
        B = rgb.shape[0]
        rgb, depth = augment.random_dihedral(rgb, depth, generator=generator)
        is_depth = self._modalities(B, generator)
        rgb_rows = (~is_depth).nonzero()[:, 0]
        depth_rows = is_depth.nonzero()[:, 0]
        x = rgb.new_empty(2 * B, 3, *rgb.shape[-2:])
        if len(rgb_rows):
            src = rgb.repeat(2, 1, 1, 1)[rgb_rows.to(rgb.device)]
            x[rgb_rows.to(rgb.device)] = rgb_to_input(self.augment_rgb(src, generator))
        if len(depth_rows):
            src = depth.repeat(2, 1, 1)[depth_rows.to(rgb.device)]
            x[depth_rows.to(rgb.device)] = depth_to_input(self.augment_depth(src, generator))
        return x

    def augment_rgb(self, rgb: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """(N, 3, S, S) in [0, 1] -> jittered, blurred, warped, with dropout; (N, 3, S, S) in [0, 1]."""
        c = self.config
        x = augment.photometric_jitter(rgb, generator, c.gain_range, c.contrast_range, c.gamma_range)
        x = augment.gaussian_blur(x, generator, c.blur_sigma_max)
        x = augment.elastic_deform(x, generator, c.elastic_amplitude, c.elastic_grid)
        x = augment.coarse_dropout(x, generator, c.dropout_boxes, c.dropout_size, fill="mean")
        return x.clamp(0.0, 1.0)

    def augment_depth(self, depth: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """(N, S, S) mm, 0 = no surface -> scaled, blurred, warped, with dropout; (N, S, S), holes kept at 0."""
        c = self.config
        lo, hi = c.depth_scale_range
        scale = torch.exp(math.log(lo) + torch.rand(depth.shape[0], generator=generator) * math.log(hi / lo))
        d = depth * scale.to(depth.device)[:, None, None]
        d = augment.filter_depth(d, lambda t: augment.gaussian_blur(t, generator, c.blur_sigma_max))
        d = augment.filter_depth(d, lambda t: augment.elastic_deform(t, generator, c.elastic_amplitude,
                                                                     c.elastic_grid))
        return augment.coarse_dropout(d[:, None], generator, c.dropout_boxes, c.dropout_size, fill=0.0)[:, 0]


# --- the run ---------------------------------------------------------------------------------------

def _load_init(encoder: BronchoEncoder, path: Path) -> None:
    """Load `path` into `encoder` in place: an `encoder.pt` (`save_encoder`) of the same architecture, or
    an official DINOv3 backbone checkpoint (`load_dinov3`)."""
    if not path.is_file():
        raise InputError(f"{path}: no such initial-weights file (--init).")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # torch raises many types; load_dinov3 below reports the unreadable file
        payload = None
    if not (isinstance(payload, dict) and "format" in payload):
        load_dinov3(encoder, path)
        return
    loaded = load_encoder(path)
    if loaded.config != encoder.config:
        raise InputError(f"{path}: that encoder's architecture ({asdict(loaded.config)}) is not the one being "
                         f"trained ({asdict(encoder.config)}); choose the matching --preset.")
    encoder.load_state_dict(loaded.state_dict())


def train_encoder(
    data: Sequence[str | Path],
    out: str | Path,
    val: Sequence[str | Path] | None = None,
    train_config: TrainConfig = DEFAULT_TRAIN,
    task_config: EncoderTaskConfig = EncoderTaskConfig(),
    init: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    stop_after_steps: int | None = None,
) -> dict:
    """Train a `BronchoEncoder` with InfoNCE; write the run folder and `<out>/encoder.pt`; return
    encoder.json's content ({} when `stop_after_steps` stopped the run before its last epoch).

    Args:
        data: training dataset folders (`bronchopt make-dataset`, phantoms only).
        out: run folder (new or empty, unless `resume`).
        val: validation dataset folders; None = hold out the last case of the last `data` folder when
            the data have at least two cases, else no validation (the last epoch is exported).
        train_config, task_config: the loop's and the task's settings.
        init: initial encoder weights: an official DINOv3 checkpoint (architecture "vits16") or an
            `encoder.pt`; None = from scratch. Not read on resume (the checkpoint has the weights).
        resume: continue the run in `out` (same settings, data and init).
        progress: progress bar.
        stop_after_steps: stop after this many steps in this call (see `fit`); nothing is exported
            until the last epoch has finished.
    Raises:
        InputError: a folder that is not a finished dataset, no training view, a batch of fewer than 2
            poses, initial weights that do not fit, or a run folder that holds another run.
    """
    if not data:
        raise InputError("Give at least one training dataset folder with --data.")
    if train_config.batch_size < 2:
        raise InputError("InfoNCE needs at least 2 poses per batch; use --batch 2 or more.")
    train_sets, train_cases, val_sets, val_cases = split_train_val(data, val)
    size = task_config.size
    train_views = ContrastiveViews(train_sets, size, task_config.init_views, train_cases)
    val_views = ContrastiveViews(val_sets, size, task_config.init_views, val_cases) if val_sets else None
    if not len(train_views):
        raise InputError("The training datasets hold no frame.")
    init_path = None if init is None else Path(init).resolve()
    config = views_run_config("encoder", asdict(train_config), task_config.to_dict(), init_path, train_sets,
                              train_cases, val_sets, val_cases, (len(train_views), len(val_views) if val_views else 0))
    torch.manual_seed(train_config.seed)
    model = ContrastiveEncoder(task_config.encoder, task_config.proj_dim)
    if init_path is not None and not resume:
        _load_init(model.encoder, init_path)
    history = fit(model, EncoderTask(task_config), train_views, val_views, train_config, out, config,
                  resume=resume, progress=progress, stop_after_steps=stop_after_steps, desc="train encoder",
                  weights=[] if init_path is None else [init_path], datasets=dataset_jsons(train_sets, val_sets))
    if len(history.epochs) < train_config.epochs:
        return {}
    meta = best_export_meta(model, out, history, train_config, config, "bronchopt-encoder-meta/1",
                            counted=model.encoder)

    def export() -> None:
        save_encoder(model.encoder.cpu(), Path(out) / EXPORT,
                     meta={k: meta[k] for k in ("parameters", "best_epoch", "train_seconds")} | {"init": config["init"]})
        fileio.write_json(Path(out) / META, meta)

    on_main(export)
    return meta


# --- command line ----------------------------------------------------------------------------------

def add_train_encoder_parser(subparsers) -> argparse.ArgumentParser:
    """Register `encoder` on the subparsers of `bronchopt train`."""
    t = EncoderTaskConfig()
    p = subparsers.add_parser("encoder", help="Broncho Encoder (InfoNCE between RGB and depth views of a pose)",
                              description="Train (or fine-tune) the Broncho Encoder on phantom datasets; writes "
                                          "RUN_DIR with checkpoint.pt (resumable), config.json, loss.png and "
                                          "encoder.pt.")
    add_data_arguments(p)
    add_loop_arguments(p, DEFAULT_TRAIN, "views")
    p.add_argument("--preset", choices=tuple(ENCODER_PRESETS), default="cpu",
                   help="encoder architecture: cpu (1.8 M parameters, patch 8) or vits16 (DINOv3 ViT-S/16) "
                        "(default cpu)")
    p.add_argument("--init", type=Path, metavar="FILE",
                   help="initial weights: an official DINOv3 ViT-S/16 checkpoint (with --preset vits16) or an "
                        "encoder.pt (default: from scratch)")
    p.add_argument("--size", type=int, default=t.size,
                   help=f"side the encoder sees, a multiple of the patch size (default {t.size})")
    p.add_argument("--temperature", type=float, default=t.temperature,
                   help=f"InfoNCE temperature (default {t.temperature})")
    p.set_defaults(func=run_train_encoder)
    return p


def run_train_encoder(args: argparse.Namespace) -> None:
    task_config = EncoderTaskConfig(encoder=EncoderConfig.preset(args.preset), size=args.size,
                                    temperature=args.temperature)
    train_config = loop_config(args, DEFAULT_TRAIN)
    meta = train_encoder(args.data, args.out, val=args.val, train_config=train_config, task_config=task_config,
                         init=args.init, resume=args.resume)
    if distributed()[0] != 0:  # rank 0 reports
        return
    best = meta["best"]
    val = (f", validation loss {best['val_loss']:.4f} (RGB-depth top-1 {best['val_top1']:.2f})"
           if best.get("val_loss") is not None else "")
    print(f"trained {meta['parameters']} encoder parameters in {meta['train_seconds']:.0f} s; best epoch "
          f"{meta['best_epoch']}{val} -> {Path(args.out) / EXPORT} (config.json, loss.png beside it)")
