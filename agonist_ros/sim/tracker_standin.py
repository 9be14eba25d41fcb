"""
The 3D Guidance tracker in simulation: the compiled ATC3DG stand-in and what feeds it (no rclpy).

* :func:`build_standin` compiles ``atc3dg_standin.c`` (next to this file) with the system C
  compiler into a shared library that ``sensor_bridge`` loads by path (``tracker.library``)
  through the same ctypes code that loads the vendor's library;
* :class:`StandinLink` sends it poses and failures over UDP (the datagrams are described in
  the C file's header comment); the stand-in binds the address in the environment variable
  :data:`ENV_ADDRESS` when ``InitializeBIRDSystem`` is called;
* :class:`TrackerEmulator` turns joint angles into what the tracker measures: per joint, a
  proximal sensor on a link held at the rig's base orientation and a distal sensor on a link
  turned by the angle about the hinge axis, each with its own mounting rotation and
  orientation noise, reported in the library's quaternion convention (frame to sensor: the
  conjugate of the sensor's orientation, see :mod:`agonist_ros.devices.atc3dg`).
"""

import hashlib
import math
import os
import pathlib
import shutil
import socket
import struct
import subprocess
from typing import Dict, Mapping, Optional, Sequence, Tuple

from agonist_ros.core import hinge
from agonist_ros.devices.checks import require_int
from agonist_ros.sim.parameters import TRACKER
import numpy as np

SOURCE = pathlib.Path(__file__).with_name('atc3dg_standin.c')
#: "host:port" the stand-in binds (read by InitializeBIRDSystem)
ENV_ADDRESS = 'AGONIST_ATC3DG_STANDIN'
#: "sensors=4,transmitters=1,attached=<mask>,init_error=<code>" (all optional)
ENV_OPTIONS = 'AGONIST_ATC3DG_STANDIN_OPTIONS'
#: the stand-in's sensor ports and the most its datagrams carry
DEFAULT_SENSORS = 4
MAX_SENSORS = 8
POSE_HEADER = struct.Struct('<4sBBHd')
POSE_SENSOR = struct.Struct('<3d4dIHH')
CONTROL = struct.Struct('<4sBBHi8I')
FLAGS = ('-shared', '-fPIC', '-O2', '-Wall', '-Wextra', '-pthread')


class CompilerMissing(OSError):
    """No C compiler to build the stand-in with."""


def compiler() -> Optional[str]:
    """Return the path of ``$CC`` (default ``cc``), or None when it is not on the PATH."""
    return shutil.which(os.environ.get('CC') or 'cc')


def build_standin(out_dir, cc: Optional[str] = None) -> pathlib.Path:
    """
    Compile the stand-in into ``out_dir`` and return the library's path.

    The file is named after a hash of the source and the flags, so a changed source is
    rebuilt and an unchanged one is not. Raises :class:`CompilerMissing` without a compiler
    and ``RuntimeError`` with the compiler's output when the build fails.
    """
    cc = cc or compiler()
    if cc is None:
        raise CompilerMissing(f'no C compiler found (CC={os.environ.get("CC", "")!r}, cc not '
                              'on PATH): install one (e.g. apt install gcc) to build the '
                              'ATC3DG stand-in')
    digest = hashlib.sha256(SOURCE.read_bytes() + ' '.join(FLAGS).encode()).hexdigest()[:12]
    out = pathlib.Path(out_dir) / f'libatc3dg_standin-{digest}.so'
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f'.{os.getpid()}.tmp')
    proc = subprocess.run([cc, *FLAGS, '-o', str(tmp), str(SOURCE)], capture_output=True,
                          text=True, timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(f'building the ATC3DG stand-in failed ({cc}):\n{proc.stderr}')
    os.replace(tmp, out)        # atomic: a parallel build never sees a half-written file
    return out


def cache_dir() -> pathlib.Path:
    """Return where simulations keep the built stand-in (``$XDG_CACHE_HOME/agonist_ros``)."""
    root = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return pathlib.Path(root) / 'agonist_ros'


def standin_for_simulation(host: str = '127.0.0.1') -> Tuple[pathlib.Path, Tuple[str, int]]:
    """
    Build the stand-in (cached) and give this process's stand-in a free UDP port.

    Sets :data:`ENV_ADDRESS` in this process's environment (the stand-in that sensor_bridge
    loads here binds it) and returns ``(library path, (host, port))`` for plant_sim.
    """
    library = build_standin(cache_dir())
    port = free_udp_port(host)
    os.environ[ENV_ADDRESS] = f'{host}:{port}'
    return library, (host, port)


def free_udp_port(host: str = '127.0.0.1') -> int:
    """Return a UDP port that is free on ``host`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class StandinLink:
    """UDP to the stand-in at ``host:port``: poses and the failure state."""

    def __init__(self, host: str, port: int) -> None:
        self.target = (host, require_int('port', port, 1, 65535))
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    @property
    def address(self) -> str:
        """``host:port``, as :data:`ENV_ADDRESS` takes it."""
        return f'{self.target[0]}:{self.target[1]}'

    def send_poses(self, time_s: float, poses: Sequence[Tuple]) -> None:
        """
        Send one measurement: ``poses[i] = (position_mm, record_quaternion[, status, quality])``.

        Sensor ``i`` of the stand-in takes ``poses[i]``; ``time_s`` becomes every record's time.
        """
        if not 1 <= len(poses) <= MAX_SENSORS:
            raise ValueError(f'{len(poses)} poses: the stand-in takes 1 ... {MAX_SENSORS}')
        parts = [POSE_HEADER.pack(b'A3DP', 1, len(poses), 0, float(time_s))]
        for pose in poses:
            position, q = pose[0], pose[1]
            status = int(pose[2]) if len(pose) > 2 else 0
            quality = int(pose[3]) if len(pose) > 3 else 0
            parts.append(POSE_SENSOR.pack(*(float(v) for v in position),
                                          *(float(v) for v in q), status, quality, 0))
        self._sock.sendto(b''.join(parts), self.target)

    def send_control(self, *, frozen: bool = False, attached: int = 0xFF,
                     record_error: int = 0, status: Mapping[int, int] = None) -> None:
        """Replace the failure state: frozen records, attached sensors, errors, status bits."""
        bits = [0] * MAX_SENSORS
        for i, s in (status or {}).items():
            bits[i] = int(s)
        error = record_error - (1 << 32) if record_error >= 1 << 31 else record_error
        self._sock.sendto(CONTROL.pack(b'A3DC', 1, int(bool(frozen)), attached & 0xFFFF, error,
                                       *bits), self.target)

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()

    def __enter__(self) -> 'StandinLink':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


IDENTITY = (1.0, 0.0, 0.0, 0.0)


class TrackerEmulator:
    """
    What the tracker measures of a rig of hinges, sent to the stand-in.

    ``pairs``: joint -> (proximal sensor, distal sensor); ``mountings``: sensor -> the
    sensor's orientation on its link (default identity); ``base``: the orientation of every
    proximal link in the transmitter frame; ``axes``: joint -> hinge axis in the proximal
    link's frame (default z). Each sensor's orientation gets a random rotation vector of
    ``noise_std / sqrt(2)`` rad RMS per axis, so that the joint angle, a difference of two
    sensors, has ``noise_std`` RMS.
    """

    def __init__(self, link: Optional[StandinLink], joints: Sequence[str],
                 pairs: Mapping[str, Tuple[int, int]], *,
                 mountings: Optional[Mapping[int, Sequence[float]]] = None,
                 base: Sequence[float] = IDENTITY, axes: Optional[Mapping[str, Sequence[float]]]
                 = None, noise_std: float = 0.0, seed: int = 0,
                 n_sensors: int = DEFAULT_SENSORS) -> None:
        self.link = link
        self.joints = tuple(joints)
        missing = [j for j in self.joints if j not in pairs]
        if missing:
            raise ValueError(f'no sensor pair for joint(s) {missing}')
        self.pairs = {j: (int(pairs[j][0]), int(pairs[j][1])) for j in self.joints}
        used = [s for p in self.pairs.values() for s in p]
        if len(set(used)) != len(used):
            raise ValueError(f'a sensor measures one link only: pairs {self.pairs}')
        if max(used) >= n_sensors:
            raise ValueError(f'sensor {max(used)} does not exist: the stand-in has {n_sensors} '
                             f'(0 ... {n_sensors - 1})')
        if not (math.isfinite(noise_std) and noise_std >= 0):
            raise ValueError(f'noise_std must be finite and >= 0 rad, got {noise_std!r}')
        self.n_sensors = n_sensors
        self.mountings = {s: hinge.normalize((mountings or {}).get(s, IDENTITY),
                                             f'mounting of sensor {s}') for s in used}
        self.base = hinge.normalize(base, 'base orientation')
        self.axes = {j: hinge.unit_vector((axes or {}).get(j, (0.0, 0.0, 1.0)),
                                          f'hinge axis of {j}') for j in self.joints}
        self.noise = noise_std / math.sqrt(2.0)
        self._rng = np.random.default_rng(seed)

    def orientations(self, angles: Sequence[float]) -> Dict[int, Tuple[float, ...]]:
        """Return every used sensor's orientation in the transmitter frame, noise included."""
        if len(angles) != len(self.joints):
            raise ValueError(f'expected {len(self.joints)} angles, got {len(angles)}')
        out = {}
        for j, theta in zip(self.joints, angles):
            p, d = self.pairs[j]
            distal_link = hinge.multiply(self.base, hinge.from_axis_angle(self.axes[j],
                                                                          float(theta)))
            for sensor, link in ((p, self.base), (d, distal_link)):
                o = hinge.multiply(link, self.mountings[sensor])
                if self.noise > 0.0:
                    o = hinge.multiply(o, hinge.from_rotation_vector(
                        self._rng.normal(0.0, self.noise, 3)))
                out[sensor] = o
        return out

    def poses(self, angles: Sequence[float]) -> list:
        """Return the stand-in's poses for every sensor port (record quaternions)."""
        orient = self.orientations(angles)
        poses = []
        for i in range(self.n_sensors):
            q = hinge.conjugate(orient.get(i, IDENTITY))
            poses.append(((100.0 * (i + 1), 0.0, 0.0), q))
        return poses

    def send(self, time_s: float, angles: Sequence[float]) -> None:
        """Send one measurement of ``angles`` (rad) taken at ``time_s``."""
        self.link.send_poses(time_s, self.poses(angles))

    def send_angles(self, angles: Sequence[float], device_time: float) -> None:
        """Send one measurement (the GloveEmulator's call, for plant_sim)."""
        self.send(device_time, angles)

    def close(self) -> None:
        """Close the link."""
        if self.link is not None:
            self.link.close()

    def calibration(self, joint: str) -> hinge.HingeCalibration:
        """Return the exact calibration of ``joint`` (what calibrate_tracker should find)."""
        p, d = self.pairs[joint]
        zero = hinge.relative_rotation(hinge.multiply(self.base, self.mountings[p]),
                                       hinge.multiply(self.base, self.mountings[d]))
        axis = hinge.rotate(hinge.conjugate(self.mountings[p]), self.axes[joint])
        return hinge.HingeCalibration(axis, zero)


# -- plant_sim's tracker mode: its parameters (one table) and the emulator they describe ----
#: ``tracker.<name>``: (default, description, lo, hi)
SIM_PARAMETERS = (
    ('host', '127.0.0.1', 'Address of the ATC3DG stand-in (the AGONIST_ATC3DG_STANDIN '
     'address of the process that loads it)', None, None),
    ('port', 50010, 'UDP port of the ATC3DG stand-in', 1, 65535),
    ('rate_hz', TRACKER.rate_hz, 'Measurement rate of the simulated tracker, Hz', 1.0, 1000.0),
    ('base', [1.0, 0.0, 0.0, 0.0], "Orientation (w, x, y, z) of every joint's proximal link in "
     "the transmitter's frame", None, None),
)
#: ``tracker.<joint>.<name>``: (default for joint index k, description)
SIM_JOINT_PARAMETERS = (
    ('proximal', lambda k: 2 * k, 'Sensor ID on the proximal link of joint {joint}'),
    ('distal', lambda k: 2 * k + 1, 'Sensor ID on the distal link of joint {joint}'),
    ('hinge_axis', lambda k: [0.0, 0.0, 1.0], 'Hinge axis of joint {joint} in the frame of its '
     "proximal link (the plant's angle turns the distal link about it)"),
    ('proximal_mounting', lambda k: [1.0, 0.0, 0.0, 0.0], 'Orientation (w, x, y, z) of the '
     'proximal sensor of joint {joint} on its link'),
    ('distal_mounting', lambda k: [1.0, 0.0, 0.0, 0.0], 'Orientation (w, x, y, z) of the distal '
     'sensor of joint {joint} on its link'),
)


def emulator_from_parameters(params: Mapping[str, object], joints: Sequence[str],
                             noise_std: float = 0.0, seed: int = 0) -> TrackerEmulator:
    """
    Build the emulator (and its link) from flat ``tracker.*`` parameters.

    Missing names take :data:`SIM_PARAMETERS` / :data:`SIM_JOINT_PARAMETERS` defaults;
    ValueError names a bad value.
    """
    def get(name, default):
        v = params.get(f'tracker.{name}')
        return default if v is None else v

    pairs, mountings, axes = {}, {}, {}
    for k, joint in enumerate(joints):
        p = int(get(f'{joint}.proximal', 2 * k))
        d = int(get(f'{joint}.distal', 2 * k + 1))
        pairs[joint] = (p, d)
        mountings[p] = tuple(get(f'{joint}.proximal_mounting', IDENTITY))
        mountings[d] = tuple(get(f'{joint}.distal_mounting', IDENTITY))
        axes[joint] = tuple(get(f'{joint}.hinge_axis', (0.0, 0.0, 1.0)))
    emulator = TrackerEmulator(None, joints, pairs, mountings=mountings,
                               base=tuple(get('base', IDENTITY)), axes=axes,
                               noise_std=noise_std, seed=seed)
    emulator.link = StandinLink(str(get('host', '127.0.0.1')), int(get('port', 50010)))
    return emulator
