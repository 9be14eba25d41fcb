"""
Recorded glove sessions (CSV or rosbag2) and a backend that replays one (no rclpy).

* :func:`read_csv` / :func:`read_bag` / :func:`load_recording` read a session into a
  :class:`Recording` (sample times, channel values, unit); errors name the file, the line
  or message and the rule;
* :class:`ReplayBackend`, a :class:`~agonist_ros.devices.sensor_backend.SensorBackend`, plays a
  recording in its own thread at its recorded pace (times ``speed``), delivering
  :class:`~agonist_ros.devices.glove_wire.GloveSample` objects as the glove receiver does,
  so sensor_bridge's channel map, jump guard and staleness apply unchanged.

The CSV format (``docs/sensor_stream.md``, "Recorded sessions"): an optional ``# unit: rad``
or ``# unit: deg`` comment (default rad; other ``#`` lines are comments), a header whose first
column is ``time`` (seconds, non-decreasing) followed by one column per channel, then one row
per sample. A bag holds ``sensor_msgs/msg/JointState`` messages (``/joint_states`` by default,
in rad); its channels are the joints in the order of its first message, times are the
messages' header stamps.
"""

import csv
from dataclasses import dataclass
import math
import os
import pathlib
import time
from typing import Callable, List, Optional, Sequence, Tuple

from agonist_ros.devices.checks import require_positive
from agonist_ros.devices.glove_wire import GloveSample, MAX_CHANNELS, UNIT_CODES
from agonist_ros.devices.sensor_backend import BackendStats, OnSample, ThreadedBackend


class RecordingError(ValueError):
    """A recording that cannot be replayed (the message names the file and the problem)."""


@dataclass(frozen=True)
class Recording:
    """A session: sample times (s), values per sample (one per channel), unit, channel names."""

    times: Tuple[float, ...]
    values: Tuple[Tuple[float, ...], ...]
    unit: str
    channels: Tuple[str, ...]
    source: str

    @property
    def duration(self) -> float:
        """Seconds from the first sample to the last."""
        return self.times[-1] - self.times[0]


def read_csv(path) -> Recording:
    """Read a CSV session (see the module docstring)."""
    unit, header, times, values = 'rad', None, [], []
    try:
        with open(path, newline='', encoding='utf-8') as f:
            for lineno, row in enumerate(csv.reader(f), start=1):
                if not row or not ''.join(row).strip():
                    continue
                if row[0].lstrip().startswith('#'):
                    text = ','.join(row).lstrip('# ').strip()
                    if text.lower().startswith('unit:'):
                        unit = text.split(':', 1)[1].strip()
                        if unit not in UNIT_CODES:
                            raise RecordingError(f'{path}:{lineno}: unit {unit!r}, expected '
                                                 f'one of {sorted(UNIT_CODES)}')
                    continue
                if header is None:
                    header = [c.strip() for c in row]
                    if header[0] != 'time' or len(header) < 2:
                        raise RecordingError(f'{path}:{lineno}: the header must be "time," '
                                             f'then one name per channel, got {header}')
                    if len(header) - 1 > MAX_CHANNELS:
                        raise RecordingError(f'{path}:{lineno}: {len(header) - 1} channels > '
                                             f'{MAX_CHANNELS}')
                    continue
                if len(row) != len(header):
                    raise RecordingError(f'{path}:{lineno}: {len(row)} columns, the header has '
                                         f'{len(header)}')
                try:
                    numbers = [float(c) for c in row]
                except ValueError:
                    raise RecordingError(f'{path}:{lineno}: not a number in {row}') from None
                _check_sample(path, lineno, numbers, times)
                times.append(numbers[0])
                values.append(tuple(numbers[1:]))
    except OSError as exc:
        raise RecordingError(f'cannot read the recording {path}: {exc.strerror}') from None
    if header is None or not times:
        raise RecordingError(f'{path}: no samples (a "time,..." header and rows expected)')
    return Recording(tuple(times), tuple(values), unit, tuple(header[1:]), str(path))


def _check_sample(path, where, numbers: Sequence[float], times: List[float]) -> None:
    bad = [i for i, v in enumerate(numbers) if not math.isfinite(v)]
    if bad:
        raise RecordingError(f'{path}:{where}: non-finite value in column(s) {bad}')
    if times and numbers[0] < times[-1]:
        raise RecordingError(f'{path}:{where}: time {numbers[0]} goes back (previous '
                             f'{times[-1]})')


def read_bag(path, topic: str = '/joint_states') -> Recording:
    """Read the JointState messages of ``topic`` from a rosbag2 directory."""
    from agonist_ros.experiments.bags import read_bag as read
    try:
        messages = read(path, [topic]).get(topic, [])
    except Exception as exc:   # rosbags raises its own types for a broken or foreign bag
        raise RecordingError(f'cannot read the bag {path}: {type(exc).__name__}: {exc}') \
            from None
    if not messages:
        raise RecordingError(f'{path}: no {topic} messages')
    names = tuple(messages[0][1].name)
    times, values = [], []
    for k, (_, msg) in enumerate(messages):
        if tuple(msg.name) != names:
            raise RecordingError(f'{path}: message {k} of {topic} names {list(msg.name)}, the '
                                 f'first named {list(names)}')
        t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        numbers = [t, *(float(v) for v in msg.position)]
        if len(numbers) - 1 != len(names):
            raise RecordingError(f'{path}: message {k} has {len(numbers) - 1} positions for '
                                 f'{len(names)} names')
        _check_sample(path, f'message {k}', numbers, times)
        times.append(t)
        values.append(tuple(numbers[1:]))
    return Recording(tuple(times), tuple(values), 'rad', names, str(path))


def load_recording(path, topic: str = '/joint_states') -> Recording:
    """Read ``path``: a ``.csv`` file, else a rosbag2 directory."""
    p = pathlib.Path(path)
    if p.suffix.lower() == '.csv':
        return read_csv(p)
    if not p.is_dir():
        raise RecordingError(f'recording {path} is neither a .csv file nor a rosbag2 '
                             'directory')
    return read_bag(p, topic)


class ReplayBackend(ThreadedBackend):
    """
    Play a :class:`Recording` as glove samples, in a thread, at its recorded pace.

    Sample ``k`` goes out ``(t_k - t_0) / speed`` s after :meth:`start` with sequence number
    ``k`` and the recorded time as ``device_time``; with ``loop`` the session starts over
    after its last sample (one mean sample period later), else the backend falls silent
    (sensor_bridge then reports the stream stale).
    """

    def __init__(self, recording: Recording, *, speed: float = 1.0, loop: bool = False,
                 clock: Callable[[], float] = time.monotonic,
                 on_sample: Optional[OnSample] = None) -> None:
        self.speed = require_positive('replay.speed', speed, '')
        super().__init__(on_sample, clock=clock, thread_name='replay')
        self.recording = recording
        self.loop = bool(loop)
        self._sent = 0
        self._passes = 0
        n = len(recording.times)
        self._gap = recording.duration / (n - 1) if n > 1 else 0.01

    @property
    def finished(self) -> bool:
        """Return True once a recording without ``loop`` has played to its end."""
        with self._lock:
            return not self.loop and self._passes >= 1

    def stats(self) -> BackendStats:
        """Return the counters: every replayed sample is received and accepted."""
        with self._lock:
            return self._stats(received=self._sent, accepted=self._sent)

    def _run(self) -> None:
        rec, seq = self.recording, 0
        start = self._clock()
        while not self._stop_event.is_set():
            for t, values in zip(rec.times, rec.values):
                due = start + (t - rec.times[0]) / self.speed
                delay = due - self._clock()
                if delay > 0 and self._stop_event.wait(delay):
                    return
                now = self._clock()
                sample = GloveSample(seq, t, rec.unit, values)
                with self._lock:
                    self._sent += 1
                    self._last_sample_time = now
                self._deliver(sample, now)
                seq = (seq + 1) % (1 << 32)
            with self._lock:
                self._passes += 1
            if not self.loop:
                return
            start += (rec.duration + self._gap) / self.speed


def describe(recording: Recording) -> str:
    """Return a one-line summary for logs and diagnostics."""
    return (f'{os.path.basename(recording.source)}: {len(recording.times)} samples of '
            f'{len(recording.channels)} channels over {recording.duration:.3g} s '
            f'({recording.unit})')
