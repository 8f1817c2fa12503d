"""Distributed training: two CPU processes (torchrun, gloo) on a tiny encoder task and a tiny pose task
end with identical weights on both ranks and one export each."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

WORKER = Path(__file__).with_name("ddp_worker.py")
REPO = Path(__file__).resolve().parents[2]


def test_two_processes_train_the_encoder_and_the_pose_head_in_step(tiny_depth_data, tmp_path):
    out = tmp_path / "runs"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(WORKER),
           str(tiny_depth_data), str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-4000:]
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["world"] == ranks[1]["world"] == 2
    for name in ("encoder", "pose"):
        assert ranks[0]["trained"][name] == ranks[1]["trained"][name], f"{name}: the ranks' weights differ"
    assert ranks[0]["pose_epochs"] == 2
    for run, export in (("encoder", "encoder.pt"), ("pose", "pose_net.pt")):
        files = sorted(p.name for p in (out / run).iterdir())
        assert files.count(export) == 1 and not [f for f in files if f.startswith(".") or f.endswith(".tmp")], files
        calls = json.loads((out / run / "provenance.json").read_text())["calls"]
        assert len(calls) == 1  # written once, by rank 0
    # the 24 pairs in batches of 4 per rank: 3 steps per epoch per rank
    history = json.loads((out / "pose" / "history.json").read_text())
    assert len(history["step_loss"]) == 2 * 3
