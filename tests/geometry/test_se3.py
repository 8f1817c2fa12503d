import math

import pytest
import torch

from bronchopt.geometry.se3 import (
    compose,
    hat,
    inverse,
    look_along,
    make_pose,
    matrix_to_quat,
    pose_distance,
    quat_to_matrix,
    right_perturb,
    rotation_angle,
    se3_exp,
    se3_log,
    so3_exp,
    so3_log,
    transform_points,
    translation_distance,
    vee,
)

F64 = torch.float64
TOL = {torch.float32: 2e-5, torch.float64: 1e-12}


@pytest.fixture(params=[torch.float32, torch.float64], ids=["f32", "f64"])
def dtype(request):
    return request.param


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_axes(n: int, dtype=F64, seed: int = 0) -> torch.Tensor:
    a = torch.randn(n, 3, generator=gen(seed), dtype=F64)
    return (a / a.norm(dim=-1, keepdim=True)).to(dtype)


def random_tangents(n: int, max_angle: float = 3.0, dtype=F64, seed: int = 0) -> torch.Tensor:
    """Tangents with translation ~ N(0, 10 mm) and rotation angle uniform in (0, max_angle)."""
    g = gen(seed)
    angle = torch.rand(n, 1, generator=g, dtype=F64) * max_angle
    v = 10.0 * torch.randn(n, 3, generator=g, dtype=F64)
    return torch.cat([v, angle * random_axes(n, seed=seed + 1)], dim=-1).to(dtype)


def random_poses(n: int, dtype=F64, seed: int = 0) -> torch.Tensor:
    return se3_exp(random_tangents(n, dtype=dtype, seed=seed))


def assert_rotation(R: torch.Tensor, tol: float) -> None:
    eye = torch.eye(3, dtype=R.dtype).expand_as(R)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=tol, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=R.dtype), atol=tol, rtol=0)


# --- so(3) -------------------------------------------------------------------------------------------


def test_hat_is_cross_product_and_vee_inverts_it():
    a, b = torch.randn(2, 5, 3, generator=gen(), dtype=F64)
    torch.testing.assert_close((hat(a) @ b[..., None]).squeeze(-1), torch.linalg.cross(a, b, dim=-1))
    torch.testing.assert_close(vee(hat(a)), a)


def test_so3_exp_gives_rotations_and_keeps_dtype(dtype):
    omega = random_tangents(64, max_angle=math.pi, dtype=dtype)[:, 3:]
    R = so3_exp(omega)
    assert R.dtype == dtype and R.shape == (64, 3, 3)
    assert_rotation(R, 10 * TOL[dtype])


def test_so3_exp_known_rotation_about_z():
    R = so3_exp(torch.tensor([0.0, 0.0, math.pi / 2], dtype=F64))
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    torch.testing.assert_close(R, expected, atol=1e-15, rtol=0)


def test_so3_log_inverts_exp(dtype):
    omega = random_tangents(256, max_angle=3.1, dtype=dtype)[:, 3:]
    torch.testing.assert_close(so3_log(so3_exp(omega)), omega, atol=10 * TOL[dtype], rtol=0)


@pytest.mark.parametrize("theta", [0.0, 1e-9, 1e-6, 1e-3, 0.00999, 0.01001])
def test_so3_round_trip_at_small_angles_is_relatively_exact(theta):
    omega = theta * random_axes(16)
    back = so3_log(so3_exp(omega))
    assert torch.all((back - omega).norm(dim=-1) <= 1e-14 * max(theta, 1e-300))
    torch.testing.assert_close(so3_exp(omega), so3_exp(back), atol=1e-15, rtol=0)


def test_so3_log_near_pi_recovers_axis_and_sign():
    n = random_axes(32)
    omega = (math.pi - 1e-6) * n
    back = so3_log(so3_exp(omega))
    torch.testing.assert_close(back, omega, atol=1e-9, rtol=0)


def test_so3_log_at_exactly_pi_is_finite_and_valid(dtype):
    n = random_axes(32, dtype=dtype)
    R = 2.0 * n[:, :, None] * n[:, None, :] - torch.eye(3, dtype=dtype)  # rotation by exactly pi
    back = so3_log(R)
    assert torch.isfinite(back).all()
    torch.testing.assert_close(back.norm(dim=-1), torch.full((32,), math.pi, dtype=dtype), atol=1e-5, rtol=0)
    # The axis is defined up to sign at pi.
    err = torch.minimum((back - math.pi * n).norm(dim=-1), (back + math.pi * n).norm(dim=-1))
    assert err.max() < (1e-5 if dtype == torch.float32 else 1e-12)
    torch.testing.assert_close(so3_exp(back), R, atol=1e-5, rtol=0)


def test_so3_log_axis_aligned_pi_rotations_use_every_branch():
    for axis in range(3):
        omega = torch.zeros(3, dtype=F64)
        omega[axis] = math.pi
        back = so3_log(so3_exp(omega))
        torch.testing.assert_close(back.abs(), omega, atol=1e-12, rtol=0)


# --- se(3) exp / log ---------------------------------------------------------------------------------


def test_se3_exp_pure_translation_and_known_screw():
    v = torch.tensor([1.0, -2.0, 3.0], dtype=F64)
    T = se3_exp(torch.cat([v, torch.zeros(3, dtype=F64)]))
    torch.testing.assert_close(T, make_pose(torch.eye(3, dtype=F64), v))

    # Rotation theta about z with v = e_x: t = V v = (sin t / t, (1 - cos t) / t, 0).
    theta = 0.8
    T = se3_exp(torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, theta], dtype=F64))
    expected_t = torch.tensor([math.sin(theta) / theta, (1 - math.cos(theta)) / theta, 0.0], dtype=F64)
    torch.testing.assert_close(T[:3, 3], expected_t, atol=1e-15, rtol=0)
    torch.testing.assert_close(T[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64), atol=0, rtol=0)


def reference_exp(xi: torch.Tensor, terms: int = 40) -> torch.Tensor:
    """exp of the twist [[hat(omega), v], [0, 0]] by its power series (float64, no cancellation for
    theta <= pi: the k-th term is theta^(k-1) |v| / k!). torch.linalg.matrix_exp is only good to ~1e-13."""
    M = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype)
    M[..., :3, :3] = hat(xi[..., 3:])
    M[..., :3, 3] = xi[..., :3]
    term = torch.eye(4, dtype=xi.dtype).expand_as(M)
    total = term
    for k in range(1, terms):
        term = term @ M / k
        total = total + term
    return total


# Both sides of the Taylor switch at theta = 1e-2, and large angles.
REFERENCE_ANGLES = [1e-6, 1e-3, 0.00999, 0.01001, 0.5, 2.0, 3.1]


@pytest.mark.parametrize("theta", REFERENCE_ANGLES)
def test_se3_exp_matches_power_series(theta):
    xi = torch.cat([100.0 * random_axes(8, seed=3), theta * random_axes(8, seed=4)], dim=-1)
    expected = reference_exp(xi)
    T = se3_exp(xi)
    torch.testing.assert_close(T[:, :3, :3], expected[:, :3, :3], atol=2e-15, rtol=0)
    torch.testing.assert_close(T[:, :3, 3], expected[:, :3, 3], atol=1e-13, rtol=0)
    torch.testing.assert_close(so3_exp(xi[:, 3:]), expected[:, :3, :3], atol=2e-15, rtol=0)


@pytest.mark.parametrize("theta", REFERENCE_ANGLES)
def test_se3_log_of_power_series(theta):
    xi = torch.cat([100.0 * random_axes(8, seed=3), theta * random_axes(8, seed=4)], dim=-1)
    torch.testing.assert_close(se3_log(reference_exp(xi)), xi, atol=2e-13, rtol=0)


def test_se3_log_inverts_exp(dtype):
    xi = random_tangents(256, max_angle=3.1, dtype=dtype)
    tol = {torch.float32: 2e-4, torch.float64: 1e-11}[dtype]
    back = se3_log(se3_exp(xi))
    assert back.dtype == dtype
    torch.testing.assert_close(back, xi, atol=tol, rtol=0)


def test_se3_exp_inverts_log_for_any_pose():
    T = se3_exp(torch.randn(256, 6, generator=gen(3), dtype=F64) * 3.0)  # angles beyond pi wrap around
    torch.testing.assert_close(se3_exp(se3_log(T)), T, atol=1e-12, rtol=0)


@pytest.mark.parametrize("theta", [0.0, 1e-9, 1e-6, math.pi - 1e-6])
def test_se3_round_trip_at_extreme_angles(theta):
    xi = torch.cat([10.0 * random_axes(8, seed=5), theta * random_axes(8, seed=6)], dim=-1)
    torch.testing.assert_close(se3_log(se3_exp(xi)), xi, atol=1e-8, rtol=0)


def test_se3_log_at_exactly_pi_is_finite():
    n = random_axes(8)
    R = 2.0 * n[:, :, None] * n[:, None, :] - torch.eye(3, dtype=F64)
    T = make_pose(R, torch.randn(8, 3, generator=gen(), dtype=F64))
    xi = se3_log(T)
    assert torch.isfinite(xi).all()
    torch.testing.assert_close(se3_exp(xi), T, atol=1e-12, rtol=0)


def test_exp_is_a_one_parameter_subgroup():
    xi = random_tangents(32, max_angle=1.0)
    torch.testing.assert_close(compose(se3_exp(0.3 * xi), se3_exp(0.7 * xi)), se3_exp(xi), atol=1e-12, rtol=0)
    torch.testing.assert_close(se3_exp(-xi), inverse(se3_exp(xi)), atol=1e-12, rtol=0)


# --- gradients ---------------------------------------------------------------------------------------


def generators() -> torch.Tensor:
    """d se3_exp / d xi at 0: translation units E_i3, then hat(e_i) in the rotation block, (6, 4, 4)."""
    G = torch.zeros(6, 4, 4, dtype=F64)
    for i in range(3):
        G[i, i, 3] = 1.0
        G[3 + i, :3, :3] = hat(torch.eye(3, dtype=F64)[i])
    return G


def test_se3_exp_jacobian_at_zero_is_the_generators():
    J = torch.autograd.functional.jacobian(se3_exp, torch.zeros(6, dtype=F64))  # (4, 4, 6)
    assert torch.isfinite(J).all()
    torch.testing.assert_close(J.permute(2, 0, 1), generators(), atol=1e-15, rtol=0)


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-6, 1e-3])
def test_log_exp_jacobian_near_identity_is_identity(scale):
    xi = scale * random_tangents(1, max_angle=1.0)[0]
    J = torch.autograd.functional.jacobian(lambda x: se3_log(se3_exp(x)), xi)
    assert torch.isfinite(J).all()
    torch.testing.assert_close(J, torch.eye(6, dtype=F64), atol=1e-6 + 10 * scale, rtol=0)


@pytest.mark.parametrize("scale", [0.0, 1e-8])
def test_se3_log_gradient_is_finite_at_identity(scale):
    T = se3_exp(scale * random_tangents(1)[0]).requires_grad_()
    (se3_log(T) * torch.arange(1.0, 7.0, dtype=F64)).sum().backward()
    assert torch.isfinite(T.grad).all() and T.grad.abs().sum() > 0


def test_so3_and_se3_exp_gradients_finite_at_zero_in_float32():
    omega = torch.zeros(4, 3, requires_grad=True)
    so3_exp(omega).sum().backward()
    xi = torch.zeros(4, 6, requires_grad=True)
    se3_exp(xi).square().sum().backward()
    assert torch.isfinite(omega.grad).all() and torch.isfinite(xi.grad).all()


def test_gradcheck_se3_exp():
    # Angles on both sides of the Taylor switch (theta = 1e-2) and up to 2.5 rad.
    xi = torch.cat([random_tangents(4, max_angle=2.5), 5e-3 * random_tangents(2, max_angle=1.0)])
    assert torch.autograd.gradcheck(se3_exp, (xi.requires_grad_(),))


def test_gradcheck_se3_log():
    xi = random_tangents(4, max_angle=1.8, seed=2)
    xi[0, 3:] *= 1e-3  # Taylor branch
    T = se3_exp(xi)
    assert torch.autograd.gradcheck(se3_log, (T.requires_grad_(),))


# --- group operations --------------------------------------------------------------------------------


def test_group_axioms(dtype):
    A, B, C = random_poses(3 * 16, dtype=dtype).reshape(3, 16, 4, 4)
    tol = 100 * TOL[dtype]
    eye = torch.eye(4, dtype=dtype).expand(16, 4, 4)
    torch.testing.assert_close(compose(compose(A, B), C), compose(A, compose(B, C)), atol=tol, rtol=tol)
    torch.testing.assert_close(compose(A, eye), A, atol=0, rtol=0)
    torch.testing.assert_close(compose(eye, A), A, atol=0, rtol=0)
    torch.testing.assert_close(compose(inverse(A), A), eye, atol=tol, rtol=0)
    torch.testing.assert_close(compose(A, inverse(A)), eye, atol=tol, rtol=0)
    torch.testing.assert_close(inverse(A).double(), torch.linalg.inv(A.double()), atol=tol, rtol=tol)
    assert_rotation(compose(A, B)[..., :3, :3], tol)


def test_make_pose_broadcasts_and_has_homogeneous_row():
    R = so3_exp(random_tangents(5)[:, 3:])
    T = make_pose(R, torch.tensor([1.0, 2.0, 3.0], dtype=F64))
    assert T.shape == (5, 4, 4)
    torch.testing.assert_close(T[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).expand(5, 4))
    torch.testing.assert_close(T[:, :3, :3], R)
    assert (T[:, :3, 3] == torch.tensor([1.0, 2.0, 3.0], dtype=F64)).all()


def test_transform_points_matches_homogeneous_product_and_broadcasts():
    T = random_poses(3)
    p = torch.randn(3, 7, 3, generator=gen(), dtype=F64)
    ph = torch.cat([p, torch.ones(3, 7, 1, dtype=F64)], dim=-1)
    expected = (T[:, None] @ ph[..., None]).squeeze(-1)[..., :3]
    torch.testing.assert_close(transform_points(T, p), expected)
    # One cloud (N, 3) against a batch of poses (B, 4, 4) gives (B, N, 3).
    assert transform_points(T, p[0]).shape == (3, 7, 3)
    torch.testing.assert_close(transform_points(T, p[0]), transform_points(T, p[0].expand(3, 7, 3)))
    # The camera centre maps to t.
    torch.testing.assert_close(transform_points(T, torch.zeros(3, 1, 3, dtype=F64))[:, 0], T[:, :3, 3])


def test_right_perturb_moves_along_camera_axes():
    position, forward = torch.tensor([1.0, 2.0, 3.0], dtype=F64), torch.tensor([1.0, 1.0, 0.0], dtype=F64)
    T_world_cam = look_along(position, forward)
    step = torch.tensor([0.0, 0.0, 2.0, 0.0, 0.0, 0.0], dtype=F64)
    moved = right_perturb(T_world_cam, step)
    torch.testing.assert_close(moved[:3, 3], T_world_cam[:3, 3] + 2.0 * T_world_cam[:3, 2])
    torch.testing.assert_close(moved, T_world_cam @ se3_exp(step))


# --- quaternions -------------------------------------------------------------------------------------


def test_quaternion_is_hamilton_scalar_last():
    s = math.sqrt(0.5)
    R = quat_to_matrix(torch.tensor([0.0, 0.0, s, s], dtype=F64))  # +90 deg about z
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    torch.testing.assert_close(R, expected, atol=1e-15, rtol=0)
    torch.testing.assert_close(matrix_to_quat(expected), torch.tensor([0.0, 0.0, s, s], dtype=F64))


def test_quat_to_matrix_normalises_and_ignores_sign():
    q = torch.randn(16, 4, generator=gen(), dtype=F64)
    R = quat_to_matrix(q)
    assert_rotation(R, 1e-14)
    torch.testing.assert_close(quat_to_matrix(3.7 * q), R)
    torch.testing.assert_close(quat_to_matrix(-q), R)


def test_matrix_quat_round_trip_and_sign_convention(dtype):
    q = torch.randn(512, 4, generator=gen(1), dtype=F64)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, 3:] < 0, -q, q).to(dtype)
    back = matrix_to_quat(quat_to_matrix(q))
    assert (back[:, 3] >= 0).all()
    torch.testing.assert_close(back, q, atol=10 * TOL[dtype], rtol=0)
    torch.testing.assert_close(back.norm(dim=-1), torch.ones(512, dtype=dtype), atol=TOL[dtype], rtol=0)


def test_matrix_to_quat_near_pi_and_each_branch():
    # Identity (qw branch), and pi rotations about x, y, z (qx, qy, qz branches, qw = 0), and near pi.
    omegas = torch.cat([torch.zeros(1, 3, dtype=F64), math.pi * torch.eye(3, dtype=F64),
                        (math.pi - 1e-7) * random_axes(8)])
    R = so3_exp(omegas)
    q = matrix_to_quat(R)
    assert torch.isfinite(q).all() and (q[:, 3] >= 0).all()
    torch.testing.assert_close(quat_to_matrix(q), R, atol=1e-14, rtol=0)
    torch.testing.assert_close(q[1:4, :3].abs(), torch.eye(3, dtype=F64), atol=1e-14, rtol=0)


def test_matrix_to_quat_gradient_is_finite_where_branches_vanish():
    # At the identity three of Shepperd's four rows have 4 qi^2 = 0; at pi about x, two do.
    for omega in ([0.0, 0.0, 0.0], [math.pi, 0.0, 0.0]):
        R = so3_exp(torch.tensor(omega, dtype=F64)).requires_grad_()
        (matrix_to_quat(R) * torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=F64)).sum().backward()
        assert torch.isfinite(R.grad).all()


# --- distances ---------------------------------------------------------------------------------------


def test_rotation_angle_of_known_rotation(dtype):
    axis = random_axes(4, dtype=dtype)
    R_a = so3_exp(random_tangents(4, dtype=dtype, seed=9)[:, 3:])
    R_b = R_a @ so3_exp(0.7 * axis)
    tol = 10 * TOL[dtype]
    torch.testing.assert_close(rotation_angle(R_a, R_b), torch.full((4,), 0.7, dtype=dtype), atol=tol, rtol=0)
    torch.testing.assert_close(rotation_angle(R_b, R_a), rotation_angle(R_a, R_b), atol=tol, rtol=0)


@pytest.mark.parametrize("theta", [1e-8, 1e-4, math.pi - 1e-7, math.pi])
def test_rotation_angle_is_accurate_near_zero_and_pi(theta):
    R = so3_exp(theta * random_axes(4))
    angle = rotation_angle(torch.eye(3, dtype=F64), R)
    # arccos((tr - 1) / 2) would be off by ~1e-8 at both ends.
    torch.testing.assert_close(angle, torch.full((4,), theta, dtype=F64), atol=theta * 1e-10, rtol=0)


def test_pose_distance_hand_built():
    T_a = random_poses(1)[0]
    delta = make_pose(so3_exp(torch.tensor([0.0, 0.2, 0.0], dtype=F64)), torch.zeros(3, dtype=F64))
    T_b = compose(T_a, delta)
    T_b[:3, 3] = T_a[:3, 3] + torch.tensor([3.0, 4.0, 0.0], dtype=F64)
    torch.testing.assert_close(translation_distance(T_a, T_b), torch.tensor(5.0, dtype=F64))
    torch.testing.assert_close(rotation_angle(T_a, T_b), torch.tensor(0.2, dtype=F64))
    torch.testing.assert_close(pose_distance(T_a, T_b), torch.tensor(0.7, dtype=F64))
    assert pose_distance(T_a, T_a).abs() < 1e-7


# --- look_along --------------------------------------------------------------------------------------


def test_look_along_is_proper_opencv_camera(dtype):
    position = torch.randn(32, 3, generator=gen(), dtype=F64).to(dtype)
    forward = 5.0 * torch.randn(32, 3, generator=gen(1), dtype=F64).to(dtype)
    roll = torch.rand(32, generator=gen(2), dtype=F64).to(dtype) * 6.0
    T = look_along(position, forward, roll)
    assert T.shape == (32, 4, 4) and T.dtype == dtype
    R = T[:, :3, :3]
    assert_rotation(R, 10 * TOL[dtype])
    z = forward / forward.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(R[:, :, 2], z, atol=10 * TOL[dtype], rtol=0)
    torch.testing.assert_close(T[:, :3, 3], position, atol=0, rtol=0)
    # A point straight ahead lies on the optical axis.
    ahead = (position + forward)[:, None]
    p_cam = transform_points(inverse(T), ahead)[:, 0]
    torch.testing.assert_close(p_cam[:, :2], torch.zeros(32, 2, dtype=dtype), atol=1e-4, rtol=0)
    assert (p_cam[:, 2] > 0).all()


def test_look_along_roll_is_right_handed_about_optical_axis():
    position, forward = torch.zeros(3, dtype=F64), torch.tensor([0.3, -1.0, 2.0], dtype=F64)
    R0 = look_along(position, forward)[:3, :3]
    R = look_along(position, forward, roll=0.4)[:3, :3]
    torch.testing.assert_close(R0.T @ R, so3_exp(torch.tensor([0.0, 0.0, 0.4], dtype=F64)))
    R90 = look_along(position, forward, roll=math.pi / 2)[:3, :3]
    torch.testing.assert_close(R90[:, 0], R0[:, 1])  # x turns into the old y


def test_look_along_up_hint_and_deterministic_default():
    forward = torch.tensor([1.0, 0.0, 0.0], dtype=F64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    R = look_along(torch.zeros(3, dtype=F64), forward, up_hint=up)[:3, :3]
    torch.testing.assert_close(R[:, 1], -up)  # image down is world down
    torch.testing.assert_close(R[:, 0], torch.tensor([0.0, -1.0, 0.0], dtype=F64))

    # Default: the world axis least parallel to forward (here x for forward = z), y = -x_world.
    R = look_along(torch.zeros(3, dtype=F64), torch.tensor([0.0, 0.0, 1.0], dtype=F64))[:3, :3]
    torch.testing.assert_close(R[:, 1], torch.tensor([-1.0, 0.0, 0.0], dtype=F64))

    # A hint parallel to forward falls back to the default instead of producing NaN.
    R = look_along(torch.zeros(3, dtype=F64), forward, up_hint=2.0 * forward)[:3, :3]
    assert torch.isfinite(R).all()
    assert_rotation(R, 1e-12)
