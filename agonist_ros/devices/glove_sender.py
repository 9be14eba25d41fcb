"""Glove stream sender: encodes and sends packets over UDP (emulators, tests, exporters)."""

import socket
from typing import Any, Sequence

from agonist_ros.devices.checks import require_int
from agonist_ros.devices.glove_wire import encode_packet


class GloveSender:
    """Send glove packets to ``host:port`` over UDP (emulators and tests)."""

    def __init__(self, host: str = '127.0.0.1', port: int = 0) -> None:
        self.target = (host, require_int('port', port, 1, 65535))
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(self, sequence: int, device_time: float, values: Sequence[float],
             unit: str = 'rad') -> None:
        """Encode and send one packet."""
        self.send_raw(encode_packet(sequence, device_time, values, unit))

    def send_raw(self, data: bytes) -> None:
        """Send arbitrary bytes (malformed-packet tests)."""
        self._sock.sendto(bytes(data), self.target)

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()

    def __enter__(self) -> 'GloveSender':
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()
