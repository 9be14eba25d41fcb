"""
glove_exporter: send the glove stream of docs/sensor_stream.md from the glove PC.

It reads joint-sensor samples from a source and sends each as one UDP datagram to
sensor_bridge (``glove.host:glove.port`` there), with a sequence number that grows by one per
packet and the time of this PC's monotonic clock. Sources:

* ``--csv FILE``: a recorded session (docs/sensor_stream.md, "Recorded sessions") replayed at
  its recorded pace (``--speed``, ``--loop``), for trying the graph without the glove;
* ``--source shapehand``: the glove itself, through the vendor SDK. The SDK's reading loop
  goes into :class:`ShapeHandSource` (this package does not ship the SDK): open the device,
  then for every frame yield ``(time.monotonic(), [one value per channel, in --unit])`` in the
  channel order the lab's ``map.<joint>.channel`` parameters expect.

A sample with a non-finite value is not sent (the stream carries finite values only); it
is counted and the count is printed at the end. Needs Python 3 with numpy (and this
package) on the glove PC; no ROS.
"""

import abc
import argparse
import math
import sys
import time
from typing import Dict, Iterator, Optional, Sequence, Tuple

from agonist_ros.devices.glove_replay import load_recording, Recording, RecordingError
from agonist_ros.devices.glove_sender import GloveSender
from agonist_ros.devices.glove_wire import SEQ_MOD, UNIT_CODES

Sample = Tuple[float, Sequence[float]]

EXAMPLES = """\
Examples:
  glove_exporter --csv session.csv --host 192.168.1.20 --port 50000
  glove_exporter --csv session.csv --speed 2 --loop          # to 127.0.0.1:50000
  glove_exporter --source shapehand --host 192.168.1.20      # once ShapeHandSource is filled in
"""


class GloveSource(abc.ABC):
    """Where samples come from: ``channels`` values per sample in ``unit``."""

    channels: int
    unit: str

    @abc.abstractmethod
    def samples(self) -> Iterator[Sample]:
        """Yield ``(device_time, values)`` as the samples arrive (blocking between them)."""


class CsvReplaySource(GloveSource):
    """A recorded session at its recorded pace; device time = this PC's monotonic clock."""

    def __init__(self, recording: Recording, speed: float = 1.0, loop: bool = False) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f'--speed must be > 0, got {speed}')
        self.recording = recording
        self.channels = len(recording.channels)
        self.unit = recording.unit
        self.speed = speed
        self.loop = loop

    def samples(self) -> Iterator[Sample]:
        """Yield the recording's values at their recorded spacing (times ``speed``)."""
        rec = self.recording
        gap = rec.duration / (len(rec.times) - 1) if len(rec.times) > 1 else 0.01
        start = time.monotonic()
        while True:
            for t, values in zip(rec.times, rec.values):
                delay = start + (t - rec.times[0]) / self.speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                yield time.monotonic(), values
            if not self.loop:
                return
            start += (rec.duration + gap) / self.speed


class ShapeHandSource(GloveSource):
    """
    The ShapeHand glove through its vendor SDK: the place where the SDK's reading loop goes.

    Fill in :meth:`__init__` (open the SDK, read the number of channels and their unit) and
    :meth:`samples` (the SDK's frame loop). Each frame must become one ``(device_time,
    values)`` pair: ``time.monotonic()`` when the frame was read, and the bend values in
    ``self.unit`` in a fixed channel order (the order the lab's ``map.<joint>.channel``
    parameters of sensor_bridge refer to). Yield as fast as the SDK delivers frames; do not
    yield a frame twice (a repeated frame is a new sequence number to sensor_bridge).
    """

    def __init__(self, unit: str = 'rad') -> None:
        raise NotImplementedError(
            'the ShapeHand SDK is not part of agonist_ros: fill in ShapeHandSource in '
            'agonist_ros/tools/glove_exporter.py with the reading loop of the SDK (see its '
            'docstring and docs/sensor_stream.md, "The exporter"), or use --csv')

    def samples(self) -> Iterator[Sample]:
        """Yield one ``(device_time, values)`` per SDK frame."""
        raise NotImplementedError


def export(source: GloveSource, sender: GloveSender, counts: Dict[str, int],
           start_sequence: int = 0, log=print) -> None:
    """Send every sample of ``source``, counting ``sent`` and ``skipped`` (non-finite)."""
    seq = start_sequence % SEQ_MOD
    for device_time, values in source.samples():
        if not all(math.isfinite(v) for v in values):
            counts['skipped'] += 1
            if counts['skipped'] == 1 or counts['skipped'] % 100 == 0:
                log(f'glove_exporter: sample with a non-finite value not sent '
                    f'({counts["skipped"]} so far)')
            continue
        sender.send(seq, device_time, values, source.unit)
        seq = (seq + 1) % SEQ_MOD
        counts['sent'] += 1


def _arguments(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog='glove_exporter', description=__doc__.strip(),
                                epilog=EXAMPLES,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument('--csv', metavar='FILE', help='replay a recorded session (.csv or a '
                     'rosbag2 directory of /joint_states)')
    src.add_argument('--source', choices=['shapehand'], help='read the glove (the SDK loop '
                     'in ShapeHandSource)')
    p.add_argument('--host', default='127.0.0.1', help='address of sensor_bridge '
                   '(default 127.0.0.1)')
    p.add_argument('--port', type=int, default=50000, help='its glove.port (default 50000)')
    p.add_argument('--speed', type=float, default=1.0, help='replay speed (default 1)')
    p.add_argument('--loop', action='store_true', help='replay the session again and again')
    p.add_argument('--unit', choices=sorted(UNIT_CODES), default='rad',
                   help='unit of the values of the shapehand source (default rad)')
    return p.parse_args(list(sys.argv[1:] if argv is None else argv))


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the exporter until the source ends or Ctrl-C (exit 0; 2 on a bad source)."""
    opts = _arguments(argv)
    try:
        if opts.csv:
            source: GloveSource = CsvReplaySource(load_recording(opts.csv), opts.speed,
                                                  opts.loop)
        else:
            source = ShapeHandSource(opts.unit)
        sender = GloveSender(opts.host, opts.port)
    except (RecordingError, ValueError, NotImplementedError, OSError) as exc:
        print(f'glove_exporter: {exc}', file=sys.stderr)
        return 2
    print(f'glove_exporter: {source.channels} channels ({source.unit}) to '
          f'{opts.host}:{opts.port}', flush=True)
    counts = {'sent': 0, 'skipped': 0}
    try:
        export(source, sender, counts)
    except KeyboardInterrupt:
        pass
    finally:
        sender.close()
    print(f'glove_exporter: sent {counts["sent"]} packets, {counts["skipped"]} samples not '
          'sent (non-finite)', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
