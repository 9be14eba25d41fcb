"""SourceLock: a stream keeps to its first sender until that sender goes stale (fake time)."""

import math

from agonist_ros.devices.source_lock import SourceLock
import pytest

REAL = ('192.168.1.20', 50123)
STRAY = ('192.168.1.99', 40000)


def _take(lock, address, now):
    """Do what the receiver does with a valid packet: admit, then record it as used."""
    if not lock.admits(address, now):
        return False
    lock.accepted(address, now)
    return True


def test_the_first_sender_binds_and_another_is_refused_while_it_is_live():
    lock = SourceLock(timeout=0.1)
    assert lock.source is None
    assert _take(lock, REAL, 0.0)
    assert lock.source == REAL
    for k in range(1, 50):   # both at 500 Hz, interleaved, for 0.1 s
        now = k * 0.002
        assert not _take(lock, STRAY, now)
        assert _take(lock, REAL, now + 0.001)
    assert lock.source == REAL
    assert lock.foreign_packets == 49 and lock.foreign_source == STRAY
    assert lock.source_changes == 0


def test_another_sender_takes_over_only_once_the_bound_one_is_stale():
    lock = SourceLock(timeout=0.1)
    assert _take(lock, REAL, 1.0)
    assert not _take(lock, STRAY, 1.0 + 0.099)
    assert lock.rebinds(STRAY) and not lock.rebinds(REAL)
    assert _take(lock, STRAY, 1.0 + 0.1)        # REAL silent for the timeout: stale
    assert lock.source == STRAY and lock.source_changes == 1
    assert not _take(lock, REAL, 1.15)           # now REAL is the other one
    assert lock.foreign_packets == 2


def test_the_bound_sender_coming_back_after_a_gap_is_not_a_change():
    lock = SourceLock(timeout=0.1)
    assert _take(lock, REAL, 0.0)
    assert _take(lock, REAL, 5.0)
    assert lock.source_changes == 0 and lock.foreign_packets == 0


def test_a_refused_packet_does_not_keep_the_lock_alive():
    """Only used packets refresh the bound sender; a flood from another cannot extend it."""
    lock = SourceLock(timeout=0.1)
    assert _take(lock, REAL, 0.0)
    for k in range(1, 10):
        assert not _take(lock, STRAY, k * 0.01)
    assert _take(lock, STRAY, 0.1)


@pytest.mark.parametrize('timeout', [0.0, -1.0, math.inf, math.nan, True, '0.1'])
def test_timeout_must_be_a_positive_finite_number(timeout):
    with pytest.raises(ValueError, match='timeout'):
        SourceLock(timeout)
