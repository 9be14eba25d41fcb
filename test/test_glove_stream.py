"""agonist_ros.devices.glove_stream re-exports the glove stream's modules under one name."""

import importlib

from agonist_ros.devices import glove_stream
import pytest

MODULES = ('channel_map', 'glove_receiver', 'glove_sender', 'glove_wire', 'jump_guard',
           'sensor_backend', 'sequence_filter')


@pytest.mark.parametrize('name', glove_stream.__all__)
def test_every_exported_name_is_the_object_of_its_own_module(name):
    owners = [m for m in MODULES
              if getattr(importlib.import_module(f'agonist_ros.devices.{m}'), name, None)
              is getattr(glove_stream, name)]
    assert owners, f'{name} is not defined by any of {MODULES}'


def test_the_names_code_was_written_against_are_there():
    # what sensor_bridge, the emulators, the benches and a tracker backend import
    for name in ('SensorBackend', 'BackendStats', 'OnSample', 'GloveReceiver', 'GloveSender',
                 'ChannelMap', 'JumpGuard', 'SequenceFilter', 'decode_packet',
                 'encode_packet', 'HEADER_SIZE', 'SEQ_MOD', 'UNIT_CODES', 'MappingError'):
        assert hasattr(glove_stream, name), name
