import pytest
from builtin_interfaces.msg import Time

from msg_adapters.errors import MessageDecodeError
from msg_adapters.time import make_header, ns_to_stamp, stamp_to_ns


def test_stamp_round_trip_including_negative_and_large():
    for ns in (0, 1, 999_999_999, 1_700_000_000_123_456_789, -1):
        st = ns_to_stamp(ns)
        assert 0 <= st.nanosec < 1_000_000_000
        assert stamp_to_ns(st) == ns


def test_stamp_from_plain_object_and_errors():
    assert stamp_to_ns(Time(sec=3, nanosec=5)) == 3_000_000_005
    with pytest.raises(MessageDecodeError, match="sec/nanosec"):
        stamp_to_ns(object())
    with pytest.raises(ValueError, match="int32"):
        ns_to_stamp(2**40 * 1_000_000_000)


def test_header():
    h = make_header(2_500_000_000, "map")
    assert (h.stamp.sec, h.stamp.nanosec, h.frame_id) == (2, 500_000_000, "map")
