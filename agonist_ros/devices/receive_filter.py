"""
Receive filters: let a python-can bus deliver only the arbitration IDs a device decodes.

A regulator bus carries command frames, feedback frames and possibly other devices' traffic;
each side decodes only its own IDs. Without a filter, python-can's Notifier thread wakes, and
takes the GIL, for every frame on the bus, including (on ``udp_multicast``) every frame the
process itself sends: the interface loops a socket's own datagrams back to it. In a process
that also runs the executor, those wake-ups delay the next command.

:func:`apply_receive_filter` installs the filter at the lowest level the interface offers:

* every interface: python-can's ``set_filters`` (exact IDs, standard and extended alike, so a
  frame with the right number but the wrong ID type still reaches the decoder and is counted
  as malformed). On ``socketcan`` python-can puts these into the kernel (``CAN_RAW_FILTER``);
  on ``virtual`` they act in the receiving thread.
* ``udp_multicast``: in addition a classic BPF socket filter (``SO_ATTACH_FILTER``, Linux) on
  the bus's socket, so datagrams for other IDs are dropped in the kernel and never wake the
  thread. The program reads the arbitration ID from python-can's msgpack frame encoding
  (:func:`can.interfaces.udp_multicast.utils.pack_message`: a fixed-order map whose first
  field is a float64 timestamp). A datagram without that layout is dropped as well: python-can
  could not decode it (``recv`` would raise ``CanOperationError`` and take the receiving
  thread through its error path for one stray packet on the group). The tests send frames
  through python-can itself, so a change of its encoding fails them rather than passing
  unnoticed.

Nothing here imports rclpy.
"""

import ctypes
import os
import socket
import struct
from typing import Iterable, List, Sequence, Tuple

import can

#: ``SO_ATTACH_FILTER`` from <asm-generic/socket.h> (Python's socket module does not export it).
SO_ATTACH_FILTER = 26
#: Largest CAN arbitration ID (29-bit extended).
_ID_MASK = 0x1FFFFFFF

# Classic BPF opcodes (<linux/filter.h>).
_LD_W_ABS, _LD_H_ABS, _LD_B_ABS = 0x20, 0x28, 0x30
_JA, _JEQ, _JGT, _JGE = 0x05, 0x15, 0x25, 0x35
_RET = 0x06
_ACCEPT_ALL = 0xFFFFFFFF   # return value: keep the whole datagram
_DROP = 0

#: Datagram offset of the msgpack payload: a UDP socket filter sees the packet from the UDP
#: header (8 bytes) on.
_UDP_HEADER = 8
#: The fixed head of ``pack_message`` output: map of 11 entries, key "timestamp", a float64.
_HEAD = b'\x8b\xa9timestamp\xcb'
#: Offset of the key "arbitration_id" (after the 8 bytes of the float64) and the key itself.
_ID_KEY_AT = len(_HEAD) + 8
_ID_KEY = b'\xaearbitration_id'
#: Offset of the arbitration ID's msgpack type byte.
_ID_AT = _ID_KEY_AT + len(_ID_KEY)
# msgpack unsigned integer forms: positive fixint < 0x80, uint8, uint16, uint32.
_FIXINT_END, _UINT8, _UINT16, _UINT32 = 0x80, 0xCC, 0xCD, 0xCE


def id_ranges(ids: Iterable[int]) -> List[Tuple[int, int]]:
    """Sort ``ids`` into inclusive contiguous ranges: {1, 2, 3, 7} -> [(1, 3), (7, 7)]."""
    ranges: List[Tuple[int, int]] = []
    for value in sorted(set(ids)):
        if isinstance(value, bool) or not (isinstance(value, int) and 0 <= value <= _ID_MASK):
            raise ValueError(f'arbitration ID {value!r} is outside 0 .. 0x{_ID_MASK:X}')
        if ranges and value == ranges[-1][1] + 1:
            ranges[-1] = (ranges[-1][0], value)
        else:
            ranges.append((value, value))
    return ranges


def udp_multicast_program(ids: Iterable[int]) -> List[Tuple[int, int, int, int]]:
    """
    Return the classic BPF program that keeps python-can ``udp_multicast`` frames with ``ids``.

    Each instruction is ``(code, jt, jf, k)``. Datagrams in python-can's encoding whose
    arbitration ID is in ``ids`` are kept whole; all others, including datagrams in any
    other layout, return 0 (dropped). An empty ``ids`` drops everything.
    """
    program: List[list] = []   # [code, jt, jf, k] with jt/jf as label names or None

    def emit(code: int, k: int = 0, jt: object = None, jf: object = None) -> None:
        program.append([code, jt, jf, k])

    labels = {}

    def label(name: str) -> None:
        labels[name] = len(program)

    base = _UDP_HEADER
    for start, chunk in _chunks(_HEAD, 0) + _chunks(_ID_KEY, _ID_KEY_AT):
        code = {4: _LD_W_ABS, 2: _LD_H_ABS, 1: _LD_B_ABS}[len(chunk)]
        emit(code, base + start)
        emit(_JEQ, int.from_bytes(chunk, 'big'), None, 'drop')
    emit(_LD_B_ABS, base + _ID_AT)                 # A = type byte (or the fixint itself)
    emit(_JGE, _FIXINT_END, None, 'id')            # fixint: A is the ID
    emit(_JEQ, _UINT8, 'u8', None)
    emit(_JEQ, _UINT16, 'u16', None)
    emit(_JEQ, _UINT32, None, 'drop')              # not an unsigned integer
    emit(_LD_W_ABS, base + _ID_AT + 1)
    emit(_JA, 'id')
    label('u16')
    emit(_LD_H_ABS, base + _ID_AT + 1)
    emit(_JA, 'id')
    label('u8')
    emit(_LD_B_ABS, base + _ID_AT + 1)
    label('id')
    for lo, hi in id_ranges(ids):                  # ascending: below lo means in none left
        emit(_JGE, lo, None, 'drop')
        emit(_JGT, hi, None, 'accept')
    label('drop')
    emit(_RET, _DROP)
    label('accept')
    emit(_RET, _ACCEPT_ALL)

    resolved = []
    for index, (code, jt, jf, k) in enumerate(program):
        if code == _JA:
            resolved.append((code, 0, 0, labels[k] - index - 1))
            continue
        jumps = [0 if target is None else labels[target] - index - 1 for target in (jt, jf)]
        if any(not 0 <= j <= 255 for j in jumps):
            raise ValueError(f'receive filter too long ({len(program)} instructions): use '
                             'fewer ID ranges')
        resolved.append((code, jumps[0], jumps[1], k))
    return resolved


def _chunks(data: bytes, offset: int) -> List[Tuple[int, bytes]]:
    """Split ``data`` into 4-, 2- and 1-byte pieces with their offsets (BPF load widths)."""
    pieces = []
    i = 0
    while i < len(data):
        width = 4 if len(data) - i >= 4 else (2 if len(data) - i >= 2 else 1)
        pieces.append((offset + i, data[i:i + width]))
        i += width
    return pieces


def attach_socket_filter(fd: int, program: Sequence[Tuple[int, int, int, int]]) -> None:
    """Attach a classic BPF ``program`` to the socket behind file descriptor ``fd``."""
    code = b''.join(struct.pack('=HBBI', *instruction) for instruction in program)
    buffer = ctypes.create_string_buffer(code, len(code))
    fprog = struct.pack('@HP', len(program), ctypes.addressof(buffer))
    # A duplicate descriptor names the same socket; the filter belongs to the socket.
    with socket.socket(fileno=os.dup(fd)) as sock:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)


def can_filters(ids: Iterable[int]) -> List[dict]:
    """python-can ``set_filters`` entries matching exactly ``ids`` (either ID type)."""
    return [{'can_id': value, 'can_mask': _ID_MASK} for value in ids]


def apply_receive_filter(bus: can.BusABC, ids: Iterable[int]) -> str:
    """
    Let ``bus`` deliver only frames with arbitration IDs in ``ids``; return where it filters.

    The result goes into diagnostics: ``'kernel (BPF) + python-can'`` on ``udp_multicast``
    (``'kernel (BPF): no frames'`` for an empty ``ids``), ``'kernel (SocketcanBus)'`` where
    python-can put the filter into the kernel, ``'python-can'`` where it filters in the
    receiving thread, ``'none'`` for an empty ``ids`` elsewhere (python-can reads an empty
    filter list as "everything"). If the kernel refuses the socket filter (no BPF), python-can's
    filter stays and the result says why (also for ID sets too scattered for one program).
    Raises ``ValueError`` for an ID outside 0..0x1FFFFFFF.
    """
    ids = sorted(set(ids))
    id_ranges(ids)   # validates, naming the bad ID
    if ids:
        bus.set_filters(can_filters(ids))
    if _is_udp_multicast(bus):
        try:
            program = udp_multicast_program(ids)
        except ValueError as exc:   # too many disjoint IDs for 8-bit jumps
            return f'python-can ({exc})' if ids else 'none'
        try:
            attach_socket_filter(bus.fileno(), program)
        except OSError as exc:
            return f'python-can (socket filter refused: {exc})' if ids else 'none'
        return 'kernel (BPF) + python-can' if ids else 'kernel (BPF): no frames'
    if not ids:
        return 'none'
    if getattr(bus, '_is_filtered', False):
        return f'kernel ({type(bus).__name__})'
    return 'python-can'


def _is_udp_multicast(bus: can.BusABC) -> bool:
    try:
        from can.interfaces.udp_multicast import UdpMulticastBus
    except ImportError:   # pragma: no cover - part of python-can
        return False
    return isinstance(bus, UdpMulticastBus)
