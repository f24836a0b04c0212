"""builtin_interfaces/Time <-> integer nanoseconds (duck-typed: anything with ``sec``/``nanosec``)."""
from __future__ import annotations

from builtin_interfaces.msg import Time
from std_msgs.msg import Header

from msg_adapters.errors import MessageDecodeError

_NS = 1_000_000_000


def stamp_to_ns(stamp) -> int:
    """Time (rclpy or rosbags) -> int nanoseconds since the epoch."""
    try:
        sec, nanosec = int(stamp.sec), int(stamp.nanosec)
    except (AttributeError, TypeError, ValueError) as err:
        raise MessageDecodeError(f"stamp: expected a Time with sec/nanosec, got {type(stamp).__name__}") from err
    return sec * _NS + nanosec


def ns_to_stamp(ns: int) -> Time:
    """int nanoseconds -> builtin_interfaces.msg.Time (floor division: negative times stay consistent)."""
    ns = int(ns)
    sec, nanosec = divmod(ns, _NS)
    if not -(2**31) <= sec < 2**31:
        raise ValueError(f"stamp {ns} ns does not fit the int32 seconds of builtin_interfaces/Time")
    return Time(sec=sec, nanosec=nanosec)


def make_header(stamp_ns: int, frame_id: str) -> Header:
    """std_msgs/Header from nanoseconds and a frame id."""
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=str(frame_id))
