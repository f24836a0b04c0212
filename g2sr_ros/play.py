"""g2sr-play: publish a bag's messages with rclpy in scaled real time (a small ``ros2 bag play``).

``g2sr-play BAG [--rate R] [--loop] [--topics T ...] [--remap FROM:=TO ...] [--start-delay S] [--qos reliable|sensor] [--wait-for-subscribers S]``

Works on anything BagReader opens (rosbag2 MCAP/sqlite3 directories, lone .mcap files). Messages are
deserialised into rclpy classes resolved from their type names and published at log-time deltas / rate.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import math
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

from g2sr_ros.bagio import BagReader
from g2sr_ros.cli_args import MAX_DURATION_S, finite_number
from g2sr_ros.ros_domain import domain_id_problem

log = logging.getLogger("g2sr-play")


def resolve_msg_class(msgtype: str) -> type:
    """"sensor_msgs/msg/Image" -> sensor_msgs.msg.Image; ValueError when it cannot be imported."""
    parts = msgtype.split("/")
    if len(parts) != 3:
        raise ValueError(f"bad message type name {msgtype!r} (expected pkg/msg/Name)")
    pkg, kind, name = parts
    try:
        cls = getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"message type {msgtype} is not available in this Python environment") from err
    return cls


def parse_remaps(items: Iterable[str]) -> dict[str, str]:
    remaps = {}
    for item in items:
        src, sep, dst = item.partition(":=")
        if not sep or not src or not dst:
            raise ValueError(f"bad remap {item!r}: expected FROM:=TO")
        remaps[src] = dst
    return remaps


def _qos(name: str):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    if name == "sensor":
        return qos_profile_sensor_data
    if name == "reliable":
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    raise ValueError(f"unknown QoS {name!r} (reliable, sensor)")


def play_bag(
    node,
    bag: str | Path,
    rate: float = 1.0,
    loop: bool = False,
    topics: Optional[Sequence[str]] = None,
    remap: Optional[dict[str, str]] = None,
    start_delay: float = 0.0,
    qos: str = "reliable",
    should_stop: Callable[[], bool] = lambda: False,
    published: Optional[Counter] = None,
    wait_for_subscribers_s: float = 0.0,
    undecodable: Optional[Counter] = None,
    wait_for_acked_s: float = 5.0,
) -> Counter:
    """Publish ``bag`` on ``node``; counts messages per output topic into ``published`` (returned; it
    stays valid when Ctrl-C interrupts) and garbled ones, skipped, per bag topic into ``undecodable``.
    Stops early when ``should_stop()`` is true.
    wait_for_subscribers_s: wait up to that long, before the start delay, until every topic has a
    subscriber (discovery across processes takes a moment; a reliable subscriber that has not matched
    yet misses the first messages).
    wait_for_acked_s: at the end, wait up to that long until every subscriber has acknowledged what was
    published (reliable QoS; 0: not at all, as ``ros2 bag play --wait-for-all-acked``): a publisher destroyed
    straight after its last message drops what is still in flight (the likely cause of an image missing in a
    loaded test run)."""
    from rclpy.serialization import deserialize_message

    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"--rate must be positive and finite, got {rate}")
    for flag, seconds in (("--start-delay", start_delay), ("--wait-for-subscribers", wait_for_subscribers_s),
                          ("--wait-for-all-acked", wait_for_acked_s)):
        if not 0 <= seconds <= MAX_DURATION_S:  # NaN fails too; inf reached time.sleep / Duration as OverflowError
            raise ValueError(f"{flag} must be 0..{MAX_DURATION_S:g} seconds, got {seconds}")
    remap = remap or {}
    profile = _qos(qos)
    published = Counter() if published is None else published
    undecodable = Counter() if undecodable is None else undecodable
    publishers: dict[str, tuple[object, type] | None] = {}
    with BagReader(bag) as reader:
        if reader.is_ros1:  # rclpy publishes CDR; every message would otherwise be counted undecodable
            raise ValueError(f"{bag} is a ROS 1 bag, whose messages rclpy cannot publish; convert it first: rosbags-convert "
                             f"--src {bag} --dst NEW_BAG --dst-storage mcap --dst-typestore ros2_jazzy")
        available = reader.topics()
        if topics is not None and (missing := sorted(set(topics) - set(available))):
            log.warning("topics not in %s: %s", bag, ", ".join(missing))
        if missing := sorted(set(remap) - set(available)):  # a typo: the topic would go out under its own name
            log.warning("remapped topics not in %s: %s", bag, ", ".join(missing))
        for topic, msgtype in available.items():
            if topics is not None and topic not in topics:
                continue
            try:
                cls = resolve_msg_class(msgtype)
            except ValueError as err:
                log.warning("skipping %s: %s", topic, err)
                publishers[topic] = None
                continue
            try:
                publishers[topic] = (node.create_publisher(cls, remap.get(topic, topic), profile), cls)
            except Exception as err:  # rclpy: an invalid topic name, or a name another type already uses
                raise ValueError(f"cannot publish {topic} [{msgtype}] as {remap.get(topic, topic)!r}: {err}") from None
        wanted = [t for t, p in publishers.items() if p is not None]
        deadline = time.monotonic() + wait_for_subscribers_s
        while wait_for_subscribers_s > 0 and not should_stop():
            unmatched = [t for t in wanted if publishers[t][0].get_subscription_count() == 0]
            if not unmatched:
                break
            if time.monotonic() > deadline:
                log.warning("no subscriber after %.1f s on %s; playing anyway", wait_for_subscribers_s, ", ".join(unmatched))
                break
            time.sleep(0.05)
        if start_delay > 0:
            time.sleep(start_delay)  # lets subscribers discover the new publishers
        while wanted:
            t_first = None
            wall0 = time.monotonic()
            for topic, _msgtype, t_ns, data in reader.raw_messages(wanted):
                if should_stop():
                    return published
                t_first = t_ns if t_first is None else t_first
                delay = wall0 + (t_ns - t_first) * 1e-9 / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                pub, cls = publishers[topic]
                try:
                    msg = deserialize_message(data, cls)
                except Exception as err:  # a garbled message: skip it, counted, and play on
                    undecodable[topic] += 1
                    log.warning("skipping an undecodable %s on %s at %d ns: %s", cls.__name__, topic, t_ns, err)
                    continue
                pub.publish(msg)
                published[remap.get(topic, topic)] += 1
            if not loop or t_first is None:
                break
        _wait_for_acked({remap.get(t, t): publishers[t][0] for t in wanted if published[remap.get(t, t)]}, wait_for_acked_s)
    return published


def _wait_for_acked(publishers: dict, timeout_s: float) -> None:
    """Wait up to timeout_s in all until every subscriber acknowledged each publisher's messages (reliable QoS;
    best effort returns at once); a topic whose messages were not all acknowledged is named."""
    from rclpy.duration import Duration

    if timeout_s <= 0:
        return
    deadline = time.monotonic() + timeout_s
    unacked = [topic for topic, pub in publishers.items()
               if not pub.wait_for_all_acked(Duration(nanoseconds=int(max(deadline - time.monotonic(), 0.0) * 1e9)))]
    if unacked:
        log.warning("messages on %s not acknowledged by every subscriber within %.1f s: they may not all have arrived",
                    ", ".join(sorted(unacked)), timeout_s)


_seconds = finite_number(0.0, MAX_DURATION_S)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="g2sr-play", description=__doc__.splitlines()[0])
    p.add_argument("bag", type=Path)
    p.add_argument("--rate", type=finite_number(0.0, 1e6, above_minimum=True), default=1.0, help="playback speed factor")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--topics", nargs="+", default=None, help="only these topics")
    p.add_argument("--remap", nargs="+", default=[], metavar="FROM:=TO", help="publish topic FROM as TO")
    p.add_argument("--start-delay", type=_seconds, default=0.5, help="seconds to wait before the first message")
    p.add_argument("--qos", choices=("reliable", "sensor"), default="reliable")
    p.add_argument("--wait-for-subscribers", type=_seconds, default=0.0, metavar="SECONDS",
                   help="first wait up to SECONDS until every topic has a subscriber")
    p.add_argument("--wait-for-all-acked", type=_seconds, default=5.0, metavar="SECONDS",
                   help="at the end, wait up to SECONDS until every subscriber acknowledged the messages (reliable QoS; 0: no wait)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    import rclpy
    from rclpy.context import Context

    a = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    try:
        remap = parse_remaps(a.remap)
    except ValueError as err:
        print(f"g2sr-play: error: {err}", file=sys.stderr)
        return 2
    problem = domain_id_problem()
    if problem is not None:  # Fast DDS would exit the process from inside node creation, unexplained
        print(f"g2sr-play: error: {problem}", file=sys.stderr)
        return 2
    context = Context()  # private context: embedding callers (tests, launch files) keep their own
    rclpy.init(args=[], context=context)  # not sys.argv: '--remap FROM:=TO' there would read as a ROS remap rule
    node = rclpy.create_node("g2sr_play", context=context)
    published: Counter = Counter()
    undecodable: Counter = Counter()
    interrupted = False
    try:
        play_bag(node, a.bag, a.rate, a.loop, a.topics, remap, a.start_delay, a.qos,
                 should_stop=lambda: not context.ok(), published=published, wait_for_subscribers_s=a.wait_for_subscribers,
                 undecodable=undecodable, wait_for_acked_s=a.wait_for_all_acked)
    except KeyboardInterrupt:
        interrupted = True
    except (FileNotFoundError, ValueError) as err:
        print(f"g2sr-play: error: {err}", file=sys.stderr)
        return 2
    finally:
        node.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)
    print("g2sr-play: " + ("interrupted; " if interrupted else "") + f"published {sum(published.values())} messages")
    for topic, n in sorted(published.items()):
        print(f"  {topic}: {n}")
    for topic, n in sorted(undecodable.items()):
        print(f"  undecodable on {topic}: {n}")
    return 130 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
