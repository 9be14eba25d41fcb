"""Helpers of the node-layer tests: an rclpy context, a spinning executor, waits, calls."""

import struct
import threading
import time

import can
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from waiting import wait_until

TRANSITIONS = {
    'configure': Transition.TRANSITION_CONFIGURE,
    'activate': Transition.TRANSITION_ACTIVATE,
    'deactivate': Transition.TRANSITION_DEACTIVATE,
    'cleanup': Transition.TRANSITION_CLEANUP,
}


class Graph:
    """Nodes spun by one SingleThreadedExecutor in a background thread, plus a helper node."""

    def __init__(self, context):
        self.context = context
        self.executor = SingleThreadedExecutor(context=context)
        self.helper = Node(f'test_helper_{threading.get_ident()}_{time.monotonic_ns()}',
                           context=context)
        self.nodes = [self.helper]
        self.executor.add_node(self.helper)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        # spin_once with a short timeout, not spin(): the wait set is rebuilt every 10 ms, so
        # subscriptions and clients created after the thread started are served promptly.
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.01)
            except rclpy.executors.ExternalShutdownException:
                break

    def add(self, node):
        """Spin ``node`` too; returns it."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    #: how long a client may wait for its server to be matched (s): discovery, not the
    #: behaviour under test; Fast DDS's shared-memory health checks can hold it for seconds
    #: after other tests' processes died (docs/safety.md, "Middleware holds")
    DISCOVERY_TIMEOUT = 10.0

    def call(self, client, request, timeout=3.0):
        """
        Call a service; return the response (AssertionError if none within ``timeout`` s).

        The server is waited for up to ``DISCOVERY_TIMEOUT`` first (or ``timeout``, if longer).
        """
        assert client.wait_for_service(timeout_sec=max(timeout, self.DISCOVERY_TIMEOUT)), \
            f'{client.srv_name} not found'
        future = client.call_async(request)
        assert wait_until(future.done, timeout), f'{client.srv_name}: no answer in {timeout} s'
        return future.result()

    def change_state(self, node_name, transition, timeout=3.0):
        """Trigger a lifecycle transition through ``<node>/change_state`` (as `ros2 lifecycle`)."""
        client = self.helper.create_client(ChangeState, f'/{node_name}/change_state')
        try:
            request = ChangeState.Request()
            request.transition.id = TRANSITIONS[transition]
            return self.call(client, request, timeout).success
        finally:
            self.helper.destroy_client(client)

    def state(self, node_name, timeout=3.0):
        """Return the lifecycle state label of ``node_name`` (as `ros2 lifecycle get`)."""
        client = self.helper.create_client(GetState, f'/{node_name}/get_state')
        try:
            return self.call(client, GetState.Request(), timeout).current_state.label
        finally:
            self.helper.destroy_client(client)

    def close(self):
        """Stop spinning and destroy every node."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=2.0)
        for node in reversed(self.nodes):
            node.destroy_node()


def diagnostics_of(messages, hardware_id):
    """Return the DiagnosticStatus entries (in order) whose hardware_id matches."""
    return [s for msg in messages for s in msg.status if s.hardware_id == hardware_id]


def values_of(status):
    """Return a DiagnosticStatus's key/values as a dict."""
    return {kv.key: kv.value for kv in status.values}


def wait_for_status(statuses, predicate, timeout=3.0):
    """
    Wait for a DiagnosticStatus of ``statuses()`` with ``predicate(status, values)``; return it.

    ``values`` is the status's key/values as a dict; the last matching status is returned, and
    the assertion message lists the last three statuses seen.
    """
    found = wait_until(lambda: [s for s in statuses() if predicate(s, values_of(s))], timeout)
    assert found, [(s.message, values_of(s)) for s in statuses()[-3:]]
    return found[-1]


# -- CAN observation and load discrimination (valve driver tests) ----------------------------
class CanRecorder:
    """
    An independent listener of a python-can bus: (time, frame index, 4 slot values, MPa).

    It decodes the documented raw layout itself (docs/can_protocol.md: little-endian u16
    counts, ``full_scale`` at 65535, command IDs ``base + k``), so it checks the wire, not the
    driver's codec. A frame's time is when it went on the bus (the bus's own stamp: the send
    time on ``virtual``, the kernel's receive time on ``udp_multicast``) on the
    ``time.monotonic()`` clock, not when this thread got to it. Datagrams python-can cannot
    decode are counted (``undecodable``) and skipped.
    """

    def __init__(self, bus, base=0x200, full_scale=0.2, frames=16):
        self._unpack = struct.Struct('<4H').unpack
        self.bus, self.base, self.count = bus, base, full_scale / 0xFFFF
        self.n_ids = frames
        self.frames = []
        self.undecodable = 0
        self._lock = threading.Lock()
        self._run = True
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        while self._run:
            try:
                msg = self.bus.recv(timeout=0.05)
            except can.CanOperationError:
                self.undecodable += 1
                continue
            if msg is None or msg.is_extended_id or len(msg.data) != 8 \
                    or not self.base <= msg.arbitration_id < self.base + self.n_ids:
                continue
            t = time.monotonic() - (time.time() - msg.timestamp) if msg.timestamp else \
                time.monotonic()
            values = [c * self.count for c in self._unpack(bytes(msg.data))]
            with self._lock:
                self.frames.append((t, msg.arbitration_id - self.base, values))

    def snapshot(self, since=-float('inf')):
        """Return the frames at or after ``since`` (monotonic s)."""
        with self._lock:
            return [f for f in self.frames if f[0] >= since]

    def latest(self, n):
        """Return the pressures of the newest complete set of ``n`` actuators (or None)."""
        out = [None] * n
        for _, k, values in reversed(self.snapshot()):
            for j, v in enumerate(values):
                i = 4 * k + j
                if i < n and out[i] is None:
                    out[i] = v
            if None not in out:
                return out
        return None

    def first_vent_after(self, t0):
        """Return the time of the first frame 0 at or after ``t0`` whose slots are all 0."""
        for t, k, values in self.snapshot(t0):
            if k == 0 and all(v == 0.0 for v in values):
                return t
        return None

    def close(self):
        self._run = False
        self._thread.join(timeout=2.0)
        self.bus.shutdown()


class Commander(threading.Thread):
    """
    Publish ``values`` at ``rate`` Hz until stopped (a controller), keeping every publish time.

    :meth:`max_gap` tells a stall of the test's own publisher from a fault of the node under
    test: a watchdog that trips while the commander paused longer than the timeout is right.
    """

    def __init__(self, publish, values, rate=100.0):
        super().__init__(daemon=True)
        self.publish, self.values, self.period = publish, values, 1.0 / rate
        self.halt = threading.Event()
        self.times = []

    def run(self):
        while not self.halt.is_set():
            self.times.append(time.monotonic())
            self.publish(self.values)
            self.halt.wait(self.period)

    @property
    def last_publish(self):
        return self.times[-1] if self.times else None

    @property
    def count(self):
        return len(self.times)

    def max_gap(self, since=-float('inf')):
        """Return the longest pause between two publishes at or after ``since``."""
        times = [t for t in self.times if t >= since]
        return max((b - a for a, b in zip(times, times[1:])), default=0.0)

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.halt.set()
        self.join(timeout=2.0)


class StallProbe(threading.Thread):
    """
    Wake every millisecond and keep the wake-up times: how long this process stalled.

    A stall of the test process (the machine busy, a garbage collection) delays the node under
    test too when it runs in this process; a time bound missed during such a stall is not the
    node's fault. :meth:`max_stall` returns the longest gap between two wake-ups in a window.
    """

    def __init__(self):
        super().__init__(daemon=True)
        self.halt = threading.Event()
        self.times = []

    def run(self):
        while not self.halt.is_set():
            self.times.append(time.monotonic())
            time.sleep(0.001)

    def max_stall(self, t0, t1):
        times = [t for t in self.times if t0 - 0.1 <= t <= t1 + 0.1]
        return max((b - a for a, b in zip(times, times[1:])), default=float('inf'))

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.halt.set()
        self.join(timeout=2.0)


def undecodable_datagram(arbitration_id):
    """
    Return the first 38 bytes of python-can's udp_multicast encoding of a frame on an ID.

    python-can's receiver raises ``CanOperationError: could not unpack received message`` for
    it; the arbitration ID sits where a filter on python-can's encoding reads it (the stray
    datagram of the receive-side fault in docs/safety.md).
    """
    import msgpack
    data = msgpack.packb({'timestamp': 1.0, 'arbitration_id': arbitration_id,
                          'is_extended_id': False, 'is_remote_frame': False,
                          'is_error_frame': False, 'channel': None, 'dlc': 8,
                          'data': bytes(8), 'is_fd': False, 'bitrate_switch': False,
                          'error_state_indicator': False}, use_bin_type=True)
    return data[:38]
