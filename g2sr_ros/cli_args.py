"""argparse types shared by the command-line tools: counts refused at parse time, not after the work."""
from __future__ import annotations

import argparse
import math
from typing import Callable


# Image sides beyond this are a typo, not a camera (100000 x 100000 ended in a MemoryError traceback)
MAX_IMAGE_SIDE = 16384
# Longest duration a tool or node parameter takes (a year): durations become integer nanoseconds, where
# 1e300 s overflowed
MAX_DURATION_S = 3.2e7


def at_least(minimum: int, maximum: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer >= minimum (and <= maximum), e.g. ``type=at_least(1)`` for a count of windows."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum or (maximum is not None and value > maximum):
            bounds = f">= {minimum}" if maximum is None else f"in {minimum}..{maximum}"
            raise argparse.ArgumentTypeError(f"expected an integer {bounds}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}" if maximum is None else f"integer in {minimum}..{maximum}"  # argparse names the type
    return parse


def finite_number(minimum: float, maximum: float, above_minimum: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite float in minimum..maximum (above_minimum: > minimum), e.g. a wait in
    seconds (inf reached time.sleep and rclpy's Duration as an OverflowError traceback)."""

    bounds = f"{'>' if above_minimum else '>='} {minimum:g} and <= {maximum:g}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        low_ok = value > minimum if above_minimum else value >= minimum
        if not (math.isfinite(value) and low_ok and value <= maximum):
            raise argparse.ArgumentTypeError(f"expected a finite number {bounds}, got {text}")
        return value

    parse.__name__ = "number"
    return parse


def image_side(minimum: int = 1) -> Callable[[str], int]:
    """An argparse type for --width / --height: an integer in minimum..MAX_IMAGE_SIDE."""
    return at_least(minimum, MAX_IMAGE_SIDE)


def topic_name(text: str) -> str:
    """An argparse type: a fully qualified ROS 2 topic name (``g2sr_ros.bagio.topic_name_problem``)."""
    from g2sr_ros.bagio import topic_name_problem

    problem = topic_name_problem(text)
    if problem is not None:
        raise argparse.ArgumentTypeError(problem)
    return text
