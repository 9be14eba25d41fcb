"""The can.* and layout.* parameter groups: one table, declared alike by every node on the bus."""

from dataclasses import fields
import os
import socket
import uuid

from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.devices.can_bus import ValveBus
from agonist_ros.devices.can_codec import RawLayout
from agonist_ros.devices.can_params import (
    bus_arguments, CAN_PARAMETERS, DEFAULT_CHANNELS, layout_from_parameters, LAYOUT_PARAMETERS)
from agonist_ros.nodes.bringup import free_udp_port
from agonist_ros.nodes.plant_sim import PlantSimNode
from agonist_ros.nodes.valve_driver import ValveDriverNode
import pytest
import rclpy
from rclpy.parameter import Parameter

DEFAULTS = {s.name: s.default for s in CAN_PARAMETERS + LAYOUT_PARAMETERS}


def test_layout_defaults_are_raw_layouts_own():
    layout = layout_from_parameters(DEFAULTS)
    assert layout == RawLayout()
    assert {s.name for s in LAYOUT_PARAMETERS} == {f'layout.{f.name}' for f in fields(RawLayout)}


@pytest.mark.parametrize('config', ['one_dof', 'index_finger', 'squse_hand'])
def test_the_shipped_configs_give_the_documented_layout(config):
    params = load_parameters(config_path(config), 'valve_driver')
    assert layout_from_parameters({**DEFAULTS, **params}) == RawLayout()


@pytest.mark.parametrize('values, words', [
    ({'layout.byte_order': 'middle'}, ["'layout.byte_order' = 'middle'", 'little']),
    ({'layout.channels_per_frame': 5}, ["'layout.channels_per_frame' = 5", '[1, 4]']),
    ({'layout.channel_map': [0, 0]}, ["'layout.channel_map' = [0, 0]", 'more than once']),
    ({'layout.channel_map': [0, 1, 2]}, ["'layout.channel_map' = [0, 1, 2]", "'actuators' (2)"]),
    ({'layout.feedback_base_id': 0x200}, ["'layout.command_base_id' = 512",
                                          "'layout.feedback_base_id' = 512", 'overlap']),
    ({'can.interface': 'can0'}, ["'can.interface' = 'can0' is not a python-can interface",
                                 'socketcan']),
])
def test_a_value_the_bus_cannot_use_names_the_parameter(values, words):
    with pytest.raises(ValueError) as err:
        layout_from_parameters({**DEFAULTS, **values}, 2)
        bus_arguments({**DEFAULTS, **values})
    for word in words:
        assert word in str(err.value)


def test_udp_multicast_never_leaves_the_host():
    port = free_udp_port()
    args = bus_arguments({**DEFAULTS, 'can.interface': 'udp_multicast', 'can.port': port})
    assert args['channel'] == DEFAULT_CHANNELS['udp_multicast']
    assert args['bus_kwargs'] == {'port': port, 'hop_limit': 0}
    with ValveBus(RawLayout(), 2, args['interface'], args['channel'],
                  bus_kwargs=args['bus_kwargs']) as valves:
        with socket.socket(fileno=os.dup(valves.bus.fileno())) as sock:
            if sock.family == socket.AF_INET6:
                hops = sock.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS)
            else:
                hops = sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL)
    assert hops == 0


def _described(node, names):
    return {d.name: (d.description, d.read_only, d.integer_range, d.floating_point_range)
            for d in node.describe_parameters(names)}


def test_valve_driver_and_plant_sim_declare_the_groups_alike(tmp_path):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file', config_path('one_dof')])
    channel = f'params-{uuid.uuid4().hex}'
    common = [Parameter('can.interface', value='virtual'), Parameter('can.channel', value=channel)]
    try:
        driver = ValveDriverNode(context=ctx, parameter_overrides=common + [
            Parameter('autostart', value=False),
            Parameter('stop_latch_file', value=str(tmp_path / 'latch'))])
        plant = PlantSimNode(context=ctx, parameter_overrides=common + [
            Parameter('glove.port', value=free_udp_port())])
        try:
            names = [s.name for s in CAN_PARAMETERS + LAYOUT_PARAMETERS]
            assert _described(driver, names) == _described(plant, names)
            values = {}
            for node in (driver, plant):
                values[node.get_name()] = [
                    node.get_parameter_or(name, Parameter(name, value=None)).value
                    for name in names]
            assert values['valve_driver'] == values['plant_sim']
        finally:
            plant.destroy_node()
            driver.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
