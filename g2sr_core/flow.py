"""Dense optical flow between two views (DESIGN.md, "Frontend 2"): pluggable estimators, DIS built in.

A flow is ``[H, W, 2]`` float32 (du, dv) on the images' device: pixel x of image0 maps to x + flow(x)
in image1.

Splat tracking differentiates the flow over a few pixels (sigma points at ±√2·σ), so what matters is
the flow's local *gradient*, not only its end-point error. Stock DIS is noisy at that scale; two
changes make it accurate (measured on textured homography pairs, see tests/g2sr_core/test_track.py):
a strong smoothness weight in DIS's variational refinement (removes patch noise) and a few
Gauss-Newton Lucas-Kanade iterations on full-resolution float grey images (removes the bias the
smoothness puts on the flow gradient and refines translation to a few hundredths of a pixel).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Protocol

import cv2
import numpy as np
import torch
from torch import Tensor


class FlowEstimator(Protocol):
    def __call__(self, image0: Tensor, image1: Tensor) -> Tensor:
        """image0, image1: [3, H, W] float in [0, 1] -> flow [H, W, 2] float32 on the images' device."""
        ...


_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass
class FlowConfig:
    method: str = "dis"  # a key of FLOW_ESTIMATORS
    dis_preset: str = "medium"  # "ultrafast" | "fast" | "medium"
    finest_scale: Optional[int] = None  # DIS finest pyramid level; None keeps the preset's (0 = full resolution)
    variational_alpha: float = 200.0  # DIS variational smoothness weight (OpenCV default 20 is too noisy)
    refine_iters: int = 3  # Lucas-Kanade refinement iterations after DIS (0 = off)
    refine_sigma: float = 4.0  # std (px) of the Gaussian window of that refinement


def check_pair(image0: Tensor, image1: Tensor, who: str) -> None:
    """Both images must be [3, H, W] of one size."""
    for name, im in (("image0", image0), ("image1", image1)):
        if im.ndim != 3 or im.shape[0] != 3:
            raise ValueError(f"{who}: {name} must be [3, H, W], got shape {tuple(im.shape)}")
    if image0.shape != image1.shape:
        raise ValueError(f"{who}: images differ in size: {tuple(image0.shape)} vs {tuple(image1.shape)}")


# Tikhonov term of the LK normal equations (grey in [0, 1], gradients per pixel): far below a textured
# window's structure tensor (~1e-3), so it only stops flat windows from dividing by zero.
_LK_DAMPING = 1e-6


def refine_flow_lk(grey0: np.ndarray, grey1: np.ndarray, flow: np.ndarray, iters: int, sigma: float) -> np.ndarray:
    """Dense Gauss-Newton Lucas-Kanade refinement of a flow.

    grey0, grey1: [H, W] float32; flow: [H, W, 2] float32 (image0 -> image1) -> refined [H, W, 2].
    Each iteration warps image1 by the current flow and solves, per pixel, the 2x2 normal equations
    of the photometric residual over a Gaussian window (gradient = mean of both images', as ESM).
    Pixels that map outside image1 carry no weight; updates are capped at 1 px per iteration so
    textureless windows cannot jump.
    """
    H, W = grey0.shape
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    d = lambda im, dx, dy: cv2.Sobel(im, cv2.CV_32F, dx, dy, ksize=1, scale=0.5)  # noqa: E731 central difference
    k = 2 * int(3.0 * sigma) + 1  # window truncated at 3 sigma
    blur = lambda im: cv2.GaussianBlur(im, (k, k), sigma)  # noqa: E731
    gx0, gy0 = d(grey0, 1, 0), d(grey0, 0, 1)
    fu, fv = flow[..., 0].copy(), flow[..., 1].copy()
    for _ in range(iters):
        mx, my = xs + fu, ys + fv
        m = ((mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)).astype(np.float32)
        w1 = cv2.remap(grey1, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        m *= 0.5  # the gradient is the mean of the two images'
        gx, gy = m * (gx0 + d(w1, 1, 0)), m * (gy0 + d(w1, 0, 1))
        e = w1 - grey0
        a, b, c = blur(gx * gx) + _LK_DAMPING, blur(gx * gy), blur(gy * gy) + _LK_DAMPING
        p, q = blur(gx * e), blur(gy * e)
        inv_det = 1.0 / (a * c - b * b)
        du, dv = (b * q - c * p) * inv_det, (b * p - a * q) * inv_det
        cap = np.minimum(1.0, 1.0 / np.maximum(np.hypot(du, dv), 1e-12))
        fu += du * cap
        fv += dv * cap
    return np.stack([fu, fv], -1)


def _to_grey(image: Tensor) -> np.ndarray:
    """[3, H, W] float in [0, 1] -> [H, W] float32 luma in [0, 1] (BT.601 weights, as cv2.cvtColor)."""
    w = torch.tensor([0.299, 0.587, 0.114], dtype=image.dtype, device=image.device)
    return torch.einsum("c,chw->hw", w, image.nan_to_num(0.0).clamp(0.0, 1.0)).to(torch.float32).cpu().numpy()


class DISFlow:
    """OpenCV DIS (Kroeger et al. 2016) on grey uint8 images of any size, then LK refinement."""

    def __init__(
        self,
        preset: str = "medium",
        finest_scale: Optional[int] = None,
        variational_alpha: float = 200.0,
        refine_iters: int = 3,
        refine_sigma: float = 4.0,
    ):
        if preset not in _DIS_PRESETS:
            raise ValueError(f"DISFlow: unknown preset {preset!r}; choose from {sorted(_DIS_PRESETS)}")
        if finest_scale is not None and finest_scale < 0:
            raise ValueError(f"DISFlow: finest_scale must be >= 0, got {finest_scale}")
        if not variational_alpha > 0:
            raise ValueError(f"DISFlow: variational_alpha must be > 0, got {variational_alpha}")
        if refine_iters < 0 or not refine_sigma > 0:
            raise ValueError(f"DISFlow: need refine_iters >= 0 and refine_sigma > 0, got {refine_iters}, {refine_sigma}")
        self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])
        if finest_scale is not None:
            self._dis.setFinestScale(finest_scale)
        self._dis.setVariationalRefinementAlpha(float(variational_alpha))
        self.refine_iters, self.refine_sigma = refine_iters, refine_sigma

    def __call__(self, image0: Tensor, image1: Tensor) -> Tensor:
        check_pair(image0, image1, "DISFlow")
        g0, g1 = _to_grey(image0), _to_grey(image1)  # [H, W] float32
        u8 = lambda g: (g * 255.0 + 0.5).astype(np.uint8)  # noqa: E731 DIS takes 8-bit grey
        flow = self._dis.calc(u8(g0), u8(g1), None)  # [H, W, 2] float32
        if self.refine_iters > 0:
            flow = refine_flow_lk(g0, g1, flow, self.refine_iters, self.refine_sigma)
        return torch.from_numpy(flow).to(image0.device)


def _make_dis(config: FlowConfig) -> FlowEstimator:
    return DISFlow(config.dis_preset, config.finest_scale, config.variational_alpha, config.refine_iters, config.refine_sigma)


# name -> factory; register a learned flow here to make it selectable by FlowConfig.method.
FLOW_ESTIMATORS: dict[str, Callable[[FlowConfig], FlowEstimator]] = {"dis": _make_dis}


def build_flow(config: FlowConfig) -> FlowEstimator:
    factory = FLOW_ESTIMATORS.get(config.method)
    if factory is None:
        raise ValueError(f"build_flow: unknown flow method {config.method!r}; choose from {sorted(FLOW_ESTIMATORS)}")
    return factory(config)


def flow_forward_backward(estimator: FlowEstimator, image0: Tensor, image1: Tensor) -> tuple[Tensor, Tensor]:
    """(fwd [H, W, 2]: image0 -> image1, bwd [H, W, 2]: image1 -> image0), one estimate per direction."""
    check_pair(image0, image1, "flow_forward_backward")
    return estimator(image0, image1), estimator(image1, image0)
