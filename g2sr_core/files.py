"""Writing result files so that an existing good file is only ever replaced by a complete new one."""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Callable, Sequence

import numpy as np


def _umask() -> int:
    """The process umask, read without changing it where the kernel reports it (Linux >= 4.7): setting it
    to 0 and back, process-wide, made files other threads created meanwhile world-writable."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o077)  # elsewhere: the briefest change, and to the stricter mask
    os.umask(mask)
    return mask


def _default_mode() -> int:
    """What open() would give a new file: 0o666 less the process umask (mkstemp's files are 0o600)."""
    return 0o666 & ~_umask()


def replace_atomically(path, write: Callable[[Path], None], suffix: str = ".tmp") -> Path:
    """write(tmp) fills a temporary file in path's folder (created if missing); it is flushed to disk and
    renamed over path. If write raises (a full disk, a failed check) the temporary file goes and path is
    left as it was. ``suffix`` ends the temporary name (writers that pick the format by extension)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, _default_mode())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def check_result_file(path, what: str, protect: Sequence = (), json_file: bool = False) -> Path:
    """ValueError unless a result file can be written at path: not a folder, in a folder that exists,
    none of the ``protect`` paths (the command's inputs and other outputs) nor inside one of them (a bag
    folder), and with ``json_file`` no existing file but a JSON one (an earlier result, not a user's
    file or a bag's metadata.yaml). For command lines, before their work rather than after it (a
    20-minute run ending in a traceback, or in a destroyed input)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path} is a folder; name a file")
    if not path.parent.is_dir():
        raise ValueError(f"{what} {path}: no folder {path.parent}")
    target = path.resolve()
    for other in protect:
        other = Path(other).resolve()
        if target == other or other in target.parents:
            raise ValueError(f"{what} {path} would write over {other}; name another file")
    if json_file and path.is_file() and path.stat().st_size > 0:  # an empty file (mktemp) holds nothing to keep
        try:
            json.loads(path.read_text())
        except (ValueError, OSError):
            raise ValueError(f"{what} {path} exists and is not a JSON file: not replacing it") from None
    return path


def write_text_atomically(path, text: str) -> Path:
    return replace_atomically(path, lambda tmp: tmp.write_text(text))


def json_text(obj) -> str:
    """Strict JSON (RFC 8259) of obj, indented: NaN and infinities, which it cannot hold, become null
    (Python's json writes bare NaN, which jq and JavaScript refuse); numpy scalars become numbers."""
    def clean(x):
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, (float, np.floating)):
            return float(x) if math.isfinite(x) else None
        if isinstance(x, np.integer):
            return int(x)
        if hasattr(x, "item") and getattr(x, "ndim", None) == 0:  # a 0-d numpy array or torch tensor
            return clean(x.item())
        return x

    return json.dumps(clean(obj), indent=2, allow_nan=False) + "\n"
