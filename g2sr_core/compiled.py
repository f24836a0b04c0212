"""torch.compile for the small tensor programs of the hot path, with an eager fallback.

The triangulation's per-splat kernels (``g2sr_core.lm_kernels``, ``g2sr_core.triangulate``) and the
detector's decoder are straight-line programs over a large batch dimension (splats, blocks). Inductor
fuses them into a few loops over that dimension (a C++ compiler on CPU, triton on CUDA), where eager
PyTorch streams hundreds of batch-sized temporaries through memory. With ``dynamic=True`` a new
batch size does not recompile. Each function is compiled ahead of time once per family of inputs
and kept in a kernel store on disk (``PrecompiledKernel``, ``kernel_store_dir``): later processes
load the program instead of tracing it again. If compiling a kernel fails (no C++ compiler, an
unsupported backend or operator), that kernel runs eagerly from then on, after one warning; the
others still compile (a compiler bug in one kernel costs only that kernel's speed). ``G2SR_COMPILE_KERNELS=0`` in the
environment turns compiling off (debugging; the test suite sets it, see tests/conftest.py). Inside
``eager_kernels()`` the calling thread runs the same functions eagerly while other threads compile
them (the node maps while its kernels compile in the background).
"""
from __future__ import annotations

import functools
import hashlib
import logging
import os
import platform
import re
import shutil
import sys
import threading
import time
import uuid
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import torch
from filelock import FileLock

COMPILE_ENV = "G2SR_COMPILE_KERNELS"
CACHE_ENV = "TORCHINDUCTOR_CACHE_DIR"
# Inductor's CPU code decides per loop whether to run it on the OpenMP threads from the batch size of the
# call that compiled it (a loop under min_chunk_size work per thread stays serial). The warm-up's small
# synthetic window left most LM loops serial for the ~10k-splat windows that follow (triangulation
# 31-33 vs 22-28 ms per 2-view window, docs/performance-log.md); dynamic_threads gives every loop nest a
# parallel scope whatever the first size was.
INDUCTOR_OPTIONS = {"cpp.dynamic_threads": True}
STORE_ENV = "G2SR_KERNEL_STORE"
# Ahead-of-time programs take float arguments and globals as constants (guarded by value): a float
# traced as a tensor input carries a guard that fails in every new process (torch 2.13).
_PRECOMPILE_CONFIG = {"specialize_float": True}
# The stores of other code versions (other fingerprints) not used for this long are deleted when a
# process opens its own store: each update of the package or torch leaves 4-9 MB behind otherwise.
STALE_STORE_DAYS = 30
MAX_PROGRAMS_PER_KERNEL = 8  # e.g. float32 / float64 / bf16 autocast on CPU / CUDA; past that, unmatched calls compile just in time
log = logging.getLogger(__name__)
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
    """Whether kernels configured with ``enabled`` get compiled in this process (each one unless
    compiling it failed, ``Kernels.failed``)."""
    return enabled and os.environ.get(COMPILE_ENV, "1") != "0"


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
    _failed: dict[str, str] = {}  # "module.qualname" -> why compiling it failed (it runs eagerly)

    def __init__(self, enabled: bool):
        self.enabled = enabled

    def run(self, fn: Callable, n: int, *args):
        """fn(*args), compiled when enabled; n is the size of the batch dimension (dynamic)."""
        cls = Kernels
        if not will_compile(self.enabled) or n < 2 or getattr(_THREAD, "eager", False):  # sizes 0/1 would specialise the graph
            return fn(*args)
        name = f"{fn.__module__}.{fn.__qualname__}"
        if name in cls._failed:
            return fn(*args)
        try:
            with cls._lock:
                compiled = cls._compiled.get(name)
                if compiled is None:
                    compiled = cls._compiled[name] = compile_kernel(fn, name)
            return compiled(*args)
        except torch.OutOfMemoryError as exc:
            # the device's memory, not the compiler: this call runs eagerly (or raises the same error), the
            # next one tries the compiled kernel again
            log.warning("%s ran out of memory compiled (%s); this call runs eagerly", name, str(exc)[:200])
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - a compiler failure: this kernel falls back, once, loudly
            result = fn(*args)  # raises where the inputs are at fault: the kernel then stays compiled
            with cls._lock:
                cls._failed[name] = reason = f"{type(exc).__name__}: {exc}"[:300]
                cls._compiled.pop(name, None)
            warnings.warn(f"torch.compile of {name} failed, running it eagerly ({reason})", RuntimeWarning, stacklevel=3)
            return result

    @staticmethod
    def failed() -> dict[str, str]:
        """The kernels whose compile failed in this process -> why (each runs eagerly)."""
        with Kernels._lock:
            return dict(Kernels._failed)


def compile_kernel(fn: Callable, name: str) -> Callable:
    """The compiled form of ``fn``: programs from the kernel store, else compiled on first call and
    stored (``PrecompiledKernel``); without a store, ``torch.compile``'s just-in-time program."""
    store, source = kernel_store_dir(), _source_hash(fn)
    if store is None or source is None:
        return _jit(fn)
    _open_store(store)
    return PrecompiledKernel(fn, store / f"{name}.{source}")


_STAMP = "last_used"


@functools.lru_cache(maxsize=None)
def _open_store(store: Path) -> None:
    """Once per process and store: stamps ``store`` as used now and deletes the stores beside it
    (other fingerprints) whose stamp is older than STALE_STORE_DAYS. Only directories that hold
    nothing but kernel stores (``*.bin`` files in subdirectories, lock files, the stamp) are deleted:
    ``G2SR_KERNEL_STORE`` may point anywhere."""
    try:
        store.mkdir(parents=True, exist_ok=True)
        (store / _STAMP).touch()
        siblings = list(store.parent.iterdir())
    except OSError:
        return  # an unwritable store: PrecompiledKernel says so when it first stores a program
    cutoff = time.time() - STALE_STORE_DAYS * 86400
    for other in siblings:
        if other == store or not _is_kernel_store(other):
            continue
        stamp = other / _STAMP
        try:
            last_used = (stamp if stamp.exists() else other).stat().st_mtime
            if last_used < cutoff:
                shutil.rmtree(other)
                log.info("deleted the kernel store %s (not used for %d days)", other, STALE_STORE_DAYS)
        except OSError as exc:
            log.warning("could not delete the stale kernel store %s (%s)", other, exc)


def _is_kernel_store(path: Path) -> bool:
    if not (path.is_dir() and len(path.name) == 16 and all(c in "0123456789abcdef" for c in path.name)):
        return False
    for entry in path.iterdir():
        if entry.is_dir():
            if not all(f.is_file() and f.suffix == ".bin" for f in entry.iterdir()):
                return False
        elif not (entry.name == _STAMP or entry.suffix == ".lock"):
            return False
    return True


def _source_hash(fn: Callable) -> str | None:
    """Hash of the file defining fn, None if it has none (this package's files are in the store's
    fingerprint already; this covers kernels defined elsewhere)."""
    try:
        return hashlib.sha256(Path(fn.__code__.co_filename).read_bytes()).hexdigest()[:12]
    except (OSError, AttributeError):
        return None


def _jit(fn: Callable) -> Callable:
    return torch.compile(fn, dynamic=True, fullgraph=True, options=INDUCTOR_OPTIONS)


def kernel_store_dir() -> Path | None:
    """Where precompiled kernels are kept: ``$G2SR_KERNEL_STORE`` ("off": none), else
    ``g2sr_kernels/<fingerprint>`` in torch's compile cache (``TORCHINDUCTOR_CACHE_DIR``): the stored
    programs hold the generated C++ / triton source, and the cache beside them its built libraries.
    The fingerprint covers what a stored program depends on: torch, Python, the CPU's vector ISA,
    the inductor options and this package's source (a changed kernel never loads an old program); a
    GPU program's file name adds the GPU it was made for (``program_tag``), so one store serves every
    process of a machine whether or not it sees the GPU.
    Other fingerprints' stores unused for STALE_STORE_DAYS are deleted (``_open_store``)."""
    chosen = os.environ.get(STORE_ENV)
    if chosen == "off" or not hasattr(torch.compiler, "load_compiled_function"):  # an older torch: no ahead-of-time API
        return None
    if chosen:
        return Path(chosen) / _fingerprint()
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    return Path(cache_dir()) / "g2sr_kernels" / _fingerprint()


@functools.lru_cache(maxsize=1)
def _fingerprint() -> str:
    h = hashlib.sha256()
    for part in (torch.__version__, sys.version, platform.machine(), torch.backends.cpu.get_cpu_capability(),
                 repr(sorted(INDUCTOR_OPTIONS.items())), repr(sorted(_PRECOMPILE_CONFIG.items()))):
        h.update(part.encode() + b"\0")
    for source in sorted(Path(__file__).parent.glob("*.py")):
        h.update(source.name.encode() + b"\0" + source.read_bytes())
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def _gpu_tag() -> str:
    """"gpu" + a hash of the GPU toolkit, triton version and GPU that torch's loader compares with a GPU
    program's (``SystemInfo.check_compatibility``: one that differs refuses to load). Asked only where
    a GPU program is stored or found: it starts CUDA, as torch's own loader does."""
    try:
        from torch._dynamo.package import SystemInfo

        info = SystemInfo.current()
        system = (info.toolkit_version, info.triton_version, info.gpu_name)
    except Exception:  # noqa: BLE001 - a torch without it, or a GPU query that fails: the toolkit alone
        system = (torch.version.cuda, torch.version.hip)
    return "gpu" + hashlib.sha256(repr(system).encode()).hexdigest()[:12]


def program_tag(args: tuple) -> str:
    """The system a program compiled for these arguments runs on: "cpu" (any process of the machine
    loads it) or ``_gpu_tag()`` (only a process with the same GPU, toolkit and triton can)."""
    gpu = any(isinstance(a, torch.Tensor) and a.device.type != "cpu" for a in args)
    return _gpu_tag() if gpu else "cpu"


# How torch's loader refuses a program made on another system (SystemInfo.check_compatibility), as
# opposed to a damaged file: the program is fine, only not for this process.
_INCOMPATIBLE = re.compile(r"Compile package was created with .*|(cuda|xpu) is not available", re.DOTALL)


class PrecompiledKernel:
    """One kernel's programs, each compiled ahead of time for one family of inputs and kept on disk.

    A call runs the first program whose guards (dtypes, devices, dynamic-shape constraints, grad and
    autocast state, constant arguments) accept its arguments; when none does, the arguments compile a
    new program (``torch.compile(...).aot_compile``), which is saved to the store so that the next
    process loads it instead of tracing (15-20 s of Python per start for the kernels of a window,
    docs/performance-log.md). A kernel the ahead-of-time path cannot capture falls back to the
    just-in-time ``torch.compile``; a program that cannot be saved still serves this process."""

    def __init__(self, fn: Callable, directory: Path):
        self.fn, self.directory = fn, directory
        self._lock = threading.RLock()  # one compile of a new program at a time; guards the order of programs
        self._jit: Callable | None = None
        self._seen: set[Path] = set()
        self.programs: tuple = ()
        self.loaded = 0
        self._load_new()

    def __call__(self, *args):
        program = self._match(args)
        if program is None:
            with self._lock:
                program = self._match(args)  # another thread may have compiled it meanwhile
                if program is None and self._jit is None and len(self.programs) < MAX_PROGRAMS_PER_KERNEL:
                    with self._store_lock():
                        self._load_new(args)  # another process may have stored one since
                        program = self._match(args)
                        if program is None:
                            self._add_program(args)
                            program = self._match(args)
                if program is None and self._jit is None:
                    self._jit = _jit(self.fn)
        # .fn: the program without its own second guard check (~60 us a call; lm_iteration runs ~15 times a window)
        return program.fn(*args) if program is not None else self._jit(*args)

    def _match(self, args: tuple):
        for i, program in enumerate(self.programs):
            if program.guard_check(*args):
                if i:  # to the front: a process's calls mostly come in one family, checked first from now on
                    with self._lock:  # not to lose a program another thread adds meanwhile
                        self.programs = (program,) + tuple(p for p in self.programs if p is not program)
                return program
        return None

    def _add_program(self, args: tuple) -> None:
        try:
            with torch._dynamo.config.patch(**_PRECOMPILE_CONFIG):
                program = _jit(self.fn).aot_compile((args, {}))
        except torch.OutOfMemoryError:
            raise  # the device's memory, not the capture: Kernels.run runs this call eagerly, the next compiles
        except Exception as exc:  # noqa: BLE001 - dynamo's ahead-of-time capture is narrower than its JIT
            log.info("%s: no ahead-of-time program (%s: %s); compiling it at each start",
                     self.directory.name, type(exc).__name__, str(exc)[:200])
            self._jit = _jit(self.fn)
            return
        self.programs = self.programs + (program,)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            path = self.directory / f"{program_tag(args)}-{uuid.uuid4().hex}.bin"
            program.save_compiled_function(str(path))  # written atomically
            self._seen.add(path)
        except Exception as exc:  # noqa: BLE001 - an unwritable store costs the next start its compile, nothing else
            log.warning("%s: could not store its compiled program in %s (%s: %s)", self.directory.name,
                        self.directory, type(exc).__name__, exc)

    @contextmanager
    def _store_lock(self) -> Iterator[None]:
        """Across processes (a node and a replay starting together): one compiles, the other then
        loads its program. A store that cannot hold the lock file gets no lock."""
        lock: FileLock | None = FileLock(str(self.directory.parent / f"{self.directory.name}.lock"))
        try:
            self.directory.parent.mkdir(parents=True, exist_ok=True)
            lock.acquire()
        except OSError:
            lock = None
        try:
            yield
        finally:
            if lock is not None:
                lock.release()

    def _load_new(self, args: tuple = ()) -> None:
        """Loads the stored programs not loaded yet that can run here: the CPU ones, and the GPU ones made
        for this process's GPU once a call brings GPU arguments (asking which GPU before would start
        CUDA in a process that may never use it). Other systems' programs stay on disk for them."""
        here = program_tag(args)
        for path in sorted(self.directory.glob("*.bin")):
            tag = path.name.split("-", 1)[0]
            if path in self._seen or (tag.startswith("gpu") and tag != here):
                continue
            self._seen.add(path)
            program = self._load(path)
            if program is not None:
                self.programs, self.loaded = self.programs + (program,), self.loaded + 1

    def _load(self, path: Path):
        try:
            with open(path, "rb") as fh:
                return torch.compiler.load_compiled_function(fh, f_globals=self.fn.__globals__)
        except torch.OutOfMemoryError as exc:  # the file is fine: a later search may load it
            log.warning("%s: no memory to load %s (%s)", self.directory.name, path, str(exc)[:200])
            self._seen.discard(path)
            return None
        except RuntimeError as exc:
            if _INCOMPATIBLE.fullmatch(str(exc)):  # kept: it serves the system that made it
                log.info("%s: skipping stored program %s made for another system (%s)", self.directory.name, path, str(exc)[:200])
                return None
            return self._drop(path, exc)
        except Exception as exc:  # noqa: BLE001 - a damaged or foreign file
            return self._drop(path, exc)

    def _drop(self, path: Path, exc: Exception) -> None:
        """A damaged or foreign file: deleted (its kernel compiles anew) -> None."""
        log.warning("%s: ignoring unreadable stored program %s (%s: %s)", self.directory.name, path,
                    type(exc).__name__, str(exc)[:200])
        path.unlink(missing_ok=True)
        return None
