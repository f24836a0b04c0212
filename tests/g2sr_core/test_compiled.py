"""g2sr_core.compiled: compile-once dispatch and the per-thread eager override."""
from __future__ import annotations

import threading

import pytest
import torch

import g2sr_core.compiled as CK


def double(x: torch.Tensor) -> torch.Tensor:
    return 2 * x


@pytest.fixture
def recording_compile(monkeypatch):
    """torch.compile replaced by a wrapper that records the threads running the "compiled" program."""
    monkeypatch.setenv(CK.COMPILE_ENV, "1")  # tests/conftest.py turns compiling off elsewhere
    monkeypatch.setattr(CK.Kernels, "_compiled", {})
    monkeypatch.setattr(CK.Kernels, "_failed", None)
    calls: list[str] = []

    def fake_compile(fn, **kwargs):
        assert kwargs == {"dynamic": True, "fullgraph": True}

        def run(*args):
            calls.append(threading.current_thread().name)
            return fn(*args)
        return run

    monkeypatch.setattr(CK.torch, "compile", fake_compile)
    return calls


def test_eager_kernels_runs_this_thread_uncompiled_while_another_compiles(recording_compile):
    kernels, x = CK.Kernels(True), torch.arange(4.0)
    with CK.eager_kernels():
        assert torch.equal(kernels.run(double, 4, x), 2 * x)
        assert recording_compile == [] and CK.Kernels._compiled == {}
        other = threading.Thread(target=kernels.run, args=(double, 4, x), name="compiler")
        other.start()
        other.join()
        assert recording_compile == ["compiler"]  # the override is this thread's only
        with CK.eager_kernels():  # nested: leaving the inner block keeps the outer one
            pass
        kernels.run(double, 4, x)
        assert recording_compile == ["compiler"]
    kernels.run(double, 4, x)
    assert recording_compile == ["compiler", "MainThread"]


def test_small_batches_and_disabled_kernels_are_not_compiled(recording_compile):
    x = torch.ones(1)
    CK.Kernels(True).run(double, 1, x)  # a batch of 1 would specialise the compiled graph
    CK.Kernels(False).run(double, 8, x)
    assert recording_compile == [] and CK.Kernels._compiled == {}


def test_compile_cache_moves_out_of_tmp_unless_the_user_chose_one(monkeypatch, tmp_path):
    monkeypatch.delenv(CK.CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    path = CK.use_persistent_compile_cache()
    assert path == str(tmp_path / "xdg" / "g2sr" / "torchinductor") == CK.os.environ[CK.CACHE_ENV]
    assert (tmp_path / "xdg" / "g2sr" / "torchinductor").is_dir()
    monkeypatch.setenv(CK.CACHE_ENV, str(tmp_path / "mine"))  # the user's choice stands
    assert CK.use_persistent_compile_cache() == str(tmp_path / "mine")
    monkeypatch.delenv(CK.CACHE_ENV)
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))  # cannot hold a directory: torch's default stays
    assert CK.use_persistent_compile_cache() is None and CK.CACHE_ENV not in CK.os.environ
