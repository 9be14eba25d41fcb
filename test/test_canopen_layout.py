"""The canopen layout (pure): parameters, the configure plan, the heartbeat consumer rule."""

import math

from agonist_ros.devices.canopen_layout import (
    CanopenLayout, HeartbeatWatch, PARAMETERS, parse_output, PDO_DISABLED, plan_modules)
import canopen
import pytest


def _ods(layout):
    return {n: canopen.import_od(layout.eds_of(n), n) for n in layout.node_ids}


def _plans(layout, n):
    return plan_modules(layout, n, _ods(layout))


def test_every_parameter_of_the_table_is_a_layout_field():
    layout = CanopenLayout.from_dict({name: default for name, default, *_ in PARAMETERS})
    assert layout == CanopenLayout()


def test_default_scaling_is_0_to_10_v_for_0_to_0_2_mpa_on_a_16_bit_output():
    layout = CanopenLayout()
    assert layout.full_scale_mpa == pytest.approx(0.2)
    assert layout.to_counts(0.0) == 0
    assert layout.to_counts(0.2) == 0x7FFF
    assert layout.to_counts(0.1) == 16384   # 16383.5 rounds half to even
    assert layout.from_input_counts(0x7FFF) == pytest.approx(0.2)


@pytest.mark.parametrize('value', [-1e-9, 0.2000001, math.nan, math.inf])
def test_to_counts_refuses_what_the_gate_should_have_clamped(value):
    with pytest.raises(ValueError, match=r'outside \[0, 0.2\] MPa'):
        CanopenLayout().to_counts(value)


def test_offset_scaling_for_a_1_to_5_v_regulator():
    # 1-5 V on a 0-10 V output: 1 V = 3277 counts, 4 V span over 0.2 MPa
    layout = CanopenLayout(zero_counts=3277, counts_per_mpa=4 * 3276.7 / 0.2)
    assert layout.to_counts(0.0) == 3277
    assert layout.to_counts(0.2) == 3277 + 13107


@pytest.mark.parametrize('kwargs, words', [
    ({'node_ids': ()}, ['node_ids']),
    ({'node_ids': (2, 2)}, ['twice', '[2, 2]']),
    ({'node_ids': (0,)}, ['node_ids', '0', '[1, 127]']),
    ({'node_ids': (2, 3), 'eds': ('a.eds', 'b.eds', 'c.eds')}, ['eds', '3 entries']),
    ({'pc_node_id': 2}, ['pc_node_id = 2']),
    ({'channel_map': ((4, 1),)}, ['channel_map[0]', 'node 4', '[2]']),
    ({'channel_map': ((2, 1), (2, 1))}, ['twice', '2:1']),
    ({'heartbeat_period': 0.1, 'consumer_timeout': 0.1}, ['consumer_timeout = 0.1',
                                                          'heartbeat_period = 0.1']),
    ({'module_heartbeat_period': 0.2}, ['module_timeout', 'module_heartbeat_period']),
    ({'counts_per_mpa': 0.0}, ['counts_per_mpa', '0.0']),
    ({'error_behaviour': 3}, ['error_behaviour', '3', '[0, 2]']),
    ({'eds': ('no_such.eds',)}, ['no_such.eds', 'not found']),
])
def test_layout_refusals_name_the_parameter_and_the_value(kwargs, words):
    with pytest.raises(ValueError) as err:
        layout = CanopenLayout(**kwargs)
        layout.eds_of(layout.node_ids[0])   # the EDS is looked up when it is needed
    for word in words:
        assert word in str(err.value)


def test_from_dict_parses_channel_map_strings_and_refuses_unknown_keys():
    layout = CanopenLayout.from_dict({'node_ids': [2, 3], 'channel_map': ['3:2', '0x2:1']})
    assert layout.channel_map == ((3, 2), (2, 1))
    assert CanopenLayout.from_dict({'channel_map': ['']}).channel_map is None
    with pytest.raises(ValueError, match='unknown canopen key'):
        CanopenLayout.from_dict({'node_id': 2})
    with pytest.raises(ValueError, match='<node id>:<0x6411 sub-index>'):
        parse_output('2-1')


def test_the_plan_configures_the_fail_safe_and_the_rpdo_of_every_used_output():
    plan, = _plans(CanopenLayout(), 2)
    final = plan.final_values()
    assert final[(0x1017, 0)] == 20                       # module heartbeat, ms
    assert final[(0x1016, 1)] == (127 << 16) | 100         # watch node 127, 100 ms
    assert final[(0x1029, 1)] == 0                         # pre-operational on comm. error
    assert final[(0x6443, 1)] == final[(0x6443, 2)] == 1   # error mode on
    assert final[(0x6444, 1)] == final[(0x6444, 2)] == 0   # error value = vent
    assert (0x6443, 3) not in final                        # unused outputs untouched
    assert final[(0x1600, 0)] == 2
    assert final[(0x1600, 1)] == 0x64110110 and final[(0x1600, 2)] == 0x64110210
    assert final[(0x1400, 2)] == 255
    assert final[(0x1400, 1)] == 0x202                     # enabled, predefined COB-ID
    assert final[(0x1401, 1)] == 0x302 | PDO_DISABLED      # unused RPDO2 disabled
    assert final[(0x1A00, 1)] == 0x64010110 and final[(0x1800, 5)] == 10
    assert [(p.cob_id, p.subindices, p.actuators) for p in plan.rpdos] == [(0x202, (1, 2),
                                                                            (0, 1))]


def test_the_mapping_is_written_in_the_cia_301_order():
    plan, = _plans(CanopenLayout(), 2)
    rpdo = [(w.index, w.subindex, w.value) for w in plan.writes if w.index in (0x1400, 0x1600)]
    assert rpdo == [(0x1400, 1, 0x202 | PDO_DISABLED), (0x1600, 0, 0),
                    (0x1600, 1, 0x64110110), (0x1600, 2, 0x64110210), (0x1600, 0, 2),
                    (0x1400, 2, 255), (0x1400, 1, 0x202)]


def test_the_hand_spreads_over_four_modules_in_seven_rpdos():
    layout = CanopenLayout(node_ids=(2, 3, 4, 5))
    plans = _plans(layout, 25)
    assert [len(p.rpdos) for p in plans] == [2, 2, 2, 1]
    assert plans[3].rpdos[0].actuators == (24,)
    assert plans[3].tpdos[0].subindices == (1,)


def test_a_channel_map_wires_actuators_to_named_outputs():
    layout = CanopenLayout(node_ids=(2, 3), channel_map=((3, 5), (2, 1), (3, 6)))
    p2, p3 = _plans(layout, 3)
    assert p2.outputs == ((1, 1),)
    assert p3.rpdos[0].subindices == (5, 6) and p3.rpdos[0].actuators == (0, 2)


@pytest.mark.parametrize('kwargs, n, words', [
    ({}, 9, ['9 actuators', '8 analogue outputs']),
    ({'channel_map': ((2, 9),)}, 1, ['actuator 0', '0x6411:09', 'module 2', '1..8']),
    ({'channel_map': ((2, 1),)}, 2, ['channel_map has 1 entries', '(2)']),
    ({'input_counts_per_mpa': 0.0, 'channel_map': ((2, 1),)}, 1, None),
])
def test_plan_refusals_name_the_actuator_module_and_object(kwargs, n, words):
    layout = CanopenLayout(**kwargs)
    if words is None:
        plan, = _plans(layout, n)
        assert plan.tpdos == ()   # no feedback: every TPDO disabled
        assert plan.final_values()[(0x1800, 1)] & PDO_DISABLED
        return
    with pytest.raises(ValueError) as err:
        _plans(layout, n)
    for word in words:
        assert word in str(err.value)


# -- the heartbeat consumer rule, on a fake clock ---------------------------------------------
def test_a_watched_producer_is_lost_after_the_timeout_once_until_heard_again():
    w = HeartbeatWatch(0.1)
    w.arm(2, now=10.0)
    assert w.next_deadline() == pytest.approx(10.1)
    assert w.check(10.0999) == []
    assert w.beat(2, 10.05, state=5) is False
    assert w.check(10.1) == []                    # the beat moved the deadline
    assert w.check(10.16) == [(2, pytest.approx(0.11))]
    assert w.check(10.5) == []                    # reported once
    assert w.lost() == (2,) and w.next_deadline() is None
    assert w.beat(2, 10.6, state=127) is True     # heard again: watched anew
    assert w.state(2) == 127 and w.lost() == ()
    assert w.check(10.69) == [] and w.check(10.71) == [(2, pytest.approx(0.11))]


def test_an_unarmed_producer_is_watched_from_its_first_heartbeat():
    w = HeartbeatWatch(0.05)
    assert w.check(100.0) == [] and w.next_deadline() is None
    w.beat(127, 1.0)
    assert w.age(127, 1.02) == pytest.approx(0.02)
    assert w.check(1.05) == [(127, pytest.approx(0.05))]
    w.forget(127)
    assert w.watched() == () and math.isnan(w.age(127, 2.0))
