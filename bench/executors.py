"""
Executor choice for ``bringup``: glove packet -> CAN command frame, in the bringup graph.

For each executor (rclpy SingleThreadedExecutor, MultiThreadedExecutor, experimental
EventsExecutor) this builds exactly what ``bringup --sim`` builds (plant_sim, valve_driver,
sensor_bridge, ar_ac_controller in one process on one executor, a private virtual CAN bus, a
free UDP port), with two changes so the bench can play the glove and time the result:

* plant_sim keeps running (its integration thread loads the process as in the demo) but its
  glove stream goes to an unused port; the bench sends the glove packets to sensor_bridge;
* the controller runs ``mode: feedback`` with ``rate_hz: 1.0`` (its fallback timer then
  never fires while samples arrive), so every command is caused by one glove packet.

Each packet puts every joint 0.02 rad above, then below its target (integral gains 0, so
no windup or saturation), so the command it causes differs from the previous one; the valve
driver's resend timer repeats the previous content and is ignored. The graph runs in its
own ROS domain (``ROS_DOMAIN_ID`` 150-229 unless set, localhost discovery).
Latency = packet sent (``time.perf_counter``) -> the last frame of the new command read from
the bus by the bench's own python-can receiver (a cycle is ``n_frames`` frames). A packet
with no new command within ``--timeout`` counts as missed. Reported: p50 / p99 / max, missed,
and the process CPU time per wall second.
"""

import argparse
import os
import platform
import sys
import threading
import time

import benchlib
import can
import numpy as np
import rclpy


def _modules():
    """Import the package from this checkout (the script is run without installing it)."""
    benchlib.use_checkout()
    from agonist_ros.core.params import config_path, load_parameters
    from agonist_ros.devices.glove_sender import GloveSender
    from agonist_ros.nodes import bringup
    return config_path, load_parameters, GloveSender, bringup


def _targets(yaml, joints):
    """Return each joint's configured target (else 0 clamped into its range), rad."""
    return np.array([yaml.get(f'joint.{j}.target', min(max(0.0, yaml.get(
        f'joint.{j}.theta_min', -1.57)), yaml.get(f'joint.{j}.theta_max', 1.57)))
        for j in joints])


class _BringupGraph:
    """The graph of ``bringup --sim`` on one executor, spun in a thread (see the docstring)."""

    def __init__(self, executor_name: str, path: str, joints):
        """Build and start the nodes of ``path`` with the bench's changes on one executor."""
        _, _, _, bringup = _modules()
        self._bringup = bringup
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, args=['bench', '--ros-args', '--params-file', path,
                                           '--log-level', 'warn'])
        plan = bringup.wiring(path, sim=True)
        self.channel = plan['valve_driver']['can.channel']
        self.glove_port = plan['sensor_bridge']['glove.port']
        plan['plant_sim']['glove.port'] = bringup.free_udp_port()     # nobody listens there
        plan['ar_ac_controller'].update({'mode': 'feedback', 'rate_hz': 1.0})
        # P only, measurements alternating around the target: no windup, no saturation, so
        # every packet changes the command
        plan['ar_ac_controller'].update({f'gains.{j}.i': 0.0 for j in joints})
        self.nodes = bringup.create_nodes(plan, context=self.ctx, executor=executor_name)
        self.last_id = 0x200 + self.nodes[0].regulators.codec.n_frames - 1
        self.executor = bringup.EXECUTORS[executor_name](self.ctx)
        self.stop = threading.Event()
        self.spinner = threading.Thread(target=bringup.spin,
                                        args=(self.nodes, self.executor, self.stop), daemon=True)
        self.spinner.start()

    def close(self):
        """Stop spinning, shut the nodes down and the context with them."""
        self.stop.set()
        self.spinner.join(timeout=5.0)
        self._bringup.shutdown_nodes(self.nodes)
        self.executor.shutdown()
        rclpy.try_shutdown(context=self.ctx)


def _new_command_frame(bus, deadline, last_id, previous):
    """
    Wait until ``deadline`` for a command that differs from ``previous``; return its timing.

    Returns ``(time of its last frame or None, frame 0x200 of the newest command seen)``.
    """
    seen_new = False
    while time.perf_counter() < deadline:
        msg = bus.recv(max(0.0, deadline - time.perf_counter()))
        if msg is None:
            break
        if msg.arbitration_id == 0x200 and not seen_new:
            data = bytes(msg.data)
            if data != previous:
                previous, seen_new = data, True
        if seen_new and msg.arbitration_id == last_id:
            return time.perf_counter(), previous
    return None, previous


def _play(bus, sender, targets, last_id, rate_hz, warmup, packets, timeout):
    """Send the packets at ``rate_hz``; return (latencies s, missed, CPU s per wall s)."""
    latencies, missed, previous = [], 0, None
    period = 1.0 / rate_hz
    cpu0, wall0 = time.process_time(), time.perf_counter()
    next_send = time.perf_counter()
    for k in range(warmup + packets):
        while bus.recv(0.0) is not None:       # drop resends queued meanwhile
            pass
        t_send = time.perf_counter()
        sender.send(k, t_send, (targets + 0.02 * (-1) ** k).tolist())
        got, previous = _new_command_frame(bus, t_send + timeout, last_id, previous)
        if k >= warmup:
            if got is None:
                missed += 1
            else:
                latencies.append(got - t_send)
        next_send += period
        time.sleep(max(0.0, next_send - time.perf_counter()))
    cpu = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    return np.array(latencies), missed, cpu


def measure(executor_name: str, config: str, rate_hz: float, packets: int,
            warmup: int, timeout: float):
    """Return (latencies in s, missed, cpu s per wall s) for one executor and config."""
    config_path, load_parameters, GloveSender, _ = _modules()
    path = config_path(config)
    yaml = load_parameters(path)
    joints = list(yaml['joints'])
    graph = _BringupGraph(executor_name, path, joints)
    bus = can.Bus(interface='virtual', channel=graph.channel)
    sender = GloveSender('127.0.0.1', graph.glove_port)
    try:
        time.sleep(0.5)          # nodes up, plant_sim settled
        return _play(bus, sender, _targets(yaml, joints), graph.last_id, rate_hz, warmup,
                     packets, timeout)
    finally:
        graph.close()
        bus.shutdown()
        sender.close()


def main(argv=None) -> int:
    """Run the comparison and print a markdown table."""
    # an isolated graph: no other process's /joint_states or /pressure_commands
    benchlib.isolate_ros_graph()
    bringup = _modules()[3]
    parser = argparse.ArgumentParser(description=__doc__.strip().split('\n')[0])
    parser.add_argument('--configs', nargs='+', default=['one_dof', 'squse_hand'])
    parser.add_argument('--executors', nargs='+', default=sorted(bringup.EXECUTORS))
    parser.add_argument('--rate', type=float, default=200.0, help='glove packets per s')
    parser.add_argument('--packets', type=int, default=1000)
    parser.add_argument('--warmup', type=int, default=100)
    parser.add_argument('--timeout', type=float, default=0.05, help='s per packet')
    parser.add_argument('--rounds', type=int, default=2,
                        help='interleaved rounds (load bursts hit every executor alike)')
    args = parser.parse_args(argv)
    print(f'- cpu: {platform.processor() or platform.machine()}, '
          f'{os.cpu_count()} logical cores; python {platform.python_version()}; '
          f'date {time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}')
    print(f'- {args.packets} packets at {args.rate:g} Hz after {args.warmup} warm-up, '
          f'{args.rounds} interleaved rounds, timeout {args.timeout * 1e3:g} ms')
    print()
    print('| config | executor | p50 ms | p99 ms | max ms | missed | CPU s/s |')
    print('|---|---|---:|---:|---:|---:|---:|')
    results = {}
    for _ in range(args.rounds):
        for config in args.configs:
            for name in args.executors:
                lat, missed, cpu = measure(name, config, args.rate, args.packets,
                                           args.warmup, args.timeout)
                r = results.setdefault((config, name), [[], 0, []])
                r[0].extend(lat.tolist())
                r[1] += missed
                r[2].append(cpu)
    _print_rows(results)
    return 0


def _print_rows(results):
    """Print one table row per (config, executor): latency percentiles, missed, CPU."""
    for (config, name), (lat, missed, cpu) in results.items():
        lat = np.array(lat) * 1e3
        if lat.size:
            stats = (f'{np.percentile(lat, 50):.3f} | {np.percentile(lat, 99):.3f} | '
                     f'{lat.max():.3f}')
        else:
            stats = '- | - | -'
        print(f'| {config} | {name} | {stats} | {missed} | {np.mean(cpu):.2f} |')


if __name__ == '__main__':
    sys.exit(main())
