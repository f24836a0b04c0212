"""Dense optical flow between two views (DESIGN.md, "Frontend 2"): pluggable estimators, DIS built in.

A flow is ``[H, W, 2]`` float32 (du, dv) on the images' device: pixel x of image0 maps to x + flow(x)
in image1.

Splat tracking differentiates the flow over a few pixels (sigma points at ±√2·σ), so what matters is
the flow's local *gradient*, not only its end-point error. Stock DIS (smoothness weight 20) is noisy
at that scale; a strong weight (200) cuts the median affine error by about a third on real pairs
(7-Scenes, against depth-derived flow: 1.3 -> 0.9 %) and 2.5x on rendered homographies. A smooth flow also bridges occlusions
consistently in both directions, so the forward-backward check alone misses them; a photometric
check (``PhotometricCheck``) marks pixels whose warped neighbourhood does not match as NaN.
"""
from __future__ import annotations

import functools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Optional, Protocol, Sequence

import cv2
import numpy as np
import torch
from torch import Tensor


class FlowEstimator(Protocol):
    def __call__(self, image0: Tensor, image1: Tensor) -> Tensor:
        """image0, image1: [3, H, W] float in [0, 1] -> flow [H, W, 2] float32 on the images' device.

        NaN marks pixels without a match (see PhotometricCheck); consumers treat them as invalid.
        """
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
    # Photometric check on any estimator's flow (None = off): flow -> NaN where the normalised residual
    # of the warped image over a window of std photometric_sigma px (box_widths) exceeds photometric_max.
    photometric_max: Optional[float] = 0.5
    photometric_sigma: float = 5.0


def check_pair(image0: Tensor, image1: Tensor, who: str) -> None:
    """Both images must be [3, H, W] of one size."""
    for name, im in (("image0", image0), ("image1", image1)):
        if im.ndim != 3 or im.shape[0] != 3:
            raise ValueError(f"{who}: {name} must be [3, H, W], got shape {tuple(im.shape)}")
    if image0.shape != image1.shape:
        raise ValueError(f"{who}: images differ in size: {tuple(image0.shape)} vs {tuple(image1.shape)}")


def _grey(image: Tensor) -> Tensor:
    """[3, H, W] float in [0, 1] -> [H, W] luma (BT.601 weights, as cv2.cvtColor), NaN-safe."""
    w = torch.tensor([0.299, 0.587, 0.114], dtype=image.dtype, device=image.device)
    return torch.einsum("c,chw->hw", w, image.nan_to_num(0.0).clamp(0.0, 1.0))


def _to_grey_u8(image: Tensor) -> np.ndarray:
    if image.device.type == "cpu":
        return _grey_u8_np(_grey_np(image))
    return (_grey(image) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()


def _grey_np(image: Tensor) -> np.ndarray:
    """_grey of a CPU image as float32 numpy [H, W] (OpenCV: about 10x faster than torch or numpy)."""
    t = image.detach().to(torch.float32)
    lo, hi = torch.aminmax(t)
    a = t.numpy()
    if not (lo >= 0 and hi <= 1):  # NaN or out of range (rare): clamp first, as _grey does
        a = np.fmin(np.fmax(a, 0.0), 1.0)  # fmax/fmin drop NaN: same as nan_to_num(0).clamp(0, 1)
    return cv2.scaleAdd(a[2], 0.114, cv2.addWeighted(a[0], 0.299, a[1], 0.587, 0.0))


def _grey_u8_np(grey: np.ndarray) -> np.ndarray:
    return (grey * np.float32(255.0) + np.float32(0.5)).astype(np.uint8)


# The check's window is a Gaussian of std sigma approximated by three box filters in a row (Kovesi 2010,
# "Fast almost-Gaussian filtering"): a box costs the same few operations per pixel at any width where a
# 31-tap Gaussian costs 62, and under load the Gaussian slowed most (docs/performance-log.md, session 19).
WINDOW_BOXES = 3


@functools.lru_cache(maxsize=16)
def box_widths(sigma: float) -> tuple[int, ...]:
    """Odd widths of the WINDOW_BOXES boxes whose cascade has the std closest to sigma (px, > 0): m boxes of
    the odd width at or below the ideal one, the others 2 px wider (sigma 5: 9, 11, 11, std 5.16 against the
    truncated Gaussian's 4.95; 9, 9, 11 has 4.83 and flagged 0.2 points more of a 7-Scenes pair)."""
    n = WINDOW_BOXES
    lo = int(math.sqrt(12.0 * sigma * sigma / n + 1.0))
    lo -= 1 - lo % 2
    std = lambda m: math.sqrt((m * lo * lo + (n - m) * (lo + 2) ** 2 - n) / 12.0)  # noqa: E731 (a box of width w: (w² - 1) / 12)
    m = min(range(n + 1), key=lambda m: (abs(std(m) - sigma), m))
    return (lo,) * m + (lo + 2,) * (n - m)


def _window_mean_torch(maps: Tensor, sigma: float) -> Tensor:
    """The window mean (``box_widths`` cascade, replicated borders) of maps [C, H, W], any device."""
    out = maps[None]
    for k in box_widths(sigma):
        r = k // 2
        out = torch.nn.functional.pad(out, (r, r, r, r), mode="replicate")
        out = torch.nn.functional.avg_pool2d(torch.nn.functional.avg_pool2d(out, (1, k), stride=1), (k, 1), stride=1)
    return out[0]


def _window_mean_np(src: np.ndarray, dst: np.ndarray, sigma: float) -> np.ndarray:
    """_window_mean_torch of one float32 map [H, W] through OpenCV, into dst (may be src) -> dst."""
    for k in box_widths(sigma):
        cv2.boxFilter(src, -1, (k, k), dst=dst, borderType=cv2.BORDER_REPLICATE)
        src = dst
    return dst


def _window_mean(maps: Tensor, sigma: float) -> Tensor:
    """_window_mean_torch, through OpenCV on CPU."""
    if maps.device.type != "cpu":
        return _window_mean_torch(maps, sigma)
    a = maps.detach().to(torch.float32).numpy()
    return torch.from_numpy(np.stack([_window_mean_np(m, np.empty_like(m), sigma) for m in a])).to(maps.dtype)


def warp_backward(image: Tensor, flow: Tensor) -> Tensor:
    """Sample image [C, H, W] at x + flow(x) (bilinear, borders replicated) -> [C, H, W]."""
    C, H, W = image.shape
    v, u = torch.meshgrid(
        torch.arange(H, dtype=flow.dtype, device=flow.device), torch.arange(W, dtype=flow.dtype, device=flow.device), indexing="ij"
    )
    # align_corners=True: normalised -1/+1 are the centres of the first/last pixel.
    gx = 2.0 * (u + flow[..., 0]) / max(W - 1, 1) - 1.0
    gy = 2.0 * (v + flow[..., 1]) / max(H - 1, 1) - 1.0
    grid = torch.stack([gx, gy], -1)[None].nan_to_num(0.0)
    return torch.nn.functional.grid_sample(image[None], grid, mode="bilinear", padding_mode="border", align_corners=True)[0]


# Variance floor of the photometric check (grey in [0, 1]): a grey-level std of ~2.5/255 counts as
# texture, so sensor noise on a flat wall is not mistaken for a mismatch.
_PHOTOMETRIC_VAR_FLOOR = 1e-4


def photometric_residual(image0: Tensor, image1: Tensor, flow: Tensor, sigma: float) -> Tensor:
    """Normalised local residual of image1 warped back by flow: [3, H, W] x2, [H, W, 2] -> [H, W].

    rho = var_w(e) / (var_w(I0) + var_w(I1∘warp) + floor), e = I1∘warp - I0, all variances over a
    window of std ``sigma`` (an almost-Gaussian box cascade, ``box_widths``). Zero-mean, so a local
    brightness offset costs nothing; ~0 where the flow matches, ~1 where two unrelated textures meet
    (an occlusion or a wrong match).
    """
    if image0.device.type == "cpu" and flow.device.type == "cpu":
        rho = _photometric_residual_np(_grey_np(image0), _grey_np(image1), flow.detach().to(torch.float32).numpy(), sigma)
        return torch.from_numpy(rho.copy()).to(flow.dtype)  # rho is a scratch buffer
    g0, g1 = _grey(image0), _grey(image1)
    w1 = warp_backward(g1[None], flow)[0]
    e = w1 - g0
    m = _window_mean(torch.stack([g0, g0 * g0, w1, w1 * w1, e * e]), sigma)
    var0, var1 = (m[1] - m[0] ** 2).clamp_min(0.0), (m[3] - m[2] ** 2).clamp_min(0.0)
    var_e = (m[4] - (m[2] - m[0]) ** 2).clamp_min(0.0)  # the blur is linear: mean(e) = mean(w1) - mean(g0)
    return var_e / (var0 + var1 + _PHOTOMETRIC_VAR_FLOOR)


_GRIDS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _pixel_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Cached float32 (u, v) pixel coordinates [H, W] each (read-only)."""
    g = _GRIDS.get((h, w))
    if g is None:
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        u.setflags(write=False)
        v.setflags(write=False)
        g = _GRIDS[(h, w)] = (u, v)
    return g


_SCRATCH = threading.local()


def _scratch(h: int, w: int) -> list[np.ndarray]:
    """Six float32 [H, W] work buffers of the calling thread, kept between calls. Fresh arrays are only
    cheap while the allocator recycles freed ones: where it hands them back to the kernel (a process that
    only computes flow) each check page-faulted ~3,500 times and a pair's flow took 0.91x as long with
    the buffers (docs/performance-log.md). They also lower a reconstruction's peak memory by a few MB."""
    bufs = getattr(_SCRATCH, "bufs", None)
    if bufs is None or bufs[0].shape != (h, w):
        bufs = _SCRATCH.bufs = [np.empty((h, w), np.float32) for _ in range(6)]
    return bufs


def _photometric_residual_np(g0: np.ndarray, g1: np.ndarray, flow: np.ndarray, sigma: float) -> np.ndarray:
    """photometric_residual on grey float32 numpy images [H, W] and flow [H, W, 2] (CPU, OpenCV).

    Same maths; the warp is cv2.remap (bilinear, replicated borders, 1/32 px interpolation grid).
    The result is one of the calling thread's scratch buffers: valid until its next call."""
    h, w = g0.shape
    u, v = _pixel_grid(h, w)
    tmp, den, w1, e, mean0, mean1 = _scratch(h, w)
    mx, my = np.add(u, flow[..., 0], out=tmp), np.add(v, flow[..., 1], out=den)  # both free after the warp
    bad = ~(np.isfinite(mx) & np.isfinite(my))
    if bad.any():  # as warp_backward: a non-finite target samples the image centre
        mx[bad], my[bad] = 0.5 * (w - 1), 0.5 * (h - 1)
    cv2.remap(g1, mx, my, cv2.INTER_LINEAR, dst=w1, borderMode=cv2.BORDER_REPLICATE)
    np.subtract(w1, g0, out=e)

    def blur(src: np.ndarray, dst: np.ndarray) -> None:
        _window_mean_np(src, dst, sigma)

    def var(x: np.ndarray, mean: np.ndarray, out: np.ndarray) -> np.ndarray:  # out may be x
        blur(np.multiply(x, x, out=tmp), out)
        out -= np.multiply(mean, mean, out=tmp)
        return np.maximum(out, 0.0, out=out)

    blur(g0, mean0)
    blur(w1, mean1)
    var(g0, mean0, den)
    den += var(w1, mean1, w1)  # the warped image is not needed after its variance
    den += np.float32(_PHOTOMETRIC_VAR_FLOOR)
    mean1 -= mean0  # the blur is linear: mean(e) = mean(w1) - mean(g0), one blur fewer
    num = var(e, mean1, e)
    num /= den
    return num


_NAN_PAIR = (float("nan"), float("nan"))


class PhotometricCheck:
    """Wraps any FlowEstimator: its flow becomes NaN where ``photometric_residual`` > max_residual."""

    def __init__(self, estimator: FlowEstimator, max_residual: float, sigma: float):
        if not max_residual > 0 or not sigma > 0:
            raise ValueError(f"PhotometricCheck: need max_residual > 0 and sigma > 0, got {max_residual}, {sigma}")
        self.estimator, self.max_residual, self.sigma = estimator, max_residual, sigma

    def __call__(self, image0: Tensor, image1: Tensor) -> Tensor:
        flow = self.estimator(image0, image1)
        rho = photometric_residual(image0.to(flow.dtype), image1.to(flow.dtype), flow, self.sigma)
        return torch.where((rho > self.max_residual)[..., None], torch.full_like(flow, float("nan")), flow)

    def check_np(self, g0: np.ndarray, g1: np.ndarray, flow: np.ndarray) -> np.ndarray:
        """The check on grey float32 numpy images [H, W] and a C-contiguous float32 flow [H, W, 2] (modified in place)."""
        rho = _photometric_residual_np(g0, g1, flow, self.sigma)
        # x + NaN = NaN: a masked add sets both channels of the rejected pixels in one pass (numpy's
        # boolean assignment into the 2-channel array took 4x as long, 0.67 vs 0.17 ms at 512x384)
        return cv2.add(flow, _NAN_PAIR, dst=flow, mask=(rho > self.max_residual).view(np.uint8))


class DISFlow:
    """OpenCV DIS (Kroeger et al. 2016) on grey uint8 images of any size."""

    def __init__(self, preset: str = "medium", finest_scale: Optional[int] = None, variational_alpha: float = 200.0):
        if preset not in _DIS_PRESETS:
            raise ValueError(f"DISFlow: unknown preset {preset!r}; choose from {sorted(_DIS_PRESETS)}")
        if finest_scale is not None and finest_scale < 0:
            raise ValueError(f"DISFlow: finest_scale must be >= 0, got {finest_scale}")
        if not variational_alpha > 0:
            raise ValueError(f"DISFlow: variational_alpha must be > 0, got {variational_alpha}")
        self._args = (preset, finest_scale, float(variational_alpha))
        self._local = threading.local()  # one cv2 DIS object per thread: calc() is not re-entrant
        self._dis = self._instance()

    def _instance(self):
        dis = getattr(self._local, "dis", None)
        if dis is None:
            preset, finest_scale, alpha = self._args
            dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])
            if finest_scale is not None:
                dis.setFinestScale(finest_scale)
            dis.setVariationalRefinementAlpha(alpha)
            self._local.dis, self._local.finest = dis, dis.getFinestScale()
        return dis

    def calc_grey(self, grey0: np.ndarray, grey1: np.ndarray) -> np.ndarray:
        """Flow between grey uint8 numpy images [H, W] -> [H, W, 2] float32 numpy (thread-safe).

        ValueError for images DIS cannot take (both sides under 12 px, or too few rows for its pyramid)."""
        dis = self._instance()
        # DIS lowers its finest scale for itself on a small image and keeps it: set it again every call, or
        # one tiny window would change every later flow (finer, 3x slower, other tracks)
        dis.setFinestScale(self._local.finest)
        try:
            return dis.calc(grey0, grey1, None)
        except cv2.error as err:
            self._local.dis = None  # a failed call may leave its state behind too
            h, w = grey0.shape[:2]
            raise ValueError(f"DIS flow cannot work on {w}x{h} images: {str(err).strip().splitlines()[-1]}") from None

    def __call__(self, image0: Tensor, image1: Tensor) -> Tensor:
        check_pair(image0, image1, "DISFlow")
        flow = self.calc_grey(_to_grey_u8(image0), _to_grey_u8(image1))  # [H, W, 2] float32
        return torch.from_numpy(flow).to(image0.device)


def _make_dis(config: FlowConfig) -> FlowEstimator:
    return DISFlow(config.dis_preset, config.finest_scale, config.variational_alpha)


# name -> factory; register a learned flow here to make it selectable by FlowConfig.method.
FLOW_ESTIMATORS: dict[str, Callable[[FlowConfig], FlowEstimator]] = {"dis": _make_dis}


def build_flow(config: FlowConfig) -> FlowEstimator:
    factory = FLOW_ESTIMATORS.get(config.method)
    if factory is None:
        raise ValueError(f"build_flow: unknown flow method {config.method!r}; choose from {sorted(FLOW_ESTIMATORS)}")
    estimator = factory(config)
    if config.photometric_max is None:
        return estimator
    return PhotometricCheck(estimator, config.photometric_max, config.photometric_sigma)


_POOL: Optional[ThreadPoolExecutor] = None
_POOL_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            # every direction of a 3-view pairs window at once where the cores exist (2 on this 2-core box)
            _POOL = ThreadPoolExecutor(max_workers=max(2, min(4, os.cpu_count() or 1)), thread_name_prefix="g2sr-flow")
        return _POOL


def _fast_parts(estimator: FlowEstimator) -> Optional[tuple[DISFlow, Optional[PhotometricCheck]]]:
    """(DIS, optional check) when the estimator is DIS, bare or photometrically checked."""
    if isinstance(estimator, DISFlow):
        return estimator, None
    if isinstance(estimator, PhotometricCheck) and isinstance(estimator.estimator, DISFlow):
        return estimator.estimator, estimator
    return None


# Run the directions of DIS concurrently on the pool (cv2 releases the GIL). Off: sequential, same results.
PARALLEL_FORWARD_BACKWARD = True


def flow_forward_backward(estimator: FlowEstimator, image0: Tensor, image1: Tensor) -> tuple[Tensor, Tensor]:
    """(fwd [H, W, 2]: image0 -> image1, bwd [H, W, 2]: image1 -> image0), one estimate per direction."""
    return flows_forward_backward(estimator, [(image0, image1)])[0]


def flows_forward_backward(estimator: FlowEstimator, pairs: Sequence[tuple[Tensor, Tensor]],
                           device: torch.device | str | None = None) -> list[tuple[Tensor, Tensor]]:
    """flow_forward_backward of each (image0, image1) pair -> [(fwd, bwd), ...] in the pairs' order, on
    ``device`` (None: the images').

    For DIS (bare or photometrically checked) each image's grey version is made once on the CPU,
    where DIS runs whatever the images' device (an image shared by two pairs, e.g. the middle view of
    3-view pairs, too), and all directions of all pairs queue on a small thread pool, so no core idles
    while the last direction of a pair finishes; the flows then move to ``device`` (``"cpu"``: they stay
    where DIS made them). Other estimators are called twice per pair.
    """
    for image0, image1 in pairs:
        check_pair(image0, image1, "flow_forward_backward")
    parts = _fast_parts(estimator)
    if parts is None:
        return [(estimator(a, b).to(device or a.device), estimator(b, a).to(device or a.device)) for a, b in pairs]
    dis, check = parts
    greys: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # id(image) -> (float grey, uint8 grey)
    for im in (im for pair in pairs for im in pair):
        if id(im) not in greys:
            g = _grey_np(im.detach().cpu())
            greys[id(im)] = (g, _grey_u8_np(g))

    def one(a: Tensor, b: Tensor) -> Tensor:
        (ga, ua), (gb, ub) = greys[id(a)], greys[id(b)]
        flow = dis.calc_grey(ua, ub)
        if check is not None:
            flow = check.check_np(ga, gb, flow)
        return torch.from_numpy(flow).to(device or a.device)

    directions = [d for a, b in pairs for d in ((a, b), (b, a))]
    if PARALLEL_FORWARD_BACKWARD:
        futures = [_pool().submit(one, a, b) for a, b in directions]
        flows = [f.result() for f in futures]
    else:
        flows = [one(a, b) for a, b in directions]
    return [(flows[2 * i], flows[2 * i + 1]) for i in range(len(pairs))]
