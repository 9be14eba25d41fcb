"""JumpGuard: implausible steps refused, real moves re-acquired."""

import math

from agonist_ros.devices.jump_guard import JumpGuard
import pytest


def test_jump_guard_rejects_a_spike():
    g = JumpGuard(max_step_rad=0.2)
    assert g.check([0.0, 0.0]).accepted
    assert g.check([0.1, 0.1]).accepted
    verdict = g.check([0.1, 1.5])
    assert not verdict.accepted and verdict.rejected == (1,)
    assert 'joint 1' in verdict.reason and '0.2' in verdict.reason
    assert g.check([0.15, 0.12]).accepted  # spike gone: back to normal
    assert g.rejected_samples == 1


def test_jump_guard_reacquires_a_real_jump():
    g = JumpGuard(max_step_rad=0.2, reacquire_count=3)
    g.check([0.0, 0.0])
    assert not g.check([0.0, 1.0]).accepted
    assert not g.check([0.05, 1.05]).accepted
    verdict = g.check([0.1, 1.1])
    assert verdict.accepted and verdict.reacquired == (1,)
    assert g.check([0.1, 1.2]).accepted  # tracks from the new level
    assert g.reacquisitions == 1


def test_jump_guard_inconsistent_noise_stays_rejected():
    g = JumpGuard(max_step_rad=0.1, reacquire_count=3)
    g.check([0.0])
    for value in [1.0, -1.0, 1.0, -1.0, 1.0]:
        assert not g.check([value]).accepted
    assert g.check([0.05]).accepted


def test_jump_guard_cannot_lock_out_forever():
    g = JumpGuard(max_step_rad=0.05, reacquire_count=4)
    g.check([0.0, 0.0, 0.0])
    accepted = [g.check([1.0 + 0.01 * k, -1.0, 0.02 * k]).accepted for k in range(10)]
    assert accepted[:3] == [False] * 3 and all(accepted[3:])


def test_jump_guard_validation_and_nan():
    with pytest.raises(ValueError, match='max_step_rad'):
        JumpGuard(0.0)
    with pytest.raises(ValueError, match='reacquire_count'):
        JumpGuard(0.1, reacquire_count=0)
    g = JumpGuard(0.1)
    g.check([0.0])
    verdict = g.check([math.nan])
    assert not verdict.accepted and 'non-finite' in verdict.reason
