"""Approximate-time pairing of images with their camera_info.

Each message is used once (as message_filters' ApproximateTime): an image pairs with the unused
camera_info nearest in stamp within ``slop_s``. Messages wait at most ``timeout_s`` (receipt time)
for a partner; then they are dropped and counted, so a missing topic is visible instead of a silent
stall. Pure logic: the caller passes receipt times, which keeps it testable.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Generic, TypeVar

A = TypeVar("A")
B = TypeVar("B")


@dataclass(frozen=True)
class Pair(Generic[A, B]):
    stamp_ns: int  # the image's stamp
    image: A
    info: B


@dataclass
class _Waiting(Generic[A]):
    stamp_ns: int
    item: A
    received_s: float


class ApproxTimeSync(Generic[A, B]):
    """Pairs images (A) with camera infos (B). ``drops`` counts by reason:
    ``image_unpaired`` / ``camera_info_unpaired`` (timed out or pushed out of a full queue)."""

    def __init__(self, slop_s: float = 0.02, timeout_s: float = 1.0, max_queue: int = 30) -> None:
        if slop_s < 0 or timeout_s <= 0 or max_queue < 1:
            raise ValueError(f"ApproxTimeSync needs slop_s >= 0, timeout_s > 0, max_queue >= 1; got {slop_s}, {timeout_s}, {max_queue}")
        self.slop_ns = int(slop_s * 1e9)
        self.timeout_s = timeout_s
        self.max_queue = max_queue
        self._images: list[_Waiting[A]] = []
        self._infos: list[_Waiting[B]] = []
        self.drops: Counter[str] = Counter()
        self.pairs_made = 0

    def clear(self) -> None:
        self._images.clear()
        self._infos.clear()

    @property
    def waiting(self) -> tuple[int, int]:
        """(images, camera infos) waiting for a partner."""
        return len(self._images), len(self._infos)

    def add_image(self, stamp_ns: int, image: A, now_s: float) -> list[Pair[A, B]]:
        self.expire(now_s)
        j = self._nearest(self._infos, stamp_ns)
        if j is not None:
            info = self._infos.pop(j)
            self.pairs_made += 1
            return [Pair(stamp_ns, image, info.item)]
        self._push(self._images, _Waiting(stamp_ns, image, now_s), "image_unpaired")
        return []

    def add_info(self, stamp_ns: int, info: B, now_s: float) -> list[Pair[A, B]]:
        self.expire(now_s)
        j = self._nearest(self._images, stamp_ns)
        if j is not None:
            image = self._images.pop(j)
            self.pairs_made += 1
            return [Pair(image.stamp_ns, image.item, info)]
        self._push(self._infos, _Waiting(stamp_ns, info, now_s), "camera_info_unpaired")
        return []

    def expire(self, now_s: float) -> int:
        """Drop messages that waited longer than the timeout; returns how many images were dropped."""
        before = len(self._images)
        self._images = self._drop_old(self._images, now_s, "image_unpaired")
        self._infos = self._drop_old(self._infos, now_s, "camera_info_unpaired")
        return before - len(self._images)

    def _drop_old(self, queue: list, now_s: float, reason: str) -> list:
        keep = [w for w in queue if now_s - w.received_s <= self.timeout_s]
        self.drops[reason] += len(queue) - len(keep)
        return keep

    def _push(self, queue: list, entry: _Waiting, reason: str) -> None:
        queue.append(entry)
        if len(queue) > self.max_queue:
            queue.pop(0)
            self.drops[reason] += 1

    def _nearest(self, queue: list, stamp_ns: int) -> int | None:
        best, best_dt = None, self.slop_ns + 1
        for j, w in enumerate(queue):  # a handful of waiting messages, not splats
            dt = abs(w.stamp_ns - stamp_ns)
            if dt < best_dt:
                best, best_dt = j, dt
        return best
