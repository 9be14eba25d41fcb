"""
Console-script entry points of the node executables: a signal during start-up ends cleanly.

Importing a node module takes a second or more (rclpy, numpy, python-can). A SIGINT in that
time would end the process with a ``KeyboardInterrupt`` traceback, and a SIGTERM with status
-15; nothing has been started yet (no node, no bus), so there is nothing to put into a safe
state. Each entry point here first makes SIGINT and SIGTERM end the process quietly with
status 0, then imports its node module and runs its ``main()``, which installs the nodes' own
handling (:func:`agonist_ros.nodes.common.init`) before it builds a node.

Only the standard library is imported here.
"""

import importlib
import signal
import sys

#: Executable -> the module whose ``main()`` it runs.
NODE_MODULES = {
    'valve_driver': 'agonist_ros.nodes.valve_driver',
    'sensor_bridge': 'agonist_ros.nodes.sensor_bridge',
    'ar_ac_controller': 'agonist_ros.nodes.ar_ac_controller',
    'plant_sim': 'agonist_ros.nodes.plant_sim',
}


def _quiet_exit(signum, frame):
    raise SystemExit(0)


def run(executable: str) -> int:
    """Run ``executable``'s ``main()``; SIGINT/SIGTERM before it takes over exit with 0."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _quiet_exit)
    return importlib.import_module(NODE_MODULES[executable]).main()


def valve_driver() -> int:
    """Run ``valve_driver``."""
    return run('valve_driver')


def sensor_bridge() -> int:
    """Run ``sensor_bridge``."""
    return run('sensor_bridge')


def ar_ac_controller() -> int:
    """Run ``ar_ac_controller``."""
    return run('ar_ac_controller')


def plant_sim() -> int:
    """Run ``plant_sim``."""
    return run('plant_sim')


if __name__ == '__main__':
    sys.exit(run(sys.argv[1]))
