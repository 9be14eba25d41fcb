"""
CAN bus load of the raw and the canopen layouts, for docs/benchmarks.md (section bus_load).

For each config (one_dof, index_finger, squse_hand) and layout, the real driver side
(``ValveBus`` / ``CanopenValveBus``) talks to the real device side (``RegulatorEmulator`` /
``CanopenRegulatorEmulator``) on a python-can ``virtual`` bus, and an independent listener
counts and keeps every frame:

* setpoint frames per command cycle (``send`` called ``--cycles`` times with random setpoints
  in [0, 0.2] MPa) and feedback frames per feedback cycle (raw feedback frames / TPDOs);
* periodic frames (heartbeats of the PC and of every module) counted over ``--window`` s.

Frames per second at ``rate_hz`` = setpoint frames per cycle x rate_hz + feedback frames per
cycle x the feedback rate (plant_sim's 100 Hz raw feedback; the modules' TPDO event timer,
10 ms) + periodic frames per second. Each frame's length on the wire is computed bit by bit:
SOF to CRC with the CRC-15 and every stuff bit the frame's own content needs, plus CRC and
ACK delimiters, ACK slot, end of frame and the 3-bit intermission; ``worst`` uses the largest
possible number of stuff bits instead. Load = bits per second / bit rate.
"""

import argparse
import os
import random
import sys
import threading
import time
import uuid

import benchlib

benchlib.use_checkout()

from agonist_ros.core.params import config_path, load_parameters  # noqa: E402
from agonist_ros.devices.can_valves import RawLayout, ValveBus  # noqa: E402
from agonist_ros.devices.canopen_layout import CanopenLayout  # noqa: E402
from agonist_ros.devices.canopen_valves import CanopenValveBus  # noqa: E402
from agonist_ros.sim.canopen_device import CanopenRegulatorEmulator  # noqa: E402
from agonist_ros.sim.emulators import RegulatorEmulator  # noqa: E402
import can  # noqa: E402

CONFIGS = ('one_dof', 'index_finger', 'squse_hand')
RATES = (100, 200, 500)
BITRATES = (1_000_000, 500_000)
FEEDBACK_HZ = 100.0       # plant_sim feedback_rate_hz; canopen.feedback_period 0.01 s
#: bits after the CRC sequence: CRC delimiter, ACK slot, ACK delimiter, EOF (7), IFS (3)
TAIL_BITS = 13


def _crc15(bits):
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return [(crc >> (14 - i)) & 1 for i in range(15)]


def _bits(value, n):
    return [(value >> (n - 1 - i)) & 1 for i in range(n)]


def frame_bits(msg: can.Message) -> int:
    """Return the length in bits of a classic CAN data frame with its stuff bits."""
    data = bytes(msg.data)
    if msg.is_extended_id:
        head = ([0] + _bits(msg.arbitration_id >> 18, 11) + [1, 1]
                + _bits(msg.arbitration_id & 0x3FFFF, 18) + [0, 0, 0])
    else:
        head = [0] + _bits(msg.arbitration_id, 11) + [0, 0, 0]
    body = head + _bits(len(data), 4) + [b for byte in data for b in _bits(byte, 8)]
    body += _crc15(body)
    stuffed, run, last = 0, 0, None
    for b in body:
        if b == last:
            run += 1
        else:
            run, last = 1, b
        if run == 5:            # a stuff bit of the other level follows (and starts a run)
            stuffed += 1
            run, last = 1, 1 - b
    return len(body) + stuffed + TAIL_BITS


def worst_bits(msg: can.Message) -> int:
    """Return the longest a frame of this DLC and ID type can be (most stuff bits)."""
    n = len(msg.data)
    stuffable = (54 if msg.is_extended_id else 34) + 8 * n
    return stuffable + (stuffable - 1) // 4 + TAIL_BITS


class Recorder(can.Listener):
    """Every frame on the bus (python-can Notifier thread)."""

    def __init__(self, channel):
        self.bus = can.Bus(interface='virtual', channel=channel)
        self.frames = []
        self.lock = threading.Lock()
        self.notifier = can.Notifier(self.bus, [self], timeout=0.05)

    def on_message_received(self, msg):
        with self.lock:
            self.frames.append(msg)

    def take(self):
        time.sleep(0.05)   # the last frames reach the listener
        with self.lock:
            out, self.frames = self.frames, []
        return out

    def close(self):
        self.notifier.stop()
        self.bus.shutdown()


def _actuators(config):
    return list(load_parameters(config_path(config), 'valve_driver')['actuators'])


def measure(config, protocol, cycles, window):
    """Frames and bits per command cycle, per feedback cycle and per second (periodic)."""
    n = len(_actuators(config))
    channel = f'busload-{uuid.uuid4().hex}'
    rec = Recorder(channel)
    if protocol == 'raw':
        layout = RawLayout()
        emu = RegulatorEmulator({'interface': 'virtual', 'channel': channel}, layout, n)
        bus = ValveBus(layout, n, 'virtual', channel)
        bus.open()
    else:
        modules = (n + 7) // 8
        layout = CanopenLayout(node_ids=tuple(range(2, 2 + modules)))
        emu = CanopenRegulatorEmulator({'interface': 'virtual', 'channel': channel}, layout, n)
        bus = CanopenValveBus(layout, n, 'virtual', channel)
        bus.open()
        bus.activate()
        time.sleep(0.2)
    rng = random.Random(1)
    try:
        rec.take()
        for _ in range(cycles):
            bus.send([rng.uniform(0.0, 0.2) for _ in range(n)])
        command = [m for m in rec.take() if not 0x700 <= m.arbitration_id < 0x780]
        for _ in range(cycles):
            emu.send_feedback([rng.uniform(0.0, 0.2) for _ in range(n)])
        feedback = [m for m in rec.take() if not 0x700 <= m.arbitration_id < 0x780]
        periodic = []
        if protocol == 'canopen':
            t0 = time.monotonic()
            time.sleep(window)
            periodic = [m for m in rec.take() if 0x700 <= m.arbitration_id < 0x780]
            window = time.monotonic() - t0
    finally:
        bus.close()
        emu.close()
        rec.close()

    def per(frames, k):
        return (len(frames) / k, sum(frame_bits(m) for m in frames) / k,
                sum(worst_bits(m) for m in frames) / k)
    return {'n': n, 'command': per(command, cycles), 'feedback': per(feedback, cycles),
            'periodic': per(periodic, window) if periodic else (0.0, 0.0, 0.0)}


def main(argv=None) -> int:
    """Run the bus-load bench (``--help``)."""
    parser = argparse.ArgumentParser(description=__doc__.strip().split('\n')[0],
                                     epilog=__doc__.split('\n\n', 1)[1])
    parser.add_argument('--cycles', type=int, default=200, help='command and feedback '
                        'cycles counted per config and layout (default 200)')
    parser.add_argument('--window', type=float, default=1.0, help='s over which the periodic '
                        'frames (heartbeats) are counted (default 1.0)')
    parser.add_argument('--markdown', action='store_true', help='print the docs table')
    args = parser.parse_args(argv)
    rows = []
    for config in CONFIGS:
        for protocol in ('raw', 'canopen'):
            m = measure(config, protocol, args.cycles, args.window)
            for rate in RATES:
                fps = (m['command'][0] * rate + m['feedback'][0] * FEEDBACK_HZ
                       + m['periodic'][0])
                bps = (m['command'][1] * rate + m['feedback'][1] * FEEDBACK_HZ
                       + m['periodic'][1])
                worst = (m['command'][2] * rate + m['feedback'][2] * FEEDBACK_HZ
                         + m['periodic'][2])
                rows.append((config, m['n'], protocol, rate, m['command'][0], fps, bps, worst))
    head = ('| config | actuators | layout | rate_hz | setpoint frames / cycle | frames/s | '
            'load 1 Mbit/s | worst 1 Mbit/s | load 500 kbit/s | worst 500 kbit/s |')
    print(head)
    print('|' + '---|' * 10)
    for config, n, protocol, rate, per_cycle, fps, bps, worst in rows:
        loads = ' | '.join(f'{100 * b / br:.1f} %' for br in BITRATES for b in (bps, worst))
        print(f'| {config} | {n} | {protocol} | {rate} | {per_cycle:g} | {fps:.0f} | {loads} |')
    if not args.markdown:
        print(f'\n{args.cycles} cycles per config and layout; periodic frames over '
              f'{args.window} s; {os.cpu_count()} CPUs', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
