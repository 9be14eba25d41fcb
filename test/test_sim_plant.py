"""Tests of the musculoskeletal plant, the muscle law and the sensor model."""

import math

from agonist_ros.sim import muscle
from agonist_ros.sim.parameters import EXTENSOR_1DOF, sim_parameters
from agonist_ros.sim.plant import BatchPlant, Plant
from agonist_ros.sim.sensor import SensorModel
import numpy as np
import pytest

IDEAL = {'force_law': 'linear', 'identical_muscles': True, 'flexor_arm_ratio': 1.0,
         'coulomb': 0.0, 'muscle_friction': 0.0, 'variation': 0.0}


def _equilibria(ars, ac, seconds=15.0, **overrides):
    plant = BatchPlant.from_config('one_dof', seeds=range(len(ars)), **overrides)
    ars = np.asarray(ars)
    plant.set_commands(np.stack([(1.0 - ars) * ac, ars * ac], axis=1))  # flexor, extensor
    plant.advance(seconds)
    return plant.theta[:, 0]


def test_table3_force_and_contraction():
    coef = muscle.coefficients(EXTENSOR_1DOF.max_force, EXTENSOR_1DOF.contraction, 0.03)
    assert muscle.static_force(0.2, 0.0, coef) == pytest.approx(28.5)
    assert muscle.static_force(0.2, 0.316, coef) == pytest.approx(0.0, abs=1e-9)
    assert muscle.max_contraction(0.2, coef) == pytest.approx(0.316)
    # the passive rubber term: below the threshold the muscle does not pull at all
    assert muscle.tension(0.02, 0.0, 0.0, coef, 150.0) == 0.0
    assert muscle.max_contraction(0.1, coef) < muscle.max_contraction(0.15, coef)


def test_proposition_linear_in_ar_independent_of_ac():
    """Section 3.6: eq. 26, identical muscles -> theta = D (2 Ar - 1), whatever Ac."""
    ars = np.linspace(0.2, 0.8, 7)
    results = [_equilibria(ars, ac, **IDEAL) for ac in (0.1, 0.15, 0.2)]
    coeffs = np.polyfit(ars, results[1], 1)
    assert np.max(np.abs(np.polyval(coeffs, ars) - results[1])) < 1e-9
    assert abs(np.polyval(coeffs, 0.5)) < 1e-9          # Ar = 0.5 is straight (eq. 40)
    for other in (results[0], results[2]):
        assert np.max(np.abs(other - results[1])) < 1e-9


def test_full_model_low_activity_is_ineffective():
    ars = np.linspace(0.0, 1.0, 11)
    th = {ac: np.degrees(_equilibria(ars, ac, seconds=8.0, variation=0.0))
          for ac in (0.1, 0.15, 0.2)}
    assert np.max(np.abs(th[0.15] - th[0.2])) <= 5.0
    assert np.max(np.abs(th[0.1] - th[0.15])) > 5.0
    assert th[0.2][0] == pytest.approx(-90.0) and th[0.2][-1] == pytest.approx(90.0)
    assert th[0.1][0] > -85.0                           # 0.1 MPa is below P-bar


def test_hard_stops_are_stable_and_small_steps_match_big_ones():
    plant = Plant.from_config('one_dof')
    plant.set_commands([0.2, 0.0])
    for _ in range(2000):
        plant.advance(0.002)
        assert -math.pi / 2 - 1e-12 <= plant.angles[0] <= math.pi / 2 + 1e-12
    assert plant.angles[0] == pytest.approx(-math.pi / 2)
    assert plant.t == pytest.approx(4.0)
    fine = _equilibria([0.35], 0.15, seconds=6.0, dt=2.5e-4)
    coarse = _equilibria([0.35], 0.15, seconds=6.0)
    assert abs(math.degrees(fine[0] - coarse[0])) < 0.5


def test_set_commands_validates_and_clips():
    plant = Plant.from_config('one_dof')
    with pytest.raises(ValueError):
        plant.set_commands([0.1])
    with pytest.raises(ValueError):
        plant.set_commands([0.1, float('nan')])
    plant.set_commands([0.5, -1.0])
    assert list(plant.commands) == [0.2, 0.0]


def test_pressure_lag_and_transport_delay():
    p = sim_parameters()
    plant = Plant.from_config('one_dof', variation=0.0)
    plant.set_commands([0.1, 0.1])
    plant.advance(p.transport_delay * 0.9)
    assert np.all(plant.pressures == 0.0)
    plant.advance(p.transport_delay * 0.1 + p.pressure_tau)
    assert plant.pressures == pytest.approx([0.1 * (1 - math.exp(-1))] * 2, rel=0.05)


def test_seeded_variation_is_reproducible_and_differs_between_trials():
    a = Plant.from_config('one_dof', seed=3)
    b = Plant.from_config('one_dof', seed=3)
    c = Plant.from_config('one_dof', seed=4)
    for plant in (a, b, c):
        plant.set_commands([0.1, 0.05])
        plant.advance(3.0)
    assert a.angles[0] == b.angles[0]
    assert a.angles[0] != c.angles[0]
    batch = BatchPlant.from_config('one_dof', seeds=[3, 4])
    batch.set_commands([0.1, 0.05])
    batch.advance(3.0)
    assert batch.theta[:, 0] == pytest.approx([a.angles[0], c.angles[0]], abs=1e-12)


def test_configs_build_in_hand_order():
    hand = Plant.from_config('squse_hand')
    assert len(hand.joints) == 17 and len(hand.actuators) == 25
    assert hand.joints[0] == 'index_dip'
    finger = Plant.from_config('index_finger')
    assert finger.actuators == ('p1', 'p2', 'p3f', 'pe')
    assert np.all(finger.angles == 0.0)                 # full extension
    with pytest.raises(TypeError):
        Plant.from_config('one_dof', not_a_parameter=1.0)


def test_shared_extensor_couples_the_finger():
    finger = Plant.from_config('index_finger', variation=0.0)
    finger.set_commands([0.0, 0.0, 0.15, 0.0])          # MP flexor only
    finger.advance(2.0)
    assert finger.angles[2] < -0.3
    assert finger.angles[0] == 0.0 and finger.angles[1] == 0.0
    finger.set_commands([0.0, 0.0, 0.15, 0.1])          # the extensor pulls all joints
    finger.advance(2.0)
    assert finger.angles[2] > -1.5


def test_sensor_rate_latency_noise_quantisation():
    s = SensorModel(1, rate_hz=100.0, noise_std=0.0, latency=0.02,
                    quantisation=math.radians(0.1), seed=1)
    assert s.reading(0.0) == (None, None)
    t = 0.0
    value = None
    while t < 0.1:
        if s.due(t):
            s.sample(t, [0.123456])
        value, stamp = s.reading(t)
        t += 0.001
    assert stamp == pytest.approx(t - 0.02, abs=0.011)
    assert value[0] == pytest.approx(round(0.123456 / math.radians(0.1)) * math.radians(0.1))
    noisy = [SensorModel(1, noise_std=0.01, seed=5) for _ in range(2)]
    for n in noisy:
        n.sample(0.0, [0.0])
    assert noisy[0].reading(1.0)[0][0] == noisy[1].reading(1.0)[0][0] != 0.0


NO_DRY_FRICTION = {'coulomb': 0.0, 'muscle_friction': 0.0, 'finger_coulomb': 0.0}


def _rest(plant, pressures, seconds=3.0):
    plant.set_commands(pressures)
    plant.advance(seconds)
    return plant.angles[0]


def test_external_torque_deflects_by_the_joint_stiffness():
    plant = Plant.from_config('one_dof', variation=0.0, **NO_DRY_FRICTION)
    rest = _rest(plant, [0.075, 0.075])
    k = plant.batch_plant.joint_stiffness()[0, 0]
    assert 0.04 < k < 0.08                                    # N m/rad at Ac = 0.15 MPa
    plant.set_external_torque([1e-3])                         # towards extension
    plant.advance(3.0)
    assert list(plant.external_torque) == [1e-3]
    assert plant.angles[0] - rest == pytest.approx(1e-3 / k, rel=0.03)
    plant.set_external_torque([0.0])
    plant.advance(3.0)
    assert plant.angles[0] == pytest.approx(rest, abs=1e-6)   # no friction: it comes back
    plant.reset()
    assert list(plant.external_torque) == [0.0]


@pytest.mark.parametrize('torque, match', [
    ([1.0, 2.0], 'expected 1 values'),
    ([float('nan')], 'hinge = nan N m is not finite'),
    ([float('inf')], 'not finite'),
    ([-50.0], 'hinge = -50.0 N m is outside \\+-10 N m'),
])
def test_external_torque_refusals_say_why_and_change_nothing(torque, match):
    plant = Plant.from_config('one_dof')
    plant.set_external_torque([2e-3])
    with pytest.raises(ValueError, match=match):
        plant.set_external_torque(torque)
    assert list(plant.external_torque) == [2e-3]
    batch = BatchPlant.from_config('index_finger', seeds=[0, 1])
    batch.set_external_torque([[0.0, 0.0, 1e-4], [0.0, 1e-4, 0.0]])    # one row per trial
    assert batch.external_torque[1, 1] == 1e-4
    with pytest.raises(ValueError, match='joint pip'):
        batch.set_external_torque([0.0, float('nan'), 0.0])


def test_rubber_term_scaled_with_pressure_has_no_threshold():
    coef = muscle.coefficients(EXTENSOR_1DOF.max_force, EXTENSOR_1DOF.contraction, 0.03)
    const = [muscle.static_force(p, 0.0, coef) for p in (0.02, 0.2)]
    scaled = [muscle.static_force(p, 0.0, coef, rubber_term='scaled') for p in (0.02, 0.2)]
    assert const[0] < 0.0 < scaled[0]                    # 0.02 MPa < threshold: only scaled pulls
    assert scaled[1] == pytest.approx(const[1])          # equal at the rated pressure
    free = [float(muscle.max_contraction(p, coef, 'scaled')) for p in (0.05, 0.1, 0.2)]
    assert free == pytest.approx([EXTENSOR_1DOF.contraction] * 3)
    assert muscle.max_contraction(0.05, coef) < muscle.max_contraction(0.2, coef)
    # so in the joint Ac = 0.1 MPa reaches the stops (no P-bar) only with the scaled term
    for term, reaches in (('constant', False), ('scaled', True)):
        plant = Plant.from_config('one_dof', variation=0.0, rubber_term=term)
        assert bool(_rest(plant, [0.1, 0.0], 5.0) <= -math.pi / 2 + 1e-3) is reaches


def test_no_pressure_lag_and_slower_venting():
    plant = Plant.from_config('one_dof', pressure_tau=0.0, transport_delay=0.0)
    plant.set_commands([0.12, 0.05])
    plant.advance(0.001)
    assert list(plant.pressures) == [0.12, 0.05]
    p = sim_parameters()
    slow = Plant.from_config('one_dof', vent_tau_ratio=3.0, transport_delay=0.0)
    slow.set_commands([0.1, 0.1])
    slow.advance(p.pressure_tau)                          # filling: one time constant
    assert slow.pressures == pytest.approx([0.1 * (1 - math.exp(-1))] * 2, rel=0.01)
    slow.advance(2.0)
    slow.set_commands([0.0, 0.0])
    slow.advance(p.pressure_tau)                          # venting: a third of one
    assert slow.pressures == pytest.approx([0.1 * math.exp(-1 / 3)] * 2, rel=0.01)


@pytest.mark.parametrize('slope', [0.0, 0.6])
def test_growing_flexor_arm_balances_the_external_torque(slope):
    """At rest with one flexor and an opposing torque: torque = tension x arm(theta)."""
    plant = BatchPlant.from_config('index_finger', variation=0.0, pressure_tau=0.0,
                                   finger_flexor_arm_slope=slope, **NO_DRY_FRICTION)
    flexor, pip = plant.model.actuator_index('p2'), plant.model.joint_index('pip')
    plant.set_commands([0.0, 0.1, 0.0, 0.0])                # PIP flexor only
    plant.set_external_torque([0.0, 0.03, 0.0])             # opposing it
    plant.advance(5.0)
    theta = plant.theta[0, pip]
    assert -math.pi / 2 < theta < 0.0 and abs(plant.omega[0, pip]) < 1e-9
    arm = plant.layout.arms[flexor, pip] * (1.0 + slope * (0.0 - theta))
    assert plant.muscle_tensions()[0, flexor] * arm == pytest.approx(0.03, rel=1e-6)
