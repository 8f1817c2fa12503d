"""`bronchopt train TASK`: one sub-command per training task, each defined beside its task.

Tasks: `depth` (`train/depth.py`), `encoder` (`train/encoder.py`), `pose` (`train/pose.py`), `offsetnet`
(`train/offsetnet.py`) and `all` (`train/all.py`: every task in order, from procedural phantoms). A
task module that is not there yet is simply not offered.
"""

from __future__ import annotations

import argparse
import importlib

__all__ = ["add_train_parser", "TASK_MODULES"]

# task module -> the function that registers its sub-command
TASK_MODULES: dict[str, str] = {
    "bronchopt.train.depth": "add_train_depth_parser",
    "bronchopt.train.encoder": "add_train_encoder_parser",
    "bronchopt.train.pose": "add_train_pose_parser",
    "bronchopt.train.offsetnet": "add_train_offsetnet_parser",
    "bronchopt.train.all": "add_train_all_parser",
}


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    """Register `bronchopt train` with its task sub-commands on argparse subparsers."""
    p = subparsers.add_parser("train", help="train a network (depth, encoder, pose, offsetnet, all) on "
                                            "rendered phantom datasets")
    tasks = p.add_subparsers(dest="task", required=True, metavar="TASK")
    for module, fn in TASK_MODULES.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name == module:
                continue
            raise
        getattr(mod, fn)(tasks)
    return p
