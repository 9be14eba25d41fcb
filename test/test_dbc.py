"""The DBC of the raw layout: written by cantools, read back by cantools, decodes our frames."""

import subprocess
import sys

from agonist_ros.devices.can_codec import RawCodec, RawLayout
from agonist_ros.devices.dbc import main, raw_layout_database
import cantools
import pytest

FS_COUNT = 0.2 / 0xFFFF


@pytest.mark.parametrize('layout', [
    RawLayout(),
    RawLayout(byte_order='big', command_base_id=0x123, feedback_base_id=None),
    RawLayout(channels_per_frame=2, channel_map=(3, 0, 5, 1, 2), full_scale_mpa=0.5),
    RawLayout(is_extended_id=True, command_base_id=0x18FF0000, feedback_base_id=0x18FF0100),
], ids=['default', 'big_endian', 'scrambled', 'extended'])
def test_a_written_dbc_decodes_every_frame_of_the_layout(tmp_path, layout):
    names = [f'm{i}' for i in range(5)]
    path = tmp_path / 'raw.dbc'
    path.write_text(raw_layout_database(layout, names).as_dbc_string())
    db = cantools.database.load_file(str(path))
    codec = RawCodec(layout, 5)
    p = [0.0, 0.01, 0.1, layout.full_scale_mpa, 0.05]
    step = layout.full_scale_mpa / 0xFFFF
    decoded = {}
    for msg in codec.encode_commands(p):
        decoded.update(db.decode_message(msg.arbitration_id, bytes(msg.data)))
    assert decoded.keys() == {f'cmd_{n}' for n in names}
    for i, n in enumerate(names):
        assert decoded[f'cmd_{n}'] == pytest.approx(p[i], abs=step / 2 + 1e-12)
    if layout.feedback_base_id is not None:
        fb = codec.encode_feedback(p)[0]
        assert db.get_message_by_frame_id(fb.arbitration_id).name == 'fb_0'
    else:
        assert [m.name for m in db.messages] == [f'cmd_{k}' for k in range(codec.n_frames)]


def test_the_readme_example_decodes_a_candump_line(tmp_path):
    out = tmp_path / 'raw.dbc'
    assert main(['--config', 'index_finger', '--out', str(out)]) == 0
    line = '  can0  200   [8]  00 00 00 80 FF FF 00 40\n'   # docs/can_protocol.md example
    proc = subprocess.run([sys.executable, '-m', 'cantools', 'decode', str(out)], input=line,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert 'cmd_p2: 0.1000015' in proc.stdout and 'cmd_p3f: 0.2 MPa' in proc.stdout


def test_a_bad_config_is_one_line_and_exit_2(capsys):
    assert main(['--config', 'no_such_config']) == 2
    assert 'raw_dbc: unknown config' in capsys.readouterr().err
