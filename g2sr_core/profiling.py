"""Peak-memory measurement of one step (CUDA peak allocated, or CPU peak resident growth), and the
median the replay and benchmark reports quote."""
from __future__ import annotations

import math
import os
import threading
import time

import numpy as np
import torch

_PAGE = os.sysconf("SC_PAGE_SIZE")
_CLEAR_REFS = "/proc/self/clear_refs"
_STATUS = "/proc/self/status"


def median(xs: list[float]) -> float:
    """Median of xs, NaN when there are none."""
    return float(np.median(xs)) if xs else math.nan


def synchronize(device: torch.device | str) -> None:
    """Wait for the device's queued work (CUDA; no-op elsewhere), so a host clock read after it covers it.
    The device itself, not the current one: on ``cuda:1`` a bare ``torch.cuda.synchronize()`` waits for
    device 0."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def resident_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE


def _status_kib(field: str) -> int:
    with open(_STATUS) as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise OSError(f"{_STATUS} has no {field}")


def reset_peak_resident() -> bool:
    """Reset the kernel's resident high-water mark (VmHWM) to the current resident set (Linux >= 4.0:
    ``5`` to /proc/self/clear_refs). -> whether it could."""
    try:
        with open(_CLEAR_REFS, "w") as f:
            f.write("5")
        _status_kib("VmHWM")
        return True
    except OSError:
        return False


def peak_resident_bytes() -> int:
    """VmHWM: the largest resident set since the process started or since ``reset_peak_resident``."""
    return _status_kib("VmHWM") * 1024


class PeakMemory:
    """``with PeakMemory(device) as pm: ...`` then ``pm.peak_mb``.

    CUDA: ``torch.cuda.max_memory_allocated`` above the allocation at entry. CPU: the kernel's
    resident high-water mark, reset at entry, minus the resident set at entry: exact and free, where
    the kernel offers it (Linux). Elsewhere the resident set is sampled every ``interval_s`` by a
    thread, which misses short peaks and, on a machine with few cores, slows the step it measures
    (~7 % on two cores: the sampler's wake-ups preempt the compute threads). Not reentrant: the
    high-water mark is the process's. Allocator caches make repeated steps cheaper, so warm up first.
    """

    def __init__(self, device: torch.device | str = "cpu", interval_s: float = 0.001):
        self.device = torch.device(device)
        self.interval_s = interval_s
        self.peak_mb = 0.0
        self.method = "cuda" if self.device.type == "cuda" else "high-water mark"

    def __enter__(self) -> "PeakMemory":
        if self.device.type == "cuda":
            synchronize(self.device)
            self._base = torch.cuda.memory_allocated(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            return self
        self._base = resident_bytes()
        if not reset_peak_resident():
            self.method = "sampled"
            self._peak = self._base
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.is_set():
            self._peak = max(self._peak, resident_bytes())
            time.sleep(self.interval_s)

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            synchronize(self.device)
            peak = torch.cuda.max_memory_allocated(self.device)
        elif self.method == "sampled":
            self._stop.set()
            self._thread.join()
            peak = max(self._peak, resident_bytes())
        else:
            peak = peak_resident_bytes()
        self.peak_mb = max(0.0, (peak - self._base) / 2**20)
