"""HandModel: the shipped configs build, and every inconsistent topology is refused clearly."""

import math
import re

from agonist_ros.core.hand import HandModel, RATED_PRESSURE, TopologyError
from agonist_ros.core.params import config_path, load_parameters
import pytest


def params(name):
    return load_parameters(config_path(name))


@pytest.mark.parametrize('name, n_joints, n_act, group_sizes', [
    ('one_dof', 1, 2, [1]),
    ('index_finger', 3, 4, [3]),
    ('squse_hand', 17, 25, [3, 3, 3, 2, 3, 1, 1, 1]),
])
def test_shipped_configs(name, n_joints, n_act, group_sizes):
    m = HandModel.from_parameters(params(name))
    assert (len(m.joints), len(m.actuators)) == (n_joints, n_act)
    assert [len(g.joints) for g in m.groups] == group_sizes
    assert m.p_max == RATED_PRESSURE


def test_index_finger_group_has_mp_master_and_shared_extensor():
    m = HandModel.from_parameters(params('index_finger'))
    (g,) = m.groups
    assert m.joints[g.master_joint] == 'mp'
    assert m.actuators[g.extensor] == 'pe'
    assert [m.actuators[f] for f in g.flexors] == ['p1', 'p2', 'p3f']


def test_round_trip_through_parameters():
    m = HandModel.from_parameters(params('squse_hand'))
    assert HandModel.from_parameters(m.to_parameters()) == m


def base():
    return dict(params('index_finger'))


def edit(changes):
    p = base()
    for key, v in changes.items():
        if v is None:
            p.pop(key, None)
        else:
            p[key] = v
    return p


@pytest.mark.parametrize('changes, words', [
    ({'joint.dip.flexor': 'p9'}, "joint.dip.flexor = 'p9' is not an actuator"),
    ({'joint.pip.flexor': 'p1'}, "'p1' is already the flexor of joint 'dip'"),
    ({'joint.dip.flexor': 'pe'}, 'flexor and extensor are the same actuator'),
    ({'joint.dip.ac': 0.1}, 'needs exactly one joint with joint.<j>.ac'),
    ({'joint.mp.ac': None}, 'got none'),
    ({'joint.mp.ac': 0.0}, 'joint.mp.ac = 0.0 MPa must be within (0, p_max = 0.2]'),
    ({'joint.mp.ac': 0.25}, 'joint.mp.ac = 0.25 MPa must be within'),
    ({'joint.dip.theta_min': 0.0}, 'joint.dip: theta_min = 0.0 must be < theta_max = 0.0'),
    ({'joint.dip.theta_max': math.nan}, 'joint.dip.theta_max = nan must be finite'),
    ({'joint.mp.delay': -0.5}, 'joint.mp.delay = -0.5 s must be >= 0'),
    ({'gains.mp.p': -1.0}, 'gains.mp.p = -1.0 must be >= 0'),
    ({'gains.mp.q': 1.0}, "unknown gain 'q'"),
    ({'joint.dip.stiffness': 1.0}, "unknown joint key 'stiffness'"),
    ({'joint.thumb.ac': 0.1}, "unknown joint 'thumb'"),
    ({'joint.pip.flexor': None}, 'joint.pip.flexor is missing'),
    ({'actuators': ['p1', 'p2', 'p3f', 'pe', 'spare']}, "actuator 'spare' is not used"),
    ({'actuators': ['p1', 'p1', 'p3f', 'pe']}, "'p1' is listed twice"),
    ({'joints': []}, 'at least one'),
    ({'joints': 'dip'}, 'must be a list'),
    ({'joints': ['dip', 'pip', 'm p']}, "'m p' is not a valid name"),
    ({'joints': ['dip', 'pip', 'mp\n']}, "'mp\\n' is not a valid name"),
    ({'actuators': ['p1', 'p2', 'p3f', 'pe\n']}, "'pe\\n' is not a valid name"),
    ({'p_max': 0.3}, 'p_max = 0.3 MPa must be within (0, 0.2]'),
    ({'joint.mp.theta_min': 'low'}, "joint.mp.theta_min = 'low' must be a number"),
])
def test_inconsistent_topologies_are_refused(changes, words):
    with pytest.raises(TopologyError, match=re.escape(words)):
        HandModel.from_parameters(edit(changes))


def test_flexor_of_one_joint_cannot_be_extensor_of_another():
    p = edit({'joint.dip.extensor': 'p2'})
    p['joint.dip.ac'] = 0.1  # a lone group of its own, so only the cross-role rule is broken
    with pytest.raises(TopologyError, match="'p2' is the flexor of joint 'pip' and the extensor"):
        HandModel.from_parameters(p)


def test_with_parameters_is_all_or_nothing():
    m = HandModel.from_parameters(base())
    m2 = m.with_parameters({'gains.mp.p': 0.6, 'joint.mp.ac': 0.18})
    assert m2.spec('mp').gains.p == 0.6 and m2.spec('mp').ac == 0.18
    with pytest.raises(TopologyError):
        m.with_parameters({'gains.mp.p': 0.7, 'joint.mp.ac': 5.0})
    assert m.spec('mp').gains.p == 0.51 and m.spec('mp').ac == 0.2


def test_lookups_name_the_known_entries():
    m = HandModel.from_parameters(base())
    with pytest.raises(TopologyError, match=r"unknown joint 'wrist' \(joints: \['dip'"):
        m.joint_index('wrist')
    with pytest.raises(TopologyError, match="unknown actuator 'x'"):
        m.actuator_index('x')
