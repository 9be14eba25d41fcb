"""
Keep a datagram stream to one sender: ``SourceLock`` (pure; the glove receiver uses it).

UDP has no connection: anything on the network can send to the glove port. The first
sender whose packet is accepted binds the lock; packets from any other address are refused
and counted while the bound sender is live, i.e. while its last accepted packet is less than
``timeout`` old. Once the bound sender has been silent for ``timeout`` the stream is stale
and the next valid packet from any address binds the lock again (a restarted exporter comes
back on a new source port). So a second sender, whatever its sequence numbers, cannot take
the stream over from a live one; it can only take over a stream that already went stale.
"""

import math
from typing import Any, Optional

from agonist_ros.devices.checks import require_positive


class SourceLock:
    """
    The sender a stream is bound to, and the packets refused from others.

    Call :meth:`admits` for every packet before using it and :meth:`accepted` for every
    packet that was used. All times are seconds on one clock.
    """

    def __init__(self, timeout: float) -> None:
        self.set_timeout(timeout)
        #: the address the stream is bound to (None before the first accepted packet)
        self.source: Optional[Any] = None
        self._t_last = -math.inf
        #: packets refused because another sender is bound
        self.foreign_packets = 0
        #: the last address refused
        self.foreign_source: Optional[Any] = None
        #: times the lock moved to another address after the bound one went stale
        self.source_changes = 0

    def set_timeout(self, timeout: float) -> None:
        """Keep to the bound sender until it is silent for ``timeout`` s (ValueError if bad)."""
        self.timeout = require_positive('timeout', timeout)

    def admits(self, address: Any, now: float) -> bool:
        """Return True if a packet from ``address`` at ``now`` may be used (else count it)."""
        if address == self.source or now - self._t_last >= self.timeout:
            return True
        self.foreign_packets += 1
        self.foreign_source = address
        return False

    def rebinds(self, address: Any) -> bool:
        """Return True if accepting a packet from ``address`` moves the lock to it."""
        return address != self.source

    def accepted(self, address: Any, now: float) -> None:
        """Record that a packet from ``address`` (admitted at ``now``) was used."""
        if address != self.source:
            if self.source is not None:
                self.source_changes += 1
            self.source = address
        self._t_last = now
