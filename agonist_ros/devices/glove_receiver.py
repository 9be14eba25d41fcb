"""
Glove stream receiver: a :class:`SensorBackend` reading the UDP socket in its own thread.

Decodes (:mod:`~agonist_ros.devices.glove_wire`), keeps to one sender
(:class:`~agonist_ros.devices.source_lock.SourceLock`), refuses packets with too few
channels, filters by sequence (:class:`~agonist_ros.devices.sequence_filter.SequenceFilter`)
and calls ``on_sample(sample, receive_time)``.
"""

import socket
import time
from typing import Callable, Dict, Optional, Tuple

from agonist_ros.devices.checks import require_int, require_positive
from agonist_ros.devices.glove_wire import decode_packet, KIND_COUNT, MAX_CHANNELS, PacketError
from agonist_ros.devices.sensor_backend import BackendStats, OnSample, ThreadedBackend
from agonist_ros.devices.sequence_filter import SequenceFilter
from agonist_ros.devices.source_lock import SourceLock


class GloveReceiver(ThreadedBackend):
    """
    UDP glove stream receiver: decode, one sender, channel count, sequence, in a thread.

    The socket is bound in the constructor (``port=0`` picks an ephemeral port; see
    :attr:`address`), so bind errors surface at configure time as ``OSError``. Call
    :meth:`start` to begin; :meth:`close` stops the thread (within ``poll_timeout``) and
    closes the socket.

    Per datagram, in this order: a packet from another address than the sender the stream
    is bound to is refused while that sender is live (:class:`SourceLock`, ``source_timeout``)
    and counted as foreign; then it is decoded (a malformed one is counted by kind); one with
    fewer channels than ``min_channels`` (the channel map's need) or, if set, another count
    than ``expected_channels`` is ``count_mismatch``; then the :class:`SequenceFilter`
    decides. The first packet that passes binds the stream to its sender.
    """

    def __init__(self, host: str = '127.0.0.1', port: int = 0,
                 on_sample: Optional[OnSample] = None, *,
                 expected_channels: Optional[int] = None, min_channels: int = 1,
                 source_timeout: float = 1.0, poll_timeout: float = 0.05,
                 clock: Callable[[], float] = time.monotonic,
                 sequence_filter: Optional[SequenceFilter] = None) -> None:
        port = require_int('port', port, 0, 65535)
        poll_timeout = require_positive('poll_timeout', poll_timeout)
        if expected_channels is not None:
            expected_channels = require_int('expected_channels', expected_channels, 1,
                                            MAX_CHANNELS)
        self._expected = expected_channels
        self._min_channels = require_int('min_channels', min_channels, 1, MAX_CHANNELS)
        self._source = SourceLock(source_timeout)
        self._filter = sequence_filter or SequenceFilter()
        self._received = 0
        self._malformed = 0
        self._by_kind: Dict[str, int] = {}
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise OSError(exc.errno, f'cannot bind UDP {host}:{port}: {exc.strerror}') from exc
        self._sock.settimeout(poll_timeout)
        super().__init__(on_sample, clock=clock, thread_name=f'glove-rx {self.address}')

    def set_source_timeout(self, timeout: float) -> None:
        """Keep to the bound sender until it is silent for ``timeout`` s (ValueError if bad)."""
        self._source.set_timeout(timeout)

    @property
    def address(self) -> Tuple[str, int]:
        """Bound (host, port)."""
        return self._sock.getsockname()[:2]

    def _prepare(self) -> None:
        if self._sock.fileno() < 0:
            raise RuntimeError('receiver is closed')

    def close(self) -> None:
        """Stop (within about ``poll_timeout``) and close the socket (idempotent)."""
        self.stop()
        self._sock.close()

    def stats(self) -> BackendStats:
        """Counters snapshot."""
        f, src = self._filter, self._source
        with self._lock:
            return self._stats(
                received=self._received, accepted=f.accepted, malformed=self._malformed,
                malformed_by_kind=dict(self._by_kind), duplicates=f.duplicates,
                out_of_order=f.out_of_order, lost=f.lost, restarts=f.restarts,
                source=_address_text(src.source), foreign_packets=src.foreign_packets,
                foreign_source=_address_text(src.foreign_source),
                source_changes=src.source_changes)

    def _count_malformed(self, kind: str, detail: str, received: bool = False) -> None:
        with self._lock:
            self._received += received
            self._malformed += 1
            self._by_kind[kind] = self._by_kind.get(kind, 0) + 1
            self._last_error = detail

    def _run(self) -> None:
        source = self._source
        while not self._stop_event.is_set():
            try:
                data, address = self._sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError as exc:  # socket closed under us, or a network error
                if self._stop_event.is_set() or self._sock.fileno() < 0:
                    return
                with self._lock:
                    self._last_error = f'recv failed: {exc}'
                self._stop_event.wait(0.05)
                continue
            now = self._clock()
            if not source.admits(address, now):     # another sender is bound and live
                with self._lock:
                    self._received += 1
                continue
            try:
                sample = decode_packet(data)
            except PacketError as exc:
                self._count_malformed(exc.kind, str(exc), received=True)
                continue
            count = len(sample.values)
            if count < self._min_channels or (self._expected is not None
                                              and count != self._expected):
                self._count_malformed(KIND_COUNT, self._count_rule(count), received=True)
                continue
            with self._lock:            # one lock per packet: count, bind, filter, stamp
                self._received += 1
                if source.rebinds(address):
                    self._filter.forget()   # another sender: its own sequence numbers
                verdict = self._filter.accept(sample.sequence, now)
                if verdict.accepted:
                    source.accepted(address, now)
                    self._last_sample_time = now
            if verdict.accepted:
                self._deliver(sample, now)

    def _count_rule(self, count: int) -> str:
        if count < self._min_channels:
            return (f'{count} channels, the channel map needs at least {self._min_channels} '
                    f'(min_channels)')
        return f'{count} channels, expected {self._expected} (expected_channels)'


def _address_text(address: Optional[Tuple[str, int]]) -> str:
    return '' if address is None else f'{address[0]}:{address[1]}'
