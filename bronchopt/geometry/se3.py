"""SO(3) / SE(3) in pure torch: exp/log, composition, quaternions, pose distances, camera look-at.

Conventions (DESIGN §3):
- Column vectors, 4x4 homogeneous poses: `p_a = R_a_b p_b + t_a_b` for `T_a_b = [[R, t], [0, 1]]`.
  A camera pose is `T_world_cam` (camera-to-world); its camera centre in world coordinates is `t`.
- se(3) tangent `xi = [v, omega]` (translation part first, then rotation vector), lengths in mm,
  angles in rad. `se3_exp(xi) = [[exp(hat(omega)), V(omega) v], [0, 1]]` with `V` the left Jacobian
  of SO(3). A right (camera-frame) update is `T <- T @ se3_exp(xi)` (`right_perturb`).
- Quaternions are Hamilton, scalar last: `[qx, qy, qz, qw]`.

Every function broadcasts over any leading dims and keeps the input's dtype and device (float32 and
float64). The trigonometric coefficients switch to Taylor series near theta = 0, and `so3_log` reads the
axis from the symmetric part of R near theta = pi, so values and autograd gradients stay finite there.
"""

from __future__ import annotations

import torch

# Below this theta^2 the coefficient functions use Taylor series: the truncation error (theta^6 terms)
# is under float64 eps at theta = 1e-2, and the closed forms are still well-conditioned above it.
_SMALL_THETA2 = 1e-4
# so3_log reads the rotation axis from the symmetric part of R when cos(theta) is below this; there
# the antisymmetric part (~ sin theta) is too small to carry the axis accurately.
_NEAR_PI_COS = -0.5


def hat(omega: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix `(..., 3, 3)` of `omega (..., 3)`, so that `hat(a) @ b = a x b`."""
    x, y, z = omega.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack(
        [
            torch.stack([zero, -z, y], dim=-1),
            torch.stack([z, zero, -x], dim=-1),
            torch.stack([-y, x, zero], dim=-1),
        ],
        dim=-2,
    )


def vee(M: torch.Tensor) -> torch.Tensor:
    """`(..., 3)` vector of the antisymmetric part of `M (..., 3, 3)`; `vee(hat(a)) = a`."""
    return 0.5 * torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], dim=-1
    )


def _eye(n: int, like: torch.Tensor) -> torch.Tensor:
    return torch.eye(n, dtype=like.dtype, device=like.device)


def _where_safe(use: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    # Replace x by 1 where its branch is not used, so that the unused branch of a torch.where never
    # divides by zero or takes sqrt(0): its gradient would be 0 * inf = NaN even though it is discarded.
    return torch.where(use, x, torch.ones_like(x))


def _so3_coeffs(theta2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`A = sin t / t`, `B = (1 - cos t) / t^2`, `C = (t - sin t) / t^3` from `t^2`, stable at t -> 0."""
    small = theta2 < _SMALL_THETA2
    t2 = _where_safe(~small, theta2)
    t = torch.sqrt(t2)
    half_sinc = torch.sin(0.5 * t) / (0.5 * t)
    a = torch.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, torch.sin(t) / t)
    # 2 sin^2(t/2) / t^2 avoids the cancellation in 1 - cos t.
    b = torch.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0, 0.5 * half_sinc**2)
    c = torch.where(small, 1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0, (t - torch.sin(t)) / (t2 * t))
    return a, b, c


def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rotation matrix `(..., 3, 3)` of the rotation vector `omega (..., 3)` (axis * angle, rad).

    Rodrigues: `R = I + A hat(w) + B hat(w)^2`, `A = sin t / t`, `B = (1 - cos t) / t^2`, `t = |w|`.
    """
    a, b, _ = _so3_coeffs((omega * omega).sum(-1))
    K = hat(omega)
    return _eye(3, omega) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector `(..., 3)` with angle in `[0, pi]` of the rotation matrix `R (..., 3, 3)`.

    `theta = atan2(|vee(R)|, (tr R - 1) / 2)` (accurate at both ends), `omega = theta / sin(theta) *
    vee(R)`. Near pi the axis comes from the symmetric part, `(R + R^T) / 2 = cos t I + (1 - cos t) n n^T`,
    with its sign taken from `vee(R)`; at exactly pi both signs are valid and the one picked is arbitrary.
    """
    w = vee(R)  # sin(theta) * n
    s2 = (w * w).sum(-1)
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) * 0.5).clamp(-1.0, 1.0)
    small = (s2 < _SMALL_THETA2) & (cos > 0)
    near_pi = cos < _NEAR_PI_COS
    # The tiny floor only matters at exactly theta = pi (s = 0) where no branch below divides by s.
    s = torch.sqrt(s2.clamp_min(torch.finfo(R.dtype).tiny))
    theta = torch.atan2(s, cos)

    # theta / sin(theta) as a series in s = sin(theta): arcsin(s) / s = 1 + s^2/6 + 3 s^4/40 + 5 s^6/112.
    series = 1.0 + s2 * (1.0 / 6.0 + s2 * (3.0 / 40.0 + s2 * 5.0 / 112.0))
    ratio = torch.where(small, series, theta / _where_safe(~small & ~near_pi, s))
    omega_general = ratio[..., None] * w

    S = 0.5 * (R + R.transpose(-1, -2))
    nnT = (S - cos[..., None, None] * _eye(3, R)) / _where_safe(near_pi, 1.0 - cos)[..., None, None]
    diag = torch.diagonal(nnT, dim1=-2, dim2=-1).clamp_min(0.0)
    j = diag.argmax(-1, keepdim=True)
    column = torch.gather(nnT, -1, j[..., None, :].expand(*nnT.shape[:-1], 1)).squeeze(-1)
    n = column / torch.sqrt(_where_safe(near_pi, torch.gather(diag, -1, j).squeeze(-1)))[..., None]
    sign = torch.where((n * w).sum(-1) < 0, -1.0, 1.0).to(R.dtype)
    omega_pi = (sign * theta)[..., None] * n

    return torch.where(near_pi[..., None], omega_pi, omega_general)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Pose `(..., 4, 4)` of the tangent `xi = [v, omega] (..., 6)` (mm, rad).

    `R = so3_exp(omega)`, `t = V v` with the left Jacobian `V = I + B hat(w) + C hat(w)^2`,
    `B = (1 - cos t) / t^2`, `C = (t - sin t) / t^3`.
    """
    v, omega = xi[..., :3], xi[..., 3:]
    a, b, c = _so3_coeffs((omega * omega).sum(-1))
    K = hat(omega)
    K2 = K @ K
    eye = _eye(3, xi)
    R = eye + a[..., None, None] * K + b[..., None, None] * K2
    V = eye + b[..., None, None] * K + c[..., None, None] * K2
    return make_pose(R, (V @ v[..., None]).squeeze(-1))


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """Tangent `[v, omega] (..., 6)` of the pose `T (..., 4, 4)`; inverse of `se3_exp` for angle < pi.

    `omega = so3_log(R)`, `v = V^-1 t`, `V^-1 = I - hat(w) / 2 + D hat(w)^2`,
    `D = (1 - (t/2) cot(t/2)) / t^2`.
    """
    R, t = T[..., :3, :3], T[..., :3, 3]
    omega = so3_log(R)
    theta2 = (omega * omega).sum(-1)
    small = theta2 < _SMALL_THETA2
    t2 = _where_safe(~small, theta2)
    half = 0.5 * torch.sqrt(t2)
    d = torch.where(
        small,
        1.0 / 12.0 + theta2 / 720.0 + theta2**2 / 30240.0,
        (1.0 - half * torch.cos(half) / torch.sin(half)) / t2,
    )
    K = hat(omega)
    V_inv = _eye(3, T) - 0.5 * K + d[..., None, None] * (K @ K)
    return torch.cat([(V_inv @ t[..., None]).squeeze(-1), omega], dim=-1)


def make_pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Homogeneous pose `(..., 4, 4)` from rotation `R (..., 3, 3)` and translation `t (..., 3)` mm."""
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    top = torch.cat([R.expand(*batch, 3, 3), t.expand(*batch, 3)[..., None]], dim=-1)
    bottom = torch.zeros(*batch, 1, 4, dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def compose(T_a_b: torch.Tensor, T_b_c: torch.Tensor) -> torch.Tensor:
    """`T_a_c = T_a_b @ T_b_c`, `(..., 4, 4)`, broadcasting leading dims."""
    return T_a_b @ T_b_c


def inverse(T_a_b: torch.Tensor) -> torch.Tensor:
    """`T_b_a (..., 4, 4)` in closed form: `[[R^T, -R^T t], [0, 1]]`."""
    R_t = T_a_b[..., :3, :3].transpose(-1, -2)
    return make_pose(R_t, -(R_t @ T_a_b[..., :3, 3:]).squeeze(-1))


def right_perturb(T_a_b: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """`T_a_b @ se3_exp(xi)`: an update `xi = [v, omega] (..., 6)` expressed in frame b (the camera)."""
    return T_a_b @ se3_exp(xi)


def transform_points(T_a_b: torch.Tensor, points_b: torch.Tensor) -> torch.Tensor:
    """`R p + t` for `points_b (..., N, 3)` with `T_a_b (..., 4, 4)` broadcast over N: `(..., N, 3)`."""
    R, t = T_a_b[..., :3, :3], T_a_b[..., :3, 3]
    return points_b @ R.transpose(-1, -2) + t[..., None, :]


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrix `(..., 3, 3)` of the Hamilton quaternion `q = [qx, qy, qz, qw] (..., 4)`.

    `q` is normalised first (any non-zero scale gives the same rotation); `q` and `-q` give the same R.
    """
    x, y, z, w = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1)
    return torch.stack(
        [
            torch.stack([1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)], dim=-1),
            torch.stack([s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)], dim=-1),
            torch.stack([s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)], dim=-1),
        ],
        dim=-2,
    )


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Unit Hamilton quaternion `[qx, qy, qz, qw] (..., 4)` with `qw >= 0` of `R (..., 3, 3)`.

    Shepperd's method: of the four expressions `4 qi^2 = 1 +- R00 +- R11 +- R22` the largest is used
    for its component and the others are read from the off-diagonal sums and differences divided by
    it, so no branch divides by a small number.
    """
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 qi^2 for i = w, x, y, z.
    four_q2 = torch.stack(
        [1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], dim=-1
    )
    # Row i holds 4 qi * [qx, qy, qz, qw].
    candidates = torch.stack(
        [
            torch.stack([r21 - r12, r02 - r20, r10 - r01, four_q2[..., 0]], dim=-1),
            torch.stack([four_q2[..., 1], r01 + r10, r02 + r20, r21 - r12], dim=-1),
            torch.stack([r01 + r10, four_q2[..., 2], r12 + r21, r02 - r20], dim=-1),
            torch.stack([r02 + r20, r12 + r21, four_q2[..., 3], r10 - r01], dim=-1),
        ],
        dim=-2,
    )
    # Divide by 4 |qi| = 2 sqrt(4 qi^2). The chosen row has 4 qi^2 >= 1 for any rotation; the floor only
    # keeps the discarded rows (and their gradients) finite.
    candidates = candidates / (2.0 * torch.sqrt(four_q2.clamp_min(0.1)))[..., None]
    best = four_q2.argmax(-1)
    q = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., 3:] < 0, -q, q)


def rotation_angle(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle `(...)` rad in `[0, pi]` between rotations `(..., 3, 3)` (or poses `(..., 4, 4)`).

    `arccos((tr(R_a^T R_b) - 1) / 2)`, evaluated as `atan2(|vee(R_a^T R_b)|, (tr - 1) / 2)` so that it is
    accurate near 0 and pi, where arccos loses half the digits.
    """
    R = R_a[..., :3, :3].transpose(-1, -2) @ R_b[..., :3, :3]
    cos = (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) * 0.5
    sin = torch.linalg.vector_norm(vee(R), dim=-1)
    return torch.atan2(sin, cos)


def translation_distance(T_a: torch.Tensor, T_b: torch.Tensor) -> torch.Tensor:
    """Distance `(...)` mm between the translations of poses `(..., 4, 4)` (camera centres)."""
    return torch.linalg.vector_norm(T_a[..., :3, 3] - T_b[..., :3, 3], dim=-1)


def pose_distance(T_a: torch.Tensor, T_b: torch.Tensor) -> torch.Tensor:
    """`D = theta + 0.1 * |dt|` `(...)` (rad + 0.1/mm * mm), the level measure of DESIGN §5."""
    return rotation_angle(T_a, T_b) + 0.1 * translation_distance(T_a, T_b)


def _orthogonal_part(u: torch.Tensor, unit: torch.Tensor) -> torch.Tensor:
    return u - (u * unit).sum(-1, keepdim=True) * unit


def look_along(
    position: torch.Tensor,
    forward: torch.Tensor,
    roll: torch.Tensor | float = 0.0,
    up_hint: torch.Tensor | None = None,
) -> torch.Tensor:
    """`T_world_cam (..., 4, 4)` of an OpenCV camera at `position (..., 3)` mm looking along `forward`.

    Camera axes in world coordinates: `z = forward / |forward|`; at zero roll `y` (image down) is the
    component of `-up_hint` orthogonal to z, and `x = y x z` (image right), so the frame is right-handed.
    `roll (...)` rad then turns the camera about its own +z (right-handed): `R = R_0 @ Rz(roll)`.
    `up_hint (..., 3)` defaults to the world axis least parallel to `forward` (first of x, y, z on
    ties); a hint (nearly) parallel to `forward` falls back to that default. `forward` must be non-zero.
    """
    z = forward / torch.linalg.vector_norm(forward, dim=-1, keepdim=True)
    if up_hint is not None:
        z, up_hint = torch.broadcast_tensors(z, up_hint.to(z))
    down = -_orthogonal_part(_eye(3, z)[z.abs().argmin(-1)], z)
    if up_hint is not None:
        hinted = -_orthogonal_part(up_hint, z)
        usable = torch.linalg.vector_norm(hinted, dim=-1) > 1e-6 * torch.linalg.vector_norm(up_hint, dim=-1)
        down = torch.where(usable[..., None], hinted, down)
    norm = torch.linalg.vector_norm(down, dim=-1, keepdim=True)
    y0 = down / norm
    x0 = torch.linalg.cross(y0, z, dim=-1)
    roll = torch.as_tensor(roll, dtype=z.dtype, device=z.device)[..., None]
    c, s = torch.cos(roll), torch.sin(roll)
    x = c * x0 + s * y0
    y = c * y0 - s * x0
    x, y, z = torch.broadcast_tensors(x, y, z)
    R = torch.stack([x, y, z], dim=-1)
    return make_pose(R, position.to(z))
