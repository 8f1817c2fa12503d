"""`bronchopt train TASK`: one sub-command per training task, each defined beside its task.

Tasks: `depth` (`train/depth.py`), `encoder` (`train/encoder.py`), `pose` (`train/pose.py`), `offsetnet`
(`train/offsetnet.py`) and `all` (`train/all.py`: every task in order, from procedural phantoms). Each
task module is imported when `bronchopt train` is parsed.
"""

from __future__ import annotations

import argparse
import importlib
from dataclasses import replace
from pathlib import Path

from bronchopt.train.loop import TrainConfig

__all__ = ["add_train_parser", "TASK_MODULES", "add_data_arguments", "add_loop_arguments", "loop_config"]

# task module -> the function that registers its sub-command
TASK_MODULES: dict[str, str] = {
    "bronchopt.train.depth": "add_train_depth_parser",
    "bronchopt.train.encoder": "add_train_encoder_parser",
    "bronchopt.train.pose": "add_train_pose_parser",
    "bronchopt.train.offsetnet": "add_train_offsetnet_parser",
    "bronchopt.train.all": "add_train_all_parser",
    "bronchopt.train.cyclegan": "add_train_cyclegan_parser",
}


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    """Register `bronchopt train` with its task sub-commands on argparse subparsers."""
    p = subparsers.add_parser("train", help="train a network (depth, encoder, pose, offsetnet, all) on "
                                            "rendered phantom datasets")
    tasks = p.add_subparsers(dest="task", required=True, metavar="TASK")
    for module, fn in TASK_MODULES.items():
        getattr(importlib.import_module(module), fn)(tasks)
    return p


def add_data_arguments(p: argparse.ArgumentParser) -> None:
    """--data, --val, --out: the flags every training task shares for its input and run folder."""
    p.add_argument("--data", type=Path, nargs="+", required=True, metavar="DIR",
                   help="training dataset folder(s) from `bronchopt make-dataset` (phantoms only)")
    p.add_argument("--val", type=Path, nargs="+", metavar="DIR",
                   help="validation dataset folder(s) (default: the last case of the data is held out)")
    p.add_argument("--out", type=Path, required=True, metavar="RUN_DIR", help="run folder to write (new or empty)")


def add_loop_arguments(p: argparse.ArgumentParser, defaults: TrainConfig, unit: str) -> None:
    """--epochs, --batch, --lr, --seed, --threads, --device, --no-amp, --resume with the task's
    defaults; `unit` names what a batch holds ("views", "pairs", "poses")."""
    d = defaults
    p.add_argument("--epochs", type=int, default=d.epochs, help=f"passes over the training {unit} (default {d.epochs})")
    p.add_argument("--batch", type=int, default=d.batch_size, help=f"{unit} per step (default {d.batch_size})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"peak learning rate (default {d.lr})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed of weights, batch order, augmentation (default {d.seed})")
    p.add_argument("--threads", type=int, default=d.threads, help=f"torch CPU threads (default {d.threads})")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=d.device, help="default auto")
    p.add_argument("--no-amp", action="store_true", help="train in float32 (default: bfloat16 autocast)")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR from its checkpoint")


def loop_config(args: argparse.Namespace, base: TrainConfig = TrainConfig()) -> TrainConfig:
    """The loop's settings from the flags of `add_loop_arguments`, the rest from `base`."""
    return replace(base, epochs=args.epochs, batch_size=args.batch, lr=args.lr, seed=args.seed, threads=args.threads,
                   device=args.device, amp=not args.no_amp)
