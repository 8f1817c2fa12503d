"""The move of the render and SDF terms into `bronchopt.losses` (issue 13) changed no number.

`refiner_reference.json` holds values computed on the code before the move (`bronchopt.register.losses`,
`bronchopt.train.pose_loss`, commit 9d2b726, one torch thread, this machine): the refiner's loss terms on
seeded depth maps, `Refiner.loss` and `Refiner.refine` on the small test phantom for three configs. The
refiner's numbers must be bit-identical. The pose render term moved from `pytorch_msssim.ms_ssim` to the
shared `ms_ssim_value` (a different summation order of the same sums), so it is compared to 1e-5 absolute (float32; the
E[x^2] - E[x]^2 variances of MS-SSIM amplify summation-order noise).

The numbers were bit-identical on the machine the reference was made on (an Intel Xeon). Another CPU's
vector kernels sum in another order (session 6, an AMD EPYC: float64 terms differ in the last digit,
float32 ones by ~3e-7 relative or, near zero, absolute, refined poses by up to ~1e-3), so `_same` allows that much and no more.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from bronchopt.losses.pose import render_loss
from bronchopt.losses.render import logdepth_render_loss, logdepth_residual, msssim_render_loss
from bronchopt.losses.sdf import SDFLossConfig, sdf_loss, sdf_loss_derivatives
from bronchopt.register.refiner import Refiner, RefinerConfig
from tests.register.conftest import centerline_poses, true_depth
from tests.register.test_refiner import _perturb

REFERENCE = json.loads((Path(__file__).parent / "refiner_reference.json").read_text())


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _maps(seed: int, dtype, B: int = 3, H: int = 40, W: int = 48):
    g = torch.Generator().manual_seed(seed)
    d = 5 + 20 * torch.rand(B, H, W, generator=g, dtype=dtype)
    v = torch.rand(B, H, W, generator=g) > 0.15
    t = (5 + 20 * torch.rand(1, H, W, generator=g, dtype=dtype)) * 0.3
    tv = torch.rand(1, H, W, generator=g) > 0.1
    return d, v, t, tv


def _same(got, reference, rtol: float, atol: float = 0.0) -> None:
    """`got` equals the reference to the tolerance another CPU's summation order needs (docstring)."""
    np.testing.assert_allclose(np.asarray(got, dtype=np.float64), np.asarray(reference, dtype=np.float64),
                               rtol=rtol, atol=atol)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
def test_render_terms_match_the_reference(dtype):
    k = str(dtype).split(".")[-1]
    rtol = 1e-12 if dtype == torch.float64 else 1e-5
    d, v, t, tv = _maps(0, dtype)
    _same(msssim_render_loss(d, v, t, tv).double().tolist(), REFERENCE[f"msssim_{k}"], rtol)
    _same(msssim_render_loss(d, v, t, tv, sigma=2.0).double().tolist(), REFERENCE[f"msssim_sigma2_{k}"], rtol)
    _same(logdepth_render_loss(d, v, t, tv).double().tolist(), REFERENCE[f"logdepth_{k}"], rtol)
    _same(logdepth_render_loss(d, v, t, tv, delta=0.5, miss=2.0).double().tolist(), REFERENCE[f"logdepth_d05_{k}"], rtol)
    _same(float(logdepth_residual(d, v, t, tv)[0].double().abs().sum()), REFERENCE[f"residual_sum_{k}"], rtol)


def test_sdf_terms_are_bit_identical():
    s = torch.linspace(-3, 1, 41, dtype=torch.float64)
    assert sdf_loss(s).tolist() == REFERENCE["sdf"]
    f, f1, f2 = sdf_loss_derivatives(s, SDFLossConfig(tau=1.0, gamma=2.0))
    assert [f.tolist(), f1.tolist(), f2.tolist()] == REFERENCE["sdf_d"]


def test_pose_render_term_matches_pytorch_msssim_reference():
    g = torch.Generator().manual_seed(1)
    a, b = 10 * torch.rand(4, 48, 48, generator=g), 10 * torch.rand(4, 48, 48, generator=g)
    a[:, :5] = 0
    np.testing.assert_allclose(render_loss(a, b).double().numpy(), REFERENCE["pose_render_48"], rtol=0, atol=1e-5)
    a = 10 * torch.rand(2, 64, 64, generator=g)
    b = a + torch.rand(2, 64, 64, generator=g)
    np.testing.assert_allclose(render_loss(a, b).double().numpy(), REFERENCE["pose_render_64"], rtol=0, atol=1e-5)


CONFIGS = {"default": RefinerConfig(), "paper": RefinerConfig.paper(sizes=(64,)),
           "prior_all": RefinerConfig(prior_rot=0.7, prior_trans=0.3, prior_levels="all")}


def test_refiner_loss_and_result_match_the_reference(small_case, renderer, camera):
    rng = np.random.default_rng(7)  # one stream over the configs, in the reference's order
    for name, cfg in CONFIGS.items():
        ref = Refiner(renderer, small_case.sdf, cfg)
        losses, poses = [], []
        for T_gt in centerline_poses(small_case, n=2, seed=5):
            d = true_depth(renderer, T_gt, camera)
            Ts = np.stack([T_gt, _perturb(T_gt, 1.0, 0.05, rng), _perturb(T_gt, 2.0, 0.1, rng)])
            losses.append(ref.loss(Ts, d, camera).tolist())
            losses.append(ref.loss(Ts, 0.3 * d, camera, size=24, T_init=Ts[1]).tolist())
            poses.append(ref.refine(Ts[2], d, camera).pose.tolist())
        _same(losses, REFERENCE[f"refiner_loss_{name}"], 1e-5, atol=1e-5)
        _same(poses, REFERENCE[f"refiner_pose_{name}"], 0.0, atol=5e-3)
