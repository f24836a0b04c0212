"""Shared fixture: round-trip rclpy messages through a real bag so tests can decode both flavours."""
from __future__ import annotations

import pytest

from g2sr_ros.bagio import BagReader, BagWriter


@pytest.fixture
def via_bag(tmp_path):
    """via_bag(msg) -> the same message as rosbags deserialises it from an MCAP bag."""
    counter = iter(range(1_000_000))

    def roundtrip(msg):
        path = tmp_path / f"bag{next(counter)}"
        with BagWriter(path) as w:
            w.write("/t", msg, 1)
        with BagReader(path) as r:
            out = [m for _, _, _, m in r.messages()]
            assert r.decode_errors == 0
        assert len(out) == 1
        return out[0]

    return roundtrip
