"""
Read a ROS 2 parameters YAML (``--params-file`` format) without ROS.

The offline tools (simulator, experiments, calibration, demo) read the same ``config/*.yaml``
the nodes get, so there is one source of truth. The ``/**`` block is shared by every node;
a node's own block overrides it. Nested mappings are flattened with ``.`` exactly as
rcl's YAML parser does (``joint: {mp: {ac: 0.2}}`` and ``joint.mp.ac: 0.2`` are the same).
"""

from dataclasses import dataclass
import os
from typing import Any, Dict, Mapping, Optional

import yaml

CONFIG_NAMES = ('one_dof', 'one_dof_tracker', 'index_finger', 'squse_hand')


def flatten(tree: Mapping[str, Any], prefix: str = '') -> Dict[str, Any]:
    """Flatten nested mappings into dotted parameter names."""
    out: Dict[str, Any] = {}
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, Mapping):
            out.update(flatten(value, name + '.'))
        else:
            out[name] = value
    return out


def _block(doc: Mapping[str, Any], node_key: str) -> Dict[str, Any]:
    entry = doc.get(node_key)
    if entry is None:
        return {}
    if not isinstance(entry, Mapping) or 'ros__parameters' not in entry:
        raise ValueError(f'block {node_key!r} has no ros__parameters mapping')
    return flatten(entry['ros__parameters'] or {})


def load_parameters(path: str, node: str = 'ar_ac_controller') -> Dict[str, Any]:
    """Return the flat parameters ``node`` would get from the YAML file at ``path``."""
    with open(path, encoding='utf-8') as f:
        doc = yaml.safe_load(f)
    if not isinstance(doc, Mapping):
        raise ValueError(f'{path}: not a ROS 2 parameters file (top level must be a mapping)')
    params = _block(doc, '/**')
    for key in (node, '/' + node, '/**/' + node):
        params.update(_block(doc, key))
    return params


def config_dir() -> str:
    """Directory of the shipped configs: the installed share/ or the source tree."""
    here = os.path.dirname(os.path.abspath(__file__))
    source = os.path.normpath(os.path.join(here, '..', '..', 'config'))
    if os.path.isdir(source):
        return source
    # colcon install: <prefix>/lib/pythonX.Y/site-packages/agonist_ros/core -> <prefix>/share
    installed = os.path.normpath(
        os.path.join(here, '..', '..', '..', '..', '..', 'share', 'agonist_ros', 'config'))
    if os.path.isdir(installed):
        return installed
    try:
        from ament_index_python.packages import get_package_share_directory
        return os.path.join(get_package_share_directory('agonist_ros'), 'config')
    except (ImportError, LookupError):
        return source


def config_path(name_or_path: str) -> str:
    """Resolve a shipped config's name (:data:`CONFIG_NAMES`) or a path to a YAML file."""
    if os.path.sep in name_or_path or name_or_path.endswith('.yaml'):
        if not os.path.isfile(name_or_path):
            raise FileNotFoundError(f'parameters file {name_or_path!r} does not exist')
        return name_or_path
    path = os.path.join(config_dir(), name_or_path + '.yaml')
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f'unknown config {name_or_path!r} (shipped: {", ".join(CONFIG_NAMES)}; '
            f'or give a path to a parameters YAML)')
    return path


@dataclass(frozen=True)
class ParamSpec:
    """
    One parameter's declaration: name, default, description, range, read-only.

    The table of a parameter group (``can.*``, ``layout.*``) is a tuple of these, declared
    by every node that uses the group (``agonist_ros.nodes.common.declare_table``).
    ``default`` None declares a parameter without a value of type ``array``
    (``'integer_array'``, ``'string_array'``, ``'double_array'``): unset unless given.
    """

    name: str
    default: Any
    description: str
    lo: Optional[float] = None
    hi: Optional[float] = None
    read_only: bool = True
    array: str = ''

    def __post_init__(self) -> None:
        if self.default is None and self.array not in ('integer_array', 'string_array',
                                                       'double_array'):
            raise ValueError(f'{self.name}: a parameter without a default needs its array '
                             f'type, got {self.array!r}')
