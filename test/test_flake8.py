"""flake8 as `colcon test` runs it (ament_flake8, 99 columns, google import order)."""

import subprocess
import sys

from conftest import REPO
import pytest

# In a child process: flake8 forks worker processes, and forking this test process after
# rclpy tests left DDS threads behind can deadlock the children.
_RUN = ('import sys; from ament_flake8.main import main_with_errors; '
        'rc, errors = main_with_errors(argv=[]); print("\\n".join(errors)); sys.exit(rc)')


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    proc = subprocess.run([sys.executable, '-c', _RUN], cwd=REPO, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, 'code style errors / warnings:\n' + proc.stdout + proc.stderr
