"""
Set targets on a live controller and confirm them from its ``~/state`` (rclpy side).

:class:`TargetClient` lives on any node (``send_targets``' own, ``trial_runner``'s): it
publishes on ``/joint_targets`` with the controller's QoS, watches
``/ar_ac_controller/state`` and reads the controller's ``joints`` and ranges through its
parameter services. :meth:`TargetClient.send` publishes, then resends every ``resend`` s
until a state message received after the first send shows every target
(:func:`agonist_ros.core.targets.applied`), or raises :class:`TargetError` at ``timeout``
saying what the state shows. Resending is harmless: a target is absolute, so the same
message twice sets the same target. The rules are in :mod:`agonist_ros.core.targets`.
"""

import math
import threading
import time
from typing import Dict, List, Mapping, Optional, Tuple

from agonist_ros.core import targets as core
from agonist_ros.nodes import common
from rclpy.parameter import parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

CONTROLLER = 'ar_ac_controller'
STATE_TOPIC = f'/{CONTROLLER}/state'


class TargetError(RuntimeError):
    """A target was not applied (the message says what the controller's state showed)."""


class TargetClient:
    """Publisher, state watcher and parameter client of one node (see the module docstring)."""

    def __init__(self, node, controller: str = CONTROLLER):
        self.node = node
        self.controller = controller
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._state: Optional[Tuple[float, List[Dict[str, float]]]] = None
        self._state_count = 0
        self._pub = node.create_publisher(JointState, '/joint_targets', common.COMMAND_QOS)
        node.create_subscription(Float64MultiArray, f'/{controller}/state', self._on_state, 10)
        self.params = AsyncParameterClient(node, controller)
        self.joints: List[str] = []
        self.limits: Dict[str, Tuple[float, float]] = {}

    def _on_state(self, msg: Float64MultiArray) -> None:
        try:
            rows = core.state_rows(msg.data, [(d.label, d.size) for d in msg.layout.dim])
        except ValueError:
            return
        with self._cond:
            self._state = (time.monotonic(), rows)
            self._state_count += 1
            self._cond.notify_all()

    # -- waiting ----------------------------------------------------------------------------
    def _result(self, future, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise TargetError(f'{what}: no answer from /{self.controller} within '
                                  f'{timeout:g} s')
            time.sleep(0.005)
        return future.result()

    def connect(self, timeout: float) -> None:
        """Wait for the controller (parameter services, one ``~/state``); read joints, ranges."""
        deadline = time.monotonic() + timeout
        if not self.params.wait_for_services(timeout_sec=timeout):
            raise TargetError(f'/{self.controller} did not appear within {timeout:g} s: is the '
                              'graph running (ros2 launch agonist_ros sim.launch.py, or '
                              'bringup)? ROS_DOMAIN_ID must match')
        left = max(0.5, deadline - time.monotonic())
        res = self._result(self.params.get_parameters(['joints']), left, 'get joints')
        self.joints = list(parameter_value_to_python(res.values[0]) or [])
        names = [f'joint.{j}.{b}' for j in self.joints for b in ('theta_min', 'theta_max')]
        left = max(0.5, deadline - time.monotonic())
        res = self._result(self.params.get_parameters(names), left, 'get ranges')
        values = [parameter_value_to_python(v) for v in res.values]
        self.limits = {j: (float(values[2 * k]), float(values[2 * k + 1]))
                       for k, j in enumerate(self.joints)}
        with self._cond:
            if not self._cond.wait_for(lambda: self._state is not None,
                                       max(0.5, deadline - time.monotonic())):
                raise TargetError(f'no {STATE_TOPIC} message within {timeout:g} s although '
                                  f'/{self.controller} answers: is it running?')

    def state(self) -> Optional[List[Dict[str, float]]]:
        """Return the rows of the latest ``~/state`` (None before the first)."""
        with self._lock:
            return None if self._state is None else self._state[1]

    def waiting(self) -> bool:
        """Return True if the controller has no target yet (state targets NaN)."""
        rows = self.state()
        return rows is not None and all(not math.isfinite(r.get('target', 0.0)) for r in rows)

    # -- sending ----------------------------------------------------------------------------
    def publish(self, values: Mapping[str, float]) -> None:
        """Publish targets (rad) once, without confirming (streams)."""
        msg = JointState(name=list(values), position=[float(v) for v in values.values()])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self._pub.publish(msg)

    def send(self, values: Mapping[str, float], timeout: float = 5.0,
             resend: float = 0.2) -> Tuple[float, int]:
        """
        Publish ``values`` (rad) until ``~/state`` shows them; return (seconds, sends).

        Raises TargetError for a joint the controller does not have, or when the state does
        not show the targets within ``timeout`` s.
        """
        why = core.check_joints(values, self.joints)
        if why is not None:
            raise TargetError(why)
        t0 = time.monotonic()
        deadline = t0 + timeout
        sends = 0
        shown: Dict[str, float] = {}
        while True:
            self.publish(values)
            sends += 1
            sent_at = time.monotonic()
            next_send = min(deadline, sent_at + resend)
            with self._cond:
                while True:
                    if self._state is not None and self._state[0] > sent_at:
                        ok, shown = core.applied(values, self._state[1], self.joints,
                                                 self.limits)
                        if ok:
                            return time.monotonic() - t0, sends
                    left = next_send - time.monotonic()
                    if left <= 0.0:
                        break
                    self._cond.wait(left)
            if time.monotonic() >= deadline:
                break
        shown_txt = ', '.join(f'{j} = {math.degrees(v):.2f} deg' for j, v in shown.items())
        want = ', '.join(f'{j} = {math.degrees(v):.2f} deg' for j, v in values.items())
        raise TargetError(f'targets {want} not applied within {timeout:g} s ({sends} sends): '
                          f'{STATE_TOPIC} shows ' + (shown_txt or 'nothing'))
