"""The accumulated splat map, bounded to ``max_splats``.

Windows are appended as they are reconstructed; beyond the cap the oldest splats (policy
``oldest``) or those farthest from the latest camera (``farthest``) are dropped.
"""
from __future__ import annotations

import torch
from torch import Tensor

from g2sr_core.types import Surfels

DROP_POLICIES = ("oldest", "farthest")


class MapStore:
    def __init__(self, max_splats: int, drop_policy: str = "oldest") -> None:
        if max_splats < 1:
            raise ValueError(f"max_splats must be >= 1, got {max_splats}")
        if drop_policy not in DROP_POLICIES:
            raise ValueError(f"drop_policy must be one of {DROP_POLICIES}, got {drop_policy!r}")
        self.max_splats = max_splats
        self.drop_policy = drop_policy
        self._map: Surfels | None = None
        self._camera_center: Tensor | None = None  # the latest window's, for "farthest"
        self.windows_added = 0
        self.dropped_total = 0

    def __len__(self) -> int:
        return 0 if self._map is None else len(self._map)

    def reset(self) -> None:
        self._map = None
        self._camera_center = None
        self.windows_added = 0

    def surfels(self) -> Surfels:
        return Surfels.empty() if self._map is None else self._map

    def add(self, surfels: Surfels, camera_center: Tensor) -> int:
        """Append a window's surfels (world frame); camera_center [3] = latest camera. Returns splats dropped."""
        part = Surfels(surfels.means, surfels.quats, surfels.scales, surfels.colors, surfels.opacities)  # map keeps geometry only
        self.windows_added += 1
        self._map = part if self._map is None else Surfels.cat([self._map, part.to(self._map.device)])
        self._camera_center = camera_center
        return self.trim()

    def trim(self) -> int:
        """Drop splats beyond max_splats by the drop policy (after add, or when the cap was lowered). Returns
        splats dropped."""
        excess = len(self) - self.max_splats
        if excess <= 0:
            return 0
        if self.drop_policy == "oldest":
            # windows are appended in order and selections keep that order: the oldest are at the head
            keep = torch.arange(excess, len(self._map), device=self._map.device)
        else:
            dist = (self._map.means - self._camera_center.to(self._map.means)).norm(dim=-1)  # [N]
            keep = torch.topk(dist, self.max_splats, largest=False).indices.sort().values
        self._map = self._map.select(keep)
        self.dropped_total += excess
        return excess
