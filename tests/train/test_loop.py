"""The trainer loop: determinism, resumption to the bit, run-folder checks."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest
import torch
from torch import nn
from torch.utils.data import Dataset

from bronchopt.errors import InputError
from bronchopt.train.loop import BEST, CHECKPOINT, StepOutput, Task, TrainConfig, fit, load_checkpoint


class Toy(Dataset):
    """y = x . w + noise, 40 samples of 6 features."""

    def __init__(self, n: int = 40) -> None:
        g = torch.Generator().manual_seed(123)
        self.x = torch.randn(n, 6, generator=g)
        self.y = self.x @ torch.arange(1.0, 7.0) + 0.1 * torch.randn(n, generator=g)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict:
        return {"x": self.x[i], "y": self.y[i]}


class ToyTask(Task):
    """MSE with input jitter from the loop's generator (so its state matters for resumption)."""

    def loss(self, model, batch, generator):
        x = batch["x"]
        if generator is not None:
            x = x + 0.05 * torch.randn(x.shape, generator=generator)
        err = model(x)[:, 0] - batch["y"]
        return StepOutput(loss=(err ** 2).mean(), metrics={"mae": float(err.detach().abs().mean())})


def toy_model(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    # dropout draws from the global RNG, whose state the checkpoint must carry too
    return nn.Sequential(nn.Linear(6, 16), nn.ReLU(), nn.Dropout(0.2), nn.Linear(16, 1))


def run(tmp, seed=0, epochs=3, resume=False, stop=None, config_extra=None):
    cfg = TrainConfig(epochs=epochs, batch_size=8, lr=1e-2, warmup_steps=2, seed=seed, amp=False, checkpoint_every=0)
    config = {"train": asdict(cfg), **(config_extra or {})}
    model = toy_model(seed)
    hist = fit(model, ToyTask(), Toy(), Toy(16), cfg, tmp, config, resume=resume, progress=False,
               stop_after_steps=stop)
    return hist, model


def test_resume_matches_uninterrupted_run(tmp_path):
    full, m_full = run(tmp_path / "a")
    assert len(full.step_loss) == 3 * 5 and len(full.epochs) == 3
    part, _ = run(tmp_path / "b", stop=7)  # stops mid epoch 2, after writing a checkpoint
    assert len(part.step_loss) == 7 and len(part.epochs) == 1
    assert load_checkpoint(tmp_path / "b")["step_in_epoch"] == 2
    resumed, m_res = run(tmp_path / "b", resume=True)
    assert resumed.step_loss == full.step_loss  # bit-identical
    calls = json.loads((tmp_path / "b" / "provenance.json").read_text())["calls"]
    assert [c["resumed"] for c in calls] == [False, True]  # one provenance block per call
    assert [e["val_loss"] for e in resumed.epochs] == [e["val_loss"] for e in full.epochs]
    for a, b in zip(m_full.state_dict().values(), m_res.state_dict().values()):
        assert torch.equal(a, b)


def test_deterministic_with_seed_and_learns(tmp_path):
    a, _ = run(tmp_path / "a", seed=5)
    b, _ = run(tmp_path / "b", seed=5)
    c, _ = run(tmp_path / "c", seed=6)
    assert a.step_loss == b.step_loss
    assert a.step_loss != c.step_loss
    assert a.epochs[-1]["train_loss"] < a.epochs[0]["train_loss"]
    assert "train_mae" in a.epochs[0] and "val_mae" in a.epochs[0]


def test_run_folder_files(tmp_path):
    hist, _ = run(tmp_path / "r", epochs=2)
    r = tmp_path / "r"
    for name in ("config.json", CHECKPOINT, BEST, "history.json", "loss.png"):
        assert (r / name).is_file(), name
    assert json.loads((r / "config.json").read_text())["train"]["epochs"] == 2
    best = load_checkpoint(r, BEST)
    assert best["record"]["val_loss"] == min(e["val_loss"] for e in hist.epochs)
    assert json.loads((r / "history.json").read_text())["step_loss"] == hist.step_loss


def test_run_folder_errors(tmp_path):
    run(tmp_path / "r", epochs=1)
    with pytest.raises(InputError, match="already holds"):
        run(tmp_path / "r", epochs=1)
    with pytest.raises(InputError, match="other settings"):
        run(tmp_path / "r", epochs=2, resume=True)
    with pytest.raises(InputError, match="nothing to resume"):
        run(tmp_path / "empty", resume=True)
    cfg = TrainConfig(batch_size=64, amp=False)
    with pytest.raises(InputError, match="fewer than one batch"):
        fit(toy_model(0), ToyTask(), Toy(), None, cfg, tmp_path / "s", {}, progress=False)
    with pytest.raises(InputError):
        TrainConfig(epochs=0)
    with pytest.raises(InputError):
        TrainConfig(lr=-1.0)


# --- two models, two optimisers: a toy GAN ------------------------------------------------------------

class Real(Dataset):
    """Samples of N(3, 0.5^2): what the generator should learn to produce."""

    def __init__(self, n: int = 96) -> None:
        self.x = 3.0 + 0.5 * torch.randn(n, 1, generator=torch.Generator().manual_seed(7))

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict:
        return {"x": self.x[i]}


class ToyGAN(Task):
    """Alternating steps: the discriminator on real vs detached fakes, then the generator against it."""

    def optimisers(self, models, config):
        return {"g": torch.optim.Adam(models["g"].parameters(), lr=config.lr, betas=(0.5, 0.9)),
                "d": torch.optim.Adam(models["d"].parameters(), lr=config.lr, betas=(0.5, 0.9))}

    @staticmethod
    def _fake(models, n, generator):
        z = torch.randn(n, 2, generator=generator) if generator is not None else torch.ones(n, 2)
        return models["g"](z)

    def step(self, models, batch, optimisers, ctx):
        real = batch["x"]
        bce = nn.functional.binary_cross_entropy_with_logits
        with ctx.autocast():
            fake = self._fake(models, len(real), ctx.generator).detach()
            logits = models["d"](torch.cat([real, fake]))[:, 0]
            target = torch.cat([torch.ones(len(real)), torch.zeros(len(real))])
            d_loss = bce(logits, target)
        ctx.update(d_loss, optimisers["d"])
        with ctx.autocast():
            g_loss = bce(models["d"](self._fake(models, len(real), ctx.generator))[:, 0], torch.ones(len(real)))
        ctx.update(g_loss, optimisers["g"])
        return StepOutput(loss=g_loss, metrics={"d_loss": float(d_loss.detach())})

    def loss(self, models, batch, generator):
        fake = self._fake(models, len(batch["x"]), generator)
        return StepOutput(loss=(fake.mean() - 3.0).abs(), metrics={"fake_mean": float(fake.mean())})


def gan_models(seed: int) -> dict:
    torch.manual_seed(seed)
    return {"g": nn.Linear(2, 1), "d": nn.Sequential(nn.Linear(1, 16), nn.LeakyReLU(0.2), nn.Linear(16, 1))}


def run_gan(tmp, epochs=6, resume=False, stop=None):
    cfg = TrainConfig(epochs=epochs, batch_size=8, lr=5e-2, warmup_steps=0, schedule="constant", amp=False,
                      checkpoint_every=0)
    models = gan_models(0)
    hist = fit(models, ToyGAN(), Real(), Real(16), cfg, tmp, {"train": asdict(cfg)}, resume=resume, progress=False,
               stop_after_steps=stop)
    return hist, models


def test_a_two_model_gan_trains_checkpoints_and_resumes(tmp_path):
    full, m_full = run_gan(tmp_path / "a")
    assert len(full.step_loss) == 6 * 12
    start = float(gan_models(0)["g"](torch.ones(1, 2)).detach().mean())
    # the generator's output (validation: z = 1) moved from its start towards the real mean 3
    assert abs(full.epochs[-1]["val_fake_mean"] - 3.0) < 0.25 * abs(start - 3.0)
    assert "train_d_loss" in full.epochs[0]
    state = load_checkpoint(tmp_path / "a")
    assert set(state["models"]) == {"g", "d"} and set(state["optimizers"]) == {"g", "d"}
    part, _ = run_gan(tmp_path / "b", stop=29)  # mid epoch 3
    assert len(part.step_loss) == 29
    resumed, m_res = run_gan(tmp_path / "b", resume=True)
    assert resumed.step_loss == full.step_loss  # bit-identical, both optimisers' states restored
    for name in ("g", "d"):
        for a, b in zip(m_full[name].state_dict().values(), m_res[name].state_dict().values()):
            assert torch.equal(a, b)
    assert set(load_checkpoint(tmp_path / "b", BEST)["models"]) == {"g", "d"}


def test_linear_schedule_holds_then_decays_towards_zero():
    """The CycleGAN anchors' rule: the rate is held for `decay_from` of the steps, then falls linearly."""
    from bronchopt.train.loop import _lr_lambda

    f = _lr_lambda(TrainConfig(warmup_steps=0, schedule="linear", decay_from=0.5), total_steps=100)
    assert f(0) == 1.0 and f(50) == 1.0
    values = [f(s) for s in range(50, 100)]
    assert all(a > b for a, b in zip(values, values[1:]))  # strictly decreasing
    assert 0.0 < f(99) < 0.05
    assert abs((f(60) - f(70)) - (f(80) - f(90))) < 1e-12  # linear
    with pytest.raises(InputError):
        TrainConfig(schedule="linear", decay_from=1.5)


class _CountingTask(ToyTask):
    """A task with state between steps (like a GAN's image pools): how many steps it has seen."""

    def __init__(self) -> None:
        self.seen = 0

    def loss(self, model, batch, generator):
        if generator is not None:
            self.seen += 1
        return super().loss(model, batch, generator)

    def state_dict(self):
        return {"seen": self.seen}

    def load_state_dict(self, state):
        self.seen = state["seen"]


def test_task_state_is_checkpointed_and_restored(tmp_path):
    cfg = TrainConfig(epochs=2, batch_size=8, lr=1e-2, warmup_steps=0, amp=False, checkpoint_every=0)
    config = {"train": asdict(cfg)}
    task = _CountingTask()
    fit(toy_model(0), task, Toy(), None, cfg, tmp_path, config, progress=False, stop_after_steps=3)
    assert task.seen == 3 and load_checkpoint(tmp_path)["task"] == {"seen": 3}
    resumed = _CountingTask()
    fit(toy_model(0), resumed, Toy(), None, cfg, tmp_path, config, resume=True, progress=False)
    assert resumed.seen == 10  # 3 restored + the 7 steps left of 2 epochs of 5


class AutocastProbe(ToyTask):
    """Records whether bf16 autocast was on in each loss call."""

    def __init__(self) -> None:
        self.seen: list[bool] = []

    def loss(self, model, batch, generator):
        self.seen.append(torch.is_autocast_enabled("cpu"))
        return super().loss(model, batch, generator)


@pytest.mark.parametrize("fast", [False, True])
def test_amp_runs_in_float32_where_bf16_would_be_emulated(tmp_path, monkeypatch, fast):
    import bronchopt.train.loop as loop

    assert loop.bf16_is_fast(torch.device("cuda")) is True      # the real check: only CPUs can lack it
    monkeypatch.setattr(loop, "bf16_is_fast", lambda device: fast)
    cfg = TrainConfig(epochs=1, batch_size=8, lr=1e-2, warmup_steps=2, amp=True, checkpoint_every=0, device="cpu")
    task = AutocastProbe()
    fit(toy_model(0), task, Toy(), Toy(16), cfg, tmp_path / "r", {"train": asdict(cfg)}, progress=False)
    assert task.seen and set(task.seen) == {fast}
