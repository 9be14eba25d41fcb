"""
One conversion used on every control cycle: a sequence of numbers -> a list of Python floats.

At the sizes of this package (1 to a few dozen values) numpy's cost per call is most of the
work, so the per-cycle paths (controller, safety gate, CAN encoder) compute with lists. This
is their common entry: the input types the nodes actually see are converted directly, and
anything else is left to the caller's numpy path, which defines the numbers and the errors.
"""

import array
from typing import Any, List, Optional

import numpy as np

_PLAIN_NUMBER_TYPES = frozenset((float, int))


def plain_floats(values: Any) -> Optional[List[float]]:
    """
    Return ``values`` as a new list of Python floats, or None if it needs the numpy path.

    Handles what rclpy delivers (``array.array('d')``), 1-D float64 arrays and lists/tuples
    of plain floats and ints (bools and other scalar types take the numpy path), giving the
    same numbers as ``np.asarray(values, dtype=float)``. Lengths and finiteness are the
    caller's checks.
    """
    kind = type(values)
    if kind is array.array:
        return values.tolist() if values.typecode == 'd' else None
    if kind is list or kind is tuple:
        types = set(map(type, values))
        if types == {float}:
            return list(values)
        if types <= _PLAIN_NUMBER_TYPES:
            try:
                return [float(x) for x in values]
            except OverflowError:   # an int beyond float range: let numpy raise
                return None
        return None
    if kind is np.ndarray and values.ndim == 1 and values.dtype == np.float64:
        return values.tolist()
    return None
