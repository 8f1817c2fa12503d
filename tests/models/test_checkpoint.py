"""Weight interpolation of two checkpoints (WiSE-FT, session 8's depth candidates) and its script."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bronchopt.errors import InputError
from bronchopt.models.checkpoint import interpolate_weights, load_checkpoint_file
from bronchopt.models.depth_net import CHECKPOINT_FORMAT, DepthNet, DepthNetConfig, save_depth_net

SMALL = DepthNetConfig(size=32, channels=(4, 8, 8), head_channels=4)
SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "weight_soup.py"


def _payload(seed: int, path: Path, config: DepthNetConfig = SMALL) -> dict:
    torch.manual_seed(seed)
    net = DepthNet(config)
    net.train()
    net(torch.rand(2, 3, config.size, config.size))  # move BatchNorm's running statistics off their start
    save_depth_net(net.eval(), path, half=False)
    return load_checkpoint_file(path, CHECKPOINT_FORMAT, "depth-network", "bronchopt train depth")


def test_interpolation_ends_and_middle(tmp_path):
    a, b = _payload(0, tmp_path / "a.pt"), _payload(1, tmp_path / "b.pt")
    for alpha, want in ((0.0, a), (1.0, b)):
        got = interpolate_weights(a, b, alpha)
        assert all(torch.allclose(got[k].float(), want["state_dict"][k].float()) for k in got)
    mid = interpolate_weights(a, b, 0.25)
    sa, sb = a["state_dict"], b["state_dict"]
    stats = [k for k in mid if k.endswith("running_mean")]
    assert stats and any(not torch.equal(sa[k], sb[k]) for k in stats)
    for k, v in mid.items():
        if v.is_floating_point():
            assert torch.allclose(v, 0.75 * sa[k] + 0.25 * sb[k], atol=1e-6), k
        else:  # the batch counter is the base's
            assert torch.equal(v, sa[k]), k
    DepthNet(SMALL).load_state_dict(mid)  # loads strictly
    assert torch.equal(sa[stats[0]], load_checkpoint_file(tmp_path / "a.pt", CHECKPOINT_FORMAT, "d", "x")
                       ["state_dict"][stats[0]])  # pure: the inputs are not edited


def test_interpolation_refuses_bad_input(tmp_path):
    a = _payload(0, tmp_path / "a.pt")
    other = _payload(1, tmp_path / "o.pt", DepthNetConfig(size=32, channels=(4, 8, 16), head_channels=4))
    with pytest.raises(InputError, match="one architecture"):
        interpolate_weights(a, other, 0.5)
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        interpolate_weights(a, a, 1.5)


def test_script_writes_a_loadable_soup_and_refuses_bad_input(tmp_path):
    _payload(0, tmp_path / "a.pt")
    _payload(1, tmp_path / "b.pt")
    out = tmp_path / "soup.pt"
    run = [sys.executable, str(SCRIPT), str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--out", str(out)]
    ok = subprocess.run(run + ["--alpha", "0.5"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    soup = load_checkpoint_file(out, CHECKPOINT_FORMAT, "depth-network", "x")
    assert soup["meta"]["soup"]["alpha"] == 0.5
    out.unlink()
    bad_alpha = run + ["--alpha", "2"]
    missing = [sys.executable, str(SCRIPT), str(tmp_path / "missing.pt"), str(tmp_path / "b.pt"),
               "--alpha", "0.5", "--out", str(out)]
    for args in (bad_alpha, missing):
        r = subprocess.run(args, capture_output=True, text=True)
        assert r.returncode == 2 and r.stderr.startswith("error: ") and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
        assert not out.exists()
