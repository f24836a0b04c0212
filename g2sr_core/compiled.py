"""torch.compile for the small tensor programs of the hot path, with an eager fallback.

The triangulation's per-splat kernels (``g2sr_core.lm_kernels``, ``g2sr_core.triangulate``) and the
detector's decoder are straight-line programs over a large batch dimension (splats, blocks). Inductor
fuses them into a few loops over that dimension (a C++ compiler on CPU, triton on CUDA), where eager
PyTorch streams hundreds of batch-sized temporaries through memory. Each function is compiled once
per process (torch caches the result on disk); with ``dynamic=True`` a new batch size does not
recompile. If compiling fails (no C++ compiler, an unsupported backend), everything runs eagerly
from then on, after one warning. ``G2SR_COMPILE_KERNELS=0`` in the environment turns compiling off
(debugging; the test suite sets it, see tests/conftest.py). Inside ``eager_kernels()`` the calling
thread runs the same functions eagerly while other threads compile them (the node maps while its
kernels compile in the background).
"""
from __future__ import annotations

import os
import threading
import warnings
from contextlib import contextmanager
from typing import Callable, Iterator

import torch

COMPILE_ENV = "G2SR_COMPILE_KERNELS"
CACHE_ENV = "TORCHINDUCTOR_CACHE_DIR"
# Inductor's CPU code decides per loop whether to run it on the OpenMP threads from the batch size of the
# call that compiled it (a loop under min_chunk_size work per thread stays serial). The warm-up's small
# synthetic window left most LM loops serial for the ~10k-splat windows that follow (triangulation
# 31-33 vs 22-28 ms per 2-view window, README Performance); dynamic_threads gives every loop nest a
# parallel scope whatever the first size was.
INDUCTOR_OPTIONS = {"cpp.dynamic_threads": True}
_THREAD = threading.local()  # .eager: this thread runs the kernels uncompiled (eager_kernels)


def use_persistent_compile_cache() -> str | None:
    """Point torch's compile cache (``TORCHINDUCTOR_CACHE_DIR``) at ``$XDG_CACHE_HOME/g2sr/torchinductor``
    (default ``~/.cache/g2sr/torchinductor``) unless the user has set it. torch's default lies in /tmp,
    which most systems empty at boot, and an empty cache costs a 2-core CPU minutes of compiling at the
    next start instead of seconds (README, Performance). The entry points call this before anything
    compiles. -> the directory in use, or None where no writable one could be made (torch's default then)."""
    if os.environ.get(CACHE_ENV):
        return os.environ[CACHE_ENV]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.path.join(base, "g2sr", "torchinductor")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    if not os.access(path, os.W_OK | os.X_OK):
        return None
    os.environ[CACHE_ENV] = path
    return path


def will_compile(enabled: bool) -> bool:
    """Whether kernels configured with ``enabled`` get compiled in this process."""
    return enabled and os.environ.get(COMPILE_ENV, "1") != "0" and Kernels._failed is None


@contextmanager
def eager_kernels() -> Iterator[None]:
    """Within this block the calling thread runs every kernel eagerly and compiles none; other
    threads are unaffected (one can compile them meanwhile: dynamo's state is per thread, and the
    eager and compiled programs compute the same maths)."""
    previous = getattr(_THREAD, "eager", False)
    _THREAD.eager = True
    try:
        yield
    finally:
        _THREAD.eager = previous


class Kernels:
    """Runs functions compiled on first use when ``enabled`` (see the module docstring)."""

    _lock = threading.Lock()
    _compiled: dict[str, Callable] = {}  # "module.qualname" -> compiled function
    _failed: str | None = None

    def __init__(self, enabled: bool):
        self.enabled = enabled

    def run(self, fn: Callable, n: int, *args):
        """fn(*args), compiled when enabled; n is the size of the batch dimension (dynamic)."""
        cls = Kernels
        if not will_compile(self.enabled) or n < 2 or getattr(_THREAD, "eager", False):  # sizes 0/1 would specialise the graph
            return fn(*args)
        name = f"{fn.__module__}.{fn.__qualname__}"
        try:
            with cls._lock:
                compiled = cls._compiled.get(name)
                if compiled is None:
                    compiled = cls._compiled[name] = torch.compile(fn, dynamic=True, fullgraph=True, options=INDUCTOR_OPTIONS)
            return compiled(*args)
        except Exception as exc:  # noqa: BLE001 - any compiler failure: fall back, once, loudly
            cls._failed = f"{type(exc).__name__}: {exc}"[:300]
            warnings.warn(f"torch.compile of {name} failed, running the kernels eagerly ({cls._failed})",
                          RuntimeWarning, stacklevel=3)
            return fn(*args)
