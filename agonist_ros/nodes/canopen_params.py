"""
The ``layout.protocol`` choice and the ``canopen.*`` parameter block, declared from one table.

valve_driver and plant_sim declare the same parameters from
:data:`agonist_ros.devices.canopen_layout.PARAMETERS`, so a config's canopen block means the
same to the driver and to the emulated modules.
"""

from agonist_ros.devices.canopen_layout import CanopenLayout, PARAMETERS
from agonist_ros.nodes import common

#: Values of ``layout.protocol``.
PROTOCOLS = ('raw', 'canopen')


def declare_protocol(node) -> str:
    """
    Declare ``layout.protocol`` and every ``canopen.<name>`` (read-only); return the protocol.

    Raises ``ValueError`` naming the parameter and the allowed values for an unknown protocol.
    """
    protocol = common.declare(
        node, 'layout.protocol', 'raw', "Regulator protocol: raw (the project's frame layout, "
        'layout.*) or canopen (CiA 401 analogue-output modules, canopen.*)', read_only=True)
    for name, default, description, lo, hi in PARAMETERS:
        array = isinstance(default, list)
        common.declare(node, f'canopen.{name}', default, f'canopen layout: {description}',
                       None if array else lo, None if array else hi, read_only=True)
    if protocol not in PROTOCOLS:
        raise ValueError(f'layout.protocol = {protocol!r} is not one of {list(PROTOCOLS)}')
    return protocol


def canopen_layout(node) -> CanopenLayout:
    """Build the :class:`CanopenLayout` of the ``canopen.*`` parameters (ValueError if bad)."""
    values = {}
    for name, *_ in PARAMETERS:
        value = node.get_parameter(f'canopen.{name}').value
        values[name] = value if isinstance(value, (str, int, float)) else list(value)
    return CanopenLayout.from_dict(values)
