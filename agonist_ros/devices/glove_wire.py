"""
Glove stream wire format (``docs/sensor_stream.md``): packet layout, encoder, decoder (pure).

:func:`encode_packet` builds a datagram, :func:`decode_packet` parses one and raises
:class:`PacketError` with a ``kind`` (``KIND_*``) for anything malformed.
"""

from dataclasses import dataclass
import math
import struct
from typing import Dict, Sequence, Tuple

from agonist_ros.devices.checks import MalformedError, require_int
import numpy as np

MAGIC = b'AGLV'
VERSION = 1
UNIT_CODES = {'rad': 0, 'deg': 1}
UNIT_NAMES = {code: name for name, code in UNIT_CODES.items()}
#: magic (4s), version (B), unit (B), channel count (H), sequence (I), device time (d)
HEADER = struct.Struct('<4sBBHId')
HEADER_SIZE = HEADER.size  # 20 bytes
VALUE = struct.Struct('<f')
MAX_CHANNELS = 1024
SEQ_MOD = 1 << 32

# PacketError kinds
KIND_SHORT = 'short'
KIND_MAGIC = 'bad_magic'
KIND_VERSION = 'bad_version'
KIND_UNIT = 'bad_unit'
KIND_COUNT = 'count_mismatch'
KIND_NON_FINITE = 'non_finite'


class PacketError(MalformedError):
    """A datagram that is not a valid glove packet; ``kind`` says how (``KIND_*``)."""


@dataclass(frozen=True)
class GloveSample:
    """One decoded packet. ``values`` are in ``unit`` ('rad' or 'deg'), one per channel."""

    sequence: int
    device_time: float
    unit: str
    values: Tuple[float, ...]

    def values_rad(self) -> np.ndarray:
        """Channel values converted to radians."""
        v = np.asarray(self.values, dtype=float)
        return np.deg2rad(v) if self.unit == 'deg' else v


def encode_packet(sequence: int, device_time: float, values: Sequence[float],
                  unit: str = 'rad') -> bytes:
    """Build one datagram; raises ValueError naming the offending field."""
    require_int('sequence', sequence, 0, SEQ_MOD - 1)
    if isinstance(device_time, bool) \
            or not isinstance(device_time, (int, float, np.integer, np.floating)) \
            or not math.isfinite(device_time):
        raise ValueError(f'device_time must be a finite number of seconds, got {device_time!r}')
    if unit not in UNIT_CODES:
        raise ValueError(f'unit must be one of {sorted(UNIT_CODES)}, got {unit!r}')
    vals = [float(v) for v in values]
    if not 1 <= len(vals) <= MAX_CHANNELS:
        raise ValueError(f'channel count {len(vals)} is outside [1, {MAX_CHANNELS}]')
    for i, v in enumerate(vals):
        if not math.isfinite(v):
            raise ValueError(f'values[{i}] = {v} is not finite')
        if abs(v) > 3.4e38:
            raise ValueError(f'values[{i}] = {v} does not fit a float32')
    head = HEADER.pack(MAGIC, VERSION, UNIT_CODES[unit], len(vals), int(sequence),
                       float(device_time))
    return head + struct.pack(f'<{len(vals)}f', *vals)


#: count -> the compiled struct of that many little-endian float32 values (filled on use)
_VALUES: Dict[int, struct.Struct] = {}


def _values_struct(count: int) -> struct.Struct:
    packer = _VALUES.get(count)
    if packer is None:
        packer = _VALUES[count] = struct.Struct(f'<{count}f')
    return packer


def decode_packet(data: bytes) -> GloveSample:
    """Parse one datagram; raises :class:`PacketError` for anything malformed."""
    data = bytes(data)
    if len(data) < HEADER_SIZE:
        raise PacketError(KIND_SHORT, f'{len(data)} bytes, the header alone is {HEADER_SIZE}')
    magic, version, unit_code, count, sequence, device_time = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PacketError(KIND_MAGIC, f'magic {magic!r}, expected {MAGIC!r}')
    if version != VERSION:
        raise PacketError(KIND_VERSION, f'version {version}, this decoder reads {VERSION}')
    if unit_code not in UNIT_NAMES:
        raise PacketError(KIND_UNIT, f'unit code {unit_code}, expected one of '
                          f'{sorted(UNIT_NAMES)} ({UNIT_NAMES})')
    if not 1 <= count <= MAX_CHANNELS:
        raise PacketError(KIND_COUNT, f'channel count {count} is outside [1, {MAX_CHANNELS}]')
    expected = HEADER_SIZE + count * VALUE.size
    if len(data) != expected:
        raise PacketError(KIND_COUNT, f'{len(data)} bytes for {count} channels, expected '
                          f'{expected}')
    if not math.isfinite(device_time):
        raise PacketError(KIND_NON_FINITE, f'device time {device_time} is not finite')
    values = _values_struct(count).unpack_from(data, HEADER_SIZE)
    # float32 values sum to far below the float64 limit, so the sum is finite iff every
    # value is: one check, and the search for the culprit only when it fails.
    if not math.isfinite(sum(values)):
        for i, v in enumerate(values):
            if not math.isfinite(v):
                raise PacketError(KIND_NON_FINITE, f'channel {i} = {v} is not finite')
    return GloveSample(sequence, device_time, UNIT_NAMES[unit_code], values)
