"""Inference checkpoints of every network: one file format, one writer, one reader.

A checkpoint is a `torch.save` dict (read back with `weights_only=True`, so it holds only tensors and
plain data):

    {"format": "bronchopt-<kind>/1",   what network it is (e.g. bronchopt-depth-net/1)
     "config": {...},                  the architecture (the network's config dataclass as a dict)
     "state_dict": {...},              the weights, float16 when saved with `half=True`
     "meta": {...}}                    how it was made (training time, epochs, data; free-form)

`save_checkpoint` writes atomically; `load_checkpoint_file` checks the format and returns the payload
with float32 weights; `build_from_checkpoint` also builds the module from its config and loads the
weights strictly. Each failure is one `InputError` sentence naming the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, TypeVar

import torch
from torch import nn

from bronchopt.errors import InputError
from bronchopt.fileio import atomic_path

__all__ = ["WEIGHTS_DIR", "save_checkpoint", "read_torch_file", "load_checkpoint_file", "build_from_checkpoint",
           "interpolate_weights", "parameter_count"]

M = TypeVar("M", bound=nn.Module)

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
"""Where the shipped weights live (`bronchopt/weights/`)."""


def save_checkpoint(module: nn.Module, path: str | Path, fmt: str, config: dict, meta: dict | None = None,
                    half: bool = True) -> None:
    """Write `module`'s weights (float16 when `half`) with its `config` dict and `meta` to `path`."""
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu().clone()
             for k, v in module.state_dict().items()}
    payload = {"format": fmt, "config": config, "state_dict": state, "meta": meta or {}}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def read_torch_file(path: str | Path, what: str):
    """`torch.load` of a local file with `weights_only=True` on the CPU; `what` names it in the
    InputError raised when it is missing or unreadable ("depth-network checkpoint")."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such {what}.")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a corrupt or foreign file
        raise InputError(f"{path}: cannot read the {what} ({type(e).__name__}).") from None


def load_checkpoint_file(path: str | Path, fmt: str, what: str, how: str) -> dict:
    """The payload of the `fmt` checkpoint at `path`, weights as float32.

    Args:
        what: the network's name for messages ("depth-network").
        how: how to make one, for messages ("bronchopt train depth").
    Raises:
        InputError: missing file, unreadable file, or another format.
    """
    path = Path(path)
    payload = read_torch_file(path, f"{what} checkpoint")
    if not isinstance(payload, dict) or payload.get("format") != fmt or "state_dict" not in payload:
        raise InputError(f"{path}: not a {fmt} checkpoint (write one with `{how}`).")
    payload["state_dict"] = {k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
    return payload


def build_from_checkpoint(path: str | Path, fmt: str, what: str, how: str, build: Callable[[dict], M]
                          ) -> tuple[M, dict]:
    """Read a checkpoint and return `(build(config) with its weights, in eval mode, payload)`; the
    payload keeps "format", "config" and "meta" (the weights are in the module).

    Raises:
        InputError: as `load_checkpoint_file`, or the weights do not fit the built module.
    """
    payload = load_checkpoint_file(path, fmt, what, how)
    try:
        module = build(payload.get("config", {}))
        module.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise InputError(f"{path}: the checkpoint does not match the {what} architecture ({e}).") from None
    payload.pop("state_dict")
    return module.eval(), payload


def interpolate_weights(base: dict, tuned: dict, alpha: float) -> dict:
    """`(1 - alpha) * base + alpha * tuned` of two checkpoint payloads of one architecture (as
    `load_checkpoint_file` returns them): every floating tensor of the state dict, BatchNorm's running
    statistics included; integer tensors (BatchNorm's batch counter) are `base`'s. Pure.

    This is WiSE-FT (Wortsman et al., "Robust fine-tuning of zero-shot models", CVPR 2022): when `tuned`
    was fine-tuned from `base` on a shifted distribution, the interpolation tends to keep `base`'s
    accuracy on its own distribution and much of `tuned`'s gain on the shift.

    Raises:
        InputError: `alpha` outside [0, 1], or the two payloads differ in format, config or tensor names.
    """
    if not 0.0 <= alpha <= 1.0:
        raise InputError(f"the interpolation weight must be in [0, 1], got {alpha}.")
    a, b = base["state_dict"], tuned["state_dict"]
    if (base.get("format") != tuned.get("format") or base.get("config") != tuned.get("config")
            or a.keys() != b.keys() or any(a[k].shape != b[k].shape for k in a)):
        raise InputError("the two checkpoints are not of one architecture.")
    return {k: torch.lerp(v.float(), b[k].float(), alpha) if v.is_floating_point() else v.clone()
            for k, v in a.items()}


def parameter_count(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
