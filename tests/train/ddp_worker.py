"""One rank of the DDP test (`test_ddp.py`): a tiny encoder run, then a tiny pose run on its export.

Run by `torchrun --nproc_per_node=2 tests/train/ddp_worker.py DATA OUT`; each rank writes
`OUT/rank<r>.json` with a digest of each model's weights as this rank holds them when training ends
(taken just before the export step loads the best epoch), so the test can check that DDP kept the
ranks' weights identical.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import torch

import bronchopt.train.encoder as encoder_task
import bronchopt.train.pose as pose_task
from bronchopt.fileio import write_json
from bronchopt.models.encoder import EncoderConfig
from bronchopt.models.pose_net import PoseNetConfig
from bronchopt.train.loop import TrainConfig, distributed

TRAINED: dict[str, str] = {}


def digest(state: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(state):
        h.update(k.encode())
        h.update(state[k].detach().float().cpu().numpy().tobytes())
    return h.hexdigest()


def recording(module, name: str):
    """The task module's `best_export_meta`, digesting the model it is given first."""
    original = module.best_export_meta

    def wrapper(model, *args, **kwargs):
        TRAINED[name] = digest(model.state_dict())
        return original(model, *args, **kwargs)

    module.best_export_meta = wrapper


def main(data: Path, out: Path) -> None:
    rank, world = distributed()
    torch.set_num_threads(1)
    recording(encoder_task, "encoder")
    recording(pose_task, "pose")
    loop = TrainConfig(epochs=2, batch_size=4, lr=1e-3, warmup_steps=1, amp=False, checkpoint_every=0)
    enc = EncoderConfig(patch_size=8, dim=32, depth=1, heads=2, n_registers=1)
    encoder_task.train_encoder([data], out / "encoder", train_config=loop, progress=False,
                               task_config=encoder_task.EncoderTaskConfig(encoder=enc, size=32, proj_dim=16,
                                                                          dense_samples=4))
    net = PoseNetConfig(feature_dim=32, dim=32, heads=2, fuser_layers=1, head_layers=1)
    meta = pose_task.train_pose([data], out / "pose", out / "encoder" / "encoder.pt", train_config=loop,
                                task_config=pose_task.PoseTaskConfig(net=net, size=32, render_size=40), progress=False)
    write_json(out / f"rank{rank}.json", {"world": world, "trained": TRAINED, "pose_epochs": len(meta["epochs"])})


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
