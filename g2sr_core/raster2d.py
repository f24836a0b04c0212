"""Differentiable, block-local 2D Gaussian splat rasterizer (DESIGN.md, "Frontend 1").

Splats are grouped by the s x s block that holds their centre (the layout the detector produces:
splat index = (block_row * Wb + block_col) * T + t). Each pixel blends only the splats of its own
block and the 8 neighbouring blocks (9T candidates), so the cost is O(pixels x 9T) instead of
O(pixels x N). Candidates are composited front to back over a black background in a global
priority order shared by every pixel (as depth order would be in 3D).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

# Opacity cap as in 3DGS: keeps transmittance (and its gradient) non-zero.
MAX_ALPHA = 0.99
# Per-chunk budget of (pixel, candidate) pairs; bounds memory at large resolutions.
_PAIR_BUDGET = 4_000_000


def _neighbourhood(x: Tensor) -> Tensor:
    """x: [B, Hb, Wb, T, C] -> [B, Hb, Wb, 9T, C]: each block's own and 8 neighbours' entries.

    Out-of-image neighbours are zero-filled (callers zero their opacity).
    """
    B, Hb, Wb, T, C = x.shape
    grid = x.reshape(B, Hb, Wb, T * C).permute(0, 3, 1, 2)  # [B, T*C, Hb, Wb]
    cols = F.unfold(grid, kernel_size=3, padding=1)  # [B, T*C*9, Hb*Wb]
    cols = cols.reshape(B, T, C, 9, Hb, Wb)
    return cols.permute(0, 4, 5, 3, 1, 2).reshape(B, Hb, Wb, 9 * T, C)


def rasterize_splats2d(
    means: Tensor,  # [B, N, 2] (u, v) pixels
    covs: Tensor,  # [B, N, 2, 2]
    colors: Tensor,  # [B, N, 3]
    opacities: Tensor,  # [B, N]
    height: int,
    width: int,
    block_size: int,
    order: Tensor | None = None,  # [N] or [B, N] int: priority rank of each splat, 0 = front
    rows_per_chunk: int | None = None,
) -> tuple[Tensor, Tensor]:
    """Render splats to image [B, 3, H, W] and accumulated opacity [B, 1, H, W].

    ``order`` is a permutation of 0..N-1 giving each splat's rank; ``None`` is the fixed order
    rank = index. ``rows_per_chunk`` (block rows rendered at once) defaults to a memory budget;
    results do not depend on it.
    """
    s = block_size
    if height % s or width % s:
        raise ValueError(f"image size {height}x{width} is not a multiple of block_size {s}")
    B, N = opacities.shape
    Hb, Wb = height // s, width // s
    if N % (Hb * Wb):
        raise ValueError(f"{N} splats do not split evenly over {Hb}x{Wb} blocks")
    T = N // (Hb * Wb)
    dev, dt = means.device, means.dtype

    if order is None:
        rank = torch.arange(N, device=dev).expand(B, N)
    else:
        rank = order.to(dev).expand(B, N)
    # log w(p) = log α - ½ (p-μ)ᵀ Σ⁻¹ (p-μ) is a quadratic in p: write it as coefficients of
    # [u², uv, v², u, v, 1] (u, v relative to the block origin, for float32 conditioning) so
    # every (pixel, candidate) pair costs one batched matmul instead of a dozen elementwise ops.
    a, b, c = covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 1]
    det = (a * c - b * b).clamp_min(1e-8)
    ia, ib, ic = c / det, -b / det, a / det  # conic (inverse covariance)
    bv, bu = torch.meshgrid(torch.arange(Hb, device=dev), torch.arange(Wb, device=dev), indexing="ij")
    origin = (torch.stack([bu, bv], dim=-1).to(dt) * s).reshape(1, Hb * Wb, 1, 2).expand(B, Hb * Wb, T, 2)
    mu = means - origin.reshape(B, N, 2)  # [B, N, 2] relative to the splat's own block
    mu_u, mu_v = mu[..., 0], mu[..., 1]
    # Zero opacity must give exactly zero weight (log 0 = -inf would poison gradients).
    log_a = torch.where(opacities > 0, torch.log(opacities.clamp(1e-30, 1.0)), torch.full_like(opacities, -1e4))
    coef = torch.stack(
        [
            -0.5 * ia, -ib, -0.5 * ic,
            ia * mu_u + ib * mu_v, ib * mu_u + ic * mu_v,
            log_a - 0.5 * (ia * mu_u * mu_u + 2 * ib * mu_u * mu_v + ic * mu_v * mu_v),
        ],
        dim=-1,
    )  # [B, N, 6]
    packed = torch.cat([coef, colors, rank.to(dt)[..., None], torch.ones_like(log_a)[..., None]], dim=-1)
    cand = _neighbourhood(packed.reshape(B, Hb, Wb, T, 11))  # [B, Hb, Wb, 9T, 11]; absent: present = 0
    # Neighbour offsets: candidate coefficients are relative to its own block; shift them to the
    # receiving block's origin (u -> u + du*s): re-expand the quadratic.
    nb = torch.arange(9, device=dev)
    shift = torch.stack([(nb % 3 - 1), (nb // 3 - 1)], dim=-1).to(dt) * s  # [9, 2] neighbour origin - own origin
    shift = shift.repeat_interleave(T, dim=0)  # [9T, 2]
    ou, ov = -shift[:, 0], -shift[:, 1]  # p_rel_neighbour = p_rel_own + (own origin - neighbour origin)
    k = cand[..., :6].unbind(-1)
    coef = torch.stack(
        [
            k[0], k[1], k[2],
            k[3] + 2 * k[0] * ou + k[1] * ov,
            k[4] + 2 * k[2] * ov + k[1] * ou,
            k[5] + k[0] * ou * ou + k[1] * ou * ov + k[2] * ov * ov + k[3] * ou + k[4] * ov,
        ],
        dim=-1,
    )  # [B, Hb, Wb, 9T, 6]
    present = cand[..., 10] > 0.5
    # Absent (off-image) neighbours: log w = -1e4, i.e. w = 0.
    coef = torch.cat([coef[..., :5], torch.where(present, coef[..., 5], torch.full_like(coef[..., 5], -1e4))[..., None]], -1)
    cols = cand[..., 6:9]
    # Sort each block's candidates front to back (absent ones last); ranks < N so N + 1 is safe.
    key = torch.where(present, cand[..., 9], torch.full_like(cand[..., 9], N + 1.0))
    idx = key.argsort(dim=-1)[..., None]  # [B, Hb, Wb, 9T, 1]
    coef = torch.gather(coef, 3, idx.expand_as(coef))
    cols = torch.gather(cols, 3, idx.expand_as(cols))

    offs = torch.arange(s, device=dev, dtype=dt)
    pv, pu = torch.meshgrid(offs, offs, indexing="ij")
    pu, pv = pu.reshape(-1), pv.reshape(-1)
    mono = torch.stack([pu * pu, pu * pv, pv * pv, pu, pv, torch.ones_like(pu)], dim=-1)  # [s*s, 6]

    rows = rows_per_chunk or max(1, _PAIR_BUDGET // max(1, B * Wb * s * s * 9 * T))
    img_parts, acc_parts = [], []
    for r0 in range(0, Hb, rows):  # loop over chunks of block rows, not over splats or pixels
        cf = coef[:, r0 : r0 + rows]  # [B, h, Wb, 9T, 6]
        cl = cols[:, r0 : r0 + rows]  # [B, h, Wb, 9T, 3]
        w = torch.exp(mono @ cf.transpose(-1, -2)).clamp(max=MAX_ALPHA)  # [B, h, Wb, s*s, 9T]
        # Exclusive transmittance T_k = prod_{j<k}(1 - w_j) via a log-space cumsum (cheap backward).
        log_t = torch.cumsum(torch.log1p(-w), dim=-1)
        trans = torch.exp(torch.cat([torch.zeros_like(log_t[..., :1]), log_t[..., :-1]], dim=-1))
        contrib = w * trans
        img_parts.append(contrib @ cl)  # [B, h, Wb, s*s, 3]
        acc_parts.append(contrib.sum(dim=-1, keepdim=True))  # [B, h, Wb, s*s, 1]
    rgb = torch.cat(img_parts, dim=1)  # [B, Hb, Wb, s*s, 3]
    acc = torch.cat(acc_parts, dim=1)

    def to_image(x: Tensor) -> Tensor:  # [B, Hb, Wb, s*s, C] -> [B, C, H, W]
        C = x.shape[-1]
        x = x.reshape(B, Hb, Wb, s, s, C).permute(0, 5, 1, 3, 2, 4)
        return x.reshape(B, C, height, width)

    return to_image(rgb), to_image(acc)
