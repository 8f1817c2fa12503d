import numpy as np
import torch

from bronchopt.anatomy.sdf import SDFGrid, compute_sdf, sample_sdf


def _ball(radius_mm=6.0, spacing=0.5, size=40):
    c = (size - 1) / 2.0
    ijk = np.stack(np.meshgrid(*[np.arange(size)] * 3, indexing="ij"), axis=-1)
    mask = np.linalg.norm((ijk - c) * spacing, axis=-1) < radius_mm
    affine = np.diag([spacing] * 3 + [1.0])
    affine[:3, 3] = [-c * spacing] * 3  # ball centred at the world origin
    return mask, affine


def test_sdf_sign_and_distance_of_a_ball():
    mask, affine = _ball()
    grid = compute_sdf(mask, affine)
    pts = np.array([[1.5, 1.0, 0.5], [3.0, 0, 0], [0, 0, 8.0], [0, 5.0, 0]])
    s = grid.sample(pts)
    np.testing.assert_allclose(s, np.linalg.norm(pts, axis=1) - 6.0, atol=0.4)
    assert s[0] < 0 and s[2] > 0


def test_torch_sampler_matches_numpy_and_has_gradient():
    mask, affine = _ball()
    grid = compute_sdf(mask, affine)
    pts = torch.tensor([[1.0, 2.0, -1.5], [4.0, 0.3, 2.0], [9.0, 0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    s = sample_sdf(pts, *grid.torch(torch.float64))
    np.testing.assert_allclose(s.detach().numpy(), grid.sample(pts.detach().numpy()), atol=1e-6)
    s.sum().backward()
    # The gradient of a ball's SDF points radially outward.
    g = pts.grad.numpy()
    radial = pts.detach().numpy() / np.linalg.norm(pts.detach().numpy(), axis=1, keepdims=True)
    cos = (g * radial).sum(1) / np.linalg.norm(g, axis=1)
    assert (cos > 0.9).all()


def test_outside_the_grid_reads_tissue():
    mask, affine = _ball()
    grid = compute_sdf(mask, affine)
    assert grid.sample(np.array([[100.0, 0, 0]]))[0] > 0


def test_save_load_round_trip(tmp_path):
    mask, affine = _ball()
    grid = compute_sdf(mask, affine)
    grid.save(tmp_path / "sdf.npz")
    back = SDFGrid.load(tmp_path / "sdf.npz")
    np.testing.assert_array_equal(back.sdf, grid.sdf)
    np.testing.assert_allclose(back.affine, affine)
    with np.load(tmp_path / "sdf.npz") as z:
        assert z["sdf"].dtype == np.float32
        np.testing.assert_allclose(z["spacing"], [0.5] * 3)


def test_slab_wise_sdf_equals_the_one_shot_transform(monkeypatch):
    """The bounded-memory slab path (clip set, here slabs of a few slices plus their halo) gives the
    one-shot EDT's values, clipped, to float32 precision."""
    from bronchopt.anatomy import sdf as sdf_module

    mask, affine = _ball(radius_mm=6.0, spacing=0.5, size=48)
    exact = np.minimum(compute_sdf(mask, affine, clip_mm=None).sdf, 10.0)
    monkeypatch.setattr(sdf_module, "SLAB_VOXELS", 48 * 48 * 4)
    np.testing.assert_allclose(compute_sdf(mask, affine).sdf, exact, atol=1e-5)
