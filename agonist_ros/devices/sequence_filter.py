"""
Sequence-number filter of a sample stream: duplicates, reordering, sender restarts (pure).

Used by the glove receiver (u32 sequence numbers of ``docs/sensor_stream.md``); any backend
whose samples carry a u32 sequence can use it the same way.
"""

import enum
import math
from typing import Optional

from agonist_ros.devices.checks import require_int, require_positive
from agonist_ros.devices.glove_wire import SEQ_MOD


class SeqVerdict(enum.Enum):
    """Outcome of :meth:`SequenceFilter.accept`."""

    ACCEPTED = 'accepted'
    RESYNC = 'resync'              # accepted: a sender restart was recognised
    DUPLICATE = 'duplicate'
    OUT_OF_ORDER = 'out_of_order'

    @property
    def accepted(self) -> bool:
        """Return True if the packet should be used."""
        return self in (SeqVerdict.ACCEPTED, SeqVerdict.RESYNC)


class SequenceFilter:
    """
    Keep packets with increasing u32 sequence numbers (modulo 2**32).

    A packet is *newer* if ``(seq - last) mod 2**32`` is in ``[1, 2**31)``: this handles the
    wraparound. Older packets and duplicates are dropped, except when the sender restarted:
    after ``restart_gap`` seconds without an accepted packet any sequence is accepted, and
    ``resync_count`` consecutive packets that follow each other (step ``1..resync_window``)
    are accepted even without a gap.
    """

    def __init__(self, restart_gap: float = 1.0, resync_count: int = 3,
                 resync_window: int = 16) -> None:
        self.restart_gap = require_positive('restart_gap', restart_gap)
        self.resync_count = require_int('resync_count', resync_count, 1)
        self.resync_window = require_int('resync_window', resync_window, 1)
        self.reset()

    def reset(self) -> None:
        """Forget the stream (the next packet is accepted) and zero the counters."""
        self.forget()
        self.accepted = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.lost = 0
        self.restarts = 0

    def forget(self) -> None:
        """Forget the stream (the next packet is accepted), keeping the counters."""
        self._last: Optional[int] = None
        self._t_last = -math.inf
        self._cand: Optional[int] = None
        self._cand_n = 0

    @property
    def last_sequence(self) -> Optional[int]:
        """Sequence number of the last accepted packet."""
        return self._last

    def accept(self, sequence: int, now: float) -> SeqVerdict:
        """Classify a packet with ``sequence`` received at time ``now`` (seconds)."""
        seq = int(sequence) % SEQ_MOD
        if self._last is None:
            return self._take(seq, now, SeqVerdict.ACCEPTED)
        diff = (seq - self._last) % SEQ_MOD
        if 0 < diff < SEQ_MOD // 2:
            self.lost += diff - 1
            return self._take(seq, now, SeqVerdict.ACCEPTED)
        if now - self._t_last >= self.restart_gap:
            self.restarts += 1
            return self._take(seq, now, SeqVerdict.RESYNC)
        # Not newer: a late/duplicated packet, or the first packets of a restarted sender.
        if self._cand is not None and 0 < (seq - self._cand) % SEQ_MOD <= self.resync_window:
            self._cand_n += 1
        else:
            self._cand_n = 1
        self._cand = seq
        if diff != 0 and self._cand_n >= self.resync_count:
            self.restarts += 1
            return self._take(seq, now, SeqVerdict.RESYNC)
        if diff == 0:
            self.duplicates += 1
            return SeqVerdict.DUPLICATE
        self.out_of_order += 1
        return SeqVerdict.OUT_OF_ORDER

    def _take(self, seq: int, now: float, verdict: SeqVerdict) -> SeqVerdict:
        self._last = seq
        self._t_last = now
        self._cand = None
        self._cand_n = 0
        self.accepted += 1
        return verdict
