"""Affine splat tracking through a dense flow (DESIGN.md, "Frontend 2 — affine splat tracking").

Each reference splat is carried into the other view by the flow at its centre; its shape by the
least-squares affine map of five sigma points, so a tracked covariance is ``A S2 Aᵀ``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from g2sr_core.types import Splats2D


@dataclass
class TrackResult:
    splats: Splats2D  # [N] tracked splats in the other view (colours/opacities copied)
    affines: Tensor  # [N, 2, 2] A: reference offsets -> other-view offsets
    valid: Tensor  # [N] bool


def _check_flow(flow: Tensor, name: str) -> None:
    if flow.ndim != 3 or flow.shape[-1] != 2:
        raise ValueError(f"{name} must be [H, W, 2], got shape {tuple(flow.shape)}")


def _inside(points: Tensor, width: int, height: int) -> Tensor:
    """points [..., 2] -> [...] bool: within the pixel-centre extent [0, W-1] x [0, H-1] (NaN -> False)."""
    u, v = points[..., 0], points[..., 1]
    return (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)


def sample_flow(flow: Tensor, points: Tensor) -> Tensor:
    """Bilinear flow lookup: flow [H, W, 2], points [..., 2] (u, v) -> [..., 2] in the points' dtype.

    Points outside [0, W-1] x [0, H-1] or non-finite give NaN.
    """
    _check_flow(flow, "sample_flow: flow")
    if points.shape[-1] != 2:
        raise ValueError(f"sample_flow: points must be [..., 2], got shape {tuple(points.shape)}")
    H, W = flow.shape[:2]
    inside = _inside(points, W, H)  # [...]
    p = torch.where(inside[..., None], points, torch.zeros_like(points)).reshape(1, 1, -1, 2)
    # align_corners=True: normalised -1/+1 are the centres of the first/last pixel (pixel-centre convention).
    scale = torch.tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)], dtype=p.dtype, device=p.device)
    grid = p * scale - 1.0
    image = flow.to(points.dtype).permute(2, 0, 1)[None]  # [1, 2, H, W]
    out = torch.nn.functional.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)
    out = out[0, :, 0].T.reshape(points.shape)  # [..., 2]
    return torch.where(inside[..., None], out, torch.full_like(out, float("nan")))


def _sqrt_factor(S: Tensor) -> tuple[Tensor, Tensor]:
    """Closed-form eigen square root of SPD 2x2 covariances: S [N, 2, 2] -> (L [N, 2, 2], ok [N]).

    Columns of L are the principal axes scaled by their standard deviations, S = L Lᵀ — i.e.
    R(θ) diag(su, sv). ok is False for non-finite or not positive-definite S (L is then zeros).
    """
    a, b, c = S[:, 0, 0], 0.5 * (S[:, 0, 1] + S[:, 1, 0]), S[:, 1, 1]
    half_tr, r = 0.5 * (a + c), torch.sqrt((0.5 * (a - c)) ** 2 + b * b)
    lam1, lam2 = half_tr + r, half_tr - r  # [N] lam1 >= lam2
    ok = torch.isfinite(S).flatten(1).all(1) & (lam2 > 0)
    theta = 0.5 * torch.atan2(2 * b, a - c)  # direction of the major axis
    cos, sin = torch.cos(theta), torch.sin(theta)
    s1, s2 = lam1.clamp_min(0).sqrt(), lam2.clamp_min(0).sqrt()
    L = torch.stack([torch.stack([cos * s1, -sin * s2], -1), torch.stack([sin * s1, cos * s2], -1)], -2)
    return torch.where(ok[:, None, None], L, torch.zeros_like(L)), ok


def _inv2(M: Tensor) -> tuple[Tensor, Tensor]:
    """Closed-form inverse of [N, 2, 2] -> (inverse, det)."""
    det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
    adj = torch.stack([torch.stack([M[:, 1, 1], -M[:, 0, 1]], -1), torch.stack([-M[:, 1, 0], M[:, 0, 0]], -1)], -2)
    return adj / torch.where(det == 0, torch.ones_like(det), det)[:, None, None], det


def track_splats(splats: Splats2D, flow_fwd: Tensor, flow_bwd: Tensor, fb_threshold_px: float = 3.0) -> TrackResult:
    """Track reference splats into the other view through flow_fwd [H, W, 2] (ref -> other).

    Invalid (never an exception) when: the forward-backward error at the tracked centre exceeds
    ``fb_threshold_px``, any sigma point leaves either image, the covariance is not SPD, or any value
    is non-finite. Invalid entries hold zeros.
    """
    _check_flow(flow_fwd, "track_splats: flow_fwd")
    _check_flow(flow_bwd, "track_splats: flow_bwd")
    if flow_fwd.shape != flow_bwd.shape:
        raise ValueError(f"track_splats: flows differ in size: {tuple(flow_fwd.shape)} vs {tuple(flow_bwd.shape)}")
    H, W = flow_fwd.shape[:2]
    mu, S = splats.means, splats.covs  # [N, 2], [N, 2, 2]

    L, ok = _sqrt_factor(S)  # [N, 2, 2]
    # Sigma offsets X (rows): 0, ±√2·L1, ±√2·L2 (L_i = columns of L).
    Lc = math.sqrt(2.0) * L.transpose(1, 2)  # [N, 2 axes, 2]
    X = torch.cat([torch.zeros_like(Lc[:, :1]), Lc[:, :1], -Lc[:, :1], Lc[:, 1:], -Lc[:, 1:]], 1)  # [N, 5, 2]
    P = mu[:, None, :] + X  # [N, 5, 2] sigma points in the reference image
    Fp = sample_flow(flow_fwd, P)  # [N, 5, 2], NaN where a sigma point leaves the reference image
    Wp = P + Fp  # [N, 5, 2] warped sigma points
    t = Fp[:, 0]  # [N, 2]
    Y = Wp - Wp[:, :1]  # [N, 5, 2] warped offsets (row 0 is zero)
    # A = Y Xᵀ (X Xᵀ)⁻¹ with offsets as columns; here rows, so Yᵀ X (Xᵀ X)⁻¹; Xᵀ X = 4·S2.
    XtX_inv, det = _inv2(X.transpose(1, 2) @ X)
    A = (Y.transpose(1, 2) @ X) @ XtX_inv  # [N, 2, 2]

    mu1 = mu + t  # [N, 2]
    S1 = A @ S @ A.transpose(1, 2)
    S1 = 0.5 * (S1 + S1.transpose(1, 2))
    back = sample_flow(flow_bwd, mu1)  # [N, 2]
    fb_err = (mu1 + back - mu).norm(dim=-1)  # [N], NaN if the centre left the image

    valid = (
        ok
        & (det > 0)
        & _inside(Wp, W, H).all(1)
        & (fb_err <= fb_threshold_px)
        & torch.isfinite(A).flatten(1).all(1)
        & torch.isfinite(S1).flatten(1).all(1)
    )  # NaN comparisons are False, so a NaN anywhere above leaves valid False
    v2, v3 = valid[:, None], valid[:, None, None]
    tracked = Splats2D(
        torch.where(v2, mu1, torch.zeros_like(mu1)),
        torch.where(v3, S1, torch.zeros_like(S1)),
        splats.colors.clone(),
        splats.opacities.clone(),
    )
    return TrackResult(tracked, torch.where(v3, A, torch.zeros_like(A)), valid)
