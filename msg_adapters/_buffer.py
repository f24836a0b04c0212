"""Byte views of message payloads: rclpy gives array.array/bytes, rosbags gives numpy uint8."""
from __future__ import annotations

import numpy as np

from msg_adapters.errors import MessageDecodeError


def as_bytes(data, field: str = "data") -> np.ndarray:
    """Payload -> flat uint8 numpy view (no copy where the buffer protocol allows)."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).view(np.uint8).reshape(-1)
    try:
        return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    except TypeError:
        pass
    try:
        return np.asarray(data, dtype=np.uint8).reshape(-1)  # e.g. a plain list of ints
    except (TypeError, ValueError) as err:
        raise MessageDecodeError(f"{field}: cannot read a byte buffer from {type(data).__name__}") from err
