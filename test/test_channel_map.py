"""ChannelMap: glove channels -> calibrated joint angles."""

import math

from agonist_ros.devices.channel_map import ChannelError, ChannelMap, JointChannel, MappingError
from agonist_ros.devices.glove_wire import GloveSample
import pytest


def _sample(values, unit='rad'):
    return GloveSample(sequence=0, device_time=0.0, unit=unit, values=tuple(values))


def test_channel_map_sign_offset_scale():
    cmap = ChannelMap.from_dict({
        'dip': {'channel': 2, 'sign': -1, 'offset': 0.1, 'scale': 2.0},
        'pip': {'channel': 0},
        'mp': {'channel': 1, 'offset': -0.5},
    })
    assert cmap.joints == ('dip', 'pip', 'mp')
    angles = cmap.apply(_sample([0.3, 0.2, 0.25]))
    assert angles == pytest.approx([-1 * 2.0 * 0.25 + 0.1, 0.3, 0.2 - 0.5])
    assert cmap.required_channels == 3


def test_channel_map_converts_degrees():
    cmap = ChannelMap.from_dict({'mp': {'channel': 0, 'sign': -1.0}})
    assert cmap.apply(_sample([90.0], unit='deg')) == pytest.approx([-math.pi / 2])


def test_channel_map_from_flat_parameters_and_order():
    params = {'glove.mp.channel': 4, 'glove.mp.sign': -1.0, 'glove.dip.channel': 0,
              'glove.dip.scale': 0.5, 'other.param': 1}
    cmap = ChannelMap.from_flat(params, joints=['dip', 'mp'])
    assert cmap.joints == ('dip', 'mp')
    assert cmap.entries == (JointChannel(0, scale=0.5), JointChannel(4, sign=-1.0))
    with pytest.raises(MappingError, match='sample has 3 channels, the channel map needs 5'):
        cmap.apply(_sample([0.0] * 3))


@pytest.mark.parametrize('d, joints, words', [
    ({'mp': {'channel': -1}}, None, ['mp', 'channel', '-1']),
    ({'mp': {'channel': 0, 'sign': 0.5}}, None, ['sign', '0.5']),
    ({'mp': {'channel': 0, 'scale': 0.0}}, None, ['scale', '0.0', '> 0']),
    ({'mp': {'channel': 0, 'offset': math.nan}}, None, ['offset', 'nan']),
    ({'mp': {'sign': 1.0}}, None, ['mp', 'needs a channel']),
    ({'mp': {'channel': 0, 'gain': 1.0}}, None, ['gain', 'allowed']),
    ({'mp': {'channel': 0}}, ['mp', 'pip'], ['pip']),
    ({'mp': {'channel': 0}, 'xx': {'channel': 1}}, ['mp'], ['unknown joint', 'xx']),
    ({'mp': 3}, None, ['mp', 'mapping']),
    ({}, None, ['at least one joint']),
])
def test_channel_map_validation(d, joints, words):
    with pytest.raises(ValueError) as err:
        ChannelMap.from_dict(d, joints)
    for word in words:
        assert word in str(err.value)


@pytest.mark.parametrize('params, message', [
    ({'map.mp.channel': 0, 'map.mp.sign': 0.5}, "parameter 'map.mp.sign' = 0.5: sign must be "
     '+1 or -1'),
    ({'map.mp.channel': 0, 'map.mp.scale': 0.0}, "parameter 'map.mp.scale' = 0.0: scale must "
     'be > 0'),
    ({'map.mp.channel': 4000}, "parameter 'map.mp.channel' = 4000: channel must be an integer "
     'in [0, 1023]'),
])
def test_from_flat_names_the_parameter_the_value_and_the_rule(params, message):
    with pytest.raises(ChannelError) as err:
        ChannelMap.from_flat(params, ['mp'], prefix='map')
    assert str(err.value).startswith(message), str(err.value)
