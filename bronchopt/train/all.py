"""`bronchopt train all`: every network of the pipeline from procedural phantoms only, in order.

    RUN/phantoms/pS.nii.gz   bronchopt phantom --seed S              (S: the preset's seeds)
    RUN/cases/pS/            bronchopt prepare
    RUN/data/pS/             bronchopt make-dataset --mode train --seed S --appearance-seed S
    RUN/cases/pSct/, RUN/data/pSct/
                             the same phantom resampled as a CT of coarser voxels (`ct_resample` at
                             `ct_spacing_for(S)`), for the depth network only (preset `ct_pairs`)
    RUN/cases/pSctn/, RUN/data/pSctn/
                             a second coarse copy with a real segmentation's boundary noise
                             (`ct_resample(..., ct_noise_for(S))`), depth network only (`ctn_pairs`)
    RUN/runs/depth/          bronchopt train depth        -> depth_net.pt
    RUN/runs/encoder/        bronchopt train encoder      -> encoder.pt (InfoNCE fine-tuning)
    RUN/encoder_untuned.pt   the same encoder at its seeded initialisation (the "untuned" ablation)
    RUN/runs/offsetnet/      bronchopt train offsetnet    -> offsetnet.pt
    RUN/runs/pose/           bronchopt train pose         -> pose_net.pt   (PoseOpt, tuned encoder)
    RUN/runs/pose_mlp/       ... --head mlp               -> pose_net.pt   (MLP, tuned encoder)
    RUN/runs/pose_untuned/   ... untuned encoder          -> pose_net.pt
    RUN/runs/pose_mlp_untuned/
    RUN/train_all.json       per stage: seconds, outputs; the preset
    RUN/weights/             the exports under their shipped names (copy them to bronchopt/weights/,
                             or pass --ship)

Under `torchrun --nproc_per_node=N` every training stage runs on N processes (DDP); rank 0 alone builds
the data, writes the exports and the summary, the other ranks wait for it at each step.

The last phantom seed is the validation case of every task. A stage whose export already exists is
skipped, so an interrupted run continues with `bronchopt train all --out RUN` (a stage interrupted
mid-way restarts from its own checkpoint). `--stages depth,encoder` runs only the named stages (of
`STAGES`: data, depth, encoder, encoder_untuned, offsetnet, pose, pose_mlp, pose_untuned,
pose_mlp_untuned), in the order above; the others are not run, a stage they need must have been run
before (its export or data in RUN), and weights/ gets the exports that exist. So the stages can be run
as separate commands, e.g. with updated code in between; train_all.json keeps every stage's seconds.
Never put a real case in the data: the evaluation case must stay unseen.

Presets: `cpu` (the shipped weights: about 2 hours on 2 cores), `tiny` (a minute: tests and smoke
runs), `paper` (ViT-S/16 at 224 px, paper epochs; initialise from an official DINOv3 file with
--dinov3; for a GPU).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import torch

from bronchopt import fileio
from bronchopt.errors import InputError
from bronchopt.geometry.camera import DEFAULT_CAMERA

__all__ = ["TrainAllPreset", "TRAIN_ALL_PRESETS", "train_all", "build_phantom_data", "add_train_all_parser", "SHIPPED_NAMES", "FINE_TUNED_NAMES",
           "STAGES"]

# the stages in the order they run
STAGES = ("data", "depth", "encoder", "encoder_untuned", "offsetnet", "pose", "pose_mlp", "pose_untuned",
          "pose_mlp_untuned")

# export of each stage -> its name in bronchopt/weights/
SHIPPED_NAMES = {
    "runs/depth/depth_net.pt": "depth_net.pt",
    "runs/encoder/encoder.pt": "encoder.pt",
    "encoder_untuned.pt": "encoder_untuned.pt",
    "runs/offsetnet/offsetnet.pt": "offsetnet.pt",
    "runs/pose/pose_net.pt": "pose_net.pt",
    "runs/pose_mlp/pose_net.pt": "pose_mlp.pt",
    "runs/pose_untuned/pose_net.pt": "pose_net_untuned.pt",
    "runs/pose_mlp_untuned/pose_net.pt": "pose_mlp_untuned.pt",
}

# weights shipped beside the exports that `train all` does not make: each is an export fine-tuned
# further by `bronchopt train depth --init`, with its training record (the `.json` beside it)
FINE_TUNED_NAMES = {
    "depth_net_looks.pt": "depth_net.pt fine-tuned on phantoms under the training and the randomised look "
                          "(bronchopt/weights/depth_net_looks.json; BENCHMARKS.md 'Session 13', 'Session 21')",
}


@dataclass(frozen=True)
class TrainAllPreset:
    """What `train all` makes and how long each task trains.

    Attributes:
        seeds: phantom seeds; the last one is the validation case.
        generations: phantom airway generations (None: the phantom default).
        pairs: train-mode pairs per training phantom.
        val_pairs: train-mode pairs of the validation phantom.
        image_size: rendered image side (px).
        size: side the encoder and pose heads work at.
        encoder_preset, pose_preset: architecture presets.
        epochs: task -> epochs.
        lr: task -> peak learning rate.
        batch: task -> batch size.
        max_pose_pairs_per_case: pairs per case the pose heads train on (0: all).
        still_share: share of those pairs added again as "still" copies started at (or a tiny
            perturbation from) the true pose (`PoseTaskConfig.still_share`).
        ct_pairs: train-mode pairs of each phantom's coarse-voxel copy (`pSct`, the validation phantom's
            copy gets `val_pairs`), which the depth network trains (and validates) on beside the
            phantoms themselves; 0: none. Real segmentations have 0.6-1 mm voxels, whose staircase and
            facets the 0.5 mm phantoms lack (BENCHMARKS.md, "Session 5: depth on coarse voxels").
        ctn_pairs: the same for a second coarse copy with segmentation noise on its boundary (`pSctn`;
            BENCHMARKS.md, "Session 7: segmentation noise"); 0: none.
    """

    seeds: tuple[int, ...] = (100, 101, 102, 103, 104, 105, 106, 107)
    generations: int | None = None
    pairs: int = 1000
    val_pairs: int = 300
    image_size: int = 200
    size: int = 128
    encoder_preset: str = "cpu"
    pose_preset: str = "cpu"
    epochs: dict = field(default_factory=lambda: {"depth": 3, "encoder": 2, "offsetnet": 8, "pose": 4, "mlp": 6})
    lr: dict = field(default_factory=lambda: {"depth": 1e-3, "encoder": 3e-4, "offsetnet": 1e-3, "pose": 3e-4,
                                              "mlp": 3e-4})
    batch: dict = field(default_factory=lambda: {"depth": 16, "encoder": 32, "offsetnet": 32, "pose": 16,
                                                 "mlp": 32})
    max_pose_pairs_per_case: int = 500
    still_share: float = 0.2
    ct_pairs: int = 500
    ctn_pairs: int = 500


TRAIN_ALL_PRESETS: dict[str, TrainAllPreset] = {
    "cpu": TrainAllPreset(),
    "tiny": TrainAllPreset(seeds=(0, 1), generations=3, pairs=24, val_pairs=8, image_size=64, size=32,
                           epochs={"depth": 1, "encoder": 1, "offsetnet": 1, "pose": 1, "mlp": 1},
                           batch={"depth": 8, "encoder": 8, "offsetnet": 8, "pose": 8, "mlp": 8},
                           max_pose_pairs_per_case=0, still_share=0.25, ct_pairs=8, ctn_pairs=8),
    "paper": TrainAllPreset(size=224, encoder_preset="vits16", pose_preset="paper",
                            epochs={"depth": 20, "encoder": 300, "offsetnet": 50, "pose": 50, "mlp": 50},
                            lr={"depth": 1e-3, "encoder": 1e-4, "offsetnet": 1e-3, "pose": 1e-4, "mlp": 1e-4},
                            max_pose_pairs_per_case=0, still_share=0.25),
}


def build_phantom_data(out: str | Path, seed: int, copy: str, pairs: int, camera, phantom_config=None,
                       workers: int = 2, progress: bool = True, look: str = "default", log=print,
                       phantom=None) -> tuple[Path, object]:
    """One training phantom's case and train-mode dataset, as `train all`'s data stage makes them.

    `copy`: "" (the phantom itself, `pS`), "ct" (`ct_resample` at `ct_spacing_for(S)`, `pSct`) or "ctn"
    (the same with `ct_noise_for(S)` segmentation noise, `pSctn`). Writes `out/phantoms/<name>.nii.gz`,
    `out/cases/<name>/` and `out/data/<name>/` (default camera `camera`, `--seed S --appearance-seed S`,
    look `look`); a finished case or dataset is kept. `phantom`: the seed's generated phantom if the
    caller has it (it is generated otherwise, and only if needed). Returns (dataset folder, phantom or None).
    """
    from bronchopt.anatomy.phantom import PhantomConfig, ct_noise_for, ct_resample, ct_spacing_for, generate_phantom, write_phantom
    from bronchopt.case import prepare_case
    from bronchopt.dataset.writer import make_dataset

    if copy not in ("", "ct", "ctn"):
        raise InputError(f"a phantom copy is '', 'ct' or 'ctn', got {copy!r}.")
    out = Path(out)
    name = f"p{seed}{copy}"
    case, ds = out / "cases" / name, out / "data" / name
    if not (case / "case.json").is_file():
        log(f"[train all] phantom {name}: generate and prepare")
        phantom = phantom or generate_phantom(seed, phantom_config or PhantomConfig())
        grid = phantom if not copy else ct_resample(phantom, ct_spacing_for(seed),
                                                    ct_noise_for(seed) if copy == "ctn" else 0.0, seed)
        nifti, _ = write_phantom(grid, out / "phantoms" / f"{name}.nii.gz")
        prepare_case(nifti, case, log=lambda _: None, overwrite=True)  # a half-written case is ours
    if not (ds / "dataset.json").is_file():
        log(f"[train all] phantom {name}: train-mode dataset")
        make_dataset([case], ds, mode="train", seed=seed, appearance_seed=seed, camera=camera,
                     pairs_per_case=pairs, workers=workers, resume=ds.exists(), progress=progress, look=look)
    return ds, phantom


def _stage(log: dict, name: str, export: Path, run, progress_print, selected: frozenset | None = None) -> None:
    """Run `run()` unless `export` exists or `name` is not `selected` (None: all); record its seconds in
    `log`."""
    if selected is not None and name not in selected:
        progress_print(f"[train all] {name}: not in --stages, not run")
        return
    if export.is_file():
        progress_print(f"[train all] {name}: {export} exists, skipped")
        log.setdefault(name, {"skipped": True, "export": str(export)})
        return
    progress_print(f"[train all] {name} ...")
    t0 = time.perf_counter()
    run()
    log[name] = {"seconds": round(time.perf_counter() - t0, 1), "export": str(export)}
    if not export.is_file():
        raise RuntimeError(f"stage {name} finished without writing {export}")


def train_all(out: str | Path, preset: TrainAllPreset = TRAIN_ALL_PRESETS["cpu"], threads: int = 2,
              workers: int = 2, dinov3: str | Path | None = None, ship: bool = False, progress: bool = True,
              log=print, appearance: str = "default", stages: Sequence[str] | None = None) -> dict:
    """Make the phantom data and train every network into `out` (see the module docstring).

    `appearance` is the datasets' look (`make-dataset --appearance`: "default" or "randomized");
    `stages` the names (of `STAGES`) to run, None = all.
    Returns train_all.json's content. Raises InputError on bad settings.
    """
    from bronchopt.anatomy.phantom import PhantomConfig
    from bronchopt.models.encoder import BronchoEncoder, EncoderConfig, save_encoder
    from bronchopt.models.pose_mlp import PoseMLPConfig
    from bronchopt.models.pose_net import PoseNetConfig
    from bronchopt.train.depth import DepthTaskConfig, train_depth
    from bronchopt.train.encoder import EncoderTaskConfig, train_encoder
    from bronchopt.train.loop import TrainConfig, distributed, on_main
    from bronchopt.train.offsetnet import OffsetTaskConfig, train_offsetnet
    from bronchopt.train.pose import PoseTaskConfig, train_pose

    if len(preset.seeds) < 2:
        raise InputError("train all needs at least two phantom seeds (the last one validates).")
    selected = None if stages is None else frozenset(stages)
    if selected is not None and (not selected or selected - set(STAGES)):
        raise InputError(f"--stages takes names of {', '.join(STAGES)}; got {', '.join(sorted(stages)) or 'none'}.")
    # Under torchrun every rank runs the training stages together; rank 0 alone builds the data,
    # writes the summary and copies the weights, and logs.
    main = distributed()[0] == 0
    if not main:
        log = lambda *_: None  # noqa: E731
    out = Path(out)
    on_main(lambda: fileio.ensure_writable_dir(out))
    summary_path = out / "train_all.json"
    summary = _read_summary(summary_path) or {"format": "bronchopt-train-all/1", "stages": {}}
    summary["preset"] = asdict(preset)
    summary["appearance"] = appearance
    stages = summary["stages"]
    camera = DEFAULT_CAMERA.resized(preset.image_size, preset.image_size)
    phantom_config = PhantomConfig() if preset.generations is None else PhantomConfig(generations=preset.generations)

    # 1. phantoms, cases, datasets (rank 0; the others wait for them)
    t0 = time.perf_counter()
    copies = (("", preset.pairs), ("ct", preset.ct_pairs), ("ctn", preset.ctn_pairs))  # `build_phantom_data`
    data, ct_data, ctn_data = ([out / "data" / f"p{seed}{copy}" for seed in preset.seeds] if pairs else []
                               for copy, pairs in copies)

    def build_data() -> None:
        for i, seed in enumerate(preset.seeds):
            last = i == len(preset.seeds) - 1
            phantom = None  # generated once per seed, for the phantom and its coarse copies
            for copy, pairs in copies:
                if pairs:
                    _, phantom = build_phantom_data(out, seed, copy, preset.val_pairs if last else pairs, camera,
                                                    phantom_config, workers, progress, appearance, log, phantom)

    if selected is None or "data" in selected:
        on_main(build_data)
        stages.setdefault("data", {"seconds": round(time.perf_counter() - t0, 1)})
    else:
        log("[train all] data: not in --stages, not run")
    train_data, val_data = data[:-1], data[-1:]
    depth_train, depth_val = train_data + ct_data[:-1] + ctn_data[:-1], val_data + ct_data[-1:] + ctn_data[-1:]

    def cfg(task: str, **kw) -> TrainConfig:
        return TrainConfig(epochs=preset.epochs[task], batch_size=preset.batch[task], lr=preset.lr[task],
                           threads=threads, **kw)

    def stage(name: str, export: Path, run) -> None:  # run it (or not), then save the summary
        _stage(stages, name, export, run, log, selected)
        if main:
            fileio.write_json(summary_path, summary)

    runs = out / "runs"
    enc_config = EncoderConfig.preset(preset.encoder_preset)
    # 2. depth network
    stage("depth", runs / "depth" / "depth_net.pt",
           lambda: train_depth(depth_train, runs / "depth", val=depth_val, train_config=cfg("depth"),
                               task_config=DepthTaskConfig(net=replace(DepthTaskConfig().net, size=preset.size)),
                               resume=(runs / "depth" / "checkpoint.pt").is_file(), progress=progress))
    # 3. encoder (InfoNCE), and its untuned twin
    stage("encoder", runs / "encoder" / "encoder.pt",
           lambda: train_encoder(train_data, runs / "encoder", val=val_data, train_config=cfg("encoder"),
                                 task_config=EncoderTaskConfig(encoder=enc_config, size=preset.size),
                                 init=dinov3, resume=(runs / "encoder" / "checkpoint.pt").is_file(),
                                 progress=progress))

    def untuned() -> None:
        torch.manual_seed(0)
        save_encoder(BronchoEncoder(enc_config), out / "encoder_untuned.pt",
                     meta={"note": "seeded random initialisation (torch.manual_seed(0)), not trained"})

    stage("encoder_untuned", out / "encoder_untuned.pt", lambda: on_main(untuned))
    # 4. OffsetNet
    stage("offsetnet", runs / "offsetnet" / "offsetnet.pt",
           lambda: train_offsetnet(train_data, runs / "offsetnet", val=val_data, train_config=cfg("offsetnet"),
                                   task_config=OffsetTaskConfig(size=preset.size),
                                   resume=(runs / "offsetnet" / "checkpoint.pt").is_file(), progress=progress))
    # 5. pose heads on each encoder
    net = PoseNetConfig.preset(preset.pose_preset, feature_dim=enc_config.dim)
    grid = preset.size // enc_config.patch_size
    mlp = PoseMLPConfig.preset(preset.pose_preset, feature_dim=enc_config.dim, grid=grid)
    for run_name, encoder, head in (("pose", runs / "encoder" / "encoder.pt", "poseopt"),
                                    ("pose_mlp", runs / "encoder" / "encoder.pt", "mlp"),
                                    ("pose_untuned", out / "encoder_untuned.pt", "poseopt"),
                                    ("pose_mlp_untuned", out / "encoder_untuned.pt", "mlp")):
        task = PoseTaskConfig(head=head, net=net, mlp=mlp, size=preset.size,
                              max_pairs_per_case=preset.max_pose_pairs_per_case, still_share=preset.still_share)
        key = "pose" if head == "poseopt" else "mlp"
        stage(run_name, runs / run_name / "pose_net.pt",
               lambda run_name=run_name, encoder=encoder, task=task, key=key: train_pose(
                   train_data, runs / run_name, encoder, val=val_data, train_config=cfg(key), task_config=task,
                   resume=(runs / run_name / "checkpoint.pt").is_file(), progress=progress))
    if not main:
        return summary

    # 6. the exports under their shipped names (rank 0)
    weights = out / "weights"
    weights.mkdir(exist_ok=True)
    made = {src: name for src, name in SHIPPED_NAMES.items() if (out / src).is_file()}  # all, unless --stages
    for src, name in made.items():
        shutil.copyfile(out / src, weights / name)
    summary["weights"] = {name: (weights / name).stat().st_size for name in made.values()}
    summary["weights_bytes"] = sum(summary["weights"].values())
    summary["missing"] = sorted(set(SHIPPED_NAMES.values()) - set(made.values()))
    summary["train_seconds"] = round(sum(s.get("seconds", 0.0) for s in stages.values()), 1)
    if ship:
        from bronchopt.models.checkpoint import WEIGHTS_DIR

        for name in made.values():
            shutil.copyfile(weights / name, WEIGHTS_DIR / name)
        summary["shipped_to"] = str(WEIGHTS_DIR)
    fileio.write_json(summary_path, summary)
    return summary


def _read_summary(path: Path) -> dict | None:
    """train_all.json's content if it exists (to continue a run), else None."""
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError:
        raise InputError(f"{path}: not a train-all summary (remove it to start over).") from None


# --- command line ----------------------------------------------------------------------------------

def add_train_all_parser(subparsers) -> argparse.ArgumentParser:
    """Register `all` on the subparsers of `bronchopt train`."""
    p = subparsers.add_parser("all", help="make phantom data and train every network (depth, encoder, OffsetNet, "
                                          "pose heads)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, metavar="RUN_DIR", help="run folder (continued if it exists)")
    p.add_argument("--preset", choices=tuple(TRAIN_ALL_PRESETS), default="cpu", help="default cpu")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads per task (default 2)")
    p.add_argument("--workers", type=int, default=2, help="processes rendering the datasets (default 2)")
    p.add_argument("--dinov3", type=Path, metavar="FILE",
                   help="official DINOv3 ViT-S/16 checkpoint to start the encoder from (preset paper)")
    p.add_argument("--ship", action="store_true", help="also copy the weights into bronchopt/weights/")
    p.add_argument("--appearance", choices=("default", "randomized"), default="default",
                   help="look of the training renders (make-dataset --appearance; default: default)")
    p.add_argument("--stages", metavar="NAME,...",
                   help="run only these stages (of " + ", ".join(STAGES) + "); the others are not run, what they "
                        "make must exist already (default: every stage)")
    p.set_defaults(func=run_train_all)
    return p


def run_train_all(args: argparse.Namespace) -> None:
    if args.threads < 1 or args.workers < 1:
        raise InputError("--threads and --workers must be at least 1.")
    from bronchopt.train.loop import distributed

    stages = None if args.stages is None else [n.strip() for n in args.stages.split(",") if n.strip()]
    s = train_all(args.out, TRAIN_ALL_PRESETS[args.preset], threads=args.threads, workers=args.workers,
                  dinov3=args.dinov3, ship=args.ship, appearance=args.appearance, stages=stages)
    if distributed()[0] != 0:
        return
    mb = s["weights_bytes"] / 2 ** 20
    where = s.get("shipped_to", Path(args.out) / "weights")
    what = "every network" if not s["missing"] else f"{len(s['weights'])} of {len(SHIPPED_NAMES)} networks"
    print(f"trained {what} in {s['train_seconds'] / 60:.1f} min; {mb:.1f} MB of weights -> {where} "
          f"(per-stage times in {Path(args.out) / 'train_all.json'})")
    if s["missing"]:
        print(f"not made yet (--stages): {', '.join(s['missing'])}")
