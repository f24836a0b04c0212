import gc
import time

import numpy as np
import pytest

from g2sr_core import profiling
from g2sr_core.profiling import PeakMemory


def _allocate_and_free(mb: int) -> None:
    a = np.ones(mb * 2**20 // 8)  # written, so resident
    time.sleep(0.02)  # long enough for the sampling fallback to see it
    del a


@pytest.mark.parametrize("method", ["high-water mark", "sampled"])
def test_peak_memory_sees_a_freed_allocation_and_not_an_earlier_one(monkeypatch, method):
    if method == "sampled":
        monkeypatch.setattr(profiling, "reset_peak_resident", lambda: False)
    elif not profiling.reset_peak_resident():
        pytest.skip("no /proc/self/clear_refs here")
    _allocate_and_free(300)  # an earlier, larger peak must not count
    # no collection inside the window: earlier tests' cyclic garbage (tensors of a reconstruction) freed there
    # lowers the resident set by as much as the 80 MB raise it (one clean-clone CI run measured 0.0 MB both ways)
    gc.collect()
    gc.disable()
    try:
        with PeakMemory("cpu") as pm:
            _allocate_and_free(80)
    finally:
        gc.enable()
    assert pm.method == method
    assert 60 < pm.peak_mb < 200


def test_peak_memory_of_nothing_is_small():
    with PeakMemory("cpu") as pm:
        pass
    assert pm.peak_mb < 5
