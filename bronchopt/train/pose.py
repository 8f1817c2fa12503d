"""Train the pose-optimisation network (`bronchopt train pose`; PoseOpt in `models/pose_net.py`, the
MLP ablation in `models/pose_mlp.py`).

Data: train-mode dataset folders of procedural phantoms (`bronchopt make-dataset --mode train`): per
pair the frame at the true pose, the depth rendered at the initial pose (`depths_init/`), both poses.
The encoder (a `bronchopt train encoder` export, or a random one for the "not fine-tuned" ablation
without DINOv3 weights) is frozen: its features of the frame and of the initial-pose depth are computed
once, at `size x size`, and cached in float16 (about 200 KB per pair with the "cpu" encoder), so a
training step runs only the pose network, the warp and the render loss. Frozen features rule out
image augmentation; the encoder's own training (InfoNCE with photometric, blur, elastic and dropout
augmentation) is what makes them robust.

Loss (DESIGN §5, paper Sec. 2.3), over the `N = steps` poses `T_i` of `iterate_features`, each step
detached from the previous one (RAFT):

    L = sum_i 0.6^(N - i) [ L_pose(T_i) + lambda_r (1 - MS-SSIM(norm d(T_i), norm d(T_gt))) ]

`L_pose`: translation direction + rotation geodesic + translation magnitude (`losses/pose.py`,
paper weights); `d(T)`: the case mesh's differentiable depth (`DepthRenderer`) at `render_size` px, so
the render term pulls the pose through the depth's exact pose derivative; `d(T_gt)` is rendered once
per pair at dataset build. `render_size = 0` drops the render term.

**Standing still** (`still_share`): a head trained only on perturbed starts never sees a start at the
truth, so at an already-refined pose it still takes a step of the size it learned. With `still_share
> 0` a share of the training pairs is added again as "still" copies: `T_init := T_gt` and `depth_init :=`
the true depth of the frame (the dataset's `depths/`), so the loss asks for a zero step; a share
`still_jitter` of those copies starts instead a tiny perturbation away (uniform per axis within
`still_trans_mm` / `still_rot_rad`, like a refiner's output), its depth cast with the case's
`Raycaster` at build. Validation pairs get no copies (their figures stay comparable between runs).

Run folder (see `train/loop.py`) plus `pose_net.pt` (the best epoch's weights in float16, read by
`models.pose_head.load_pose_head`; copy it to `bronchopt/weights/` to ship it) and `pose_net.json` (how
it was made).
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset
from tqdm import tqdm

from bronchopt import fileio
from bronchopt.config import check_literals
from bronchopt.dataset.reader import BenchmarkDataset
from bronchopt.dataset.sampling import apply_perturbation
from bronchopt.errors import InputError
from bronchopt.geometry.camera import Camera
from bronchopt.geometry.se3 import rotation_angle, translation_distance

from bronchopt.images import depth_to_input, resize_depth, resize_frame, rgb_to_input, uint8_to_float
from bronchopt.models.encoder import BronchoEncoder, EncoderConfig, load_encoder
from bronchopt.models.pose_mlp import PoseMLP, PoseMLPConfig
from bronchopt.models.pose_head import save_pose_head
from bronchopt.models.pose_net import FeatureLoop, PoseNet, PoseNetConfig
from bronchopt.render.diff import DepthRenderer
from bronchopt.render.raycast import Raycaster
from bronchopt.train.cli import add_data_arguments, add_loop_arguments, loop_config
from bronchopt.train.data import data_summary, dataset_jsons, split_train_val
from bronchopt.train.loop import StepOutput, Task, TrainConfig, best_export_meta, distributed, fit, on_main
from bronchopt.losses.pose import PoseLossConfig, pose_sequence_loss

__all__ = ["PoseTaskConfig", "PoseFeaturePairs", "PoseTask", "train_pose", "add_train_pose_parser", "EXPORT",
           "encode_pairs"]

EXPORT = "pose_net.pt"
DEFAULT_EPOCHS = 8


@dataclass(frozen=True)
class PoseTaskConfig:
    """Settings of the pose task (saved in config.json with the loop's `TrainConfig`).

    Attributes:
        head: "poseopt" (`PoseNet`) or "mlp" (`PoseMLP`, the ablation).
        net: PoseNet architecture (head "poseopt"); `feature_dim` must match the encoder.
        mlp: PoseMLP architecture (head "mlp").
        size: side of the frames the encoder sees (a multiple of its patch size).
        render_size: side of the depth maps of the render loss (0: no render term).
        loss: the pose loss weights (paper values).
        max_pairs_per_case: use at most this many pairs of each case (0: all), spread evenly.
        still_share: add this share of the training pairs again as "still" copies that start at (or,
            for `still_jitter` of them, a tiny perturbation from) the true pose (0: none; see the
            module docstring).
        still_jitter: share of the still copies perturbed by at most `still_trans_mm` (mm, per axis)
            and `still_rot_rad` (rad, per axis) instead of starting exactly at the truth.
    """

    head: Literal["poseopt", "mlp"] = "poseopt"
    net: PoseNetConfig = field(default_factory=lambda: PoseNetConfig.preset("cpu"))
    mlp: PoseMLPConfig = field(default_factory=lambda: PoseMLPConfig.preset("cpu"))
    size: int = 128
    render_size: int = 48
    loss: PoseLossConfig = field(default_factory=PoseLossConfig)
    max_pairs_per_case: int = 0
    still_share: float = 0.0
    still_jitter: float = 0.5
    still_trans_mm: float = 0.3
    still_rot_rad: float = 0.015

    def __post_init__(self) -> None:
        check_literals(self)
        if self.size < 8 or self.render_size < 0 or self.max_pairs_per_case < 0:
            raise InputError("size must be >= 8, render_size and max_pairs_per_case >= 0.")
        if not (0.0 <= self.still_share <= 1.0 and 0.0 <= self.still_jitter <= 1.0):
            raise InputError("still_share and still_jitter must lie in [0, 1].")
        if self.still_trans_mm < 0 or self.still_rot_rad < 0:
            raise InputError("still_trans_mm and still_rot_rad must be >= 0.")
        if 0 < self.render_size <= 32:
            raise InputError(f"render_size must be 0 (no render loss) or above 32 px for 5-level MS-SSIM, got "
                             f"{self.render_size}.")

    def build(self) -> nn.Module:
        """A freshly initialised pose head."""
        return PoseNet(self.net) if self.head == "poseopt" else PoseMLP(self.mlp)

    def to_dict(self) -> dict:
        return asdict(self)


# --- data ------------------------------------------------------------------------------------------

@torch.no_grad()
def encode_pairs(encoder: BronchoEncoder, rgb: torch.Tensor, depth: torch.Tensor, batch: int = 32
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Features `(N, D, h, w)` float16 of frames `rgb (N, 3, S, S)` in [0, 1] and of depth maps
    `depth (N, S, S)` mm, in batches, by the frozen `encoder`."""
    F_I, F_d = [], []
    for i in range(0, len(rgb), batch):
        F_I.append(encoder(rgb_to_input(rgb[i:i + batch].float())).features.half())
        F_d.append(encoder(depth_to_input(depth[i:i + batch].float())).features.half())
    return torch.cat(F_I), torch.cat(F_d)


class PoseFeaturePairs(Dataset):
    """The pairs of train-mode dataset folders with frozen-encoder features, cached in memory.

    Each item: F_I, F_d (D, h, w) float16 features of the frame and of the initial-pose depth;
    depth_init (S, S) mm; depth_gt (R, R) mm at the true pose (R = `render_size`, absent when 0);
    T_gt, T_init (4, 4) float64; case (int, an index into `renderers`).

    With `still` (a `PoseTaskConfig` with `still_share > 0`) the dataset pairs are followed by their
    still copies (module docstring); `self.still` (N,) bool marks them, `self.pairs[i]` is the source
    pair of item i.

    Args:
        datasets, cases: the folders and, per folder, the case names to use (None = all).
        encoder: the frozen encoder (eval mode).
        size, render_size, max_pairs_per_case: as in `PoseTaskConfig`.
        progress: progress bar while encoding.
        still: settings of the still copies (None: none); `seed` seeds which pairs and perturbations.
    """

    def __init__(self, datasets: Sequence[BenchmarkDataset], cases: Sequence[Sequence[str] | None],
                 encoder: BronchoEncoder, size: int, render_size: int, max_pairs_per_case: int = 0,
                 progress: bool = True, still: "PoseTaskConfig | None" = None, seed: int = 0) -> None:
        self.size, self.render_size = size, render_size
        self.renderers: list[DepthRenderer] = []
        self.camera: Camera | None = None
        items: list[tuple[BenchmarkDataset, str, object]] = []
        for ds, keep in zip(datasets, cases):
            if ds.mode != "train":
                raise InputError(f"{ds.root}: a benchmark-mode dataset has no initial-pose views; make the "
                                 "training data with `bronchopt make-dataset --mode train`.")
            for name, case in ds.cases.items():
                if keep is not None and name not in keep:
                    continue
                if self.camera is None:
                    self.camera = case.camera
                elif case.camera != self.camera:
                    raise InputError(f"{ds.root}/{name}: all training cases must share one camera.")
                pairs = case.pairs
                if max_pairs_per_case and len(pairs) > max_pairs_per_case:
                    pairs = [pairs[i] for i in np.linspace(0, len(pairs) - 1, max_pairs_per_case).round().astype(int)]
                items += [(ds, name, p) for p in pairs]
        rng = np.random.default_rng(seed)
        n_data = len(items)
        n_still = int(round(still.still_share * n_data)) if still is not None else 0
        still_of = np.sort(rng.choice(n_data, n_still, replace=False)) if n_still else np.zeros(0, dtype=int)
        jittered = rng.random(n_still) < (still.still_jitter if still is not None else 0.0)
        self.pairs = items + [items[j] for j in still_of]
        n = len(self.pairs)
        self.still = torch.zeros(n, dtype=torch.bool)
        self.still[n_data:] = True
        rgb = torch.zeros(n, 3, size, size, dtype=torch.uint8)
        self.depth_init = torch.zeros(n, size, size, dtype=torch.float16)
        self.T_gt = torch.zeros(n, 4, 4, dtype=torch.float64)
        self.T_init = torch.zeros(n, 4, 4, dtype=torch.float64)
        self.case = torch.zeros(n, dtype=torch.int64)
        keys: dict[tuple[str, str], int] = {}
        for i, (ds, name, p) in enumerate(tqdm(self.pairs, desc="load pairs", disable=not progress, leave=False)):
            case = ds.cases[name]
            key = (str(ds.root), name)
            if key not in keys:
                keys[key] = len(self.renderers)
                self.renderers.append(DepthRenderer(Raycaster.from_mesh(case.anatomy().mesh, robust=False)))
            self.case[i] = keys[key]
            T_gt = np.array(case.poses[p.frame_id], dtype=np.float64)
            self.T_gt[i] = torch.tensor(T_gt)
            if i >= n_data and jittered[i - n_data]:  # a tiny perturbation of the truth, its depth cast now
                omega = rng.uniform(-still.still_rot_rad, still.still_rot_rad, 3)
                dt = rng.uniform(-still.still_trans_mm, still.still_trans_mm, 3)
                T_init = apply_perturbation(T_gt, omega, dt)
                depth = self.renderers[keys[key]].raycaster.cast(T_init, case.camera).depth[0]
            elif i >= n_data:  # exactly at the truth: the frame's own depth
                T_init, depth = T_gt, torch.from_numpy(case.depth(p.frame_id))
            else:
                T_init = np.array(p.T_init, dtype=np.float64)
                depth = torch.from_numpy(case.init_depth(p.pair_id))
            rgb[i] = resize_frame(case.image(p.frame_id), size)
            self.depth_init[i] = resize_depth(depth, size).half()
            self.T_init[i] = torch.tensor(T_init)
        self.F_I, self.F_d = encode_pairs(encoder, uint8_to_float(rgb), self.depth_init.float())
        self.depth_gt = None
        if render_size:
            self.depth_gt = torch.zeros(n, render_size, render_size, dtype=torch.float16)
            cam = self.render_camera
            for c, renderer in enumerate(self.renderers):
                idx = torch.nonzero(self.case == c).squeeze(1)
                for j in range(0, len(idx), 256):
                    sel = idx[j:j + 256]
                    with torch.no_grad():
                        self.depth_gt[sel] = renderer(self.T_gt[sel].float(), cam).depth.half()

    @property
    def feature_camera(self) -> Camera:
        """The camera of the `size x size` frames the features come from."""
        return self.camera.resized(self.size, self.size)

    @property
    def render_camera(self) -> Camera:
        return self.camera.resized(self.render_size, self.render_size)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, i: int) -> dict:
        item = {"F_I": self.F_I[i], "F_d": self.F_d[i], "depth_init": self.depth_init[i].float(),
                "T_gt": self.T_gt[i], "T_init": self.T_init[i], "case": self.case[i]}
        if self.depth_gt is not None:
            item["depth_gt"] = self.depth_gt[i].float()
        return item


# --- the task --------------------------------------------------------------------------------------

class PoseTask(Task):
    """Loss of a pose head on a batch of `PoseFeaturePairs` items (see the module docstring). The model
    is the head's `FeatureLoop` (or its DDP wrapper): calling it runs the whole refinement loop.

    Args:
        config: the task settings.
        feature_camera: intrinsics of the `size x size` frames.
        renderers: the cases' differentiable renderers, indexed by the items' `case`.
        render_camera: intrinsics of the render loss's maps.
    """

    def __init__(self, config: PoseTaskConfig, feature_camera: Camera, renderers: Sequence[DepthRenderer],
                 render_camera: Camera | None) -> None:
        self.config = config
        self.camera = feature_camera
        self.renderers = list(renderers)
        self.render_camera = render_camera

    def loss(self, model: nn.Module, batch: dict, generator: torch.Generator | None) -> StepOutput:
        T_gt, T_init = batch["T_gt"], batch["T_init"]
        it = model(batch["F_I"].float(), batch["F_d"].float(), batch["depth_init"], T_init, self.camera)
        depth_pred = depth_true = None
        if self.config.render_size and "depth_gt" in batch:
            depth_pred = self._render(it.poses, batch["case"])
            depth_true = batch["depth_gt"]
        seq = pose_sequence_loss(it.poses, T_gt, T_init, depth_pred, depth_true, self.config.loss)
        with torch.no_grad():
            T = it.poses[-1]
            metrics = {"trans_mm": float(translation_distance(T, T_gt).mean()),
                       "rot_rad": float(rotation_angle(T[:, :3, :3], T_gt[:, :3, :3]).mean()),
                       "init_trans_mm": float(translation_distance(T_init, T_gt).mean())}
            last = seq.steps[-1]
            if last.render is not None:
                metrics["render"] = float(last.render.mean())
        return StepOutput(loss=seq.loss, metrics=metrics)

    def _render(self, poses: torch.Tensor, case: torch.Tensor) -> torch.Tensor:
        """Differentiable depth `(N, B, R, R)` at every step's poses `(N, B, 4, 4)`, per case's mesh."""
        N, B = poses.shape[:2]
        R = self.render_camera
        flat = poses.reshape(N * B, 4, 4)
        case_nb = case.repeat(N)
        order, depths = [], []
        for c in torch.unique(case_nb).tolist():
            idx = torch.nonzero(case_nb == c).squeeze(1)
            order.append(idx)
            depths.append(self.renderers[c](flat[idx].float(), R).depth.float())
        depth = torch.cat(depths)[torch.argsort(torch.cat(order))]
        return depth.reshape(N, B, R.height, R.width)


# --- the run ---------------------------------------------------------------------------------------

def _encoder(path: str | Path | None, preset: str, seed: int) -> tuple[BronchoEncoder, dict]:
    """The frozen encoder: from an `encoder.pt`, or a seeded random one (the "not fine-tuned" ablation
    when no pretrained weights exist)."""
    if path is not None:
        enc = load_encoder(path)
        info = {"encoder": str(Path(path).resolve()), "encoder_config": asdict(enc.config)}
    else:
        torch.manual_seed(seed)
        enc = BronchoEncoder(EncoderConfig.preset(preset))
        info = {"encoder": f"random ({preset}, seed {seed})", "encoder_config": asdict(enc.config)}
    for p in enc.parameters():
        p.requires_grad_(False)
    return enc.eval(), info


def train_pose(
    data: Sequence[str | Path],
    out: str | Path,
    encoder: str | Path | None,
    val: Sequence[str | Path] | None = None,
    train_config: TrainConfig = TrainConfig(),
    task_config: PoseTaskConfig = PoseTaskConfig(),
    encoder_preset: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    stop_after_steps: int | None = None,
) -> dict:
    """Train a pose head on a frozen encoder; write the run folder and `<out>/pose_net.pt`; return
    pose_net.json's content ({} until the last epoch has run).

    Args:
        data: training dataset folders (train mode, phantoms only).
        out: run folder (new or empty, unless `resume`).
        encoder: an `encoder.pt` (`bronchopt train encoder`); None = a random encoder of
            `encoder_preset` (the ablation without fine-tuning).
        val: validation folders; None = hold out the last case (see `train.data.split_train_val`).
        train_config, task_config: the loop's and the task's settings.
    Raises:
        InputError: bad folders or settings, a benchmark-mode folder, or encoder features whose width
            does not match the head's `feature_dim`.
    """
    train_sets, train_cases, val_sets, val_cases = split_train_val(data, val)
    enc, enc_info = _encoder(encoder, encoder_preset, train_config.seed)
    feature_dim = task_config.net.feature_dim if task_config.head == "poseopt" else task_config.mlp.feature_dim
    if enc.config.dim != feature_dim:
        raise InputError(f"The encoder gives {enc.config.dim}-channel features but the pose head expects "
                         f"{feature_dim}.")
    if task_config.size % enc.config.patch_size:
        raise InputError(f"size {task_config.size} is not a multiple of the encoder's patch size "
                         f"{enc.config.patch_size}.")
    args = (enc, task_config.size, task_config.render_size, task_config.max_pairs_per_case, progress)
    threads = torch.get_num_threads()
    torch.set_num_threads(train_config.threads)  # encoding the features; `fit` sets its own
    try:
        train_pairs = PoseFeaturePairs(train_sets, train_cases, *args, still=task_config, seed=train_config.seed)
        val_pairs = PoseFeaturePairs(val_sets, val_cases, *args) if val_sets else None
    finally:
        torch.set_num_threads(threads)
    if not len(train_pairs):
        raise InputError("The training datasets hold no pair.")
    renderers = train_pairs.renderers
    if val_pairs is not None:  # one renderer list: validation cases follow the training ones
        offset = len(renderers)
        val_pairs.case += offset
        renderers = renderers + val_pairs.renderers
    render_camera = train_pairs.render_camera if task_config.render_size else None
    task = PoseTask(task_config, train_pairs.feature_camera, renderers, render_camera)
    config = {"task": "pose", "train": asdict(train_config), "pose": task_config.to_dict(), **enc_info,
              "data": data_summary(train_sets, train_cases), "val": data_summary(val_sets, val_cases),
              "pairs": {"train": len(train_pairs), "train_still": int(train_pairs.still.sum()),
                        "val": len(val_pairs) if val_pairs else 0}}
    torch.manual_seed(train_config.seed)
    net = task_config.build()
    loop = FeatureLoop(net)  # the head's loop through `forward`, so that DDP can wrap it
    history = fit(loop, task, train_pairs, val_pairs, train_config, out, config, resume=resume,
                  progress=progress, stop_after_steps=stop_after_steps, desc=f"train pose ({task_config.head})",
                  weights=[] if encoder is None else [encoder], datasets=dataset_jsons(train_sets, val_sets))
    if len(history.epochs) < train_config.epochs:
        return {}
    meta = best_export_meta(loop, out, history, train_config, config, "bronchopt-pose-net-meta/1", counted=net,
                            head=task_config.head, size=task_config.size)

    def export() -> None:
        save_pose_head(net.cpu(), Path(out) / EXPORT, size=task_config.size,
                       meta={k: meta[k] for k in ("parameters", "best_epoch", "train_seconds", "head")})
        fileio.write_json(Path(out) / "pose_net.json", meta)

    on_main(export)
    return meta


# --- command line ----------------------------------------------------------------------------------

def add_train_pose_parser(subparsers) -> argparse.ArgumentParser:
    """Register `pose` on the subparsers of `bronchopt train`."""
    p = subparsers.add_parser("pose", help="pose-optimisation network (PoseOpt, or the MLP ablation) on a frozen "
                                           "encoder",
                              description="Train the pose network on train-mode phantom datasets with the pose "
                                          "and render losses; writes RUN_DIR with checkpoint.pt (resumable), "
                                          "config.json, loss.png and pose_net.pt.")
    add_data_arguments(p)
    add_loop_arguments(p, TrainConfig(epochs=DEFAULT_EPOCHS, lr=3e-4), "pairs")
    p.add_argument("--encoder", type=Path, metavar="FILE",
                   help="encoder.pt from `bronchopt train encoder` (default: a random, not fine-tuned encoder)")
    p.add_argument("--head", choices=("poseopt", "mlp"), default="poseopt", help="default poseopt")
    p.add_argument("--render-size", type=int, default=PoseTaskConfig().render_size,
                   help=f"side of the render-loss depth maps, 0 = no render term (default {PoseTaskConfig().render_size})")
    p.add_argument("--max-pairs-per-case", type=int, default=0, help="use at most this many pairs per case (0: all)")
    p.add_argument("--still-share", type=float, default=PoseTaskConfig().still_share,
                   help="add this share of the training pairs again, started at (or a tiny perturbation from) "
                        f"the true pose, so the head learns to stand still (default {PoseTaskConfig().still_share})")
    p.set_defaults(func=run_train_pose)
    return p


def run_train_pose(args: argparse.Namespace) -> None:
    train_config = loop_config(args)
    task = PoseTaskConfig(head=args.head, render_size=args.render_size, max_pairs_per_case=args.max_pairs_per_case,
                          still_share=args.still_share)
    meta = train_pose(args.data, args.out, args.encoder, val=args.val, train_config=train_config, task_config=task,
                      resume=args.resume)
    if distributed()[0] != 0:  # rank 0 reports
        return
    best = meta["best"]
    val = (f", validation {best['val_trans_mm']:.2f} mm / {best['val_rot_rad']:.3f} rad"
           if best.get("val_trans_mm") is not None else "")
    print(f"trained {meta['parameters']} parameters ({meta['head']}) in {meta['train_seconds']:.0f} s; best epoch "
          f"{meta['best_epoch']}{val} -> {Path(args.out) / EXPORT} (config.json, loss.png beside it)")
