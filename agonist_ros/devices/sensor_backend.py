"""
The seam between sensor_bridge and a sensor device: ``SensorBackend`` and ``BackendStats``.

A backend delivers samples from its own thread through ``on_sample(sample, receive_time)``
(the glove stream's :class:`~agonist_ros.devices.glove_receiver.GloveReceiver`, a tracker,
...). No rclpy.
"""

import abc
from dataclasses import dataclass, field
import math
from typing import Any, Callable, Dict, Optional

#: ``on_sample(sample, receive_time)``; the sample type is the backend's (GloveSample here)
OnSample = Callable[[Any, float], None]


@dataclass(frozen=True)
class BackendStats:
    """Counters of a :class:`SensorBackend` (a snapshot)."""

    received: int = 0
    accepted: int = 0
    malformed: int = 0
    malformed_by_kind: Dict[str, int] = field(default_factory=dict)
    duplicates: int = 0
    out_of_order: int = 0
    lost: int = 0
    restarts: int = 0
    callback_errors: int = 0
    last_error: str = ''
    #: receive time (backend clock) of the last accepted sample, NaN if none
    last_sample_time: float = math.nan
    running: bool = False
    #: the sender the stream is bound to (``host:port``; '' if none or not applicable)
    source: str = ''
    #: samples refused because they came from another sender than ``source``
    foreign_packets: int = 0
    #: the last such sender ('' if none)
    foreign_source: str = ''
    #: times the stream was bound to another sender after the bound one went stale
    source_changes: int = 0


class SensorBackend(abc.ABC):
    """
    A device that delivers samples from its own thread: glove stream, tracker, ...

    ``on_sample(sample, receive_time)`` is called from the backend's thread; it must be quick
    and thread-safe (e.g. store the latest sample under a lock).
    """

    @abc.abstractmethod
    def start(self, on_sample: Optional[OnSample] = None) -> None:
        """Start delivering samples."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop delivering samples and join the thread (prompt, bounded)."""

    @abc.abstractmethod
    def stats(self) -> BackendStats:
        """Counters snapshot."""
