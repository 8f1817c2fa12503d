"""DepthNet and the DepthEstimator interface: shapes, positivity, resizing, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bronchopt.config import from_dict
from bronchopt.errors import InputError
from bronchopt.models.depth_net import (DEFAULT_TTA, SHIPPED_CHECKPOINT, DepthEstimator, DepthNet, DepthNetConfig,
                                        DepthNetEstimator, load_depth_estimator, parameter_count, save_depth_net)

SMALL = DepthNetConfig(size=32, channels=(4, 8, 8), head_channels=4)


@pytest.fixture(scope="module")
def shipped() -> DepthEstimator:
    return load_depth_estimator()


@pytest.mark.parametrize("shape", [(128, 128), (200, 200), (64, 96), (37, 51)])
def test_estimator_shape_and_positivity(shape):
    torch.manual_seed(0)
    est = DepthNetEstimator(DepthNet(SMALL))
    rgb = torch.rand(2, 3, *shape)
    before = rgb.clone()
    d = est(rgb)
    assert d.shape == (2, *shape) and d.dtype == torch.float32
    assert torch.isfinite(d).all() and (d > 0).all()
    assert torch.equal(rgb, before)  # the input is not edited
    assert not d.requires_grad
    # geometric mean 1 per image (at the working size; resizing out keeps it close)
    assert torch.allclose(torch.log(d).mean(dim=(1, 2)), torch.zeros(2), atol=0.05)


def test_forward_output_and_validation():
    net = DepthNet(SMALL)
    out = net(torch.rand(3, 3, 32, 32))
    assert out.log_depth.shape == (3, 32, 32)
    assert torch.allclose(torch.log(out.depth).mean(dim=(1, 2)), torch.zeros(3), atol=1e-5)
    with pytest.raises(ValueError):
        DepthNetEstimator(net)(torch.rand(3, 32, 32))
    with pytest.raises(ValueError):
        DepthNetConfig(size=100)  # not a multiple of 32
    with pytest.raises(ValueError):
        from_dict(DepthNetConfig, {"size": 128, "width": 3})


def test_default_size_is_small():
    n = parameter_count(DepthNet())
    assert 0.5e6 <= n <= 1.5e6


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(1)
    net = DepthNet(SMALL).eval()
    path = tmp_path / "d.pt"
    save_depth_net(net, path, meta={"note": "test"}, half=False)
    est = load_depth_estimator(path)  # with the default test-time augmentation
    rgb = torch.rand(1, 3, 32, 32)
    assert est.tta == DEFAULT_TTA
    assert torch.allclose(est(rgb), DepthNetEstimator(net, DEFAULT_TTA)(rgb), atol=1e-6)
    assert torch.allclose(load_depth_estimator(path, tta=1)(rgb), DepthNetEstimator(net)(rgb), atol=1e-6)
    save_depth_net(net, path, half=True)
    assert torch.allclose(load_depth_estimator(path, tta=1)(rgb), DepthNetEstimator(net)(rgb), rtol=2e-2)


def test_bad_checkpoints(tmp_path):
    with pytest.raises(InputError):
        load_depth_estimator(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError):
        load_depth_estimator(junk)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, other)
    with pytest.raises(InputError):
        load_depth_estimator(other)


def test_shipped_checkpoint(shipped):
    assert SHIPPED_CHECKPOINT.is_file() and SHIPPED_CHECKPOINT.stat().st_size <= 5 * 1024 * 1024
    assert SHIPPED_CHECKPOINT.with_suffix(".json").is_file()
    # the shipped estimator: depth_net.pt over the four quarter turns
    assert isinstance(shipped, DepthEstimator) and isinstance(shipped, DepthNetEstimator)
    assert shipped.tta == DEFAULT_TTA == 4 and shipped.elements == (0, 1, 2, 3)
    assert not shipped.net.training and shipped.device.type == "cpu"
    assert all(not p.requires_grad or p.grad is None for p in shipped.net.parameters())
    d = shipped(torch.rand(1, 3, 200, 200))
    assert d.shape == (1, 200, 200) and (d > 0).all()
    # a TTA given: the same network with that augmentation
    single = load_depth_estimator(tta=1)
    assert isinstance(single, DepthNetEstimator) and single.elements == (0,)


def test_dihedral_inverse_undoes_each_element():
    from bronchopt.images import dihedral, dihedral_inverse

    x = torch.arange(2 * 3 * 4 * 4, dtype=torch.float32).reshape(2, 3, 4, 4)
    assert len({tuple(dihedral(x, k).flatten().tolist()) for k in range(8)}) == 8
    for k in range(8):
        assert torch.equal(dihedral_inverse(dihedral(x, k), k), x)
    with pytest.raises(ValueError):
        dihedral_inverse(x, 8)


def test_test_time_augmentation_averages_the_turned_back_predictions():
    from bronchopt.images import dihedral, dihedral_inverse

    torch.manual_seed(0)
    net = DepthNet(SMALL).eval()
    rgb = torch.rand(2, 3, 32, 32)  # the working size: no resizing between the net and the check
    plain, flip = DepthNetEstimator(net), DepthNetEstimator(net, tta=2)
    with torch.no_grad():
        z = torch.stack([dihedral_inverse(net(dihedral(rgb, k)).log_depth, k) for k in (0, 4)]).mean(0)
    expected = torch.exp(z - z.mean(dim=(-2, -1), keepdim=True))
    assert torch.allclose(flip(rgb), expected, atol=1e-5)
    assert not torch.allclose(flip(rgb), plain(rgb), atol=1e-3)  # an untrained net is not symmetric
    # averaging over the whole group makes the estimate equivariant: turn the image, the depth turns
    full = DepthNetEstimator(net, tta=8)
    for k in (1, 4, 7):
        assert torch.allclose(full(dihedral(rgb, k)), dihedral(full(rgb), k), atol=1e-4)
    assert DepthNetEstimator(net).tta == 1 and load_depth_estimator(tta=4).tta == 4
    with pytest.raises(ValueError):
        DepthNetEstimator(net, tta=3)


def test_an_ensemble_weighs_its_members_by_their_elements():
    from bronchopt.models.depth_net import DepthEnsemble

    torch.manual_seed(0)
    a, b = DepthNet(SMALL).eval(), DepthNet(SMALL).eval()
    rgb = torch.rand(2, 3, 32, 32)
    # one network split over the quarter turns is that network with tta 4
    split = DepthEnsemble([DepthNetEstimator(a, elements=(0, 2)), DepthNetEstimator(a, elements=(1, 3))])
    assert torch.allclose(split(rgb), DepthNetEstimator(a, tta=4)(rgb), atol=1e-5) and split.tta == 4
    # two networks: the log-depth is the element-weighted mean of theirs (3 : 1 here)
    ens = DepthEnsemble([DepthNetEstimator(a, elements=(0, 1, 2)), DepthNetEstimator(b, elements=(3,))])
    with torch.no_grad():
        z = (3 * DepthNetEstimator(a, elements=(0, 1, 2)).log_depth(rgb) + DepthNetEstimator(b, elements=(3,)).log_depth(rgb)) / 4
    assert torch.allclose(ens(rgb), torch.exp(z - z.mean(dim=(-2, -1), keepdim=True)), atol=1e-5)
    assert not torch.allclose(ens(rgb), DepthNetEstimator(a, tta=4)(rgb), atol=1e-3)
    with pytest.raises(ValueError):
        DepthNetEstimator(a, elements=(8,))
    with pytest.raises(ValueError):
        DepthEnsemble([])



def test_disagreement_is_the_variance_across_elements_after_each_images_mean():
    from bronchopt.models.depth_net import disagreement

    torch.manual_seed(0)
    pattern = torch.randn(2, 8, 8)
    same = torch.stack([pattern, pattern + 3.0])  # a shift per element is the unknown scale: no disagreement
    assert torch.allclose(disagreement(same), torch.zeros(2), atol=1e-6)
    apart = torch.stack([pattern, -pattern])
    expect = (pattern - pattern.mean(dim=(-2, -1), keepdim=True)).pow(2).mean(dim=(-2, -1)) * 2
    assert torch.allclose(disagreement(apart), expect, atol=1e-5)
    with pytest.raises(ValueError):
        disagreement(pattern[None])


def test_a_fallback_replaces_only_the_images_its_primary_disagrees_on():
    from bronchopt.models.depth_net import DepthFallback, disagreement

    torch.manual_seed(0)
    net, other = DepthNet(SMALL).eval(), DepthNet(SMALL).eval()
    rgb = torch.rand(3, 3, 32, 32)
    primary, fallback = DepthNetEstimator(net, tta=4), DepthNetEstimator(other, tta=4)
    u = disagreement(primary.element_log_depths(rgb))
    tau = float(u.sort().values[1])  # images with the two lowest disagreements stay with the primary
    d = DepthFallback(primary, fallback, tau)(rgb)
    kept, away = u <= tau, u > tau
    assert kept.sum() == 2 and away.sum() == 1
    assert torch.allclose(d[kept], primary(rgb)[kept], atol=1e-6)
    assert torch.allclose(d[away], fallback(rgb[away]), atol=1e-6)
    # at or above every disagreement it is the primary exactly
    assert torch.equal(DepthFallback(primary, fallback, float(u.max()))(rgb), primary(rgb))
    assert DepthFallback(primary, fallback, 1.0).tta == 4
    with pytest.raises(ValueError):
        DepthFallback(DepthNetEstimator(net), fallback, 1.0)  # one element cannot disagree
    with pytest.raises(ValueError):
        DepthFallback(primary, fallback, -1.0)


def test_log_depth_distance_is_the_scale_invariant_error_between_the_estimates():
    from bronchopt.eval.metrics import scale_invariant_log
    from bronchopt.models.depth_net import log_depth_distance

    torch.manual_seed(0)
    a, b = torch.randn(2, 8, 8), torch.randn(2, 8, 8)
    assert torch.allclose(log_depth_distance(a, a + 2.5), torch.zeros(2), atol=1e-6)  # a scale is no distance
    d = log_depth_distance(a, b)
    for i in range(2):
        si = scale_invariant_log(torch.exp(a[i]).numpy(), torch.exp(b[i]).numpy())
        assert float(d[i]) == pytest.approx(si, rel=1e-4)
    with pytest.raises(ValueError):
        log_depth_distance(a, b[:1])


def test_a_router_reads_with_the_secondary_only_where_the_two_networks_part():
    from bronchopt.models.depth_net import DepthRouter, log_depth_distance

    torch.manual_seed(0)
    net, other = DepthNet(SMALL).eval(), DepthNet(SMALL).eval()
    rgb = torch.rand(3, 3, 32, 32)
    primary, secondary = DepthNetEstimator(net, tta=4), DepthNetEstimator(other, tta=4)
    with torch.no_grad():
        dist = log_depth_distance(primary.log_depth(rgb), DepthNetEstimator(other).log_depth(rgb))
    tau = float(dist.sort().values[1])  # the two images the networks read alike stay with the primary
    router = DepthRouter(primary, secondary, tau)
    z, routed = router.route(rgb)
    assert routed.tolist() == (dist > tau).tolist() and int(routed.sum()) == 1
    d = router(rgb)
    assert torch.allclose(d[~routed], primary(rgb)[~routed], atol=1e-6)
    assert torch.allclose(d[routed], secondary(rgb[routed]), atol=1e-5)  # the probe and the other three turns
    assert d.shape == (3, 32, 32) and router.tta == 4
    # at or above every distance it is the primary exactly; at 0 it is the secondary everywhere
    assert torch.equal(DepthRouter(primary, secondary, float(dist.max()))(rgb), primary(rgb))
    assert torch.allclose(DepthRouter(primary, secondary, 0.0)(rgb), secondary(rgb), atol=1e-5)
    with pytest.raises(ValueError):
        DepthRouter(primary, secondary, -1.0)
    other_size = DepthNetEstimator(DepthNet(DepthNetConfig(size=64, channels=(4, 8, 8), head_channels=4)))
    with pytest.raises(ValueError):
        DepthRouter(primary, other_size, 1.0)


def test_a_router_that_keeps_masked_frames_reads_them_with_the_primary():
    """`keep_masked`: a frame with a scope's black surround keeps the primary's estimate, however far
    the two networks part; other frames are routed as before."""
    from bronchopt.images import fov_disc, rgb_to_tensor
    from bronchopt.models.depth_net import DepthRouter, has_fov_mask

    torch.manual_seed(1)
    primary = DepthNetEstimator(DepthNet(SMALL).eval(), tta=4)
    secondary = DepthNetEstimator(DepthNet(SMALL).eval(), tta=4)
    frames = (torch.rand(2, 32, 32, 3) * 200 + 40).to(torch.uint8).numpy()  # no black pixel
    frames[1][~fov_disc(32, 32, 15.5, 15.5, 14.0)] = 0  # the second shows a fiberscope's mask
    rgb = torch.stack([rgb_to_tensor(f) for f in frames])
    assert has_fov_mask(rgb).tolist() == [False, True]
    everywhere = DepthRouter(primary, secondary, 0.0)  # every frame the networks read apart is routed
    keeping = DepthRouter(primary, secondary, 0.0, keep_masked=True)
    assert everywhere.route(rgb)[1].tolist() == [True, True] and keeping.route(rgb)[1].tolist() == [True, False]
    d = keeping(rgb)
    assert torch.allclose(d[1], primary(rgb[1:])[0], atol=1e-6) and torch.allclose(d[0], everywhere(rgb)[0], atol=1e-6)


def test_candidates_build_the_router_from_the_environment(monkeypatch):
    """`BRONCHOPT_DEPTH_ROUTER=PATH:TAU` (benchmarks/candidates.py, session 20's judge) is a router from
    the shipped network to PATH at that threshold, both over the four quarter turns."""
    import importlib.util
    from pathlib import Path

    from bronchopt.models.depth_net import DepthRouter

    bench = Path(__file__).resolve().parents[2] / "benchmarks"
    monkeypatch.syspath_prepend(str(bench))
    spec = importlib.util.spec_from_file_location("candidates_under_test", bench / "candidates.py")
    candidates = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(candidates)
    other = bench / "weights" / "depth_net_s13_ctrl.pt"
    monkeypatch.setenv("BRONCHOPT_DEPTH_ROUTER", f"{other}:0.25")
    est = candidates._estimator()
    assert isinstance(est, DepthRouter) and est.max_distance == 0.25 and not est.keep_masked
    monkeypatch.setenv("BRONCHOPT_DEPTH_ROUTER_KEEP_MASKED", "1")
    assert candidates._estimator().keep_masked
    assert est.primary.elements == est.secondary.elements == (0, 1, 2, 3)
    # the primary is the shipped network and the secondary the one at PATH
    from bronchopt.models.depth_net import load_depth_net

    def same(net, ref):
        a, b = net.state_dict(), ref.state_dict()
        return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    assert same(est.primary.net, load_depth_net(SHIPPED_CHECKPOINT)) and same(est.secondary.net, load_depth_net(other))
    assert not same(est.primary.net, est.secondary.net)


def test_bronchopts_estimator_routes_from_the_shipped_network_to_the_many_looks_one():
    """`load_looks_router` (the pipeline's packaged estimator since session 21): the shipped network and
    `depth_net_looks.pt` (with its training record), both over the four quarter turns, at
    `LOOKS_ROUTE_DISTANCE`; a random image is estimated as any estimate is."""
    from bronchopt.models.depth_net import (LOOKS_CHECKPOINT, LOOKS_ROUTE_DISTANCE, DepthRouter, load_depth_net,
                                            load_looks_router)

    assert LOOKS_CHECKPOINT.is_file() and LOOKS_CHECKPOINT.with_suffix(".json").is_file()
    router = load_looks_router()
    assert isinstance(router, DepthRouter) and router.max_distance == LOOKS_ROUTE_DISTANCE
    assert router.primary.elements == router.secondary.elements == (0, 1, 2, 3)
    for net, path in ((router.primary.net, SHIPPED_CHECKPOINT), (router.secondary.net, LOOKS_CHECKPOINT)):
        ref = load_depth_net(path).state_dict()
        assert all(torch.equal(v, ref[k]) for k, v in net.state_dict().items())
    assert not torch.equal(next(router.primary.net.parameters()), next(router.secondary.net.parameters()))
    d = router(torch.rand(2, 3, 64, 64))
    assert d.shape == (2, 64, 64) and (d > 0).all() and torch.isfinite(d).all()
    assert load_looks_router(tta=1).primary.elements == (0,)


def test_a_surround_filled_reading_sees_no_black_outside_the_field_of_view():
    """`SurroundFilled` (session 22): a masked frame is read after its black surround takes the colour
    of the nearest pixel inside (`images.fill_outside`); a frame without a mask is read as it is."""
    from bronchopt.images import detect_fov_mask, fill_outside, fov_disc, rgb_to_tensor
    from bronchopt.models.depth_net import SurroundFilled

    torch.manual_seed(2)
    primary = DepthNetEstimator(DepthNet(SMALL).eval(), tta=4)
    frames = (torch.rand(2, 32, 32, 3) * 200 + 40).to(torch.uint8).numpy()
    inside = fov_disc(32, 32, 15.5, 15.5, 14.0)
    frames[1][~inside] = 0
    rgb = torch.stack([rgb_to_tensor(f) for f in frames])
    detected = detect_fov_mask(frames[1])  # the disc, less its one-pixel edge
    assert detected is not None and not (detected & ~inside).any()
    filled = fill_outside(frames[1], detected)
    assert (filled[detected] == frames[1][detected]).all() and filled[~inside].min() >= 40  # no black left
    est = SurroundFilled(primary)
    d = est(rgb)
    assert torch.equal(d[0], primary(rgb[:1])[0])
    assert torch.allclose(d[1], primary(rgb_to_tensor(filled)[None])[0], atol=1e-6)
    assert not torch.allclose(d[1], primary(rgb[1:])[0], atol=1e-3)  # the surround changed the reading
    assert est.tta == 4


def test_fill_outside_copies_the_nearest_inside_pixel():
    from bronchopt.images import fill_outside

    rgb = np.zeros((3, 4, 3), np.uint8)
    rgb[1, 1] = (10, 20, 30)
    rgb[1, 2] = (200, 100, 50)
    inside = np.zeros((3, 4), bool)
    inside[1, 1:3] = True
    out = fill_outside(rgb, inside)
    assert out[:, 0].tolist() == [[10, 20, 30]] * 3 and out[:, 3].tolist() == [[200, 100, 50]] * 3
    assert np.array_equal(fill_outside(rgb, np.zeros((3, 4), bool)), rgb)  # nothing inside: unchanged
    with pytest.raises(ValueError):
        fill_outside(rgb, np.ones((2, 2), bool))
