"""
The argument checks the device modules share; each error names the argument, rule and value.

* :func:`require_int`: an integer (not a bool; numpy integers too) in ``[lo, hi]``, or
  ``>= lo`` without ``hi``;
* :func:`require_positive`: a finite number > 0 (a time, a rate, a scale);
* :func:`parse_int`: an integer string from a parameter file (``'0x200'``, ``'512'``);
* :class:`MalformedError`: a received datagram or frame that a decoder refuses, with a
  ``kind`` that diagnostics count by.

No rclpy.
"""

import math
from typing import Any, Optional

import numpy as np


class MalformedError(ValueError):
    """A datagram or frame that does not fit its format; ``kind`` says how (stable strings)."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f'{kind}: {detail}')
        self.kind = kind
        self.detail = detail


def _unit(unit: str) -> str:
    return f' {unit}' if unit else ''


def require_int(name: str, value: Any, lo: int, hi: Optional[int] = None, unit: str = '',
                show_hex: bool = False) -> int:
    """
    Return ``value`` as an int if it is an integer in ``[lo, hi]`` (``>= lo``: no ``hi``).

    Otherwise ``ValueError`` naming ``name``, the range (with ``unit``) and the value, the
    value also in hex with ``show_hex`` (CAN IDs).
    """
    rule = f'>= {lo}' if hi is None else f'in [{lo}, {hi}]'
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f'{name} must be an integer {rule}{_unit(unit)}, got {value!r}')
    number = int(value)
    if number < lo or (hi is not None and number > hi):
        if hi is None:
            raise ValueError(f'{name} must be an integer {rule}{_unit(unit)}, got {value!r}')
        shown = f'{number} (0x{number:X})' if show_hex else f'{number}'
        raise ValueError(f'{name} = {shown} is outside [{lo}, {hi}]{_unit(unit)}')
    return number


def require_positive(name: str, value: Any, unit: str = 's') -> float:
    """Return ``value`` as a float if it is a finite number > 0, else ``ValueError``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(value) or value <= 0:
        raise ValueError(f'{name} must be a finite number > 0{_unit(unit)}, got {value!r}')
    return float(value)


def parse_int(name: str, value: Any) -> Any:
    """Return an integer string (``'0x200'``, ``'512'``) as an int; other values as given."""
    if isinstance(value, str):
        try:
            return int(value, 0)
        except ValueError:
            raise ValueError(f'{name} must be an integer (e.g. 512 or "0x200"), '
                             f'got {value!r}') from None
    return value
