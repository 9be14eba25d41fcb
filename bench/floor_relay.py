"""
The floor of bench/latency.py: a bare rclpy two-hop relay, one hop per process.

``a``: a thread reading a UDP socket unpacks the glove packet's angles (``struct``, no
checks) and publishes a JointState on ``/joint_states`` from that thread (as sensor_bridge
does); ``b``: subscribes it and publishes a Float64MultiArray of ``--actuators`` values on
``/pressure_commands``; ``c``: subscribes that and sends one CAN frame (id 0x200, the first
value as a little-endian float64) on a ``udp_multicast`` bus with hop limit 0. Same message
types, QoS, QoS-event handlers (none of rclpy's defaults on the hops' own publishers and
subscriptions, as in the nodes) and spin loop (``common.spin_nodes``, executor from
``AGONIST_EXECUTOR``) as the nodes; none of their work (checks, mapping, control law, safety
gate, encoding) and none of their timers.

Run: ``python bench/floor_relay.py a|b|c [options] [--ros-args ...]``.
"""

import argparse
import socket
import struct
import sys
import threading
from typing import Callable

import benchlib
import can
from rclpy.node import Node
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray


def hop_a(node: Node, args) -> Callable[[], None]:
    """Relay UDP -> JointState, published from the receive thread; return the closer."""
    from agonist_ros.devices.glove_wire import HEADER_SIZE
    from agonist_ros.nodes import common
    pub = node.create_publisher(JointState, '/joint_states', common.SENSOR_QOS,
                                event_callbacks=common.publisher_events())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(('127.0.0.1', args.glove_port))
    sock.settimeout(0.05)
    names = [f'j{k}' for k in range(args.joints)]
    fmt = f'<{args.joints}f'
    halt = threading.Event()

    def relay():
        while not halt.is_set():
            try:
                data = sock.recv(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            msg = JointState(name=names, position=list(struct.unpack_from(fmt, data,
                                                                          HEADER_SIZE)))
            msg.header.stamp = node.get_clock().now().to_msg()
            pub.publish(msg)

    thread = threading.Thread(target=relay, daemon=True)
    thread.start()

    def close():
        halt.set()
        thread.join(timeout=1.0)
        sock.close()
    return close


def hop_b(node: Node, args) -> Callable[[], None]:
    """Relay JointState -> Float64MultiArray of ``--actuators`` values (the angles, repeated)."""
    from agonist_ros.nodes import common
    pub = node.create_publisher(Float64MultiArray, '/pressure_commands', common.COMMAND_QOS,
                                event_callbacks=common.publisher_events())
    m = args.actuators

    def on_state(msg):
        pos = list(msg.position)
        pub.publish(common.multiarray((pos * (m // len(pos) + 1))[:m], 'actuators'))

    node.create_subscription(JointState, '/joint_states', on_state, common.SENSOR_QOS,
                             event_callbacks=common.subscription_events())
    return lambda: None


def hop_c(node: Node, args) -> Callable[[], None]:
    """Relay Float64MultiArray -> one CAN frame carrying the first value."""
    from agonist_ros.nodes import common
    bus = can.Bus(interface='udp_multicast', channel=args.group, port=args.can_port,
                  hop_limit=0)

    def on_command(msg):
        bus.send(can.Message(arbitration_id=0x200, is_extended_id=False,
                             data=struct.pack('<d', msg.data[0])))

    node.create_subscription(Float64MultiArray, '/pressure_commands', on_command,
                             common.COMMAND_QOS, event_callbacks=common.subscription_events())
    return bus.shutdown


HOPS = {'a': hop_a, 'b': hop_b, 'c': hop_c}


def main(argv=None) -> int:
    """Run one hop until SIGINT."""
    argv = list(sys.argv if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.strip().split('\n')[0])
    parser.add_argument('hop', choices=sorted(HOPS))
    parser.add_argument('--glove-port', type=int, default=50000, help='a: UDP port')
    parser.add_argument('--joints', type=int, default=1, help='a: angles per packet')
    parser.add_argument('--actuators', type=int, default=2, help='b: values per command')
    parser.add_argument('--group', default='239.74.163.2', help='c: multicast group')
    parser.add_argument('--can-port', type=int, default=43113, help='c: multicast port')
    args = parser.parse_args(remove_ros_args(argv)[1:])
    benchlib.use_checkout()
    from agonist_ros.nodes import common
    common.init(argv)
    node = Node(f'floor_{args.hop}')
    close = HOPS[args.hop](node, args)
    try:
        return common.spin_nodes([node])
    finally:
        close()


if __name__ == '__main__':
    sys.exit(main())
