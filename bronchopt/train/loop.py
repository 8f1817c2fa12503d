"""The one trainer loop: every network (depth, encoder, pose, baselines) is trained by `fit`.

A task module supplies the model, the datasets and a `Task` (its loss on a batch); the loop owns the
rest: batching, optimiser (AdamW) and learning-rate schedule (linear warm-up, then cosine or
constant), bf16 autocast, gradient clipping, validation, checkpoints, the loss curves and the progress
bar. Run folder:

    <run>/config.json     the resolved configuration (written by the caller through `fit(config=...)`)
    <run>/checkpoint.pt   the last state: model, optimiser, scheduler, epoch, step, RNG states, history
    <run>/best.pt         the model weights of the epoch with the lowest validation loss (or the last
                          epoch, without validation), with that epoch and its losses
    <run>/history.json    per-epoch means (train and validation loss and metrics, lr, seconds) and
                          the per-step training losses
    <run>/loss.png        training loss per step (and its running mean), train / validation per epoch

Determinism: the batches of epoch `e` are a permutation drawn from `seed` and `e`, augmentation draws
from one `torch.Generator` seeded from `seed` (the task receives it), and the global torch RNG is
seeded from `seed` too; all three states are in the checkpoint. So with the same data, seed and
thread count, a run interrupted and resumed (`resume=True`) gives the same loss sequence, to the bit,
as an uninterrupted one. Checkpoints are written every `checkpoint_every` steps and at each epoch's
end, atomically.

Distributed: under `torchrun --nproc_per_node=N` (WORLD_SIZE > 1) the loop joins the process group
(gloo on CPU, nccl on CUDA), wraps the model in DistributedDataParallel and gives each rank every N-th
batch of the epoch's permutation; rank 0 writes the files. The same code runs in one process unchanged.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Protocol

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, default_collate

from bronchopt import fileio
from bronchopt.errors import InputError

__all__ = ["TrainConfig", "StepOutput", "Task", "History", "fit", "load_checkpoint", "plot_history", "CHECKPOINT",
           "BEST", "best_export_meta"]

CHECKPOINT = "checkpoint.pt"
BEST = "best.pt"
HISTORY = "history.json"
CONFIG = "config.json"
PLOT = "loss.png"


@dataclass(frozen=True)
class TrainConfig:
    """Settings of the trainer loop (the task's own settings live in its config).

    Attributes:
        epochs: passes over the training set.
        batch_size: samples per optimiser step (per process under torchrun); the last partial batch
            of an epoch is dropped, so every step sees the same number of samples.
        lr: peak learning rate of AdamW.
        weight_decay: AdamW's decoupled weight decay.
        warmup_steps: linear warm-up from lr/100 to lr over this many steps.
        schedule: "cosine" (to lr/100 at the last step) or "constant" after the warm-up.
        grad_clip: clip the gradient's global norm to this value; None = no clipping.
        seed: seed of the initial weights (set by the task), the batch order and the augmentation.
        amp: bfloat16 autocast for the forward pass (about 2x faster on CPUs with AMX/AVX512-BF16).
        threads: torch CPU threads per process.
        device: "auto" (CUDA when present, else CPU), "cpu" or "cuda".
        checkpoint_every: also write checkpoint.pt every this many steps (0 = at epoch ends only).
        workers: DataLoader worker processes (0 = load in the training process); does not change results.
    """

    epochs: int = 10
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    schedule: Literal["cosine", "constant"] = "cosine"
    grad_clip: float | None = 1.0
    seed: int = 0
    amp: bool = True
    threads: int = 1
    device: str = "auto"
    checkpoint_every: int = 500
    workers: int = 0

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "threads"):
            if getattr(self, name) < 1:
                raise InputError(f"The {name.replace('_', ' ')} must be at least 1, got {getattr(self, name)}.")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise InputError(f"The learning rate must be a positive number, got {self.lr}.")
        if self.weight_decay < 0 or self.warmup_steps < 0 or self.checkpoint_every < 0 or self.workers < 0:
            raise InputError("weight_decay, warmup_steps, checkpoint_every and workers must not be negative.")
        if self.schedule not in ("cosine", "constant"):
            raise InputError(f"The schedule must be 'cosine' or 'constant', got {self.schedule!r}.")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise InputError(f"grad_clip must be positive or None, got {self.grad_clip}.")
        if self.device not in ("auto", "cpu", "cuda"):
            raise InputError(f"The device must be 'auto', 'cpu' or 'cuda', got {self.device!r}.")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InputError(f"The seed must be a non-negative integer, got {self.seed!r}.")


@dataclass(frozen=True)
class StepOutput:
    """A task's loss on one batch.

    Attributes:
        loss: scalar tensor that is minimised (with its graph when training).
        metrics: extra per-batch means to log (floats), e.g. the terms of the loss.
    """

    loss: torch.Tensor
    metrics: dict[str, float] = field(default_factory=dict)


class Task(Protocol):
    """What a training task gives the loop besides its model and data."""

    def loss(self, model: nn.Module, batch: Any, generator: torch.Generator | None) -> StepOutput:
        """Loss of `model` on a collated `batch` (on the training device; never edited).

        `generator` is given for training batches (draw augmentations from it, on the CPU) and is None
        for validation batches (no augmentation).
        """
        ...


@dataclass
class History:
    """What a run has logged so far (saved in checkpoint.pt and history.json).

    Attributes:
        step_loss: training loss of every optimiser step, in order.
        epochs: one dict per finished epoch: epoch, train_loss, val_loss (None without validation),
            train_<metric>, val_<metric>, lr (at the epoch's end), seconds (wall time of the epoch).
        seconds: total wall time spent in training and validation over all (resumed) calls.
    """

    step_loss: list[float] = field(default_factory=list)
    epochs: list[dict] = field(default_factory=list)
    seconds: float = 0.0



# --- distributed helpers ---------------------------------------------------------------------------

def _world() -> tuple[int, int]:
    """(rank, world size), joining the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world


def _all_sum(values: list[float], world: int, device: torch.device) -> list[float]:
    if world == 1:
        return values
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def _barrier(world: int) -> None:
    if world > 1:
        import torch.distributed as dist

        dist.barrier()


# --- the loop --------------------------------------------------------------------------------------

def _resolve_device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda was asked for, but torch sees no CUDA device.")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _epoch_batches(n: int, batch_size: int, seed: int, epoch: int, rank: int, world: int) -> list[list[int]]:
    """This rank's batches of epoch `epoch`: a seeded permutation cut into full batches, dealt round-robin."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    perm = torch.randperm(n, generator=g).tolist()
    batches = [perm[i:i + batch_size] for i in range(0, n - batch_size + 1, batch_size)]
    batches = batches[: len(batches) - len(batches) % world]
    return batches[rank::world]


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to_device(v, device) for v in batch)
    return batch


def _lr_lambda(config: TrainConfig, total_steps: int) -> Callable[[int], float]:
    def f(step: int) -> float:
        if step < config.warmup_steps:
            return 0.01 + 0.99 * step / config.warmup_steps
        if config.schedule == "constant":
            return 1.0
        span = max(1, total_steps - config.warmup_steps)
        progress = min(1.0, (step - config.warmup_steps) / span)
        return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * progress))

    return f


def _unwrap(model: nn.Module) -> nn.Module:
    return model.module if hasattr(model, "module") and isinstance(model.module, nn.Module) else model


def _save(obj: Any, path: Path) -> None:
    with fileio.atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_checkpoint(run_dir: str | Path, name: str = CHECKPOINT) -> dict:
    """The dict saved in `<run_dir>/checkpoint.pt` (or `best.pt`), on the CPU."""
    path = Path(run_dir) / name
    if not path.is_file():
        raise InputError(f"{path}: no checkpoint there; train first (or leave out --resume).")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises many types for a corrupt file
        raise InputError(f"{path}: cannot read the checkpoint ({type(e).__name__}: {e}).") from None


def _check_run_dir(run_dir: Path, config: dict, resume: bool) -> None:
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError(f"{run_dir}: the run folder is a file.")
    has_run = (run_dir / CONFIG).is_file() or (run_dir / CHECKPOINT).is_file()
    if resume:
        if not (run_dir / CHECKPOINT).is_file():
            raise InputError(f"{run_dir}: nothing to resume ({CHECKPOINT} is missing); leave out --resume.")
        saved = json.loads((run_dir / CONFIG).read_text()) if (run_dir / CONFIG).is_file() else None
        if saved != json.loads(json.dumps(config)):
            raise InputError(f"{run_dir}: the run there was started with other settings or data; resume it with "
                             f"the same options, or choose a new --out.")
    elif has_run:
        raise InputError(f"{run_dir}: already holds a training run; pass --resume to continue it, or choose a new --out.")


def fit(
    model: nn.Module,
    task: Task,
    train_set: Dataset,
    val_set: Dataset | None,
    train_config: TrainConfig,
    run_dir: str | Path,
    config: dict,
    resume: bool = False,
    progress: bool = True,
    stop_after_steps: int | None = None,
    desc: str = "train",
) -> History:
    """Train `model` on `train_set` with `task.loss`; write the run folder (see the module docstring).

    Args:
        model: the network, freshly initialised (its weights are replaced by the checkpoint's on resume).
        task: supplies the loss of a batch.
        train_set, val_set: map-style datasets whose items `default_collate` can batch; val may be None.
        train_config: the loop's settings.
        run_dir: the run folder; must be new or empty unless `resume`.
        config: the resolved configuration of the whole run (JSON-able; it should include
            `asdict(train_config)`), written to config.json; a resumed run must match it exactly.
        resume: continue from `<run_dir>/checkpoint.pt`.
        progress: tqdm progress bar per epoch on stderr.
        stop_after_steps: return (after writing a checkpoint) once this many optimiser steps have run
            in this call, e.g. to split a run into time slices; None = run to the end.
        desc: label of the progress bar.
    Returns:
        The run's `History` (also in history.json).
    Raises:
        InputError: a training set smaller than one batch, or a run folder that holds another run
            (or nothing to resume).
    """
    threads = torch.get_num_threads()
    try:
        return _fit(model, task, train_set, val_set, train_config, Path(run_dir), config, resume, progress,
                    stop_after_steps, desc)
    finally:
        torch.set_num_threads(threads)


def _fit(model: nn.Module, task: Task, train_set: Dataset, val_set: Dataset | None, cfg: TrainConfig,
         run_dir: Path, config: dict, resume: bool, progress: bool, stop_after_steps: int | None,
         desc: str) -> History:
    from tqdm import tqdm

    rank, world = _world()
    torch.set_num_threads(cfg.threads)
    device = _resolve_device(cfg.device)
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if len(train_set) < cfg.batch_size * world:
        raise InputError(f"The training set has {len(train_set)} sample(s), fewer than one batch of "
                         f"{cfg.batch_size} per process; use a smaller --batch or more data.")
    if rank == 0:
        _check_run_dir(run_dir, config, resume)
        fileio.ensure_writable_dir(run_dir, "run folder")
        if not resume:
            fileio.write_json(run_dir / CONFIG, config)
    _barrier(world)

    steps_per_epoch = len(_epoch_batches(len(train_set), cfg.batch_size, cfg.seed, 0, rank, world))
    total_steps = steps_per_epoch * cfg.epochs
    model.to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg, total_steps))
    gen = torch.Generator().manual_seed(cfg.seed * 7919 + rank)
    torch.manual_seed(cfg.seed + rank)
    history = History()
    epoch, step_in_epoch, running = 0, 0, {"n": 0.0, "sums": {}, "seconds": 0.0}
    best_val = math.inf
    if resume:
        state = load_checkpoint(run_dir)
        _unwrap(model).load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        if len(state["generator"]) != world:
            raise InputError(f"{run_dir}: the run there used {len(state['generator'])} process(es); resume it "
                             f"with the same number.")
        gen.set_state(state["generator"][rank])
        torch.set_rng_state(state["torch_rng"])
        history = History(**state["history"])
        epoch, step_in_epoch, running = state["epoch"], state["step_in_epoch"], state["running"]
        best_val = state["best_val"]
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    def checkpoint() -> None:
        gens = [gen.get_state()]
        if world > 1:
            import torch.distributed as dist

            gens = [None] * world
            dist.all_gather_object(gens, gen.get_state())
        if rank == 0:
            _save({"model": _unwrap(model).state_dict(), "optimizer": opt.state_dict(),
                   "scheduler": sched.state_dict(), "generator": gens, "torch_rng": torch.get_rng_state(),
                   "epoch": epoch, "step_in_epoch": step_in_epoch, "running": running,
                   "history": asdict(history), "best_val": best_val, "config": config}, run_dir / CHECKPOINT)
            fileio.write_json(run_dir / HISTORY, asdict(history))

    t_mark = time.perf_counter()

    def lap() -> None:
        """Add the wall time since the last lap to the run's and the epoch's totals."""
        nonlocal t_mark
        now = time.perf_counter()
        history.seconds += now - t_mark
        running["seconds"] += now - t_mark
        t_mark = now

    steps_this_call = 0
    while epoch < cfg.epochs:
        batches = _epoch_batches(len(train_set), cfg.batch_size, cfg.seed, epoch, rank, world)
        # An own generator: a DataLoader draws its base seed from the global RNG otherwise, which would
        # shift the dropout stream of a resumed run by one draw.
        loader = DataLoader(train_set, batch_sampler=batches[step_in_epoch:], num_workers=cfg.workers,
                            collate_fn=default_collate, generator=torch.Generator().manual_seed(cfg.seed + epoch))
        model.train()
        bar = tqdm(total=len(batches), initial=step_in_epoch, disable=not progress or rank != 0,
                   desc=f"{desc} epoch {epoch + 1}/{cfg.epochs}", unit="step", dynamic_ncols=True)
        for batch in loader:
            batch = _to_device(batch, device)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.amp):
                out = task.loss(model, batch, gen)
            opt.zero_grad(set_to_none=True)
            out.loss.backward()
            if cfg.grad_clip is not None:
                nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
            loss = float(out.loss.detach())
            history.step_loss.append(loss)
            running["n"] += 1
            for k, v in {"loss": loss, **out.metrics}.items():
                running["sums"][k] = running["sums"].get(k, 0.0) + float(v)
            step_in_epoch += 1
            steps_this_call += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4f}", lr=f"{sched.get_last_lr()[0]:.2e}")
            stopping = stop_after_steps is not None and steps_this_call >= stop_after_steps
            if step_in_epoch < len(batches) and (stopping or (cfg.checkpoint_every
                                                               and step_in_epoch % cfg.checkpoint_every == 0)):
                lap()
                checkpoint()
            if stopping and step_in_epoch < len(batches):
                bar.close()
                return history
        bar.close()

        n = running["n"]
        keys = sorted(running["sums"])
        sums = _all_sum([running["sums"][k] for k in keys] + [n], world, device)
        record = {"epoch": epoch + 1, **{f"train_{k}": s / sums[-1] for k, s in zip(keys, sums[:-1])}}
        record["val_loss"] = None
        if val_set is not None and len(val_set):
            record.update(_validate(model, task, val_set, cfg, device, rank, world))
        record["lr"] = sched.get_last_lr()[0]
        lap()
        epoch_s = running["seconds"]
        record["seconds"] = round(epoch_s, 2)
        history.epochs.append(record)
        epoch, step_in_epoch, running = epoch + 1, 0, {"n": 0.0, "sums": {}, "seconds": 0.0}
        score = record["val_loss"] if record["val_loss"] is not None else -epoch
        if rank == 0 and score < best_val:
            _save({"model": _unwrap(model).state_dict(), "epoch": epoch, "record": record, "config": config},
                  run_dir / BEST)
        best_val = min(best_val, score)
        checkpoint()
        if rank == 0:
            plot_history(history, run_dir / PLOT)
        if progress and rank == 0:
            val = f", val {record['val_loss']:.4f}" if record["val_loss"] is not None else ""
            tqdm.write(f"{desc} epoch {epoch}/{cfg.epochs}: train {record['train_loss']:.4f}{val} "
                       f"({epoch_s:.0f} s)")
        if stop_after_steps is not None and steps_this_call >= stop_after_steps:
            return history
    _barrier(world)
    return history


@torch.no_grad()
def _validate(model: nn.Module, task: Task, val_set: Dataset, cfg: TrainConfig, device: torch.device,
              rank: int, world: int) -> dict:
    """Mean validation loss and metrics over this rank's share of val_set, summed over ranks."""
    model.eval()
    idx = list(range(rank, len(val_set), world))
    batches = [idx[i:i + cfg.batch_size] for i in range(0, len(idx), cfg.batch_size)]
    loader = DataLoader(val_set, batch_sampler=batches, num_workers=cfg.workers, collate_fn=default_collate,
                        generator=torch.Generator().manual_seed(0))
    sums: dict[str, float] = {}
    count = 0
    for batch in loader:
        size = len(next(iter(batch.values()))) if isinstance(batch, dict) else len(batch[0])
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.amp):
            out = task.loss(model, _to_device(batch, device), None)
        for k, v in {"loss": float(out.loss), **out.metrics}.items():
            sums[k] = sums.get(k, 0.0) + float(v) * size
        count += size
    keys = sorted(sums)
    total = _all_sum([sums[k] for k in keys] + [float(count)], world, device)
    return {f"val_{k}": s / total[-1] for k, s in zip(keys, total[:-1])}


def plot_history(history: History, path: str | Path) -> None:
    """PNG of the training loss per step (with its running mean) and the train / validation loss per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.6))
    steps = np.asarray(history.step_loss)
    if len(steps):
        ax0.plot(np.arange(1, len(steps) + 1), steps, lw=0.5, alpha=0.4, label="step")
        w = max(1, min(200, len(steps) // 20))
        smooth = np.convolve(steps, np.ones(w) / w, mode="valid")
        ax0.plot(np.arange(w, len(steps) + 1), smooth, lw=1.5, label=f"mean of {w}")
    ax0.set(xlabel="step", ylabel="training loss", title="training loss per step")
    ax0.legend()
    ep = [e["epoch"] for e in history.epochs]
    ax1.plot(ep, [e["train_loss"] for e in history.epochs], "o-", label="train")
    val = [(e["epoch"], e["val_loss"]) for e in history.epochs if e.get("val_loss") is not None]
    if val:
        ax1.plot(*zip(*val), "s-", label="validation")
    ax1.set(xlabel="epoch", ylabel="loss", title="loss per epoch")
    ax1.legend()
    fig.tight_layout()
    with fileio.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def best_export_meta(model: nn.Module, run_dir: str | Path, history: History, train_config: TrainConfig,
                     config: dict, fmt: str, counted: nn.Module | None = None, **extra) -> dict:
    """Load the best epoch's weights (`best.pt`) into `model` and return the metadata of its export:
    format, parameter count (of `counted`, default `model`), best epoch and its losses, every epoch's
    record, training seconds, threads, machine, the run's config, and `extra` fields."""
    import platform

    best = load_checkpoint(run_dir, BEST)
    model.load_state_dict(best["model"])
    counted = model if counted is None else counted
    return {"format": fmt, "parameters": sum(p.numel() for p in counted.parameters() if p.requires_grad),
            **extra, "best_epoch": best["epoch"], "best": best["record"], "epochs": history.epochs,
            "train_seconds": round(history.seconds, 1), "threads": train_config.threads,
            "machine": f"{platform.platform()}; {os.cpu_count()} CPU(s); torch {torch.__version__}",
            "config": config}

