"""
The ``can.*`` and ``layout.*`` parameter groups: one table each, for every node on the bus.

valve_driver and plant_sim declare both groups from these tables
(``agonist_ros.nodes.common.declare_table``), so a name, default, range or description
exists once. :func:`bus_arguments` and :func:`layout_from_parameters` turn the declared
values into :func:`can.Bus` arguments and a :class:`~agonist_ros.devices.can_codec.RawLayout`;
a value they cannot use raises ``ValueError`` naming the parameter, the value and the rule.
The ``layout.*`` defaults are :class:`RawLayout`'s own. Nothing here imports rclpy.
"""

from dataclasses import fields
from typing import Any, Dict, Mapping, Optional

from agonist_ros.core.params import ParamSpec
from agonist_ros.devices.can_codec import RawCodec, RawLayout
import can

#: python-can's default multicast group (IPv4) for ``udp_multicast`` when no channel is given.
UDP_MULTICAST_GROUP = '239.74.163.2'
#: Channel used when ``can.channel`` is empty, per interface.
DEFAULT_CHANNELS = {'virtual': 'agonist', 'socketcan': 'can0',
                    'udp_multicast': UDP_MULTICAST_GROUP}

CAN_PARAMETERS = (
    ParamSpec('can.interface', 'virtual', 'python-can interface: socketcan (lab PC), virtual '
              '(one process), udp_multicast (across processes, never leaves this host)'),
    ParamSpec('can.channel', '', 'python-can channel (can0, a virtual bus name, a multicast '
              f'group); empty = the interface default {DEFAULT_CHANNELS}'),
    ParamSpec('can.bitrate', 1000000, 'CAN bit rate, bit/s (0 = leave the interface as '
              'configured)', 0, 8000000),
    ParamSpec('can.port', 43113, 'UDP port of the udp_multicast interface', 1, 65535),
)

_LAYOUT = {f.name: f.default for f in fields(RawLayout)}
_LAYOUT_DOC = {
    'command_base_id': ('ID of command frame 0 (frame k on base + k)', 0, 0x1FFFFFFF),
    'feedback_base_id': ('ID of feedback frame 0; -1 = the regulators send no feedback',
                         -1, 0x1FFFFFFF),
    'channels_per_frame': ('16-bit channels per 8-byte frame', 1, 4),
    'full_scale_mpa': ('MPa at 65535 counts (the largest encodable pressure)', 1e-6, 10.0),
    'byte_order': ('byte order of every channel: little | big', None, None),
    'is_extended_id': ('29-bit (extended) arbitration IDs', None, None),
}
LAYOUT_PARAMETERS = tuple(
    ParamSpec(f'layout.{key}', -1 if _LAYOUT[key] is None else _LAYOUT[key],
              f'Raw CAN layout: {doc} (docs/can_protocol.md)', lo, hi)
    for key, (doc, lo, hi) in _LAYOUT_DOC.items()) + (
    ParamSpec('layout.channel_map', None, 'Raw CAN layout: wire slot of every actuator '
              '(unset = identity; docs/can_protocol.md)', array='integer_array'),)


def bus_arguments(values: Mapping[str, Any]) -> Dict[str, Any]:
    """
    Return ``interface``, ``channel``, ``bitrate`` (None: as configured) and ``bus_kwargs``.

    ``udp_multicast`` always gets ``hop_limit=0`` (frames never leave this host) and
    ``can.port``; an empty ``can.channel`` is the interface's :data:`DEFAULT_CHANNELS` entry.
    """
    interface = values['can.interface']
    if interface not in can.VALID_INTERFACES:
        raise ValueError(f"parameter 'can.interface' = {interface!r} is not a python-can "
                         f'interface (one of {", ".join(sorted(can.VALID_INTERFACES))})')
    channel = values['can.channel'] or DEFAULT_CHANNELS.get(interface, '')
    kwargs: Dict[str, Any] = {}
    if interface == 'udp_multicast':
        kwargs = {'port': int(values['can.port']), 'hop_limit': 0}
    return {'interface': interface, 'channel': channel,
            'bitrate': int(values.get('can.bitrate', 0) or 0) or None, 'bus_kwargs': kwargs}


def layout_from_parameters(values: Mapping[str, Any],
                           n_channels: Optional[int] = None) -> RawLayout:
    """
    Return the :class:`RawLayout` of the ``layout.*`` values (and check it for ``n_channels``).

    An error names the parameter and its value, then RawLayout's rule.
    """
    given = {key[len('layout.'):]: value for key, value in values.items()
             if key.startswith('layout.') and key[len('layout.'):] in _LAYOUT}
    given['channel_map'] = given.get('channel_map') or []
    try:
        layout = RawLayout.from_dict(given)
        if n_channels is not None:
            RawCodec(layout, n_channels)
    except ValueError as exc:
        text = str(exc)
        key = next((k for k in _LAYOUT if text.startswith(k)),
                   next((k for k in _LAYOUT if k in text), None))
        if key is None or text.startswith('command IDs'):
            ids = {k: given.get(k) for k in ('command_base_id', 'feedback_base_id')}
            raise ValueError(f"parameters 'layout.command_base_id' = {ids['command_base_id']}, "
                             f"'layout.feedback_base_id' = {ids['feedback_base_id']} for "
                             f'{n_channels} actuators: {text}') from None
        if key == 'channel_map' and 'n_channels' in text:
            raise ValueError(f"parameter 'layout.channel_map' = {given[key]} must list one "
                             f"wire slot per entry of 'actuators' ({n_channels}): {text}") \
                from None
        raise ValueError(f"parameter 'layout.{key}' = {given.get(key)!r}: {text}") from None
    return layout
