"""Rotations and the EWA projection of surfels (DESIGN.md, "Projection")."""
from __future__ import annotations

import torch
from torch import Tensor

from g2sr_core.types import Camera

# Third (normal) scale of a surfel relative to its in-plane scale: flat but not singular.
SURFEL_EPS_RATIO = 1e-4


def quat_to_rotmat(q: Tensor) -> Tensor:
    """q: [..., 4] (w, x, y, z), any norm -> R: [..., 3, 3]."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(R: Tensor) -> Tensor:
    """R: [..., 3, 3] -> q: [..., 4] (w, x, y, z), w >= 0. Branch-free: all four candidates, the one
    with the largest 4·(w², x², y², z²) kept (the first on a tie). In components, so that compiled with
    dynamic shapes it is one loop over the batch (``triangulate.finish_problem``)."""
    m = [[R[..., i, j] for j in range(3)] for i in range(3)]
    t = [1 + m[0][0] + m[1][1] + m[2][2], 1 + m[0][0] - m[1][1] - m[2][2],
         1 - m[0][0] + m[1][1] - m[2][2], 1 - m[0][0] - m[1][1] + m[2][2]]  # 4 * (w², x², y², z²)
    a, b, c = m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]  # 4w·(x, y, z)
    d, e, g = m[1][0] + m[0][1], m[0][2] + m[2][0], m[2][1] + m[1][2]  # 4·(xy, xz, yz)
    cands = [[t[0], a, b, c], [a, t[1], d, e], [b, d, t[2], g], [c, e, g, t[3]]]
    q, best = cands[0], t[0]
    for tk, cand in zip(t[1:], cands[1:]):
        take = tk > best
        q = [torch.where(take, x, y) for x, y in zip(cand, q)]
        best = torch.where(take, tk, best)
    inv = 1.0 / (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt().clamp_min(1e-12)
    sign = torch.where(q[0] < 0, -inv, inv)
    return torch.stack([x * sign for x in q], -1)


def skew(w: Tensor) -> Tensor:
    """w: [..., 3] -> [w]x: [..., 3, 3]."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(w.shape[:-1] + (3, 3))


def so3_exp(w: Tensor) -> Tensor:
    """Rodrigues: w: [..., 3] axis-angle -> R: [..., 3, 3]; exact near zero (Taylor terms)."""
    theta2 = (w * w).sum(-1, keepdim=True).unsqueeze(-1)  # [..., 1, 1]
    theta = theta2.sqrt()
    small = theta2 < 1e-8
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta.clamp_min(1e-12))
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-24))
    W = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(W)
    return eye + a * W + b * (W @ W)


def transform_points(T: Tensor, X: Tensor) -> Tensor:
    """T: [4, 4], X: [N, 3] -> [N, 3]."""
    return X @ T[:3, :3].T + T[:3, 3]


def project_points(cam: Camera, X: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """World points X: [N, 3] -> pixels uv [N, 2], depth z [N], J [N, 2, 3] = d(uv)/d(x_cam).

    Points at z <= 0 get finite garbage; callers mask with ``z > 0``.
    """
    return project_points_with(cam.T_cam_world.to(X), cam.K.to(X), X)


def project_points_with(Tcw: Tensor, K: Tensor, X: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """project_points at the camera Tcw [4, 4] (world to camera), K [3, 3], in X's dtype: tensors only,
    so that a compiled kernel can call it."""
    xc = transform_points(Tcw, X)  # [N, 3]
    z = xc[:, 2]
    zs = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = fx * xc[:, 0] / zs + cx
    v = fy * xc[:, 1] / zs + cy
    J = torch.zeros(X.shape[0], 2, 3, dtype=X.dtype, device=X.device)
    J[:, 0, 0] = fx / zs
    J[:, 0, 2] = -fx * xc[:, 0] / (zs * zs)
    J[:, 1, 1] = fy / zs
    J[:, 1, 2] = -fy * xc[:, 1] / (zs * zs)
    return torch.stack([u, v], -1), z, J


def surfel_axes(quats: Tensor, scales: Tensor, eps: Tensor | float) -> Tensor:
    """Scaled axes L = R diag(s_u, s_v, ε): quats [N, 4], scales [N, 2], eps [N] or float -> [N, 3, 3]."""
    R = quat_to_rotmat(quats)
    eps_t = torch.as_tensor(eps, dtype=scales.dtype, device=scales.device).expand(scales.shape[0])
    s = torch.cat([scales, eps_t[:, None]], dim=-1)  # [N, 3]
    return R * s[:, None, :]


def surfel_eps(scales: Tensor) -> Tensor:
    """Normal scale ε per surfel: [N, 2] -> [N]."""
    return SURFEL_EPS_RATIO * scales.max(dim=-1).values


def project_surfels(cam: Camera, means: Tensor, quats: Tensor, scales: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """EWA projection (DESIGN.md): surfels -> 2D Gaussians.

    means [N, 3], quats [N, 4], scales [N, 2] ->
    mu2 [N, 2], S2 [N, 2, 2] = M Mᵀ, depth [N] (camera z of the mean), M [N, 2, 3] = J R_cw R diag(s_u, s_v, ε).
    """
    return project_surfels_with(cam.T_cam_world.to(means), cam.K.to(means), means, quats, scales)


def project_surfels_with(Tcw: Tensor, K: Tensor, means: Tensor, quats: Tensor, scales: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """project_surfels at the camera Tcw [4, 4] (world to camera), K [3, 3]: tensors only, as project_points_with."""
    uv, z, J = project_points_with(Tcw, K, means)
    L = surfel_axes(quats, scales, surfel_eps(scales))  # [N, 3, 3]
    # the 3x3 products as broadcast sums, not matmul: compiled (the renderer's footprints), they fuse
    # into one loop over the surfels, where a batched matmul of 3x3 blocks is an external call each
    A = (Tcw[:3, :3, None] * L[:, None]).sum(2)  # [N, 3, 3] = R_cw L
    M = (J[..., None] * A[:, None]).sum(2)  # [N, 2, 3]
    return uv, (M[:, :, None] * M[:, None]).sum(-1), z, M


def look_at(eye: Tensor, target: Tensor, up: Tensor | None = None) -> Tensor:
    """T_world_cam of an optical-frame camera at ``eye`` looking at ``target`` (z forward, y down)."""
    eye, target = eye.to(torch.float64), target.to(torch.float64)
    up = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64) if up is None else up.to(torch.float64)
    z = target - eye
    if not (torch.isfinite(z).all() and torch.isfinite(up).all() and z.norm() > 0 and up.norm() > 0):
        raise ValueError(f"look_at needs finite eye != target and a non-zero up; got eye {eye.tolist()}, "
                         f"target {target.tolist()}, up {up.tolist()}")  # a NaN rotation otherwise
    z = z / z.norm()
    # y (down) = -up projected off z; x = y × z = z × up keeps the frame right-handed
    x = torch.linalg.cross(z, up)
    if x.norm() < 1e-6 * up.norm():  # looking along up: any x ⟂ z will do
        x = torch.linalg.cross(z, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
        if x.norm() < 1e-6:
            x = torch.linalg.cross(z, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T
