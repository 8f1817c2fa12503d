"""Checkpoints of the pose heads (`PoseNet`, the PoseOpt head, or `PoseMLP`, the ablation): one file
format for both, with the frame side the head was trained at. Its own module because it needs both
head classes, which import each other's shared parts only one way (`pose_mlp` -> `pose_net`)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from torch import nn

from bronchopt.models.checkpoint import WEIGHTS_DIR, build_from_checkpoint, save_checkpoint
from bronchopt.models.pose_mlp import PoseMLP, PoseMLPConfig
from bronchopt.models.pose_net import PoseNet, PoseNetConfig
from bronchopt.config import from_dict

__all__ = ["save_pose_head", "load_pose_head", "CHECKPOINT_FORMAT", "SHIPPED_CHECKPOINT"]

CHECKPOINT_FORMAT = "bronchopt-pose-net/1"
SHIPPED_CHECKPOINT = WEIGHTS_DIR / "pose_net.pt"


def save_pose_head(net: nn.Module, path: str | Path, size: int, meta: dict | None = None) -> None:
    """Write a pose head (`PoseNet` or `PoseMLP`) with the frame side `size` it was trained at."""
    head = "mlp" if isinstance(net, PoseMLP) else "poseopt"
    save_checkpoint(net, path, CHECKPOINT_FORMAT, {"head": head, "size": size, "net": asdict(net.config)}, meta)


def load_pose_head(path: str | Path | None = None) -> tuple[nn.Module, int]:
    """`(pose head in eval mode, frame side it was trained at)` from a `save_pose_head` file; None =
    the shipped `bronchopt/weights/pose_net.pt`.

    Raises:
        InputError: missing or foreign file, or weights that do not fit.
    """
    def build(c: dict) -> nn.Module:
        if c.get("head") == "mlp":
            return PoseMLP(from_dict(PoseMLPConfig, c["net"]))
        return PoseNet(from_dict(PoseNetConfig, c["net"]))

    path = SHIPPED_CHECKPOINT if path is None else Path(path)
    net, payload = build_from_checkpoint(path, CHECKPOINT_FORMAT, "pose-network", "bronchopt train pose", build)
    return net, int(payload["config"]["size"])
