"""Calibration of theta_min/theta_max: the YAML it writes works and cuts the FF error."""

import math

from agonist_ros.core.hand import HandModel
from agonist_ros.core.params import load_parameters
from agonist_ros.experiments import calibration, protocols
import numpy as np


def test_one_dof_calibration_cuts_feedforward_error(tmp_path):
    changes = calibration.calibrate('one_dof', ac=0.15, ars=np.linspace(0.05, 0.95, 11),
                                    duration=6.0,
                                    window=(math.radians(-75.0), math.radians(-15.0)))
    path = calibration.write_params_file('one_dof', changes, str(tmp_path / 'cal.yaml'))
    params = load_parameters(path)
    HandModel.from_parameters(params)                  # the controller accepts it
    assert params['joint.hinge.theta_min'] == changes['joint.hinge.theta_min']

    def errors(cfg):
        st = protocols.step_response(cfg, acs=(0.15,), modes=('feedforward',), trials=1,
                                     duration=6.0, plant_config='one_dof')
        fin = np.degrees(st.result.final(0.5)[:, 0])
        return np.abs(fin - np.array([lab['target_deg'] for lab in st.labels]))
    before, after = errors('one_dof'), errors(path)
    assert np.all(after <= before / 3)


def test_fit_recovers_a_line_and_ignores_stop_points():
    ars = np.linspace(0, 1, 11)
    theta = np.clip(-1.0 + 2.2 * ars, -1.0, 1.0)[:, None]
    lo, hi = calibration.fit_ranges(ars, theta, [-1.0], [1.0])
    assert lo[0] == np.float64(-1.0) or abs(lo[0] + 1.0) < 1e-9
    assert abs(hi[0] - 1.2) < 1e-9
