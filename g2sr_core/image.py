"""Image preparation: any camera image -> [3, H, W] float RGB, and crops/resizes that keep K exact.

Pixel centres sit at integer coordinates (CONVENTIONS.md), so a resize by (sx, sy) maps a source
coordinate x to (x + 0.5) * sx - 0.5 — the mapping cv2.resize uses — and a crop shifts the
principal point by the crop offset.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import Tensor

from g2sr_core.types import Camera

# Integer dtypes and the value that maps to 1.0.
_INT_FULL_SCALE = {torch.uint8: 255.0, torch.uint16: 65535.0}


# Float images above this are not [0, 1] images with some overshoot (clamped) but another range
FLOAT_IMAGE_MAX = 2.0


def to_rgb_float(image: np.ndarray | Tensor, device=None) -> Tensor:
    """Camera image -> [3, H, W] float32 RGB in [0, 1] on ``device`` (default: the input's device).

    Accepts channel-last HxW (grey), HxWx1, HxWx3 (RGB) and HxWx4 (RGBA, alpha dropped) arrays or
    tensors of dtype uint8, uint16 or float (floats are taken as [0, 1] and clamped; one above
    FLOAT_IMAGE_MAX is refused as another range). A tensor that is
    already channel-first [1|3, H, W] is accepted too. Non-finite values, other dtypes, other ranks
    or channel counts raise ValueError.
    """
    if isinstance(image, np.ndarray):
        if not image.flags.writeable:  # e.g. decoded from a message buffer; torch wants writable memory
            image = image.copy()
        if image.dtype == np.uint16:
            # torch supports few uint16 ops; widen first, scale by the uint16 range below.
            t = torch.from_numpy(image.astype(np.int32))
            full = 65535.0
        elif image.dtype == np.uint8:
            t, full = torch.from_numpy(np.ascontiguousarray(image)), 255.0
        elif np.issubdtype(image.dtype, np.floating):
            t, full = torch.from_numpy(np.ascontiguousarray(image)), None
        else:
            raise ValueError(f"to_rgb_float: unsupported image dtype {image.dtype} (uint8, uint16 or float)")
        channel_first = False
    elif isinstance(image, Tensor):
        if image.dtype in _INT_FULL_SCALE:
            t, full = image, _INT_FULL_SCALE[image.dtype]
        elif image.is_floating_point():
            t, full = image, None
        else:
            raise ValueError(f"to_rgb_float: unsupported image dtype {image.dtype} (uint8, uint16 or float)")
        channel_first = image.ndim == 3 and image.shape[-1] not in (1, 3, 4) and image.shape[0] in (1, 3)
    else:
        raise ValueError(f"to_rgb_float: expected a numpy array or torch tensor, got {type(image).__name__}")

    if t.ndim == 2:
        t = t[None]  # [1, H, W]
    elif t.ndim == 3:
        if not channel_first:
            if t.shape[-1] not in (1, 3, 4):
                raise ValueError(f"to_rgb_float: expected 1, 3 or 4 channels, got shape {tuple(t.shape)}")
            t = t.permute(2, 0, 1)  # [C, H, W]
    else:
        raise ValueError(f"to_rgb_float: expected an HxW or HxWxC image, got shape {tuple(t.shape)}")
    if t.shape[1] == 0 or t.shape[2] == 0:
        raise ValueError(f"to_rgb_float: empty image of shape {tuple(image.shape)}")

    t = t.to(device=device if device is not None else t.device)
    # channel-first in the float conversion itself: a later .contiguous() of the permuted float image
    # would be a second, strided pass (3x slower for a camera image)
    t = t.to(torch.float32, memory_format=torch.contiguous_format)
    if full is None:
        if not torch.isfinite(t).all():
            raise ValueError("to_rgb_float: image contains NaN or inf")
        top = float(t.max())
        if top > FLOAT_IMAGE_MAX:  # clamped, a 0..255 float image was white: 430 surfels at 33 % AbsRel, silently
            raise ValueError(f"to_rgb_float: a float image must be in [0, 1], this one reaches {top:g} "
                             "(0..255 values? pass it as uint8 or divide by 255)")
        t = t.clamp(0.0, 1.0)
    else:
        t = t.div_(full)  # an integer image: the float conversion was a copy, so in place is safe
    if t.shape[0] == 4:
        t = t[:3]
    elif t.shape[0] == 1:
        t = t.expand(3, -1, -1)
    return t.contiguous()


def image_std(image: Tensor) -> float:
    """Standard deviation (unbiased, as ``Tensor.std``) over every channel and pixel of a float image
    [C, H, W]. On the CPU through OpenCV in one float64 pass: 0.25 against 0.8 ms for torch at 512x384x3."""
    if image.device.type != "cpu" or image.dtype != torch.float32 or image.numel() < 2:
        return float(image.std())
    a = image.detach().contiguous().numpy().reshape(-1, image.shape[-1])  # one channel: OpenCV's std over all entries
    n = a.size
    return float(cv2.meanStdDev(a)[1][0, 0]) * (n / (n - 1)) ** 0.5


def _check_camera_matches(cam: Camera, width: int, height: int, who: str) -> None:
    if cam.width != width or cam.height != height:
        raise ValueError(f"{who}: camera is {cam.width}x{cam.height} but the image is {width}x{height}")


def fit_to_multiple(image: Tensor, cam: Camera, multiple: int) -> tuple[Tensor, Camera]:
    """Centre-crop image [3, H, W] so H and W are multiples of ``multiple``; K shifted to match."""
    if multiple < 1:
        raise ValueError(f"fit_to_multiple: multiple must be >= 1, got {multiple}")
    if image.ndim != 3:
        raise ValueError(f"fit_to_multiple: expected a [C, H, W] image, got shape {tuple(image.shape)}")
    H, W = image.shape[-2:]
    _check_camera_matches(cam, W, H, "fit_to_multiple")
    if H < multiple or W < multiple:
        raise ValueError(f"fit_to_multiple: image {W}x{H} is smaller than the block size {multiple}")
    H2, W2 = H - H % multiple, W - W % multiple
    top, left = (H - H2) // 2, (W - W2) // 2
    return image[:, top : top + H2, left : left + W2], cam.cropped(left, top, W2, H2)


# what cv2.resize takes in every interpolation mode (int8, int32, float16, bool only with nearest)
RESIZABLE_DTYPES = tuple(np.dtype(d) for d in (np.uint8, np.uint16, np.int16, np.float32, np.float64))


def resize_and_crop(
    image: np.ndarray, cam: Camera, width: int, height: int, interpolation: int | None = None
) -> tuple[np.ndarray, Camera]:
    """Resize an HxW[xC] image keeping its aspect so it covers (width, height), then centre-crop.

    The per-axis scale is the exact ratio of integer sizes cv2.resize uses, so K stays exact.
    Default INTER_AREA when shrinking (no aliasing), INTER_LINEAR when enlarging; depth maps pass
    ``cv2.INTER_NEAREST`` so no depth is blended across an edge (or with NaN).
    """
    if not isinstance(image, np.ndarray):
        raise ValueError(f"resize_and_crop: expected a numpy image, got {type(image).__name__}")
    if int(width) != width or int(height) != height or width < 1 or height < 1:
        raise ValueError(f"resize_and_crop: target size must be positive integers, got {width}x{height}")
    width, height = int(width), int(height)
    if image.ndim not in (2, 3) or image.shape[0] == 0 or image.shape[1] == 0 or (image.ndim == 3 and not 1 <= image.shape[2] <= 4):
        raise ValueError(f"resize_and_crop: expected a non-empty HxW or HxWxC image (C 1..4), got shape {image.shape}")
    if image.dtype not in RESIZABLE_DTYPES:  # others raised a bare cv2.error
        raise ValueError(f"resize_and_crop: image dtype {image.dtype} not supported ({', '.join(str(d) for d in RESIZABLE_DTYPES)})")
    H, W = image.shape[:2]
    _check_camera_matches(cam, W, H, "resize_and_crop")
    s = max(width / W, height / H)
    # Round, but never below the target (float error could leave one pixel short).
    W1, H1 = max(width, round(W * s)), max(height, round(H * s))
    if (W1, H1) != (W, H):
        interp = interpolation if interpolation is not None else (cv2.INTER_AREA if s < 1.0 else cv2.INTER_LINEAR)
        resized = cv2.resize(image, (W1, H1), interpolation=interp)
        if image.ndim == 3 and resized.ndim == 2:  # cv2 drops a trailing singleton channel
            resized = resized[..., None]
        cam = cam.scaled(W1 / W, H1 / H, W1, H1)
    else:
        resized = image
    top, left = (H1 - height) // 2, (W1 - width) // 2
    return np.ascontiguousarray(resized[top : top + height, left : left + width]), cam.cropped(left, top, width, height)
