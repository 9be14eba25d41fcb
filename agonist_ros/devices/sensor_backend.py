"""
The seam between sensor_bridge and a sensor device: ``SensorBackend`` and ``BackendStats``.

A backend delivers samples from its own thread through ``on_sample(sample, receive_time)``
(the glove stream's :class:`~agonist_ros.devices.glove_receiver.GloveReceiver`, a tracker,
...). :class:`ThreadedBackend` is that thread, the callback and the counters every backend
shares. No rclpy.
"""

import abc
from dataclasses import dataclass, field
import math
import threading
import time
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


class ThreadedBackend(SensorBackend):
    """
    A :class:`SensorBackend` whose device is read by :meth:`_run` in a daemon thread.

    :meth:`start` takes the callback (or the constructor's), does nothing while the thread
    runs, calls :meth:`_prepare` (open the device) and starts the thread; :meth:`stop` sets
    ``_stop_event``, which :meth:`_run` watches, joins the thread (not from itself) and calls
    :meth:`_stopped` (close the device). :meth:`_deliver` hands a sample to the callback; an
    exception there is the callback's fault: counted (``callback_errors``, ``last_error``),
    and the thread goes on. :meth:`_stats` fills the counters kept here into a
    :class:`BackendStats`. ``_lock`` guards the counters; ``clock`` stamps samples.
    """

    def __init__(self, on_sample: Optional[OnSample] = None, *,
                 clock: Callable[[], float] = time.monotonic,
                 thread_name: str = 'sensor-rx') -> None:
        self._on_sample = on_sample
        self._clock = clock
        self._thread_name = thread_name
        self._lock = threading.Lock()
        self._stop_event = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._callback_errors = 0
        self._last_error = ''
        #: receive time of the last accepted sample (the subclass sets it), NaN if none
        self._last_sample_time = math.nan

    @abc.abstractmethod
    def _run(self) -> None:
        """Read the device until ``_stop_event`` is set (the backend's thread)."""

    def _prepare(self) -> None:
        """Make the device ready before the thread starts (raise if it cannot be)."""

    def _stopped(self) -> None:
        """Release what :meth:`_prepare` took, once the thread has ended."""

    def start(self, on_sample: Optional[OnSample] = None) -> None:
        """Start the thread; ``on_sample`` overrides the constructor's callback."""
        if on_sample is not None:
            self._on_sample = on_sample
        if self._on_sample is None:
            raise ValueError('on_sample callback is required (constructor or start())')
        if self.running:
            return
        self._prepare()
        self._stop_event.clear()
        self._thread = threading.Thread(target=self._run, name=self._thread_name, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and join it (it watches ``_stop_event``), then release the device."""
        self._stop_event.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        self._thread = None
        self._stopped()

    def close(self) -> None:
        """Stop; idempotent."""
        self.stop()

    def __enter__(self) -> 'ThreadedBackend':
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    @property
    def running(self) -> bool:
        """Return True while the thread runs."""
        thread = self._thread
        return thread is not None and thread.is_alive()

    def _deliver(self, sample: Any, now: float) -> None:
        try:
            self._on_sample(sample, now)
        except Exception as exc:  # the callback's fault: count it, keep the thread going
            with self._lock:
                self._callback_errors += 1
                self._last_error = f'on_sample raised {type(exc).__name__}: {exc}'

    def _stats(self, **fields: Any) -> BackendStats:
        """Return :class:`BackendStats` of ``fields`` and the counters kept here (hold _lock)."""
        return BackendStats(callback_errors=self._callback_errors, last_error=self._last_error,
                            last_sample_time=self._last_sample_time, running=self.running,
                            **fields)
