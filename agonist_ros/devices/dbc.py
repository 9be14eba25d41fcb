"""
A DBC file of the ``raw`` layout, generated from the layout parameters with ``cantools``.

``raw_dbc --config index_finger > raw.dbc`` writes one message per command frame
(``cmd_<k>``, ID ``command_base_id + k``) and per feedback frame (``fb_<k>``), one signal per
actuator (``cmd_<actuator>`` / ``fb_<actuator>``: 16 bit unsigned, the layout's byte order,
``full_scale_mpa / 65535`` MPa per count, at the actuator's wire slot). Then
``candump can0 | python -m cantools decode raw.dbc`` shows the pressures. Unused slots carry
no signal. Nothing here imports rclpy.
"""

import argparse
import sys
from typing import List, Optional, Sequence

from agonist_ros.core.params import config_path, load_parameters
from agonist_ros.devices.can_codec import BYTES_PER_CHANNEL, COUNTS_MAX, RawCodec, RawLayout
from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import BaseConversion

#: ``layout.<key>`` parameters of valve_driver that shape the raw layout.
LAYOUT_KEYS = ('command_base_id', 'feedback_base_id', 'channels_per_frame', 'full_scale_mpa',
               'byte_order', 'is_extended_id', 'channel_map')


def _signal(name: str, position: int, layout: RawLayout) -> Signal:
    bits = 8 * BYTES_PER_CHANNEL
    if layout.byte_order == 'little':
        start, order = 8 * BYTES_PER_CHANNEL * position, 'little_endian'
    else:   # DBC numbers a big-endian signal from its most significant bit
        start, order = 8 * BYTES_PER_CHANNEL * position + 7, 'big_endian'
    return Signal(name, start, bits, byte_order=order, is_signed=False,
                  conversion=BaseConversion.factory(scale=layout.full_scale_mpa / COUNTS_MAX),
                  minimum=0.0, maximum=layout.full_scale_mpa, unit='MPa')


def raw_layout_database(layout: RawLayout, actuators: Sequence[str]) -> Database:
    """Return the cantools database of ``layout`` for the named ``actuators`` (in order)."""
    names = [str(a) for a in actuators]
    if len(set(names)) != len(names) or not names:
        raise ValueError(f'actuators must be distinct names, got {names}')
    codec = RawCodec(layout, len(names))
    cpf = layout.channels_per_frame
    messages: List[Message] = []
    kinds = [('cmd', layout.command_base_id, 'valve_driver')]
    if layout.feedback_base_id is not None:
        kinds.append(('fb', layout.feedback_base_id, 'regulators'))
    for kind, base, sender in kinds:
        for k in range(codec.n_frames):
            signals = [_signal(f'{kind}_{name}', layout.slot_of(i) % cpf, layout)
                       for i, name in enumerate(names) if layout.slot_of(i) // cpf == k]
            messages.append(Message(
                base + k, f'{kind}_{k}', layout.bytes_per_frame, signals,
                senders=[sender], is_extended_frame=layout.is_extended_id,
                comment=('setpoints' if kind == 'cmd' else 'measured pressures')
                + f' of frame {k} (docs/can_protocol.md)'))
    return Database(messages=messages)


def layout_from_config(name_or_path: str):
    """Return ``(RawLayout, actuators)`` of a config's valve_driver block."""
    params = load_parameters(config_path(name_or_path), 'valve_driver')
    layout = RawLayout.from_dict({k: params[f'layout.{k}'] for k in LAYOUT_KEYS
                                  if f'layout.{k}' in params})
    actuators = params.get('actuators')
    if not actuators:
        raise ValueError(f'{name_or_path}: no "actuators" parameter')
    return layout, list(actuators)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Write the DBC of a config's raw layout (``raw_dbc --help``)."""
    parser = argparse.ArgumentParser(
        prog='raw_dbc', description=__doc__.strip().split('\n')[0] + ' Example: raw_dbc '
        '--config index_finger --out raw.dbc; candump can0 | python -m cantools decode raw.dbc')
    parser.add_argument('--config', default='one_dof', help='one_dof | index_finger | '
                        'squse_hand | a parameters YAML (its valve_driver layout.* and '
                        'actuators); default one_dof')
    parser.add_argument('--out', default='-', help='DBC file to write (default: stdout)')
    args = parser.parse_args(argv)
    try:
        layout, actuators = layout_from_config(args.config)
        text = raw_layout_database(layout, actuators).as_dbc_string()
    except (ValueError, FileNotFoundError) as exc:
        print(f'raw_dbc: {exc}', file=sys.stderr)
        return 2
    if args.out == '-':
        sys.stdout.write(text)
    else:
        with open(args.out, 'w', encoding='ascii') as f:
            f.write(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
