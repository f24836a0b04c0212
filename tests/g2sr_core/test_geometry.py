"""Rotations, EWA projection and look_at (g2sr_core/geometry.py)."""
from __future__ import annotations

import math

import pytest
import torch

from g2sr_core.geometry import (
    look_at,
    project_points,
    project_surfels,
    quat_to_rotmat,
    rotmat_to_quat,
    skew,
    so3_exp,
    surfel_axes,
    surfel_eps,
)
from g2sr_core.types import Camera

F64 = torch.float64


def _camera(seed: int = 0) -> Camera:
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[500.0, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]], dtype=F64)
    eye = torch.randn(3, generator=g, dtype=F64)
    return Camera(K, look_at(eye, eye + torch.tensor([0.2, -0.1, 1.0], dtype=F64)), 640, 480)


def _random_quats(n: int, seed: int) -> torch.Tensor:
    q = torch.randn(n, 4, generator=torch.Generator().manual_seed(seed), dtype=F64)
    return q / q.norm(dim=-1, keepdim=True)


def test_quaternion_matrix_round_trip():
    q = _random_quats(1000, 1)
    # include the branches where x, y or z dominates (rotations by ~180 degrees) and the identity
    q = torch.cat([q, torch.eye(4, dtype=F64), torch.tensor([[1e-9, 0.6, 0.8, 0.0]], dtype=F64)])
    R = quat_to_rotmat(q)
    eye = torch.eye(3, dtype=F64).expand_as(R)
    assert torch.allclose(R @ R.transpose(-1, -2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(len(q), dtype=F64), atol=1e-12)
    q2 = rotmat_to_quat(R)
    assert (q2[:, 0] >= 0).all()
    same = torch.minimum((q2 - q).abs().amax(-1), (q2 + q).abs().amax(-1))  # q and -q are one rotation
    assert same.max() < 1e-9
    assert torch.allclose(quat_to_rotmat(q2), R, atol=1e-12)


def test_quat_to_rotmat_matches_axis_angle():
    axis = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    axis = axis / axis.norm()
    theta = 0.7
    q = torch.cat([torch.tensor([math.cos(theta / 2)], dtype=F64), math.sin(theta / 2) * axis])
    assert torch.allclose(quat_to_rotmat(q), so3_exp(theta * axis), atol=1e-12)
    # unnormalised quaternions describe the same rotation
    assert torch.allclose(quat_to_rotmat(3.0 * q), quat_to_rotmat(q), atol=1e-12)


def test_so3_exp_orthonormal_and_small_angles():
    g = torch.Generator().manual_seed(2)
    w = torch.randn(500, 3, generator=g, dtype=F64) * torch.logspace(-10, 0.5, 500, dtype=F64)[:, None]
    R = so3_exp(w)
    eye = torch.eye(3, dtype=F64).expand_as(R)
    assert torch.allclose(R @ R.transpose(-1, -2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(500, dtype=F64), atol=1e-12)
    # second-order Taylor expansion is exact to O(|w|^3) for tiny angles, and R w = w (axis fixed)
    tiny = torch.tensor([[1e-6, -2e-6, 3e-7], [0.0, 0.0, 0.0]], dtype=F64)
    W = skew(tiny)
    assert torch.allclose(so3_exp(tiny), torch.eye(3, dtype=F64) + W + 0.5 * W @ W, atol=1e-17)
    assert torch.allclose((R @ w[..., None])[..., 0], w, atol=1e-12)
    # float32 near zero stays finite and orthonormal
    R32 = so3_exp(torch.full((1, 3), 1e-5, dtype=torch.float32))
    assert torch.isfinite(R32).all() and torch.allclose(R32 @ R32.transpose(-1, -2), torch.eye(3).expand_as(R32), atol=1e-6)


def test_project_points_jacobian_matches_autograd():
    cam = _camera(3)
    g = torch.Generator().manual_seed(3)
    X = cam.center + (cam.T_world_cam[:3, :3] @ (torch.randn(20, 3, generator=g, dtype=F64) * 0.5 + torch.tensor([0, 0, 3.0], dtype=F64)).T).T
    uv, z, J = project_points(cam, X)
    assert (z > 0).all()
    Rcw = cam.R_cw
    for i in range(X.shape[0]):
        Jw = torch.autograd.functional.jacobian(lambda x: project_points(cam, x[None])[0][0], X[i])  # [2, 3] world
        assert torch.allclose(J[i] @ Rcw, Jw, rtol=1e-9, atol=1e-9)
    # uv is the pinhole projection of the camera-frame point
    xc = X @ Rcw.T + cam.t_cw
    assert torch.allclose(uv, (xc[:, :2] / xc[:, 2:]) * torch.stack([cam.K[0, 0], cam.K[1, 1]]) + cam.K[:2, 2], atol=1e-9)


def _surfels_in_front(cam: Camera, n: int, seed: int, size: float):
    g = torch.Generator().manual_seed(seed)
    local = torch.randn(n, 3, generator=g, dtype=F64) * torch.tensor([0.4, 0.3, 0.3], dtype=F64) + torch.tensor([0, 0, 3.0], dtype=F64)
    means = (cam.T_world_cam[:3, :3] @ local.T).T + cam.center
    quats = _random_quats(n, seed + 1)
    scales = size * (0.5 + torch.rand(n, 2, generator=g, dtype=F64))
    return means, quats, scales


def test_project_surfels_covariance_is_the_linearised_projection():
    cam = _camera(4)
    means, quats, scales = _surfels_in_front(cam, 8, 4, 0.05)
    mu2, S2, z, M = project_surfels(cam, means, quats, scales)
    L = surfel_axes(quats, scales, surfel_eps(scales))
    S3 = L @ L.transpose(-1, -2)
    for i in range(len(means)):
        Jw = torch.autograd.functional.jacobian(lambda x: project_points(cam, x[None])[0][0], means[i])
        assert torch.allclose(S2[i], Jw @ S3[i] @ Jw.T, rtol=1e-9, atol=1e-12)
    assert torch.allclose(S2, M @ M.transpose(-1, -2))
    assert torch.allclose(mu2, project_points(cam, means)[0])


def test_project_surfels_matches_monte_carlo_for_small_surfels():
    cam = _camera(5)
    means, quats, scales = _surfels_in_front(cam, 3, 5, 0.01)
    _, S2, _, _ = project_surfels(cam, means, quats, scales)
    L = surfel_axes(quats, scales, surfel_eps(scales))  # [3, 3, 3]
    g = torch.Generator().manual_seed(6)
    for i in range(3):
        pts = means[i] + torch.randn(100_000, 3, generator=g, dtype=F64) @ L[i].T
        uv = project_points(cam, pts)[0]
        emp = torch.cov(uv.T)
        assert torch.allclose(emp, S2[i], rtol=0.03, atol=0.03 * S2[i].diagonal().max().item())


def test_surfel_axes_is_rotation_times_scales():
    q = _random_quats(5, 7)
    s = torch.rand(5, 2, dtype=F64) + 0.1
    L = surfel_axes(q, s, surfel_eps(s))
    R = quat_to_rotmat(q)
    assert torch.allclose(L.norm(dim=-2)[:, :2], s)  # column norms are the scales
    assert torch.allclose(L[:, :, 2].norm(dim=-1), 1e-4 * s.max(-1).values)
    assert torch.allclose(L / L.norm(dim=-2, keepdim=True), R)


@pytest.mark.parametrize(
    "eye,target",
    [([0.0, 0.0, 0.0], [0.0, 0.0, 5.0]), ([1.0, -2.0, 0.5], [3.0, 1.0, 4.0]), ([0.0, 0.0, 0.0], [4.0, 0.0, 0.0])],
)
def test_look_at_is_an_optical_frame_looking_at_the_target(eye, target):
    eye, target = torch.tensor(eye, dtype=F64), torch.tensor(target, dtype=F64)
    T = look_at(eye, target)
    R = T[:3, :3]
    assert torch.allclose(R.T @ R, torch.eye(3, dtype=F64), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.tensor(1.0, dtype=F64))
    assert torch.allclose(T[:3, 3], eye)
    fwd = (target - eye) / (target - eye).norm()
    assert torch.allclose(R[:, 2], fwd, atol=1e-12)  # z forward
    up = torch.tensor([0.0, -1.0, 0.0], dtype=F64)  # default: world up is -y (OpenCV world)
    assert (R[:, 1] @ up) < 0  # image y points down, away from up
    # the target lands on the principal point; a point above it lands above (smaller v)
    cam = Camera(torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]], dtype=F64), T, 640, 480)
    uv, z, _ = project_points(cam, torch.stack([target, target + 0.3 * up, target + 0.3 * torch.linalg.cross(fwd, up)]))
    assert torch.allclose(uv[0], torch.tensor([320.0, 240.0], dtype=F64), atol=1e-9) and (z > 0).all()
    assert uv[1, 1] < 240 - 1 and abs(uv[1, 0] - 320) < 1e-6
    assert uv[2, 0] > 320 + 1  # fwd x up is the camera's right


def test_look_at_along_the_up_axis_is_still_a_rotation():
    T = look_at(torch.zeros(3, dtype=F64), torch.tensor([0.0, -3.0, 0.0], dtype=F64))
    R = T[:3, :3]
    assert torch.isfinite(T).all()
    assert torch.allclose(R.T @ R, torch.eye(3, dtype=F64), atol=1e-12)
    assert torch.allclose(R[:, 2], torch.tensor([0.0, -1.0, 0.0], dtype=F64))


def test_look_at_a_target_at_the_eye_or_with_no_up_is_refused():
    eye = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    for target, up in ((eye.clone(), None), (eye + 1, torch.zeros(3, dtype=F64)),
                       (torch.tensor([math.nan, 0.0, 0.0], dtype=F64), None)):  # each gave a NaN rotation
        with pytest.raises(ValueError, match="look_at needs finite eye != target and a non-zero up"):
            look_at(eye, target, up)
