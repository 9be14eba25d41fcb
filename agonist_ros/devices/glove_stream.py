"""
The glove stream's names in one module: re-exports of the modules that hold each idea.

Code written against this single module (``from agonist_ros.devices.glove_stream import
SensorBackend``) keeps working; nothing in agonist_ros imports it, and new code imports from
the module that holds the idea:

* :mod:`~agonist_ros.devices.glove_wire`: packet format, :func:`encode_packet`,
  :func:`decode_packet`, :class:`PacketError` and its kinds, :class:`GloveSample`;
* :mod:`~agonist_ros.devices.channel_map`: :class:`ChannelMap`, :class:`JointChannel`,
  :class:`MappingError`, :class:`ChannelError`;
* :mod:`~agonist_ros.devices.sequence_filter`: :class:`SequenceFilter`, :class:`SeqVerdict`;
* :mod:`~agonist_ros.devices.jump_guard`: :class:`JumpGuard`, :class:`JumpVerdict`;
* :mod:`~agonist_ros.devices.source_lock`: :class:`SourceLock`;
* :mod:`~agonist_ros.devices.sensor_backend`: :class:`SensorBackend`, :class:`BackendStats`,
  ``OnSample``;
* :mod:`~agonist_ros.devices.glove_receiver`: :class:`GloveReceiver`;
* :mod:`~agonist_ros.devices.glove_sender`: :class:`GloveSender`.
"""

from agonist_ros.devices.channel_map import (
    ChannelError, ChannelMap, JointChannel, MappingError)
from agonist_ros.devices.glove_receiver import GloveReceiver
from agonist_ros.devices.glove_sender import GloveSender
from agonist_ros.devices.glove_wire import (
    decode_packet, encode_packet, GloveSample, HEADER, HEADER_SIZE, KIND_COUNT, KIND_MAGIC,
    KIND_NON_FINITE, KIND_SHORT, KIND_UNIT, KIND_VERSION, MAGIC, MAX_CHANNELS, PacketError,
    SEQ_MOD, UNIT_CODES, UNIT_NAMES, VALUE, VERSION)
from agonist_ros.devices.jump_guard import JumpGuard, JumpVerdict
from agonist_ros.devices.sensor_backend import BackendStats, OnSample, SensorBackend
from agonist_ros.devices.sequence_filter import SequenceFilter, SeqVerdict
from agonist_ros.devices.source_lock import SourceLock

__all__ = [
    'BackendStats', 'ChannelError', 'ChannelMap', 'decode_packet', 'encode_packet',
    'GloveReceiver', 'GloveSample', 'GloveSender', 'HEADER', 'HEADER_SIZE', 'JointChannel',
    'JumpGuard', 'JumpVerdict', 'KIND_COUNT', 'KIND_MAGIC', 'KIND_NON_FINITE', 'KIND_SHORT',
    'KIND_UNIT', 'KIND_VERSION', 'MAGIC', 'MappingError', 'MAX_CHANNELS', 'OnSample',
    'PacketError', 'SEQ_MOD', 'SensorBackend', 'SeqVerdict', 'SequenceFilter', 'SourceLock',
    'UNIT_CODES', 'UNIT_NAMES', 'VALUE', 'VERSION',
]
