"""The argument checks every device module uses: what passes, and what each refusal says."""

import math

from agonist_ros.devices.checks import MalformedError, parse_int, require_int, require_positive
import numpy as np
import pytest


@pytest.mark.parametrize('args, expected', [
    (('port', 0, 0, 65535), 0),
    (('port', 65535, 0, 65535), 65535),
    (('n', np.int64(7), 1, None), 7),
    (('n', 10 ** 12, 1, None), 10 ** 12),
])
def test_require_int_returns_a_plain_int(args, expected):
    value = require_int(*args)
    assert value == expected and type(value) is int


@pytest.mark.parametrize('args, kwargs, message', [
    (('port', 70000, 0, 65535), {}, 'port = 70000 is outside [0, 65535]'),
    (('port', -1, 1, 65535), {}, 'port = -1 is outside [1, 65535]'),
    (('port', True, 0, 65535), {}, 'port must be an integer in [0, 65535], got True'),
    (('port', 5.0, 0, 65535), {}, 'port must be an integer in [0, 65535], got 5.0'),
    (('bitrate', 0, 1, 8000000, 'bit/s'), {}, 'bitrate = 0 is outside [1, 8000000] bit/s'),
    (('command_base_id', 0x800, 0, 0x7FF), {'show_hex': True},
     'command_base_id = 2048 (0x800) is outside [0, 2047]'),
    (('count', 0, 1), {}, 'count must be an integer >= 1, got 0'),
    (('count', '3', 1), {}, "count must be an integer >= 1, got '3'"),
])
def test_require_int_names_the_argument_the_rule_and_the_value(args, kwargs, message):
    with pytest.raises(ValueError) as err:
        require_int(*args, **kwargs)
    assert str(err.value) == message


@pytest.mark.parametrize('value', [1e-9, 3, np.float32(0.5), np.int16(2)])
def test_require_positive_returns_a_float(value):
    out = require_positive('t', value)
    assert out == pytest.approx(float(value)) and type(out) is float


@pytest.mark.parametrize('value', [0, 0.0, -1.0, math.nan, math.inf, True, '1', None])
def test_require_positive_refuses_what_is_not_a_finite_positive_number(value):
    with pytest.raises(ValueError) as err:
        require_positive('send_timeout', value)
    assert str(err.value) == f'send_timeout must be a finite number > 0 s, got {value!r}'


def test_require_positive_unit():
    with pytest.raises(ValueError, match=r'^rate must be a finite number > 0 Hz, got -2$'):
        require_positive('rate', -2, 'Hz')
    with pytest.raises(ValueError, match=r'^speed must be a finite number > 0, got 0$'):
        require_positive('speed', 0, '')


@pytest.mark.parametrize('value, expected', [('0x200', 0x200), ('512', 512), (' 7 ', 7),
                                             (9, 9), (None, None)])
def test_parse_int_reads_integer_strings_and_passes_other_values(value, expected):
    assert parse_int('id', value) == expected


def test_parse_int_refuses_a_string_that_is_no_integer():
    with pytest.raises(ValueError, match=r'id must be an integer \(e.g. 512 or "0x200"\), '
                                         r"got '0x2g0'"):
        parse_int('id', '0x2g0')


def test_malformed_error_carries_its_kind_and_detail():
    err = MalformedError('dlc', '3 bytes, expected 8')
    assert isinstance(err, ValueError)
    assert (err.kind, err.detail, str(err)) == ('dlc', '3 bytes, expected 8',
                                                'dlc: 3 bytes, expected 8')
