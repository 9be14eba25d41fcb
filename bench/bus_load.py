"""
CAN bus load of the raw and the canopen layouts, for docs/benchmarks.md (section bus_load).

For each config (one_dof, index_finger, squse_hand) and layout, the real driver side
(``ValveBus`` / ``CanopenValveBus``) talks to the real device side (``RegulatorEmulator`` /
``CanopenRegulatorEmulator``) on a python-can ``virtual`` bus, and an independent listener
counts and keeps every frame:

* setpoint frames per command cycle and feedback frames per feedback cycle (raw feedback
  frames / TPDOs): ``--cycles`` times ``send`` and ``send_feedback`` with random pressures in
  [0, 0.2] MPa, one pair every ~5 ms;
* periodic frames (heartbeats of the PC, which go out with the setpoints at most every 20 ms,
  and of every module) per second over the same run.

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
import can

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


def measure(config, protocol, cycles):
    """Frames and bits per command cycle, per feedback cycle and per second (periodic)."""
    benchlib.use_checkout()
    from agonist_ros.core.params import config_path, load_parameters
    from agonist_ros.devices.can_bus import ValveBus
    from agonist_ros.devices.can_codec import RawLayout
    from agonist_ros.devices.canopen_layout import CanopenLayout
    from agonist_ros.devices.canopen_valves import CanopenValveBus
    from agonist_ros.sim.canopen_device import CanopenRegulatorEmulator
    from agonist_ros.sim.emulators import RegulatorEmulator
    n = len(load_parameters(config_path(config), 'valve_driver')['actuators'])
    channel = f'busload-{uuid.uuid4().hex}'
    rec = Recorder(channel)
    if protocol == 'raw':
        layout = RawLayout()
        emu = RegulatorEmulator({'interface': 'virtual', 'channel': channel}, layout, n)
        bus = ValveBus(layout, n, 'virtual', channel)
        bus.open()
    else:
        modules = (n + 7) // 8
        # generous timeouts: a stall of this one process must not trip a watch (the frame
        # counts do not depend on them; heartbeats stay at the default 20 ms)
        layout = CanopenLayout(node_ids=tuple(range(2, 2 + modules)), consumer_timeout=0.5,
                               module_timeout=0.5)
        emu = CanopenRegulatorEmulator({'interface': 'virtual', 'channel': channel}, layout, n)
        bus = CanopenValveBus(layout, n, 'virtual', channel)
        bus.open()
        bus.activate()
        for _ in range(20):       # the modules go operational (the driver sends meanwhile)
            bus.send([0.0] * n)
            time.sleep(0.01)
    if protocol == 'raw':
        cmd_ids = {bus.codec.command_id(k) for k in range(bus.codec.n_frames)}
        fb_ids = {bus.codec.feedback_id(k) for k in range(bus.codec.n_frames)}
    else:
        cmd_ids = {p.cob_id for plan in bus.plans for p in plan.rpdos}
        fb_ids = {p.cob_id for plan in bus.plans for p in plan.tpdos}
    rng = random.Random(1)
    try:
        with rec.lock:         # (no pause here: the modules watch the driver's heartbeat)
            first = len(rec.frames)
        t0 = time.monotonic()
        for _ in range(cycles):   # one command and one feedback cycle every ~5 ms
            bus.send([rng.uniform(0.0, 0.2) for _ in range(n)])
            emu.send_feedback([rng.uniform(0.0, 0.2) for _ in range(n)])
            time.sleep(0.005)
        window = time.monotonic() - t0
        frames = rec.take()[first:]
        if bus.health.value != 'ok':
            raise RuntimeError(f'{config} {protocol}: bus {bus.status().last_error}')
    finally:
        bus.close()
        emu.close()
        rec.close()
    command = [m for m in frames if m.arbitration_id in cmd_ids]
    feedback = [m for m in frames if m.arbitration_id in fb_ids]
    periodic = [m for m in frames if 0x700 <= m.arbitration_id < 0x780]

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
    parser.add_argument('--markdown', action='store_true', help='print the docs table')
    args = parser.parse_args(argv)
    rows = []
    for config in CONFIGS:
        for protocol in ('raw', 'canopen'):
            m = measure(config, protocol, args.cycles)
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
        print(f'\n{args.cycles} cycles per config and layout; {os.cpu_count()} CPUs',
              file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
