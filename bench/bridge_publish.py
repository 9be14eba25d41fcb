"""
Where sensor_bridge publishes: from the receive thread, or handed to the executor.

Three cases, each a glove packet sent over UDP on 127.0.0.1 -> ``/joint_states`` received by
a subscriber in a separate process (``time.monotonic`` on both sides, one host):

* ``floor``: a bare relay (a thread reading a UDP socket publishes a JointState),
* ``receive_thread``: sensor_bridge as shipped (decode, filters, map, publish in the
  receive thread),
* ``executor``: sensor_bridge with ``publish_from: executor`` (guard-condition hand-off).

Run: ``.venv/bin/python bench/bridge_publish.py [--rate 100 500] [--count 1000]``.
"""

import argparse
import socket
import subprocess
import sys
import threading
import time

import benchlib
import numpy as np
import rclpy

SUBSCRIBER = """
import sys, time, rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
n = int(sys.argv[1])
rclpy.init()
node = Node('bench_bridge_subscriber')
times = []
node.create_subscription(JointState, '/joint_states', lambda m: times.append(time.monotonic()),
                         QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
print('ready', flush=True)
deadline = time.monotonic() + 60.0
while len(times) < n and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.1)
print(' '.join(repr(t) for t in times), flush=True)
"""


def _floor_source(joints):
    """Return the bare relay: (node, send one packet, close)."""
    from agonist_ros.nodes import common
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    n_joints = len(joints)
    node = Node('bench_floor')
    pub = node.create_publisher(JointState, '/joint_states', common.SENSOR_QOS)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(('127.0.0.1', 0))
    sock.settimeout(0.05)
    halt = threading.Event()

    def relay():
        while not halt.is_set():
            try:
                sock.recvfrom(65535)
            except socket.timeout:
                continue
            pub.publish(JointState(name=joints, position=[0.0] * n_joints))

    threading.Thread(target=relay, daemon=True).start()
    target = sock.getsockname()
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    payload = bytes(20 + 4 * n_joints)
    return node, lambda: out.sendto(payload, target), halt.set


def _bridge_source(case, joints):
    """Return sensor_bridge publishing from ``case``: (node, send, close)."""
    from agonist_ros.nodes.sensor_bridge import SensorBridgeNode
    from agonist_ros.sim.emulators import GloveEmulator
    from rclpy.parameter import Parameter

    node = SensorBridgeNode(parameter_overrides=[
        Parameter('joints', value=joints), Parameter('glove.port', value=0),
        Parameter('publish_from', value=case), Parameter('stale_timeout', value=10.0),
        Parameter('jump_guard.max_step', value=0.0)])
    host, port = node.address.rsplit(':', 1)
    sender = GloveEmulator(host, int(port), len(joints))

    def close():
        node.close()
        sender.close()
    return node, lambda: sender.send_angles([0.0] * len(joints)), close


def _send_and_receive(node, send, rate, count):
    """Start the subscriber process, wait for it, send; return (send times, receive times)."""
    proc = subprocess.Popen([sys.executable, '-c', SUBSCRIBER, str(count)],
                            stdout=subprocess.PIPE, text=True)
    try:
        if proc.stdout.readline().strip() != 'ready':
            raise RuntimeError('subscriber did not start')
        deadline = time.monotonic() + 20.0
        while node.count_subscribers('/joint_states') == 0:
            if time.monotonic() > deadline:
                raise RuntimeError('subscriber not discovered')
            time.sleep(0.01)
        time.sleep(0.5)
        sends = benchlib.pace(lambda k: send(), rate, count)
        return sends, [float(t) for t in proc.stdout.readline().split()]
    finally:
        proc.kill()
        proc.wait()


def run_case(case, rate, count, n_joints):
    """Return latencies (s) of one case, or raise RuntimeError."""
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    executor = SingleThreadedExecutor()
    joints = [f'j{i}' for i in range(n_joints)]
    if case == 'floor':
        node, send, close = _floor_source(joints)
    else:
        node, send, close = _bridge_source(case, joints)
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()
    try:
        sends, received = _send_and_receive(node, send, rate, count)
    finally:
        executor.shutdown()
        close()
        node.destroy_node()
        rclpy.try_shutdown()
    return np.array(received) - np.array(sends[:len(received)])


def main(argv=None):
    """Run every case at every rate in a fresh process each and print a table."""
    parser = argparse.ArgumentParser(description=__doc__.strip().split('\n')[0])
    parser.add_argument('--rate', type=float, nargs='+', default=[100.0, 500.0])
    parser.add_argument('--count', type=int, default=1000)
    parser.add_argument('--joints', type=int, default=1)
    parser.add_argument('--case', choices=('floor', 'receive_thread', 'executor'))
    args = parser.parse_args(argv)
    benchlib.isolate_ros_graph()
    if args.case:   # child: one case, print the numbers
        benchlib.use_checkout()
        for rate in args.rate:
            lat = run_case(args.case, rate, args.count, args.joints) * 1e6
            print(f'| {args.case} | {rate:g} | {args.joints} | {len(lat)}/{args.count} | '
                  f'{np.percentile(lat, 50):.0f} | {np.percentile(lat, 99):.0f} | '
                  f'{lat.max():.0f} |', flush=True)
        return 0
    print('| case | rate Hz | joints | received | p50 us | p99 us | max us |')
    print('|---|---|---|---|---|---|---|')
    for rate in args.rate:
        for case in ('floor', 'receive_thread', 'executor'):
            subprocess.run([sys.executable, __file__, '--case', case, '--rate', str(rate),
                            '--count', str(args.count), '--joints', str(args.joints)],
                           check=False, stderr=subprocess.DEVNULL)
    return 0


if __name__ == '__main__':
    sys.exit(main())
