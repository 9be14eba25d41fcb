"""
How long a publishing rclpy process stops when a peer dies with ``kill -9``, per DDS transport.

The valve driver publishes from its executor thread, and rclpy holds the GIL in
``Publisher.publish`` while ``rcl_publish`` runs, so a publish that waits in the middleware
stops every Python thread of the process: the watchdog, the heartbeat watch, the CAN send.
Fast DDS's shared-memory transport can wait there: opening (or regenerating) a port whose
listener does not answer its health check sleeps in steps of ``healthy_check_timeout_ms``/3
(333 ms) up to ``healthy_check_timeout_ms`` (1 s). With ``ROS_AUTOMATIC_DISCOVERY_RANGE=
LOCALHOST`` rmw_fastrtps always adds the shared-memory transport; with the ``SUBNET`` range,
``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` leaves it out.

A stand-in of the driver's traffic (no package code: the middleware is what is measured)
publishes two 25-value Float64MultiArray topics at 100 Hz from its executor and records how
long each ``publish()`` took and the longest stop of a pure-Python thread beside it. Peers
(stand-ins of the controller) subscribe to both and publish at 200 Hz; each cycle ends every
peer and starts it again at once, as the fault suite does. Modes, all in this run:

* ``localhost-sigint``: localhost range, peers end with SIGINT (the baseline: no dead port);
* ``localhost-kill``: localhost range (shared memory and UDP), peers killed with ``kill -9``;
* ``udp-kill``: subnet range with UDPv4 only, peers killed with ``kill -9``.

    .venv/bin/python bench/dds_pause.py --cycles 30 --peers 3 --markdown
"""

import argparse
import bisect
import json
import os
import signal
import subprocess
import sys
import threading
import time

import benchlib

MODES = {
    'localhost-sigint': ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}, signal.SIGINT),
    'localhost-kill': ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}, signal.SIGKILL),
    'udp-kill': ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
                  'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'}, signal.SIGKILL),
}
SLOW = 0.05   # a publish() or a thread stop longer than this is counted (s)
_EMIT = threading.Lock()


def _emit(**record) -> None:
    """Write one JSON line (whole: the publisher's threads write concurrently)."""
    with _EMIT:
        sys.stdout.write(json.dumps(record) + '\n')
        sys.stdout.flush()


def _records(stream) -> list:
    """Read the publisher's JSON lines until it ends (a torn line is skipped)."""
    out = []
    for line in stream:
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out


def run_publisher() -> None:
    """Stand in for the driver: one JSON line per slow publish or thread stop."""
    import rclpy
    from std_msgs.msg import Float64MultiArray

    def ticker() -> None:
        last = time.monotonic()
        while True:
            time.sleep(0.002)
            now = time.monotonic()
            if now - last > SLOW:
                _emit(stop=now - last, t=time.time())
            last = now

    rclpy.init()
    node = rclpy.create_node('dds_pause_publisher')
    pubs = [node.create_publisher(Float64MultiArray, name, 10)
            for name in ('/dds_pause/states', '/dds_pause/applied')]
    node.create_subscription(Float64MultiArray, '/dds_pause/commands', lambda m: None, 10)
    msg = Float64MultiArray(data=[0.1] * 25)

    def tick() -> None:
        for pub in pubs:
            t0 = time.monotonic()
            pub.publish(msg)
            took = time.monotonic() - t0
            if took > SLOW:
                _emit(publish=took, t=time.time())

    node.create_timer(0.01, tick)
    node.create_timer(0.25, lambda: _emit(matched=pubs[0].get_subscription_count(),
                                          t=time.time()))
    threading.Thread(target=ticker, daemon=True).start()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass


def run_peer() -> None:
    """Stand in for the controller: subscribe to both topics, publish at 200 Hz."""
    import rclpy
    from std_msgs.msg import Float64MultiArray
    rclpy.init()
    node = rclpy.create_node('dds_pause_peer')
    for name in ('/dds_pause/states', '/dds_pause/applied'):
        node.create_subscription(Float64MultiArray, name, lambda m: None, 10)
    pub = node.create_publisher(Float64MultiArray, '/dds_pause/commands', 10)
    msg = Float64MultiArray(data=[0.1] * 25)
    node.create_timer(0.005, lambda: pub.publish(msg))
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass


def _start(role: str, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, os.path.abspath(__file__), '--role', role],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)


def _end(proc: subprocess.Popen, sig: int) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(5.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def run_mode(mode: str, cycles: int, peers: int, up: float, domain: int) -> dict:
    """Run ``cycles`` end-and-restart cycles of ``peers`` peers; return what was measured."""
    extra, sig = MODES[mode]
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    env.pop('FASTDDS_BUILTIN_TRANSPORTS', None)
    env.update(extra)
    pub = _start('publisher', env)
    events = []
    reader = threading.Thread(target=lambda: events.extend(_records(pub.stdout)), daemon=True)
    reader.start()
    time.sleep(2.0)
    ends = []
    group = [_start('peer', env) for _ in range(peers)]
    try:
        for k in range(cycles):
            time.sleep(up)
            ends.append(time.time())
            for proc in group:
                _end(proc, sig)
            group = [_start('peer', env) for _ in range(peers)]
            print(f'  {mode}: cycle {k + 1}/{cycles}', file=sys.stderr, end='\r')
        time.sleep(up)
    finally:
        for proc in group:
            _end(proc, signal.SIGKILL)
        _end(pub, signal.SIGINT)
        reader.join(2.0)
    print(file=sys.stderr)
    publishes = [e['publish'] for e in events if 'publish' in e]
    stops = [e['stop'] for e in events if 'stop' in e]
    matched = [max((e['matched'] for e in events if 'matched' in e and t - 0.5 <= e['t'] <= t),
                   default=0) for t in ends]
    # the cycle of an event: the last end before it (before the first end: the first cycle)
    hit = {max(0, bisect.bisect_right(ends, e['t']) - 1)
           for e in events if 'publish' in e or 'stop' in e}
    return {'mode': mode, 'cycles': cycles, 'peers': peers, 'ends': cycles * peers,
            'slow_publishes': len(publishes), 'max_publish_s': max(publishes, default=0.0),
            'stops': len(stops), 'max_stop_s': max(stops, default=0.0),
            'cycles_with_a_stop': len(hit),
            'cycles_matched': sum(m >= peers for m in matched),
            'publishes': sorted(publishes, reverse=True)[:8]}


def markdown(rows: list) -> str:
    """Return the table of docs/benchmarks.md."""
    lines = ['| mode | peer ends | cycles with every peer matched | cycles with a stop > 50 ms '
             '| publish() > 50 ms | longest publish() | longest stop of a Python thread |',
             '|---|---|---|---|---|---|---|']
    for r in rows:
        lines.append(f"| {r['mode']} | {r['ends']} ({r['cycles']} cycles of {r['peers']}) | "
                     f"{r['cycles_matched']} | "
                     f"{r['cycles_with_a_stop']} | {r['slow_publishes']} | "
                     f"{r['max_publish_s']:.3f} s | {r['max_stop_s']:.3f} s |")
    return '\n'.join(lines)


def main(argv=None) -> int:
    """Run the modes (or one role, for the child processes) and print the results."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split('\n\n', 1)[1])
    parser.add_argument('--cycles', type=int, default=30, help='end-and-restart cycles per '
                        'mode (default 30; 4-12 s each on a 2-core machine: the peers '
                        'start, run --up s, end)')
    parser.add_argument('--peers', type=int, default=3, help='peers ended per cycle '
                        '(default 3)')
    parser.add_argument('--up', type=float, default=3.0, help='seconds the peers run per '
                        'cycle (default 3: started, matched and publishing)')
    parser.add_argument('--modes', default=','.join(MODES),
                        help=f'comma-separated, of {", ".join(MODES)} (default all)')
    parser.add_argument('--markdown', action='store_true', help='print the table of '
                        'docs/benchmarks.md')
    parser.add_argument('--role', choices=('publisher', 'peer'), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == 'publisher':
        run_publisher()
        return 0
    if args.role == 'peer':
        run_peer()
        return 0
    modes = [m.strip() for m in args.modes.split(',') if m.strip()]
    unknown = [m for m in modes if m not in MODES]
    if unknown or args.cycles < 1 or args.peers < 1:
        parser.error(f'--modes must be of {", ".join(MODES)} (got {unknown}); --cycles and '
                     f'--peers must be >= 1')
    base = int(benchlib.isolate_ros_graph(dict(os.environ))['ROS_DOMAIN_ID'])
    header = benchlib.machine()
    rows = [run_mode(m, args.cycles, args.peers, args.up, (base + i) % 230)
            for i, m in enumerate(modes)]
    print('\n'.join(header))
    if args.markdown:
        print(markdown(rows))
    else:
        for r in rows:
            print(json.dumps(r))
    return 0


if __name__ == '__main__':
    sys.exit(main())
