"""g2sr_core.compiled: compile-once dispatch and the per-thread eager override."""
from __future__ import annotations

import threading

import torch

import g2sr_core.compiled as CK


def double(x: torch.Tensor) -> torch.Tensor:
    return 2 * x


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


def weighted_rows(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (x * w).sum(-1) + torch.exp(x[:, 0])


def test_compiled_loops_use_the_threads_whatever_the_first_batch_size(monkeypatch):
    """Inductor's CPU loops are parallel or serial by the size of the call that compiled them; the
    kernels are compiled by a small warm-up window, then run on windows 10-100x larger."""
    from torch._inductor.utils import run_and_get_code

    monkeypatch.setenv(CK.COMPILE_ENV, "1")  # tests/conftest.py turns compiling off elsewhere
    monkeypatch.setattr(CK.Kernels, "_compiled", {})
    monkeypatch.setattr(CK.Kernels, "_failed", None)
    x, w = torch.randn(64, 3), torch.randn(64, 3)
    out, code = run_and_get_code(CK.Kernels(True).run, weighted_rows, 64, x, w)
    assert CK.Kernels._failed is None, CK.Kernels._failed
    torch.testing.assert_close(out, weighted_rows(x, w))
    assert "#pragma omp parallel" in "\n".join(code)  # 64 rows: serial without cpp.dynamic_threads
