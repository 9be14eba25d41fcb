"""Helpers of the node-layer tests: an rclpy context, a spinning executor, waits, calls."""

import threading
import time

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

    def call(self, client, request, timeout=3.0):
        """Call a service with a timeout; returns the response (AssertionError if none)."""
        assert client.wait_for_service(timeout_sec=timeout), f'{client.srv_name} not found'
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
