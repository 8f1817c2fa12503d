"""The one trainer loop: every network (depth, encoder, pose, baselines, GANs) is trained by `fit`.

A task module supplies the model(s), the datasets and a `Task`; the loop owns the rest: batching,
optimisers (AdamW by default) and their learning-rate schedule (linear warm-up, then cosine,
constant or linear decay), bf16 autocast, gradient clipping, validation, checkpoints, the loss curves, the
provenance record and the progress bar. Run folder:

    <run>/config.json      the resolved configuration (written by the caller through `fit(config=...)`)
    <run>/provenance.json  one `bronchopt.provenance.provenance` block per call of `fit` (started or
                           resumed): code version and commit, the config, the sha256 of every weight file
                           loaded and of every dataset.json
    <run>/checkpoint.pt    the last state: models, optimisers, schedulers, epoch, step, RNG states, history
    <run>/best.pt          the models' weights of the epoch with the lowest validation loss (or the last
                           epoch, without validation), with that epoch and its losses
    <run>/history.json     per-epoch means (train and validation loss and metrics, lr, seconds) and
                           the per-step training losses
    <run>/loss.png         training loss per step (and its running mean), train / validation per epoch

**The task API.** `fit(models, task, ...)` takes one `nn.Module` or a dict `{name: nn.Module}`; the
task sees them in the same form (under torchrun each trainable one wrapped in
DistributedDataParallel, so call them, not their other methods: a model's loop must be reachable
through `forward`, e.g. `models.pose_net.FeatureLoop`). A task subclasses `Task` and overrides:

    loss(models, batch, generator) -> StepOutput       required: the loss of a batch; used for
                                                       validation (generator None) and by the default step
    optimisers(models, config) -> {name: Optimizer}    default: one AdamW ("main") over every parameter
    step(models, batch, optimisers, ctx) -> StepOutput default: ctx.autocast() around `loss`, then
                                                       ctx.update(loss, optimisers["main"])

`ctx` (`StepContext`) gives the training generator, `autocast()` (bf16 when `config.amp`) and
`update(loss, optimiser)` (zero the grads, backward, clip to `grad_clip`, step). A GAN is two models
and two optimisers with an alternating step:

    class GANTask(Task):
        def optimisers(self, models, config):
            return {"g": AdamW(models["g"].parameters(), config.lr), "d": AdamW(models["d"].parameters(), config.lr)}

        def step(self, models, batch, optimisers, ctx):
            with ctx.autocast():
                d_loss = discriminator_loss(models["d"], batch, models["g"](batch["z"]).detach())
            ctx.update(d_loss, optimisers["d"])
            with ctx.autocast():
                g_loss = generator_loss(models["d"], models["g"](batch["z"]))
            ctx.update(g_loss, optimisers["g"])
            return StepOutput(loss=g_loss, metrics={"d_loss": float(d_loss)})

        def loss(self, models, batch, generator):      # validation
            ...

(`tests/train/test_loop.py` trains, checkpoints and resumes such a toy GAN). Every optimiser gets the
same learning-rate schedule, stepped once per `step`; `StepOutput.loss` is what is logged (and, for
validation, what picks the best epoch).

Determinism: the batches of epoch `e` are a permutation drawn from `seed` and `e`, augmentation draws
from one `torch.Generator` seeded from `seed` (the task receives it), and the global torch RNG is
seeded from `seed` too; all three states are in the checkpoint. So with the same data, seed and
thread count, a run interrupted and resumed (`resume=True`) gives the same loss sequence, to the bit,
as an uninterrupted one. Checkpoints are written every `checkpoint_every` steps and at each epoch's
end, atomically.

Distributed: under `torchrun --nproc_per_node=N` (WORLD_SIZE > 1) the loop joins the process group
(gloo on CPU, nccl on CUDA; `distributed()`), wraps every trainable model in DistributedDataParallel
and gives each rank every N-th batch of the epoch's permutation; rank 0 writes the files. Task modules
export through `on_main` (rank 0 writes, every rank waits). The same code runs in one process unchanged.
"""

from __future__ import annotations

import json
import math
import os
import time
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, Sequence, TypeVar, Union

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, default_collate

from bronchopt import fileio
from bronchopt.config import check_literals
from bronchopt.errors import InputError
from bronchopt.provenance import provenance, sha256_file

__all__ = ["TrainConfig", "StepOutput", "StepContext", "Task", "History", "fit", "load_checkpoint", "plot_history",
           "CHECKPOINT", "BEST", "PROVENANCE", "best_export_meta", "distributed", "barrier", "on_main"]

CHECKPOINT = "checkpoint.pt"
BEST = "best.pt"
HISTORY = "history.json"
CONFIG = "config.json"
PROVENANCE = "provenance.json"
PLOT = "loss.png"
CHECKPOINT_FORMAT = "bronchopt-train-checkpoint/2"
# The name a single model (not a dict) is stored under in checkpoint.pt and best.pt.
SINGLE = "model"

Models = Union[nn.Module, Mapping[str, nn.Module]]
R = TypeVar("R")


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
        schedule: after the warm-up, "cosine" (to lr/100 at the last step), "constant", or "linear":
            constant until `decay_from` of the steps, then linearly towards zero (the CycleGAN anchors'
            rule: keep the rate for n_epochs, then decay it over n_epochs_decay).
        decay_from: where the "linear" schedule starts to decay, as a share of all steps (0-1).
        grad_clip: clip the gradient's global norm to this value; None = no clipping.
        seed: seed of the initial weights (set by the task), the batch order and the augmentation.
        amp: bfloat16 autocast for the forward pass (about 2x faster on CPUs with AMX/AVX512-BF16);
            on a CPU without them (`bf16_is_fast`) the run trains in float32 instead, since there the
            emulated bfloat16 is about 10x slower (BENCHMARKS.md, "Session 7").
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
    schedule: Literal["cosine", "constant", "linear"] = "cosine"
    decay_from: float = 0.0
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
        check_literals(self)
        if not 0.0 <= self.decay_from <= 1.0:
            raise InputError(f"decay_from must lie in [0, 1], got {self.decay_from}.")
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
        loss: scalar tensor that is minimised (with its graph when training) and logged.
        metrics: extra per-batch means to log (floats), e.g. the terms of the loss.
    """

    loss: torch.Tensor
    metrics: dict[str, float] = field(default_factory=dict)


@dataclass
class StepContext:
    """What `Task.step` gets besides the models, the batch and the optimisers.

    Attributes:
        config: the loop's settings.
        device: the training device.
        generator: the training batches' generator (draw augmentations from it, on the CPU).
    """

    config: TrainConfig
    device: torch.device
    generator: torch.Generator

    def autocast(self) -> AbstractContextManager:
        """bf16 autocast on the training device when `config.amp`, else a no-op context."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.config.amp)

    def update(self, loss: torch.Tensor, optimiser: torch.optim.Optimizer) -> None:
        """One optimiser step on `loss`: zero that optimiser's gradients, backward, clip the global norm
        of its parameters' gradients to `config.grad_clip`, step."""
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.grad_clip is not None:
            nn.utils.clip_grad_norm_([p for g in optimiser.param_groups for p in g["params"]], self.config.grad_clip)
        optimiser.step()


class Task:
    """A training task: its loss, and optionally its optimisers and its step (see the module docstring)."""

    def loss(self, models: Models, batch: Any, generator: torch.Generator | None) -> StepOutput:
        """Loss of the model(s) on a collated `batch` (on the training device; never edited).

        `generator` is given for training batches (draw augmentations from it, on the CPU) and is None
        for validation batches (no augmentation).
        """
        raise NotImplementedError

    def optimisers(self, models: Models, config: TrainConfig) -> dict[str, torch.optim.Optimizer]:
        """Default: one AdamW, "main", over every parameter of every model, at `config.lr`."""
        mods = [models] if isinstance(models, nn.Module) else list(models.values())
        params = [p for m in mods for p in m.parameters()]
        return {"main": torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)}

    def step(self, models: Models, batch: Any, optimisers: Mapping[str, torch.optim.Optimizer],
             ctx: StepContext) -> StepOutput:
        """Default: the loss under autocast, one update of the "main" optimiser."""
        with ctx.autocast():
            out = self.loss(models, batch, ctx.generator)
        ctx.update(out.loss, optimisers["main"])
        return out

    def state_dict(self) -> dict:
        """State the task keeps between steps (e.g. a GAN's image pools), saved in checkpoint.pt.
        Default: none."""
        return {}

    def load_state_dict(self, state: dict) -> None:
        """Restore what `state_dict` returned (called on resume; not called for checkpoints without it)."""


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

def distributed() -> tuple[int, int]:
    """(rank, world size), joining the process group under torchrun (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world


def barrier() -> None:
    """Wait for every rank (nothing in one process)."""
    if distributed()[1] > 1:
        import torch.distributed as dist

        dist.barrier()


def on_main(fn: Callable[[], R]) -> R | None:
    """Run `fn()` on rank 0 only (exports, dataset builds, logs), then wait for every rank; returns
    its result on rank 0, None elsewhere."""
    result = fn() if distributed()[0] == 0 else None
    barrier()
    return result


def _all_sum(values: list[float], world: int, device: torch.device) -> list[float]:
    if world == 1:
        return values
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def _gather(obj: Any, world: int) -> list:
    if world == 1:
        return [obj]
    import torch.distributed as dist

    out = [None] * world
    dist.all_gather_object(out, obj)
    return out


# --- helpers ---------------------------------------------------------------------------------------

def bf16_is_fast(device: torch.device) -> bool:
    """Whether bfloat16 autocast speeds training up on `device`: CUDA, or a CPU with AVX512-BF16 or
    AMX. On an AVX2-only CPU (e.g. the 2-core AMD EPYC of session 7) it ran ~10x slower than float32."""
    if device.type != "cpu":
        return True
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")  # private in torch 2.13: absent = no
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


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
        if config.schedule == "linear":
            # anchors: lr * (1 - max(0, e - n_epochs) / (n_epochs_decay + 1)), here per step
            hold = max(config.warmup_steps, int(round(config.decay_from * total_steps)))
            return 1.0 - max(0, step - hold) / (max(0, total_steps - hold) + 1)
        span = max(1, total_steps - config.warmup_steps)
        progress = min(1.0, (step - config.warmup_steps) / span)
        return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * progress))

    return f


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


def _as_dict(models: Models) -> dict[str, nn.Module]:
    return {SINGLE: models} if isinstance(models, nn.Module) else dict(models)


def _upgrade(state: dict) -> dict:
    """A checkpoint of the one-model loop (before format 2) in the current layout."""
    if "models" in state:
        return state
    state = dict(state)
    state["models"] = {SINGLE: state.pop("model")}
    if "optimizer" in state:
        state["optimizers"] = {"main": state.pop("optimizer")}
        state["schedulers"] = {"main": state.pop("scheduler")}
    return state


def _write_provenance(run_dir: Path, config: dict, weights: Sequence[str | Path], datasets: Sequence[str | Path],
                      resume: bool) -> None:
    """Append this call's provenance block to provenance.json."""
    path = run_dir / PROVENANCE
    calls = json.loads(path.read_text()).get("calls", []) if resume and path.is_file() else []
    block = provenance(config, [Path(w).resolve() for w in weights])
    block["datasets"] = [{"path": str(Path(d).resolve()), "sha256": sha256_file(d)} for d in datasets]
    block["resumed"] = resume
    fileio.write_json(path, {"format": "bronchopt-train-provenance/1", "calls": calls + [block]})


def fit(
    models: Models,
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
    weights: Sequence[str | Path] = (),
    datasets: Sequence[str | Path] = (),
) -> History:
    """Train `models` on `train_set` with `task`; write the run folder (see the module docstring).

    Args:
        models: the network, or a dict of named networks, freshly initialised (their weights are
            replaced by the checkpoint's on resume).
        task: supplies the loss of a batch, and optionally the optimisers and the step.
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
        weights: weight files the run loaded (initial weights, a frozen encoder), for provenance.json.
        datasets: the `dataset.json` files of the training and validation data, for provenance.json.
    Returns:
        The run's `History` (also in history.json).
    Raises:
        InputError: a training set smaller than one batch, or a run folder that holds another run
            (or nothing to resume).
    """
    threads = torch.get_num_threads()
    try:
        run = _Run(models, task, train_config, Path(run_dir), config, len(train_set))
        run.start(resume, weights, datasets)
        return run.train(train_set, val_set, progress, stop_after_steps, desc)
    finally:
        torch.set_num_threads(threads)


class _Run:
    """The state of one `fit` call: models, optimisers, schedules, RNGs, position and history."""

    def __init__(self, models: Models, task: Task, cfg: TrainConfig, run_dir: Path, config: dict, n_train: int):
        self.rank, self.world = distributed()
        torch.set_num_threads(cfg.threads)
        device = _resolve_device(cfg.device)
        if device.type == "cuda" and self.world > 1:
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
        if cfg.amp and not bf16_is_fast(device):
            cfg = replace(cfg, amp=False)  # emulated bf16 would be ~10x slower: train in float32
        if n_train < cfg.batch_size * self.world:
            raise InputError(f"The training set has {n_train} sample(s), fewer than one batch of "
                             f"{cfg.batch_size} per process; use a smaller --batch or more data.")
        self.task, self.cfg, self.run_dir, self.config, self.device = task, cfg, run_dir, config, device
        self.n_train = n_train
        self.single = isinstance(models, nn.Module)
        self.modules = _as_dict(models)  # unwrapped: what is saved and loaded
        for m in self.modules.values():
            m.to(device)
        self.optimisers = task.optimisers(models, cfg)
        total_steps = len(self._batches(0)) * cfg.epochs
        self.schedulers = {k: torch.optim.lr_scheduler.LambdaLR(o, _lr_lambda(cfg, total_steps))
                           for k, o in self.optimisers.items()}
        self.generator = torch.Generator().manual_seed(cfg.seed * 7919 + self.rank)
        torch.manual_seed(cfg.seed + self.rank)
        self.history = History()
        self.epoch, self.step_in_epoch = 0, 0
        self.running: dict = {"n": 0.0, "sums": {}, "seconds": 0.0}
        self.best_val = math.inf
        self._t_mark = time.perf_counter()

    def _batches(self, epoch: int) -> list[list[int]]:
        return _epoch_batches(self.n_train, self.cfg.batch_size, self.cfg.seed, epoch, self.rank, self.world)

    def start(self, resume: bool, weights: Sequence[str | Path], datasets: Sequence[str | Path]) -> None:
        """Check and prepare the run folder, restore the checkpoint on resume, wrap for DDP."""
        if self.rank == 0:
            _check_run_dir(self.run_dir, self.config, resume)
            fileio.ensure_writable_dir(self.run_dir, "run folder")
            if not resume:
                fileio.write_json(self.run_dir / CONFIG, self.config)
            _write_provenance(self.run_dir, self.config, weights, datasets, resume)
        barrier()
        if resume:
            self._restore(_upgrade(load_checkpoint(self.run_dir)))
        self.models = self._wrapped()

    def _restore(self, state: dict) -> None:
        for k, m in self.modules.items():
            m.load_state_dict(state["models"][k])
        for k, o in self.optimisers.items():
            o.load_state_dict(state["optimizers"][k])
            self.schedulers[k].load_state_dict(state["schedulers"][k])
        if len(state["generator"]) != self.world:
            raise InputError(f"{self.run_dir}: the run there used {len(state['generator'])} process(es); resume it "
                             f"with the same number.")
        self.generator.set_state(state["generator"][self.rank])
        torch.set_rng_state(state["torch_rng"])
        self.history = History(**state["history"])
        self.epoch, self.step_in_epoch, self.running = state["epoch"], state["step_in_epoch"], state["running"]
        self.best_val = state["best_val"]
        if state.get("task"):
            self.task.load_state_dict(state["task"])

    def _wrapped(self) -> Models:
        """The models as the task sees them: each trainable one in DistributedDataParallel under torchrun."""
        if self.world == 1:
            wrapped = self.modules
        else:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            wrapped = {k: DistributedDataParallel(m, device_ids=ids) if any(p.requires_grad for p in m.parameters())
                       else m for k, m in self.modules.items()}
        return wrapped[SINGLE] if self.single else wrapped

    def _set_mode(self, train: bool) -> None:
        for m in self.modules.values():
            m.train(train)

    def _lap(self) -> None:
        """Add the wall time since the last lap to the run's and the epoch's totals."""
        now = time.perf_counter()
        self.history.seconds += now - self._t_mark
        self.running["seconds"] += now - self._t_mark
        self._t_mark = now

    def checkpoint(self) -> None:
        """Write checkpoint.pt and history.json (rank 0; every rank's generator state is gathered)."""
        generators = _gather(self.generator.get_state(), self.world)
        if self.rank == 0:
            _save({"format": CHECKPOINT_FORMAT,
                   "models": {k: m.state_dict() for k, m in self.modules.items()},
                   "optimizers": {k: o.state_dict() for k, o in self.optimisers.items()},
                   "schedulers": {k: s.state_dict() for k, s in self.schedulers.items()},
                   "generator": generators, "torch_rng": torch.get_rng_state(),
                   "epoch": self.epoch, "step_in_epoch": self.step_in_epoch, "running": self.running,
                   "history": asdict(self.history), "best_val": self.best_val, "config": self.config,
                   "task": self.task.state_dict()},
                  self.run_dir / CHECKPOINT)
            fileio.write_json(self.run_dir / HISTORY, asdict(self.history))

    def _log_step(self, out: StepOutput) -> float:
        loss = float(out.loss.detach())
        self.history.step_loss.append(loss)
        self.running["n"] += 1
        for k, v in {"loss": loss, **out.metrics}.items():
            self.running["sums"][k] = self.running["sums"].get(k, 0.0) + float(v)
        return loss

    def train(self, train_set: Dataset, val_set: Dataset | None, progress: bool, stop_after_steps: int | None,
              desc: str) -> History:
        """Run epochs until the last, or until `stop_after_steps` steps of this call have run."""
        from tqdm import tqdm

        cfg = self.cfg
        ctx = StepContext(cfg, self.device, self.generator)
        steps = 0
        while self.epoch < cfg.epochs:
            batches = self._batches(self.epoch)
            # An own generator: a DataLoader draws its base seed from the global RNG otherwise, which would
            # shift the dropout stream of a resumed run by one draw.
            loader = DataLoader(train_set, batch_sampler=batches[self.step_in_epoch:], num_workers=cfg.workers,
                                collate_fn=default_collate,
                                generator=torch.Generator().manual_seed(cfg.seed + self.epoch))
            self._set_mode(True)
            bar = tqdm(total=len(batches), initial=self.step_in_epoch, disable=not progress or self.rank != 0,
                       desc=f"{desc} epoch {self.epoch + 1}/{cfg.epochs}", unit="step", dynamic_ncols=True)
            for batch in loader:
                out = self.task.step(self.models, _to_device(batch, self.device), self.optimisers, ctx)
                for s in self.schedulers.values():
                    s.step()
                loss = self._log_step(out)
                self.step_in_epoch += 1
                steps += 1
                bar.update(1)
                lr = next(iter(self.schedulers.values())).get_last_lr()[0]
                bar.set_postfix(loss=f"{loss:.4f}", lr=f"{lr:.2e}")
                stopping = stop_after_steps is not None and steps >= stop_after_steps
                mid_epoch = self.step_in_epoch < len(batches)
                if mid_epoch and (stopping or (cfg.checkpoint_every and self.step_in_epoch % cfg.checkpoint_every == 0)):
                    self._lap()
                    self.checkpoint()
                if stopping and mid_epoch:
                    bar.close()
                    return self.history
            bar.close()
            self._end_epoch(val_set, progress, desc)
            if stop_after_steps is not None and steps >= stop_after_steps:
                return self.history
        barrier()
        return self.history

    def _end_epoch(self, val_set: Dataset | None, progress: bool, desc: str) -> None:
        """Reduce the epoch's means over ranks, validate, keep the best weights, checkpoint, plot."""
        from tqdm import tqdm

        keys = sorted(self.running["sums"])
        sums = _all_sum([self.running["sums"][k] for k in keys] + [self.running["n"]], self.world, self.device)
        record = {"epoch": self.epoch + 1, **{f"train_{k}": s / sums[-1] for k, s in zip(keys, sums[:-1])}}
        record["val_loss"] = None
        if val_set is not None and len(val_set):
            record.update(self._validate(val_set))
        record["lr"] = next(iter(self.schedulers.values())).get_last_lr()[0]
        self._lap()
        epoch_s = self.running["seconds"]
        record["seconds"] = round(epoch_s, 2)
        self.history.epochs.append(record)
        self.epoch, self.step_in_epoch = self.epoch + 1, 0
        self.running = {"n": 0.0, "sums": {}, "seconds": 0.0}
        score = record["val_loss"] if record["val_loss"] is not None else -self.epoch
        if self.rank == 0 and score < self.best_val:
            _save({"format": CHECKPOINT_FORMAT, "models": {k: m.state_dict() for k, m in self.modules.items()},
                   "epoch": self.epoch, "record": record, "config": self.config}, self.run_dir / BEST)
        self.best_val = min(self.best_val, score)
        self.checkpoint()
        if self.rank == 0:
            plot_history(self.history, self.run_dir / PLOT)
            if progress:
                val = f", val {record['val_loss']:.4f}" if record["val_loss"] is not None else ""
                tqdm.write(f"{desc} epoch {self.epoch}/{self.cfg.epochs}: train {record['train_loss']:.4f}{val} "
                           f"({epoch_s:.0f} s)")

    @torch.no_grad()
    def _validate(self, val_set: Dataset) -> dict:
        """Mean validation loss and metrics over this rank's share of val_set, summed over ranks."""
        cfg = self.cfg
        self._set_mode(False)
        idx = list(range(self.rank, len(val_set), self.world))
        batches = [idx[i:i + cfg.batch_size] for i in range(0, len(idx), cfg.batch_size)]
        loader = DataLoader(val_set, batch_sampler=batches, num_workers=cfg.workers, collate_fn=default_collate,
                            generator=torch.Generator().manual_seed(0))
        sums: dict[str, float] = {}
        count = 0
        for batch in loader:
            size = len(next(iter(batch.values()))) if isinstance(batch, dict) else len(batch[0])
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=cfg.amp):
                out = self.task.loss(self.models, _to_device(batch, self.device), None)
            for k, v in {"loss": float(out.loss), **out.metrics}.items():
                sums[k] = sums.get(k, 0.0) + float(v) * size
            count += size
        keys = sorted(sums)
        total = _all_sum([sums[k] for k in keys] + [float(count)], self.world, self.device)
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
                     config: dict, fmt: str, counted: nn.Module | None = None, name: str = SINGLE, **extra) -> dict:
    """Load the best epoch's weights (`best.pt`, the model stored under `name`) into `model` and return
    the metadata of its export: format, parameter count (of `counted`, default `model`), best epoch and
    its losses, every epoch's record, training seconds, threads, machine, the run's config, and `extra`
    fields."""
    import platform

    best = _upgrade(load_checkpoint(run_dir, BEST))
    model.load_state_dict(best["models"][name])
    counted = model if counted is None else counted
    return {"format": fmt, "parameters": sum(p.numel() for p in counted.parameters() if p.requires_grad),
            **extra, "best_epoch": best["epoch"], "best": best["record"], "epochs": history.epochs,
            "train_seconds": round(history.seconds, 1), "threads": train_config.threads,
            "machine": f"{platform.platform()}; {os.cpu_count()} CPU(s); torch {torch.__version__}",
            "config": config}
