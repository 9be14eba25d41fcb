"""Deadline polling shared by every test layer (no ROS import: the pure tests use it too)."""

import time


def wait_until(predicate, timeout=2.0, period=0.002):
    """Poll ``predicate`` until it is truthy or ``timeout`` s passed; return its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period)
    return predicate()
