"""
What the node policies share (no rclpy): report levels, a log throttle, name-list checks.

A node policy (:mod:`~agonist_ros.core.bridge_policy`,
:mod:`~agonist_ros.core.controller_policy`) takes ``now`` in every method and returns what
to do; the node acts on the answer. Levels are those of ``diagnostic_msgs/DiagnosticStatus``
(``OK`` 0, ``WARN`` 1, ``ERROR`` 2) as plain integers.
"""

import math
from typing import Any, Dict, List, Sequence

OK = 0
WARN = 1
ERROR = 2


class Throttle:
    """At most one event of each kind per ``period`` seconds of the caller's clock."""

    def __init__(self, period: float) -> None:
        self.period = float(period)
        self._last: Dict[str, float] = {}

    def due(self, kind: str, now: float) -> bool:
        """Return True (and start a new period) if an event of ``kind`` may happen at ``now``."""
        last = self._last.get(kind, -math.inf)
        if now - last >= self.period or now < last:   # a clock that jumped back: allow
            self._last[kind] = now
            return True
        return False


def check_names(parameter: str, value: Any) -> List[str]:
    """
    Return ``value`` as a list of distinct, non-empty names, else raise ValueError.

    The message names the parameter, its value and the rule, as a configuration error at
    start must (a duplicate name would otherwise surface as rclpy's "parameter declared
    twice" for the first per-name parameter).
    """
    if isinstance(value, str) or not isinstance(value, Sequence) or not value:
        raise ValueError(f'parameter {parameter!r} = {value!r} must be a non-empty list of '
                         'names')
    names = list(value)
    seen = set()
    for name in names:
        if not isinstance(name, str) or not name.strip():
            raise ValueError(f'parameter {parameter!r} = {names!r}: {name!r} is not a name')
        if name in seen:
            raise ValueError(f'parameter {parameter!r} = {names!r} lists {name!r} twice; '
                             'each name must appear once')
        seen.add(name)
    return names
