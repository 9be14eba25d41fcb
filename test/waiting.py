"""Deadline polling and process ending shared by every test layer (no ROS import)."""

import signal
import subprocess
import time


def wait_until(predicate, timeout=2.0, period=0.002):
    """Poll ``predicate`` until it is truthy or ``timeout`` s passed; return its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period)
    return predicate()


def end_processes(pairs, timeout=10.0):
    """
    End the ``(Popen, log file)`` pairs: SIGINT to each still running, then wait for each.

    A process still running ``timeout`` s after its SIGINT gets SIGKILL; the logs are closed.
    """
    for proc, _ in pairs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    for proc, log in pairs:
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


def stop_process(proc, timeout=20.0) -> str:
    """
    SIGINT ``proc`` if it still runs (Ctrl-C), wait ``timeout`` s, then SIGKILL; return its output.

    The output is what its stdout pipe held ('' without one).
    """
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out or ''
