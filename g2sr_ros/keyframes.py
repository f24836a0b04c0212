"""Keyframe policy and the sliding window of the latest ``window_size`` keyframes.

A frame becomes a keyframe when the camera moved at least ``min_translation_m`` or turned at least
``min_rotation_deg`` since the previous keyframe; the first frame always does. Every new keyframe
completes a window (the latest ``window_size`` keyframes, oldest first) once enough exist.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from g2sr_ros.pose_buffer import rotation_angle

Decision = Literal["keyframe", "no_motion", "stamp_backwards"]


@dataclass(frozen=True)
class Keyframe:
    stamp_ns: int
    rgb: np.ndarray  # [H, W, 3] uint8 RGB
    K: np.ndarray  # [3, 3]
    T_world_cam: np.ndarray  # [4, 4]
    frame_id: str  # the camera's optical frame


class KeyframeWindow:
    def __init__(self, min_translation_m: float, min_rotation_deg: float, window_size: int) -> None:
        if window_size not in (2, 3):
            raise ValueError(f"window_size must be 2 or 3, got {window_size}")
        if min_translation_m < 0 or min_rotation_deg < 0:
            raise ValueError(f"keyframe thresholds must be >= 0, got {min_translation_m} m, {min_rotation_deg} deg")
        if min_translation_m == 0 and min_rotation_deg == 0:
            raise ValueError("at least one keyframe threshold must be > 0 (identical views cannot be triangulated)")
        self.min_translation_m = min_translation_m
        self.min_rotation_rad = np.deg2rad(min_rotation_deg)
        self._window: deque[Keyframe] = deque(maxlen=window_size)

    @property
    def window_size(self) -> int:
        return self._window.maxlen

    @property
    def last(self) -> Keyframe | None:
        return self._window[-1] if self._window else None

    def reset(self) -> None:
        self._window.clear()

    def decide(self, stamp_ns: int, T_world_cam: np.ndarray) -> Decision:
        """Would a frame at this stamp and pose be a keyframe? (Cheap: called before decoding.)"""
        last = self.last
        if last is None:
            return "keyframe"
        if stamp_ns <= last.stamp_ns:
            return "stamp_backwards"
        moved = float(np.linalg.norm(T_world_cam[:3, 3] - last.T_world_cam[:3, 3]))
        turned = rotation_angle(last.T_world_cam[:3, :3], T_world_cam[:3, :3])
        if (self.min_translation_m > 0 and moved >= self.min_translation_m) or (
            self.min_rotation_rad > 0 and turned >= self.min_rotation_rad
        ):
            return "keyframe"
        return "no_motion"

    def add(self, kf: Keyframe) -> list[Keyframe] | None:
        """Append a keyframe (``decide`` said so); returns the full window, oldest first, or None."""
        self._window.append(kf)
        return list(self._window) if len(self._window) == self._window.maxlen else None
