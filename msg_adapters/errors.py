"""The one error type of the message adapters."""
from __future__ import annotations


class MessageDecodeError(ValueError):
    """A ROS message could not be turned into numpy/core data.

    The message names the offending field, encoding or size so that a node can log it and drop the
    message instead of crashing.
    """
