"""The posed frames of a recorded sequence and the reconstruction windows they form (replay, bench).
No ROS, no Open3D."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from g2sr_core.types import Camera


@dataclass
class Frame:
    stamp_ns: int
    rgb: np.ndarray  # [H, W, 3] uint8
    camera: Camera
    gt_depth: np.ndarray | None  # [H, W] float32 metres, NaN invalid


@dataclass
class Window:
    context: list[int]  # frame indices, reference first
    targets: list[int]  # frames midway between consecutive context frames


def plan_windows(num_frames: int, views: int, gap: int, stride: int = 1) -> list[Window]:
    """Context frames i, i+gap (, i+2gap) for i = 0, stride, ...; targets midway between them."""
    if gap < 2:
        raise ValueError(f"context gap must be >= 2 so a target frame lies between context frames, got {gap}")
    span = (views - 1) * gap
    return [
        Window([i + j * gap for j in range(views)], [i + j * gap + gap // 2 for j in range(views - 1)])
        for i in range(0, num_frames - span, stride)
    ]
