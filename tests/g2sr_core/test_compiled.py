"""g2sr_core.compiled: compile-once dispatch and the per-thread eager override."""
from __future__ import annotations

import logging
import subprocess
import sys
import textwrap
import threading
import warnings

import pytest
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


def triple(x: torch.Tensor) -> torch.Tensor:
    return 3 * x


def test_a_kernel_that_fails_to_compile_runs_eagerly_and_the_others_still_compile(failing_compile, recording_compile):
    failing_compile(f"{double.__module__}.double", "unsupported operator")
    kernels, x = CK.Kernels(True), torch.arange(4.0)
    with pytest.warns(RuntimeWarning, match="test_compiled.double failed, running it eagerly"):
        assert torch.equal(kernels.run(double, 4, x), 2 * x)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second attempt, no second warning
        assert torch.equal(kernels.run(double, 4, x), 2 * x)
    assert torch.equal(kernels.run(triple, 4, x), 3 * x)
    assert recording_compile == ["MainThread"]  # triple's call, compiled; double's both ran eagerly
    assert list(CK.Kernels.failed()) == [f"{double.__module__}.double"]
    assert "unsupported operator" in CK.Kernels.failed()[f"{double.__module__}.double"]
    assert CK.will_compile(True)


def rows_of_three(x: torch.Tensor) -> torch.Tensor:
    if x.shape[-1] != 3:
        raise ValueError(f"need rows of 3, got {x.shape[-1]}")
    return x.sum(-1)


def test_an_input_the_kernel_refuses_raises_and_leaves_it_compiled(recording_compile):
    kernels = CK.Kernels(True)
    with pytest.raises(ValueError, match="rows of 3"):  # the same error as uncompiled, no fallback warning
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            kernels.run(rows_of_three, 4, torch.ones(4, 2))
    assert CK.Kernels.failed() == {}
    assert torch.equal(kernels.run(rows_of_three, 4, torch.ones(4, 3)), torch.full((4,), 3.0))
    assert recording_compile == ["MainThread", "MainThread"]  # both calls went through the compiled kernel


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


def test_compiled_loops_use_the_threads_whatever_the_first_batch_size(kernel_store):
    """Inductor's CPU loops are parallel or serial by the size of the call that compiled them; the
    kernels are compiled by a small warm-up window, then run on windows 10-100x larger."""
    from torch._inductor.utils import run_and_get_code

    x, w = torch.randn(64, 3), torch.randn(64, 3)
    out, code = run_and_get_code(CK.Kernels(True).run, weighted_rows, 64, x, w)
    assert CK.Kernels.failed() == {}, CK.Kernels.failed()
    torch.testing.assert_close(out, weighted_rows(x, w))
    assert "#pragma omp parallel" in "\n".join(code)  # 64 rows: serial without cpp.dynamic_threads


_TWO_RUNS = textwrap.dedent("""
    import sys, torch
    sys.path.insert(0, {dir!r})
    import g2sr_core.compiled as CK
    from kernel_module import weighted_rows
    from torch._dynamo.utils import counters
    x, w = torch.randn(300, 3), torch.randn(300, 3)
    out = CK.Kernels(True).run(weighted_rows, 300, x, w)
    torch.testing.assert_close(out, weighted_rows(x, w))
    small = CK.Kernels(True).run(weighted_rows, 7, x[:7], w[:7])  # another batch size: the same program
    torch.testing.assert_close(small, weighted_rows(x[:7], w[:7]))
    kernel = CK.Kernels._compiled["kernel_module.weighted_rows"]
    print(kernel.loaded, len(kernel.programs), counters["stats"]["unique_graphs"])
""")


def _start_new_process(tmp_path, store) -> subprocess.Popen:
    (tmp_path / "kernel_module.py").write_text(textwrap.dedent('''
        import torch

        def weighted_rows(x, w):
            return (x * w).sum(-1) + torch.exp(x[:, 0])
    '''))
    env = {**CK.os.environ, CK.COMPILE_ENV: "1", CK.STORE_ENV: str(store)}
    return subprocess.Popen([sys.executable, "-c", _TWO_RUNS.format(dir=str(tmp_path))], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _result(proc: subprocess.Popen) -> list[int]:
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    return [int(v) for v in out.split()]


def _run_in_new_process(tmp_path, store) -> list[int]:
    return _result(_start_new_process(tmp_path, store))


def test_a_kernel_compiled_in_one_process_is_loaded_not_traced_in_the_next(tmp_path):
    store = tmp_path / "kernels"
    assert _run_in_new_process(tmp_path, store) == [0, 1, 1]  # compiled here: one program, one graph traced
    assert len(list(store.rglob("*.bin"))) == 1
    assert _run_in_new_process(tmp_path, store) == [1, 1, 0]  # loaded: nothing traced


def test_processes_starting_together_compile_a_kernel_once(tmp_path):
    store = tmp_path / "kernels"
    procs = [_start_new_process(tmp_path, store) for _ in range(2)]
    # one compiles and stores, the other waits for the store's lock and loads its program
    assert sorted(_result(p) for p in procs) == [[0, 1, 1], [1, 1, 0]]
    assert len(list(store.rglob("*.bin"))) == 1


def test_a_changed_kernel_source_does_not_load_the_old_program(tmp_path):
    store = tmp_path / "kernels"
    _run_in_new_process(tmp_path, store)
    (tmp_path / "kernel_module.py").write_text((tmp_path / "kernel_module.py").read_text().replace("torch.exp", "torch.sin"))
    env = {**CK.os.environ, CK.COMPILE_ENV: "1", CK.STORE_ENV: str(store)}
    script = _TWO_RUNS.format(dir=str(tmp_path)).replace("torch.exp", "torch.sin")
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert [int(v) for v in done.stdout.split()] == [0, 1, 1]
    assert len(list(store.rglob("*.bin"))) == 2


def test_inputs_no_stored_program_accepts_get_a_program_of_their_own(kernel_store, monkeypatch):
    x, w = torch.randn(50, 3), torch.randn(50, 3)
    CK.Kernels(True).run(weighted_rows, 50, x, w)
    out64 = CK.Kernels(True).run(weighted_rows, 50, x.double(), w.double())  # dtypes are guarded
    torch.testing.assert_close(out64, weighted_rows(x.double(), w.double()))
    assert len(CK.Kernels._compiled[f"{__name__}.weighted_rows"].programs) == 2

    def no_compiler(*args, **kwargs):
        raise AssertionError("compiled although a stored program fits")

    monkeypatch.setattr(CK.Kernels, "_compiled", {})  # a new process: both programs load, nothing compiles
    monkeypatch.setattr(CK.torch, "compile", no_compiler)
    for dtype in (torch.float32, torch.float64):
        got = CK.Kernels(True).run(weighted_rows, 50, x.to(dtype), w.to(dtype))
        torch.testing.assert_close(got, weighted_rows(x.to(dtype), w.to(dtype)))
    assert CK.Kernels.failed() == {}, CK.Kernels.failed()
    kernel = CK.Kernels._compiled[f"{__name__}.weighted_rows"]
    assert kernel.loaded == 2
    for dtype in (torch.float32, torch.float64):  # the family called last is checked first from then on
        CK.Kernels(True).run(weighted_rows, 50, x.to(dtype), w.to(dtype))
        assert kernel.programs[0].guard_check(x.to(dtype), w.to(dtype))


def test_a_damaged_stored_program_is_dropped_and_compiled_again(kernel_store, caplog):
    x, w = torch.randn(50, 3), torch.randn(50, 3)
    CK.Kernels(True).run(weighted_rows, 50, x, w)
    (stored,) = kernel_store.rglob("*.bin")
    stored.write_bytes(stored.read_bytes()[:100])  # e.g. a disk that filled up
    CK.Kernels._compiled.clear()
    with caplog.at_level(logging.WARNING, logger=CK.__name__):
        torch.testing.assert_close(CK.Kernels(True).run(weighted_rows, 50, x, w), weighted_rows(x, w))
    assert "unreadable stored program" in caplog.text and not stored.exists()
    assert CK.Kernels.failed() == {} and len(list(kernel_store.rglob("*.bin"))) == 1


def test_an_unwritable_store_still_compiles(kernel_store, caplog):
    kernel_store.parent.mkdir(parents=True, exist_ok=True)
    kernel_store.write_text("")  # a file where the store's directory should be
    x, w = torch.randn(50, 3), torch.randn(50, 3)
    with caplog.at_level(logging.WARNING, logger=CK.__name__):
        torch.testing.assert_close(CK.Kernels(True).run(weighted_rows, 50, x, w), weighted_rows(x, w))
    assert "could not store" in caplog.text and CK.Kernels.failed() == {}


def project(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return x @ w


def test_a_program_compiled_under_autocast_serves_only_autocast_calls(kernel_store):
    """The detector runs under bf16 autocast on some CPUs and in float32 elsewhere (and in tests)."""
    x, w = torch.randn(64, 16), torch.randn(16, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert CK.Kernels(True).run(project, 64, x, w).dtype == torch.bfloat16
    CK.Kernels._compiled.clear()  # a new process: the bf16 program loads
    out = CK.Kernels(True).run(project, 64, x, w)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, x @ w)  # float32 accuracy: bf16 rounding would miss it by ~1e-2
    assert CK.Kernels._compiled[f"{__name__}.project"].loaded == 1
    assert len(CK.Kernels._compiled[f"{__name__}.project"].programs) == 2


def test_a_program_another_process_stored_meanwhile_is_loaded_not_compiled_again(kernel_store, monkeypatch):
    name = f"{__name__}.weighted_rows"
    first, second = CK.compile_kernel(weighted_rows, name), CK.compile_kernel(weighted_rows, name)  # both find no program
    x, w = torch.randn(50, 3), torch.randn(50, 3)
    second(x, w)  # compiles and stores

    def no_compiler(*args, **kwargs):
        raise AssertionError("compiled although the store holds a program for these inputs")

    monkeypatch.setattr(CK.torch, "compile", no_compiler)
    torch.testing.assert_close(first(x, w), weighted_rows(x, w))
    assert first.loaded == 1 and len(list(kernel_store.rglob("*.bin"))) == 1


def test_opening_a_store_deletes_only_other_versions_stores_unused_for_a_month(tmp_path, monkeypatch):
    root = tmp_path / "stores"
    monkeypatch.setenv(CK.STORE_ENV, str(root))
    monkeypatch.setattr(CK, "_fingerprint", lambda: "a" * 16)
    CK._open_store.cache_clear()

    def old_store(name: str, days: float, extra: str | None = None):
        kernel = root / name / "g2sr_core.x.f.0123456789ab"
        kernel.mkdir(parents=True)
        (kernel / "p.bin").write_bytes(b"")
        (root / name / "g2sr_core.x.f.0123456789ab.lock").write_text("")
        if extra:
            (root / name / extra).write_text("mine")
        stamp = root / name / "last_used"
        stamp.touch()
        then = CK.time.time() - days * 86400
        CK.os.utime(stamp, (then, then))
        return root / name

    stale = old_store("b" * 16, days=31)
    recent = old_store("c" * 16, days=3)
    foreign = old_store("d" * 16, days=90, extra="notes.txt")  # not only kernel stores: never deleted
    unrelated = root / "holiday-photos"
    unrelated.mkdir()
    CK.compile_kernel(double, f"{__name__}.double")
    assert not stale.exists() and recent.exists() and foreign.exists() and unrelated.exists()
    assert (root / ("a" * 16) / "last_used").exists()  # this version's store: stamped as used now
    CK._open_store.cache_clear()


def test_a_program_torch_refuses_as_another_systems_is_kept_and_this_process_compiles_its_own(kernel_store, caplog, monkeypatch):
    import dataclasses

    from torch._dynamo.package import SystemInfo

    x, w = torch.randn(50, 3), torch.randn(50, 3)
    CK.Kernels(True).run(weighted_rows, 50, x, w)
    (stored,) = kernel_store.rglob("*.bin")
    CK.Kernels._compiled.clear()

    def refuse(fh, f_globals=None):  # torch's own refusal: "cuda is not available" here, "different GPU" on a GPU
        here = SystemInfo.current()
        here.check_compatibility(dataclasses.replace(here, gpu_name="another GPU"), "cuda")
        raise AssertionError("SystemInfo.check_compatibility accepted another GPU")

    monkeypatch.setattr(torch.compiler, "load_compiled_function", refuse)
    with caplog.at_level(logging.INFO, logger=CK.__name__):
        torch.testing.assert_close(CK.Kernels(True).run(weighted_rows, 50, x, w), weighted_rows(x, w))
    assert "made for another system" in caplog.text and "unreadable" not in caplog.text
    assert stored.exists() and len(list(kernel_store.rglob("*.bin"))) == 2  # the other system's, and this one's


def test_gpu_programs_carry_their_gpu_in_the_name_and_other_gpus_programs_are_left_alone(kernel_store, monkeypatch):
    import dataclasses

    from torch._dynamo.package import SystemInfo

    x, w = torch.randn(50, 3), torch.randn(50, 3)
    CK.Kernels(True).run(weighted_rows, 50, x, w)
    (stored,) = kernel_store.rglob("*.bin")
    assert stored.name.startswith("cpu-")  # any process of the machine loads it, whether it sees a GPU or not
    other_gpu = stored.with_name("gpu0123456789ab-" + stored.name.split("-", 1)[1])
    other_gpu.write_bytes(b"not loadable here")  # would be dropped as damaged if this process tried it
    CK.Kernels._compiled.clear()
    CK.Kernels(True).run(weighted_rows, 50, x, w)
    assert CK.Kernels._compiled[f"{__name__}.weighted_rows"].loaded == 1 and other_gpu.exists()

    # the tag follows the arguments' device and the GPU torch's loader checks; the store's name does not
    store, gpu = CK._fingerprint(), (torch.empty(1, device="meta"),)
    assert CK.program_tag((x, w)) == "cpu" and CK.program_tag(gpu).startswith("gpu")
    here = CK.program_tag(gpu)
    another = dataclasses.replace(SystemInfo.current(), gpu_name="NVIDIA H100 80GB HBM3", toolkit_version="12.8")
    monkeypatch.setattr(SystemInfo, "current", classmethod(lambda cls: another))
    CK._gpu_tag.cache_clear()
    CK._fingerprint.cache_clear()
    try:
        assert CK.program_tag(gpu) != here and CK._fingerprint() == store
    finally:
        monkeypatch.undo()
        CK._gpu_tag.cache_clear()


def test_running_out_of_gpu_memory_does_not_turn_a_kernel_off(compiling, monkeypatch):
    calls = []

    def compiled_once_short_of_memory(fn, name):
        def run(*args):
            calls.append(len(calls))
            if len(calls) == 1:
                raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
            return fn(*args)
        return run

    monkeypatch.setattr(compiling, "compile_kernel", compiled_once_short_of_memory)
    kernels, x = CK.Kernels(True), torch.arange(4.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "failed, running it eagerly" warning
        assert torch.equal(kernels.run(double, 4, x), 2 * x)  # this call: eagerly
        assert torch.equal(kernels.run(double, 4, x), 2 * x)  # the next: compiled again
    assert calls == [0, 1] and CK.Kernels.failed() == {}


def test_running_out_of_memory_while_compiling_compiles_at_the_next_call(kernel_store, monkeypatch):
    real_jit, attempts = CK._jit, []

    class ShortOfMemoryOnce:  # as torch.compile(...) whose first ahead-of-time capture runs out of memory
        def __init__(self, fn):
            self.fn = fn

        def aot_compile(self, spec):
            attempts.append(len(attempts))
            if len(attempts) == 1:
                raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
            return real_jit(self.fn).aot_compile(spec)

    monkeypatch.setattr(CK, "_jit", ShortOfMemoryOnce)  # not callable: a fallback to the just-in-time path fails
    x, w = torch.randn(50, 3), torch.randn(50, 3)
    torch.testing.assert_close(CK.Kernels(True).run(weighted_rows, 50, x, w), weighted_rows(x, w))
    assert list(kernel_store.rglob("*.bin")) == [] and CK.Kernels.failed() == {}
    torch.testing.assert_close(CK.Kernels(True).run(weighted_rows, 50, x, w), weighted_rows(x, w))
    assert attempts == [0, 1] and len(list(kernel_store.rglob("*.bin"))) == 1 and CK.Kernels.failed() == {}
