"""Suite-wide settings and shared fixtures."""
import os
import threading

import pytest

# torch.compile of the triangulation kernels (g2sr_core.lm_kernels) costs 20-60 s per variant on a
# 2-core box. The suite runs the kernels eagerly (the same code) and compiles them in one test,
# test_compiled_kernels_match_eager_and_fall_back_when_compiling_fails. Subprocesses inherit this.
os.environ.setdefault("G2SR_COMPILE_KERNELS", "0")

# The compile cache the entry points use (g2sr_core.compiled.use_persistent_compile_cache), from the
# start: the tests that call an entry point's main() would otherwise move it mid-run, and the tests
# that compile after them would start from an empty cache.
from g2sr_core.compiled import use_persistent_compile_cache  # noqa: E402

use_persistent_compile_cache()


@pytest.fixture
def compiling(monkeypatch):
    """Kernels compile in this test (tests/conftest.py turns compiling off elsewhere), from a fresh
    state: nothing compiled yet, no earlier failure -> g2sr_core.compiled."""
    import g2sr_core.compiled as CK

    monkeypatch.setenv(CK.COMPILE_ENV, "1")
    monkeypatch.setattr(CK.Kernels, "_compiled", {})
    monkeypatch.setattr(CK.Kernels, "_failed", {})
    return CK


@pytest.fixture
def recording_compile(compiling, monkeypatch):
    """Kernels "compile" (g2sr_core.compiled.compile_kernel replaced by a pass-through wrapper) and
    record the names of the threads that run the compiled programs."""
    threads: list[str] = []

    def fake_compile(fn, name):
        def run(*args):
            threads.append(threading.current_thread().name)
            return fn(*args)
        return run

    monkeypatch.setattr(compiling, "compile_kernel", fake_compile)
    return threads


@pytest.fixture
def kernel_store(compiling, monkeypatch, tmp_path):
    """Kernels compile for real, into an empty kernel store of their own -> its directory."""
    monkeypatch.setenv(compiling.STORE_ENV, str(tmp_path / "kernels"))
    return tmp_path / "kernels"


@pytest.fixture
def failing_compile(recording_compile, monkeypatch):
    """As recording_compile, and ``failing_compile(name, reason)`` makes compiling that kernel raise
    RuntimeError(reason) (an operator or backend one kernel trips over)."""
    import g2sr_core.compiled as CK

    compile_others = CK.compile_kernel

    def fail(name: str, reason: str) -> None:
        def compile_kernel(fn, kernel_name):
            if kernel_name == name:
                raise RuntimeError(reason)
            return compile_others(fn, kernel_name)

        monkeypatch.setattr(CK, "compile_kernel", compile_kernel)

    return fail
