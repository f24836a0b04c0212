"""The ROS domain a process joins, checked before rclpy starts.

DDS's standard port mapping puts a domain's ports at 7400 + 250 * domain + a few: above domain 232 they
pass 65535. Fast DDS (the RMW here) then prints "Calculated port number is too high" and exits the whole
process with status 1 from inside node creation, before the process can say anything; a ROS_DOMAIN_ID
that is not an integer fails rclpy.init with a traceback. The tools check first and say what is wrong.
"""
from __future__ import annotations

import os
from typing import Mapping, Optional

MAX_DOMAIN_ID = 232  # 7400 + 250 * 232 = 65400: the last domain whose ports fit in 16 bits


def domain_id_problem(domain_id: Optional[int] = None, env: Mapping[str, str] = os.environ) -> Optional[str]:
    """What is wrong with the domain a node would join (``domain_id``, else ROS_DOMAIN_ID in ``env``,
    unset or empty meaning 0), or None when it is usable."""
    if domain_id is None:
        text = env.get("ROS_DOMAIN_ID", "").strip()
        if not text:
            return None
        try:
            domain_id = int(text)
        except ValueError:
            return f"ROS_DOMAIN_ID must be an integer in 0..{MAX_DOMAIN_ID}, got {text!r}"
        where = "ROS_DOMAIN_ID"
    else:
        where = "the ROS domain id"
    if not 0 <= domain_id <= MAX_DOMAIN_ID:
        return (f"{where} must be in 0..{MAX_DOMAIN_ID}, got {domain_id}: DDS's ports for a domain above "
                f"{MAX_DOMAIN_ID} pass 65535, and Fast DDS then exits the process")
    return None
