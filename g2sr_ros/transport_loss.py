"""Messages lost before they reached a subscription, counted from DDS publication sequence numbers.

A KEEP_LAST reader history that the executor did not drain in time (a loaded machine, the interpreter
lock held by a kernel compile) or a best-effort sample lost on the wire drops messages without any event:
rclpy's ``message_lost`` event stays silent for both with Fast DDS (measured with a depth-2 reliable and
a sensor-data subscription, 50 messages each). What does arrive is each message's
``publication_sequence_number``: its writer numbers its samples 1, 2, 3, ..., so a jump from n to n + k
means k - 1 messages never reached the node.
"""
from __future__ import annotations


class PublicationGaps:
    """The gaps in one subscription's publication sequence numbers.

    The numbers are per writer, and the message info does not say which writer sent a message: with
    several publishers on the topic their numbers interleave, so nothing is counted then (and the count
    starts over once a single one is left). A publisher that restarts numbers from 1 again: a number at or
    below the last one starts over as well, counting nothing.
    """

    def __init__(self) -> None:
        self._last: int | None = None

    def observe(self, sequence_number: int | None, publishers: int) -> int:
        """One received message's publication sequence number (None or 0 where the middleware gives none)
        and the topic's publisher count -> how many messages went missing right before it."""
        if not sequence_number or publishers != 1:
            self._last = None
            return 0
        last, self._last = self._last, int(sequence_number)
        if last is None or self._last <= last:
            return 0
        return self._last - last - 1
