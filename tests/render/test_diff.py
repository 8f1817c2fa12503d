"""Differentiable depth: equal to Embree's, and its pose gradient against finite differences that re-cast.

The finite differences call the renderer at `T exp(+-h e_k)`, so Embree picks the hit triangles anew at
each perturbed pose; they are compared with autograd through `se3_exp` on pixels whose triangle is the
same at 0 and +-h for every k and whose 3x3 neighbourhood has no depth edge.
"""

import numpy as np
import pytest
import torch
import trimesh

from bronchopt.geometry.camera import DEFAULT_CAMERA, Camera
from bronchopt.geometry.se3 import look_along, se3_exp
from bronchopt.render.diff import DepthRenderer
from bronchopt.render.raycast import Raycaster

F64 = torch.float64
CAMERA = DEFAULT_CAMERA.resized(48, 48)
SPHERE_RADIUS = 20.0


@pytest.fixture(scope="module")
def sphere() -> DepthRenderer:
    """The inside of a subdivided icosphere (5120 faces): curved, so the hit triangle changes with pose."""
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=SPHERE_RADIUS)
    mesh.invert()
    return DepthRenderer(mesh)


def off_centre_pose(dtype=F64) -> torch.Tensor:
    return look_along(
        torch.tensor([4.0, -3.0, 6.0], dtype=dtype), torch.tensor([0.3, 0.5, 1.0], dtype=dtype), roll=0.7
    )


def autograd_jacobian(renderer: DepthRenderer, T0: torch.Tensor, camera: Camera) -> torch.Tensor:
    """(H, W, 6) d depth / d xi of `T0 exp(xi)` at xi = 0, by autograd through `se3_exp`."""
    xi = torch.zeros(6, dtype=T0.dtype, requires_grad=True)
    J = torch.autograd.functional.jacobian(
        lambda x: renderer(T0 @ se3_exp(x), camera).depth[0], xi, vectorize=True
    )
    return J


def recast_finite_differences(
    renderer: DepthRenderer, T0: torch.Tensor, camera: Camera, h: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Central differences `(H, W, 6)` of depth at `T0 exp(+-h e_k)`, each a fresh render (Embree
    re-cast), and the `(H, W)` mask of pixels whose hit triangle is the same at 0 and at every +-h."""
    base = renderer(T0, camera)
    same = base.valid[0].clone()
    columns = []
    for k in range(6):
        e = torch.zeros(6, dtype=T0.dtype)
        e[k] = h
        plus, minus = renderer(T0 @ se3_exp(e), camera), renderer(T0 @ se3_exp(-e), camera)
        same &= (plus.tri_id[0] == base.tri_id[0]) & (minus.tri_id[0] == base.tri_id[0])
        columns.append((plus.depth[0] - minus.depth[0]) / (2 * h))
    return torch.stack(columns, dim=-1), same


def smooth_interior(depth: torch.Tensor, valid: torch.Tensor, rel: float) -> torch.Tensor:
    """(H, W) pixels whose 8 neighbours are valid and within `rel` (relative) of their depth."""
    H, W = depth.shape
    ok = torch.zeros(H, W, dtype=torch.bool)
    d, v = depth[1:-1, 1:-1], valid[1:-1, 1:-1]
    inner = v.clone()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            nb = depth[1 + dy:H - 1 + dy, 1 + dx:W - 1 + dx]
            nv = valid[1 + dy:H - 1 + dy, 1 + dx:W - 1 + dx]
            inner &= nv & ((nb - d).abs() <= rel * d)
    ok[1:-1, 1:-1] = inner
    return ok


def assert_gradients_agree(fd: torch.Tensor, ad: torch.Tensor, mask: torch.Tensor, rel: float = 0.01) -> None:
    f, a = fd[mask], ad[mask]  # (M, 6)
    # Components that vanish analytically (e.g. a pixel's depth under a spin about its own ray) need a
    # floor; it is far below the typical gradient of a few mm per mm or rad.
    bad = (f - a).abs() > rel * a.abs() + 1e-6
    assert not bad.any(), (
        f"{int(bad.any(-1).sum())} of {len(a)} pixels disagree; worst |fd - ad| = {(f - a).abs().max():.3g}"
    )


def test_depth_equals_embree_at_the_cast_pose(sphere):
    from_centre = look_along(torch.zeros(3, dtype=F64), torch.tensor([1.0, 0.0, 0.0], dtype=F64))
    poses = torch.stack([off_centre_pose(), from_centre])
    result = sphere(poses, CAMERA)
    hits = sphere.raycaster.cast(poses, CAMERA)
    assert result.depth.dtype == F64 and result.depth.shape == (2, 48, 48)
    assert torch.equal(result.valid, hits.valid) and torch.equal(result.tri_id, hits.tri_id)
    assert result.valid.all()
    assert (result.depth - hits.depth.to(F64)).abs().max() <= 1e-4
    # Inside a sphere every hit lies on the (faceted) sphere; from its centre the ray length is r.
    ray_len = torch.linalg.vector_norm(CAMERA.ray_directions(dtype=F64), dim=-1)
    distance = result.depth[1] * ray_len
    assert distance.max() <= SPHERE_RADIUS + 1e-6 and distance.min() >= 0.99 * SPHERE_RADIUS


def test_float32_depth_equals_embree(sphere):
    T = off_centre_pose(torch.float32)
    result = sphere(T, CAMERA)
    assert result.depth.dtype == torch.float32
    assert (result.depth - sphere.raycaster.cast(T, CAMERA).depth).abs().max() <= 1e-4


def test_pose_gradient_matches_recast_finite_differences(sphere):
    T0 = off_centre_pose()
    ad = autograd_jacobian(sphere, T0, CAMERA)
    fd, same = recast_finite_differences(sphere, T0, CAMERA, h=1e-4)
    base = sphere(T0, CAMERA)
    mask = same & smooth_interior(base.depth[0], base.valid[0], rel=0.05)
    assert mask.sum() > 0.8 * mask.numel()
    # Every parameter moves the depth somewhere: none of the six columns is trivially zero.
    assert (ad[mask].abs().amax(0) > 0.05).all()
    assert_gradients_agree(fd, ad, mask)


def test_recast_differences_see_the_curvature(sphere):
    """With a step that crosses facets, re-cast differences follow the sphere while frozen triangles
    would follow one plane: the two visibly differ, so the FD test above does exercise re-casting."""
    T0 = off_centre_pose()
    h = 0.5
    base = sphere(T0, CAMERA)
    e = torch.zeros(6, dtype=F64)
    e[0] = h
    recast = sphere(T0 @ se3_exp(e), CAMERA)
    frozen = sphere.reintersect(T0 @ se3_exp(e), CAMERA, base.tri_id)
    changed = (recast.tri_id != base.tri_id) & recast.valid & frozen.valid
    assert changed.float().mean() > 0.2
    assert (recast.depth - frozen.depth)[changed].abs().max() > 1e-3
    kept = ~changed & recast.valid & frozen.valid
    assert torch.equal(recast.depth[kept], frozen.depth[kept])


def test_analytic_jacobian_matches_autograd(sphere):
    T0 = off_centre_pose()
    result = sphere(T0, CAMERA, with_jacobian=True)
    assert result.jacobian.shape == (1, 48, 48, 6) and result.jacobian.dtype == F64
    ad = autograd_jacobian(sphere, T0, CAMERA)
    torch.testing.assert_close(result.jacobian[0], ad, rtol=1e-9, atol=1e-9)


def test_misses_give_zero_depth_zero_gradient_and_zero_jacobian():
    # One big triangle in front of the camera covers only part of the image.
    vertices = np.array([[-5.0, -5.0, 10.0], [40.0, -5.0, 10.0], [-5.0, 40.0, 10.0]])
    renderer = DepthRenderer(Raycaster(vertices, np.array([[0, 2, 1]])))
    xi = torch.zeros(6, dtype=F64, requires_grad=True)
    T = look_along(torch.zeros(3, dtype=F64), torch.tensor([0.0, 0.0, 1.0], dtype=F64)) @ se3_exp(xi)
    result = renderer(T, CAMERA, with_jacobian=True)
    miss = ~result.valid[0]
    assert miss.sum() > 100 and (~miss).sum() > 100
    assert (result.depth[0][miss] == 0).all() and (result.tri_id[0][miss] == -1).all()
    assert (result.jacobian[0][miss] == 0).all()
    # The plane z = 10 is perpendicular to the optical axis: depth 10 at every hit pixel.
    torch.testing.assert_close(result.depth[0][~miss], torch.full((int((~miss).sum()),), 10.0, dtype=F64))
    result.depth[0][miss].sum().backward()
    assert torch.equal(xi.grad, torch.zeros(6, dtype=F64))


def test_bad_inputs_raise(sphere):
    with pytest.raises(TypeError):
        sphere(off_centre_pose().numpy(), CAMERA)
    with pytest.raises(ValueError):
        sphere.reintersect(off_centre_pose(), CAMERA, torch.zeros(1, 10, 10, dtype=torch.int64))


# --- the real airway (needs ../shared) ----------------------------------------------------------


@pytest.fixture(scope="module")
def atm_renderer_and_pose(atm_prepared):
    from bronchopt.case import load_case

    case = load_case(atm_prepared[0])
    trachea = case.tree.by_id()[case.tree.root]
    p = trachea.points
    i = len(p) // 3
    # Looking distally along the centerline's chord over a few points, a third of the way down.
    forward = p[min(i + 5, len(p) - 1)] - p[max(i - 5, 0)]
    T0 = look_along(torch.as_tensor(p[i], dtype=F64), torch.as_tensor(forward, dtype=F64), roll=0.4)
    return DepthRenderer(case.mesh), T0


@pytest.mark.slow
def test_pose_gradient_matches_recast_finite_differences_on_the_atm_trachea(atm_renderer_and_pose):
    renderer, T0 = atm_renderer_and_pose
    camera = DEFAULT_CAMERA.resized(64, 64)
    base = renderer(T0, camera, with_jacobian=True)
    assert base.valid.all(), "from inside the trachea every ray meets the airway wall"
    assert (base.depth - renderer.raycaster.cast(T0, camera).depth.to(F64)).abs().max() <= 1e-3
    ad = autograd_jacobian(renderer, T0, camera)
    torch.testing.assert_close(base.jacobian[0], ad, rtol=1e-8, atol=1e-8)
    fd, same = recast_finite_differences(renderer, T0, camera, h=1e-4)
    mask = same & smooth_interior(base.depth[0], base.valid[0], rel=0.05)
    assert mask.sum() > 0.3 * mask.numel()
    assert_gradients_agree(fd, ad, mask)


def test_caches_first_filled_in_inference_mode_serve_autograd_later():
    # the registration methods score in inference mode; the rays and planes they cache there must
    # still be normal tensors, or a later refiner step with autograd (Adam) could not save them
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=SPHERE_RADIUS)
    mesh.invert()
    renderer = DepthRenderer(mesh)
    T = off_centre_pose()
    with torch.inference_mode():
        first = renderer(T, CAMERA).depth
    xi = torch.zeros(6, dtype=F64, requires_grad=True)
    depth = renderer(T @ se3_exp(xi), CAMERA).depth
    depth.sum().backward()
    assert torch.equal(depth.detach(), first) and xi.grad.abs().sum() > 0
