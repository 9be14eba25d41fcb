"""Calibration of theta_min/theta_max: the YAML it writes works and cuts the FF error."""

import math

from agonist_ros.core.hand import HandModel
from agonist_ros.core.params import load_parameters
from agonist_ros.experiments import calibration, protocols
import numpy as np
import pytest


def _node_parameters(path, names):
    """Start the real ar_ac_controller node with ``--params-file path``; return values."""
    import rclpy
    from agonist_ros.nodes.ar_ac_controller import ArAcControllerNode
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file', str(path)])
    try:
        node = ArAcControllerNode(context=ctx)
        values = [node.get_parameter(n).value for n in names]
        node.destroy_node()
        return values
    finally:
        rclpy.shutdown(context=ctx)


def test_one_dof_calibration_cuts_feedforward_error(tmp_path):
    ars = np.linspace(0.05, 0.95, 11)
    changes = calibration.calibrate('one_dof', ac=0.15, ars=ars, duration=6.0,
                                    window=(math.radians(-75.0), math.radians(-15.0)))
    path = calibration.write_params_file('one_dof', changes, str(tmp_path / 'cal.yaml'))
    params = load_parameters(path)
    HandModel.from_parameters(params)                  # the controller accepts it
    assert params['joint.hinge.theta_min'] == changes['joint.hinge.theta_min']
    assert _node_parameters(path, ['joint.hinge.theta_min', 'joint.hinge.theta_max']) == [
        changes['joint.hinge.theta_min'], changes['joint.hinge.theta_max']]
    # the steps' targets are not sweep points
    swept = np.degrees(-math.pi / 2 + ars * math.pi)
    assert np.min(np.abs(swept[:, None] - np.array([-30.0, -60.0]))) > 1.0

    def errors(cfg):
        st = protocols.step_response(cfg, acs=(0.15,), modes=('feedforward',),
                                     duration=6.0, plant_config='one_dof')
        fin = np.degrees(st.result.final(0.5)[:, 0])
        return np.abs(fin - np.array([lab['target_deg'] for lab in st.labels]))
    before, after = errors('one_dof'), errors(path)
    assert np.all(after <= before / 3)


@pytest.mark.slow
@pytest.mark.parametrize('delay', [None, 0.0])
def test_finger_synergy_calibration_cuts_feedforward_error(tmp_path, delay):
    # delay None: the config's 0.5 s MP delay (section 6.2, second trial); 0.0: the first trial
    info = {}
    changes = calibration.calibrate_synergy('index_finger', delay=delay, info=info)
    assert np.all(np.abs(info['goals'] - info['theta']) <= math.radians(0.5))
    path = calibration.write_params_file('index_finger', changes, str(tmp_path / 'cal.yaml'),
                                         note='test')
    params = load_parameters(path)
    HandModel.from_parameters(params)                  # the controller accepts it
    nominal = protocols.load_config('index_finger')
    schedule = nominal['joint.mp.delay'] if delay is None else delay
    assert params['joint.mp.delay'] == schedule
    # evaluation postures on the synergy, none of them a calibration point: the section 6
    # targets (s = 1) and s = 0.6, Ac3 0.2 MPa, feedforward from full extension
    for s in (1.0, 0.6):
        assert min(abs(s - c) for c in calibration.SYNERGY_SCALES) > 0.05
        targets = tuple(s * t for t in protocols.FINGER_TARGETS_DEG)

        def errors(cfg):
            st = protocols.finger_step(cfg, delays=(schedule,), targets_deg=targets, ac=0.2,
                                       plant_config='index_finger')
            return np.abs(np.degrees(st.result.final(0.5)[0]) - np.array(targets))
        before, after = errors(nominal), errors(params)
        assert np.all(after <= before / 3), (s, before, after)


def test_solve_postures_finds_the_ar_that_holds_a_posture():
    params = protocols.load_config('index_finger')
    goal = np.radians([[-25.0, -30.0, -40.0]])
    ar, theta, its = calibration.solve_postures(params, goal, delay=0.5)
    assert its <= 10
    assert np.all(np.abs(theta - goal) <= math.radians(0.2))
    again = calibration.steady_angles(params, ar, delay=0.5)
    assert np.allclose(again, theta)                   # deterministic plant: it holds


def test_fit_recovers_a_line_and_ignores_stop_points():
    ars = np.linspace(0, 1, 11)
    theta = np.clip(-1.0 + 2.2 * ars, -1.0, 1.0)[:, None]
    lo, hi = calibration.fit_ranges(ars, theta, [-1.0], [1.0])
    assert abs(lo[0] + 1.0) < 1e-9
    assert abs(hi[0] - 1.2) < 1e-9


def test_fit_takes_one_ar_per_joint():
    ars = np.array([[0.2, 0.6], [0.4, 0.5], [0.8, 0.3]])
    theta = np.column_stack([-1.0 + 2.0 * ars[:, 0], -2.0 + 1.5 * ars[:, 1]])
    lo, hi = calibration.fit_ranges(ars, theta, [-9.0, -9.0], [9.0, 9.0])
    assert np.allclose(lo, [-1.0, -2.0]) and np.allclose(hi, [1.0, -0.5])
