"""
The ROS domains of a test run: a block of its own, reserved against every other run here.

Each test run (one pytest process) takes a block of :data:`ROLES` consecutive domains, one
per kind of graph it starts, so that no node of one graph reaches another's: the run's own
nodes, the graph tests, the fault suite, the hardening tests and the two live-calibration
graphs. The block is reserved with an exclusive ``flock`` on a file in the system temp
directory, held until the process ends, so runs going on at the same time on this machine
(a developer's and a CI run, or several developers') never share a domain. Domains stay
within 1 ... 228 (ROS 2 with localhost discovery takes 0 ... 232).
"""

import fcntl
import os
import pathlib
import tempfile

#: the graphs of a run, each in a domain of its own (their order fixes the offsets)
ROLES = ('run', 'graph', 'fault', 'hardening', 'calibrate_one_dof', 'calibrate_finger')
#: blocks of len(ROLES) domains in 1 ... 228
SLOTS = 228 // len(ROLES)
#: environment variable that carries the block to every process of the run
ENV_BLOCK = 'AGONIST_TEST_DOMAIN_BLOCK'
_held = []


def reserve() -> int:
    """
    Reserve a free block for this process (first try: pid-derived) and return its index.

    The lock lasts as long as the process. Raises RuntimeError when every block is taken.
    """
    folder = pathlib.Path(tempfile.gettempdir()) / 'agonist_ros_test_domains'
    folder.mkdir(exist_ok=True)
    start = os.getpid() % SLOTS
    for i in range(SLOTS):
        block = (start + i) % SLOTS
        handle = open(folder / f'{block}.lock', 'w')
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        _held.append(handle)
        return block
    raise RuntimeError(f'all {SLOTS} blocks of test ROS domains are taken by other runs '
                       f'(lock files in {folder})')


def domain(role: str) -> int:
    """Return the ROS domain of ``role`` (one of :data:`ROLES`) in this run's block."""
    block = int(os.environ[ENV_BLOCK])
    return 1 + len(ROLES) * block + ROLES.index(role)
