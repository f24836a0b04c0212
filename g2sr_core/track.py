"""Affine splat tracking through a dense flow (DESIGN.md, "Frontend 2 — affine splat tracking").

Each reference splat is carried into the other view by the flow at its centre; its shape by the
least-squares affine map of five sigma points, so a tracked covariance is ``A S2 Aᵀ``.

Dense flow is biased within about a patch of an image border: there its patches are matched against
replicated pixels, and the smoothness term has a free (zero normal derivative) boundary that flattens
the flow's gradient. On rendered homography pairs the median affine error of DIS tracks within 16 px
of either image's border is 4-18x the interior one (padding the images before DIS does not remove
it, and made real-pair affines ~10 % worse). So tracks whose sigma points come within
``border_margin_px`` of either border are rejected: at 8 px, 92/95 % of the kept splats of the test
pairs are within 2 % / 0.3 px instead of 85/88 %, for 7-8 % fewer tracks. On a real 7-Scenes pair
(small flow gradients, so little bias) it costs 6 % of the tracks and leaves their accuracy unchanged.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from g2sr_core.types import Splats2D, as_index, take_rows

# Half the footprint of DIS "medium"'s patch (8 px at its finest scale, half resolution): a sigma point
# this far inside has a whole patch around it. 0 keeps every sigma point that is inside the images.
BORDER_MARGIN_PX = 8.0


@dataclass
class TrackResult:
    splats: Splats2D  # [N] tracked splats in the other view (colours/opacities copied)
    affines: Tensor  # [N, 2, 2] A: reference offsets -> other-view offsets
    valid: Tensor  # [N] bool

    def select(self, mask: Tensor) -> "TrackResult":
        """The tracks where mask [N] (bool or indices) selects."""
        idx = as_index(mask)
        return TrackResult(self.splats.select(idx), take_rows(self.affines, idx), take_rows(self.valid, idx))


def _check_flow(flow: Tensor, name: str) -> None:
    if flow.ndim != 3 or flow.shape[-1] != 2:
        raise ValueError(f"{name} must be [H, W, 2], got shape {tuple(flow.shape)}")


def sample_flow(flow: Tensor, points: Tensor) -> Tensor:
    """Bilinear flow lookup: flow [H, W, 2], points [..., 2] (u, v) -> [..., 2] in the points' dtype.

    Points outside [0, W-1] x [0, H-1] or non-finite give NaN.
    """
    _check_flow(flow, "sample_flow: flow")
    if points.shape[-1] != 2:
        raise ValueError(f"sample_flow: points must be [..., 2], got shape {tuple(points.shape)}")
    fu, fv = _sample_uv(flow, points[..., 0], points[..., 1])
    return torch.stack([fu, fv], -1)


def _sample_uv(flow: Tensor, u: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
    """sample_flow on separate coordinate tensors u, v [...] -> (flow_u, flow_v) [...] each."""
    H, W = flow.shape[:2]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)  # [...] (NaN -> False)
    # align_corners=True: normalised -1/+1 are the centres of the first/last pixel (pixel-centre convention).
    # Points outside are masked below; non-finite ones must not reach grid_sample.
    gx = u.nan_to_num(0.0, 0.0, 0.0).clamp(-1.0, W) * (2.0 / max(W - 1, 1)) - 1.0
    gy = v.nan_to_num(0.0, 0.0, 0.0).clamp(-1.0, H) * (2.0 / max(H - 1, 1)) - 1.0
    grid = torch.stack([gx.reshape(-1), gy.reshape(-1)], -1)[None, None]  # [1, 1, M, 2]
    image = flow.to(u.dtype).permute(2, 0, 1)[None]  # [1, 2, H, W]
    out = torch.nn.functional.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)[0, :, 0]  # [2, M]
    nan = torch.full_like(u, float("nan"))
    return torch.where(inside, out[0].view(u.shape), nan), torch.where(inside, out[1].view(u.shape), nan)


# Slack in pixels for the bounds below: the tracked centre is the flow interpolated by grid_sample, whose
# float32 rounding may put it a hair outside the convex hull of the four pixels it blends
_TRACKABLE_SLACK_PX = 1e-3
_CELL = np.ones((2, 2), np.uint8)


def trackable_blocks(flow_fwd: Tensor, block_size: int, border_margin_px: float = BORDER_MARGIN_PX) -> Tensor:
    """Blocks of the reference view where some splat can pass ``track_splats``: flow_fwd [H, W, 2] -> [Hb, Wb]
    bool, on the CPU.

    Conservative, from the flow alone: a block is False only when every centre a splat of it can have
    (inside the block, ``detect``) fails ``track_splats``' checks of the centre, whatever the splat. Such
    a centre's flow is the bilinear blend of the 2x2 pixels around it, so it fails when one of them is
    NaN or when all four pixels' targets lie beyond one side of the other view's inner rectangle (a
    blend of them does too); and every centre of a block fails within ``border_margin_px`` of the
    reference's border.
    The detector skips the False blocks (``Detector.detect(blocks=...)``): ~24 % of the blocks of 7-Scenes
    pairs (of the ~40 % without a tracked splat), ~8 % on the demo (docs/performance-log.md).
    """
    _check_flow(flow_fwd, "trackable_blocks: flow_fwd")
    H, W = flow_fwd.shape[:2]
    s, m, slack = block_size, border_margin_px, _TRACKABLE_SLACK_PX
    if H % s or W % s:
        raise ValueError(f"trackable_blocks: flow of {W}x{H} is not a whole number of {s}-pixel blocks")
    # OpenCV's 2x2 morphology on numpy: ~1 ms at 512x384, 5x faster than the same with torch ops
    flow = flow_fwd.detach().to("cpu", torch.float32).numpy()
    tu = flow[..., 0] + np.arange(W, dtype=np.float32)  # [H, W] targets in the other view (NaN: no match)
    tv = flow[..., 1] + np.arange(H, dtype=np.float32)[:, None]
    # ok[y, x]: the cell of the centres in [x, x+1] x [y, y+1], i.e. of pixels y..y+1 x x..x+1; the last row
    # and column replicate the border pixels, as the sampling does (a centre exactly on the last pixel)
    cell = dict(kernel=_CELL, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
    ok = cv2.erode((np.isfinite(tu) & np.isfinite(tv)).view(np.uint8), **cell).view(bool)
    ok &= cv2.dilate(tu, **cell) >= m - slack  # NaN pixels: their cells are already False
    ok &= cv2.erode(tu, **cell) <= W - 1 - m + slack
    ok &= cv2.dilate(tv, **cell) >= m - slack
    ok &= cv2.erode(tv, **cell) <= H - 1 - m + slack
    # A block's centres lie in (s*b - 0.5, s*b + s - 0.5): cells s*b - 1 .. s*b + s - 1, i.e. s + 1 cells
    # overlapping the next block's by one. With a False cell -1 in front, a max over s + 1 at stride s.
    padded = np.zeros((H + 1, W + 1), np.uint8)
    padded[1:, 1:] = ok
    blocks = cv2.dilate(padded, np.ones((s + 1, s + 1), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    blocks = blocks[0:H:s, 0:W:s].astype(bool)
    # and the centre itself at least border_margin_px inside the reference: block b's open interval reaches it
    bv, bu = np.arange(H // s) * s - 0.5, np.arange(W // s) * s - 0.5
    blocks &= ((bv + s > m - slack) & (bv < H - 1 - m + slack))[:, None] & ((bu + s > m - slack) & (bu < W - 1 - m + slack))[None, :]
    return torch.from_numpy(blocks)


def track_splats(
    splats: Splats2D, flow_fwd: Tensor, flow_bwd: Tensor, fb_threshold_px: float = 3.0, border_margin_px: float = BORDER_MARGIN_PX
) -> TrackResult:
    """Track reference splats into the other view through flow_fwd [H, W, 2] (ref -> other).

    Invalid (never an exception) when: the forward-backward error at the tracked centre exceeds
    ``fb_threshold_px``, any sigma point comes within ``border_margin_px`` of either image's border
    (or leaves it), the covariance is not SPD, or any value is non-finite. Invalid entries hold zeros.
    """
    _check_flow(flow_fwd, "track_splats: flow_fwd")
    _check_flow(flow_bwd, "track_splats: flow_bwd")
    if flow_fwd.shape != flow_bwd.shape:
        raise ValueError(f"track_splats: flows differ in size: {tuple(flow_fwd.shape)} vs {tuple(flow_bwd.shape)}")
    if not border_margin_px >= 0:
        raise ValueError(f"track_splats: border_margin_px must be >= 0, got {border_margin_px}")
    H, W = flow_fwd.shape[:2]
    mu, S = splats.means, splats.covs  # [N, 2], [N, 2, 2]
    # Component-wise on [N] vectors (ops on [N, 2, 2] with 2-long inner loops are several times slower).
    a, b, c = S[:, 0, 0], 0.5 * (S[:, 0, 1] + S[:, 1, 0]), S[:, 1, 1]
    half_tr, rad = 0.5 * (a + c), torch.sqrt((0.5 * (a - c)) ** 2 + b * b)
    lam1, lam2 = half_tr + rad, half_tr - rad  # [N] lam1 >= lam2
    ok = torch.isfinite(S).flatten(1).all(1) & (lam2 > 0)
    theta = 0.5 * torch.atan2(2 * b, a - c)  # direction of the major axis
    cos, sin = torch.cos(theta), torch.sin(theta)
    s1, s2 = lam1.clamp_min(0).sqrt(), lam2.clamp_min(0).sqrt()
    # L = R(θ) diag(s1, s2) = [[L00, L01], [L10, L11]], columns L1 = (L00, L10), L2 = (L01, L11)
    zero = torch.zeros_like(s1)
    L00, L01, L10, L11 = (torch.where(ok, x, zero) for x in (cos * s1, -sin * s2, sin * s1, cos * s2))
    # Sigma points mu + X_l, X = (0, ±√2·L1, ±√2·L2), per coordinate: [5, N]
    r2 = math.sqrt(2.0)
    mu_u, mu_v = mu[:, 0], mu[:, 1]
    Pu = mu_u + r2 * torch.stack([zero, L00, -L00, L01, -L01])
    Pv = mu_v + r2 * torch.stack([zero, L10, -L10, L11, -L11])
    Fu, Fv = _sample_uv(flow_fwd, Pu, Pv)  # [5, N], NaN where a sigma point leaves the reference image
    Wu, Wv = Pu + Fu, Pv + Fv  # [5, N] warped sigma points
    # A = Y Xᵀ (X Xᵀ)⁻¹ with X Xᵀ = 4 L Lᵀ and Y Xᵀ = √2 (D1 L1ᵀ + D2 L2ᵀ), D1 = Wp1 − Wp2, D2 = Wp3 − Wp4
    # (the centre's own warp cancels): A = [D1 D2] L⁻¹ / (2√2).
    D1u, D1v, D2u, D2v = Wu[1] - Wu[2], Wv[1] - Wv[2], Wu[3] - Wu[4], Wv[3] - Wv[4]  # [N]
    detL = L00 * L11 - L01 * L10  # = s1 s2
    det = 16.0 * detL * detL  # det(X Xᵀ)
    k = (1.0 / (2.0 * r2)) / torch.where(detL == 0, torch.ones_like(detL), detL)
    A00, A01 = k * (D1u * L11 - D2u * L10), k * (D2u * L00 - D1u * L01)
    A10, A11 = k * (D1v * L11 - D2v * L10), k * (D2v * L00 - D1v * L01)
    A = torch.stack([torch.stack([A00, A01], -1), torch.stack([A10, A11], -1)], -2)  # [N, 2, 2]

    mu1u, mu1v = mu_u + Fu[0], mu_v + Fv[0]  # [N] tracked centre
    mu1 = torch.stack([mu1u, mu1v], -1)  # [N, 2]
    # S1 = A S Aᵀ (symmetric by construction; S's own asymmetry averages out as in ½(A S Aᵀ + A Sᵀ Aᵀ))
    r0a, r0b = A00 * a + A01 * b, A00 * b + A01 * c  # row 0 of A S
    r1a, r1b = A10 * a + A11 * b, A10 * b + A11 * c
    S00, S01, S11 = r0a * A00 + r0b * A01, r0a * A10 + r0b * A11, r1a * A10 + r1b * A11
    S1 = torch.stack([torch.stack([S00, S01], -1), torch.stack([S01, S11], -1)], -2)  # [N, 2, 2]
    bu, bv = _sample_uv(flow_bwd, mu1u, mu1v)  # [N]
    fb_err = torch.hypot(mu1u + bu - mu_u, mu1v + bv - mu_v)  # [N], NaN if the centre left the image

    m = border_margin_px
    inner = lambda u, v: ((u >= m) & (u <= W - 1 - m) & (v >= m) & (v <= H - 1 - m)).all(0)  # noqa: E731  [5, N] -> [N]
    valid = (
        ok
        & (det > 0)
        & inner(Pu, Pv)
        & inner(Wu, Wv)
        & (fb_err <= fb_threshold_px)
        & torch.isfinite(A00 + A01 + A10 + A11)
        & torch.isfinite(S00 + S01 + S11)
    )  # NaN comparisons are False, so a NaN anywhere above leaves valid False
    v2, v3 = valid[:, None], valid[:, None, None]
    tracked = Splats2D(
        torch.where(v2, mu1, torch.zeros_like(mu1)),
        torch.where(v3, S1, torch.zeros_like(S1)),
        splats.colors.clone(),
        splats.opacities.clone(),
    )
    return TrackResult(tracked, torch.where(v3, A, torch.zeros_like(A)), valid)
