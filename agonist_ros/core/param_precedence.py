"""
Which ``--params-file`` / ``-p`` value a node gets, as rcl and rclpy (Jazzy) decide (pure).

rcl collects every ``--params-file`` and every ``-p`` of the ROS arguments, in the order
they are given, into one table of *node keys* (``/**``, ``valve_driver``, ``/valve_driver``,
``/*``, ...; ``valve_driver`` and ``/valve_driver`` are two keys). A plain ``-p name:=value``
goes under ``/**``, ``-p node:name:=value`` under the key ``node``. Then, measured here
(``test/test_param_precedence.py`` checks every rule below against rclpy):

1. **Keys in order of first appearance.** rclpy walks the keys in the order in which each
   first appeared and lets every key that matches the node's name overwrite the values of
   the keys before it. The shipped configs name ``/**`` first, so their node blocks beat a
   plain ``-p``, wherever it stands; a ``-p node:name:=value`` given *before* the file
   creates the key ``node`` before ``/**``, so the file's ``/**`` block beats it too.
2. **The last value within a key.** A later value for the same key and name replaces an
   earlier one of the same type: ``-p node:name:=value`` *after* the file beats the file's
   ``node:`` block.
3. **One value per type.** A key keeps one value per type and rclpy reads the first type
   set, in the order bool, integer, double, string, byte, bool, integer, double and string
   arrays. So a later ``-p node:can.bitrate:=500000.0`` (a double) does not replace the
   file's integer ``1000000``, while a later integer replaces a double (and the node then
   gets an integer).

:class:`Overrides` holds the arguments in order; :meth:`Overrides.resolve` returns what a
node gets and from where; :meth:`Overrides.shadowed` names every ``-p`` addressed to a node
that does not decide its value, why, and a form that does.
"""

from dataclasses import dataclass
import math
import re
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import yaml

#: The order in which rclpy reads a parameter's value of a node key (the first type set).
READ_ORDER = ('bool', 'integer', 'double', 'string', 'byte_array', 'bool_array',
              'integer_array', 'double_array', 'string_array')
#: The node key of a plain ``-p name:=value``.
ALL_NODES = '/**'


def value_type(value: Any) -> str:
    """Return the rcl type name of a YAML value (bool, integer, double, string, arrays)."""
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'integer'
    if isinstance(value, float):
        return 'double'
    if isinstance(value, bytes):
        return 'byte_array'
    if isinstance(value, (list, tuple)):
        first = value_type(value[0]) if value else 'string'
        return first + '_array' if first in ('bool', 'integer', 'double', 'string') \
            else 'string_array'
    return 'string'


def parse_value(text: str) -> Any:
    """Return the value of ``-p name:=<text>`` as rcl types it (YAML; anything else a string)."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if value is None:
        return text
    return value


def same_value(a: Any, b: Any) -> bool:
    """Return True if ``a`` and ``b`` are the same parameter value (500 and 500.0 are)."""
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b or (isinstance(a, float) and isinstance(b, float)
                          and math.isnan(a) and math.isnan(b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b))
    return a == b


@dataclass(frozen=True)
class Origin:
    """Where a value came from: ``-p <text>`` or ``--params-file <path>`` (key ``key``)."""

    kind: str      # 'rule' or 'file'
    text: str      # the rule as given (``node:name:=value``) or the file's path
    key: str       # the node key
    position: int  # index of the argument among the ROS arguments (order given)

    def describe(self) -> str:
        """Return the origin as a user writes it."""
        if self.kind == 'rule':
            return f'-p {self.text}'
        return f"--params-file {self.text} (its '{self.key}:' block)"


@dataclass(frozen=True)
class Rule:
    """One ``-p`` argument: its node key, parameter name, value and text."""

    key: str
    name: str
    value: Any
    origin: Origin
    value_text: str


@dataclass(frozen=True)
class Resolved:
    """The value a node gets for one parameter and where it came from."""

    value: Any
    origin: Origin


def _flatten(prefix: str, tree: Mapping[str, Any], out: Dict[str, Any]) -> None:
    for k, v in tree.items():
        name = f'{prefix}.{k}' if prefix else str(k)
        if isinstance(v, Mapping):
            _flatten(name, v, out)
        else:
            out[name] = v


def file_entries(doc: Mapping[str, Any]) -> List[Tuple[str, Dict[str, Any]]]:
    """Return ``(node key, {flat name: value})`` of a params file, in the file's order."""
    out: List[Tuple[str, Dict[str, Any]]] = []

    def walk(key: str, tree: Mapping[str, Any]) -> None:
        for k, v in tree.items():
            if k == 'ros__parameters' and isinstance(v, Mapping):
                flat: Dict[str, Any] = {}
                _flatten('', v, flat)
                out.append((key, flat))
            elif isinstance(v, Mapping):
                walk(f'{key}/{k}' if key else str(k), v)
    if isinstance(doc, Mapping):
        walk('', doc)
    return out


def ros_arguments(argv: Sequence[str]) -> List[Tuple[str, str]]:
    """
    Return ``('file', path)`` and ``('rule', 'name:=value')`` of ``argv`` in order.

    Only arguments inside ``--ros-args`` sections (up to ``--`` or the next section) count.
    """
    out: List[Tuple[str, str]] = []
    inside = False
    args = list(argv)
    i = 0
    while i < len(args):
        a = args[i]
        if a == '--ros-args':
            inside = True
        elif a == '--':
            inside = False
        elif inside and a in ('-p', '--param') and i + 1 < len(args):
            out.append(('rule', args[i + 1]))
            i += 1
        elif inside and a == '--params-file' and i + 1 < len(args):
            out.append(('file', args[i + 1]))
            i += 1
        i += 1
    return out


def split_rule(text: str) -> Tuple[str, str, str]:
    """Return ``(node key, name, value text)`` of ``[node:]name:=value``."""
    head, sep, value = text.partition(':=')
    if not sep:
        raise ValueError(f'-p {text!r} is not name:=value')
    node, colon, name = head.rpartition(':')
    return (node if colon else ALL_NODES), name, value


def key_matches(key: str, node_fqn: str) -> bool:
    """Return True if the node key ``key`` applies to the node ``node_fqn`` (as rclpy)."""
    key = key if key.startswith('/') else '/' + key
    pattern = key.replace('/*', r'(/\w+)')
    try:
        return re.fullmatch(pattern, node_fqn) is not None
    except re.error:
        return False


class Overrides:
    """The ``--params-file`` / ``-p`` arguments of a process, in order (module docstring)."""

    def __init__(self, writes: Sequence[Tuple[str, str, Any, Origin]],
                 rules: Sequence[Rule] = ()):
        #: ``(key, name, value, origin)`` in the order rcl takes them
        self.writes = list(writes)
        self.rules = list(rules)

    @classmethod
    def from_argv(cls, argv: Sequence[str],
                  load: Optional[Callable[[str], Any]] = None) -> 'Overrides':
        """Build from a command line; ``load(path)`` reads a params file (default: YAML)."""
        load = load or _load_yaml
        writes: List[Tuple[str, str, Any, Origin]] = []
        rules: List[Rule] = []
        for position, (kind, text) in enumerate(ros_arguments(argv)):
            if kind == 'file':
                try:
                    doc = load(text)
                except (OSError, yaml.YAMLError):
                    continue   # reported by the node's own start-up check
                for key, params in file_entries(doc):
                    origin = Origin('file', text, key, position)
                    writes += [(key, name, value, origin) for name, value in params.items()]
            else:
                try:
                    key, name, value_text = split_rule(text)
                except ValueError:
                    continue
                origin = Origin('rule', text, key, position)
                value = parse_value(value_text)
                writes.append((key, name, value, origin))
                rules.append(Rule(key, name, value, origin, value_text))
        return cls(writes, rules)

    def with_rule(self, text: str) -> 'Overrides':
        """Return a copy with ``-p text`` appended after every argument."""
        key, name, value_text = split_rule(text)
        position = 1 + max((o.position for _, _, _, o in self.writes), default=-1)
        origin = Origin('rule', text, key, position)
        value = parse_value(value_text)
        return Overrides(self.writes + [(key, name, value, origin)],
                         self.rules + [Rule(key, name, value, origin, value_text)])

    def _table(self) -> List[Tuple[str, Dict[str, Dict[str, Tuple[Any, Origin]]]]]:
        """Return ``[(key, {name: {type: (value, origin)}})]`` in first-appearance order."""
        order: List[str] = []
        table: Dict[str, Dict[str, Dict[str, Tuple[Any, Origin]]]] = {}
        for key, name, value, origin in self.writes:
            if key not in table:
                table[key] = {}
                order.append(key)
            table[key].setdefault(name, {})[value_type(value)] = (value, origin)
        return [(k, table[k]) for k in order]

    def resolve(self, node_fqn: str) -> Dict[str, Resolved]:
        """Return ``{name: Resolved}`` of every parameter the arguments give ``node_fqn``."""
        out: Dict[str, Resolved] = {}
        for key, params in self._table():
            if not key_matches(key, node_fqn):
                continue
            for name, slots in params.items():
                kind = next(t for t in READ_ORDER if t in slots)
                value, origin = slots[kind]
                out[name] = Resolved(value, origin)
        return out

    def rules_for(self, node_fqn: str) -> List[Rule]:
        """Return the ``-p`` rules whose key applies to ``node_fqn``, in order."""
        return [r for r in self.rules if key_matches(r.key, node_fqn)]

    def shadowed(self, node_fqn: str, declared: Mapping[str, Any],
                 local: Iterable[str] = ()) -> List[str]:
        """
        Return one line per ``-p`` addressed to ``node_fqn`` that does not set its value.

        ``declared``: the node's values of the parameters the rules name (a name the node
        does not declare is absent); ``local``: names the process sets itself (overrides
        given to the node's constructor, which win over every argument). A rule whose value
        the node has anyway (the same value from elsewhere) is not reported.
        """
        resolved = self.resolve(node_fqn)
        node = node_fqn.rsplit('/', 1)[-1]
        local = set(local)
        lines = []
        for rule in self.rules_for(node_fqn):
            name = rule.name
            if name not in declared:
                if rule.key != ALL_NODES:
                    lines.append(f'-p {rule.origin.text} has no effect: {node_fqn} declares no '
                                 f"parameter '{name}' (`ros2 param list {node_fqn}`)")
                continue
            if same_value(declared[name], rule.value):
                continue
            now = declared[name]
            if name in local:
                lines.append(f'-p {rule.origin.text} has no effect: {name} = {now!r} is set by '
                             'the process itself (its wiring), which wins over every argument')
                continue
            winner = resolved.get(name)
            why = self._why(rule, winner)
            fix = self._fix(node_fqn, node, rule, declared[name])
            lines.append(f'-p {rule.origin.text} has no effect: {name} = {now!r} from '
                         + (winner.origin.describe() if winner else 'its default')
                         + f' ({why}); {fix}')
        return lines

    def _why(self, rule: Rule, winner: Optional[Resolved]) -> str:
        if winner is None:
            return 'no argument sets it'
        w = winner.origin
        if w.key != rule.key:
            return (f"rcl takes the node keys in the order they first appear, and '{w.key}' "
                    f"first appears after '{rule.key}'")
        if w.position > rule.origin.position:
            return 'a later value for the same node key replaces it'
        return (f'rcl keeps one value per type and reads {value_type(winner.value)} before '
                f'{value_type(rule.value)}')

    def _fix(self, node_fqn: str, node: str, rule: Rule, current: Any) -> str:
        """Return the form of this override that sets the value, found by trying each."""
        texts = [rule.value_text]
        if isinstance(current, int) and not isinstance(current, bool) \
                and isinstance(rule.value, float) and rule.value.is_integer():
            texts.insert(0, str(int(rule.value)))       # an integer parameter: no '.0'
        for text in texts:
            for form in (f'{node}:{rule.name}:={text}', f'{rule.name}:={text}'):
                got = self.with_rule(form).resolve(node_fqn).get(rule.name)
                if got is not None and got.origin.text == form and \
                        _accepted(got.value, current) and same_value(got.value,
                                                                     parse_value(text)):
                    return f'give `-p {form}` after the last --params-file'
        return ('no -p form can set it: put it into a --params-file given after the others, '
                f"under the key '{node}'")


def _accepted(value: Any, current: Any) -> bool:
    """Return True if a node declaring ``current``'s type takes ``value`` (integer->double)."""
    kind, want = value_type(value), value_type(current)
    return kind == want or (kind == 'integer' and want == 'double') or (
        kind == 'integer_array' and want == 'double_array')


def _load_yaml(path: str) -> Any:
    with open(path, encoding='utf-8') as f:
        return yaml.safe_load(f)
