"""
Glove packet -> CAN frame through the three-process graph, beside a bare two-hop floor.

For each config two graphs run, each as three processes in its own ROS domain (localhost
discovery) on its own ``udp_multicast`` CAN bus (hop limit 0, a per-run group and port):

* ``nodes``: ``python -m agonist_ros.nodes.<name> --ros-args --params-file
  config/<cfg>.yaml -p <node>:<param>:=<value>`` for sensor_bridge, ar_ac_controller and
  valve_driver, as shipped except the wiring (glove port, CAN bus) and the controller's law;
* ``floor``: bench/floor_relay.py: UDP -> JointState (process a), -> Float64MultiArray
  (process b), -> one CAN frame (process c), the same message types, QoS, spin loop and
  executor, none of the nodes' work.

The executor of every process is the one ``--executor`` names (``AGONIST_EXECUTOR``, read
by ``common.spin_nodes``; the nodes ship with ``single``).

Attribution. Every packet (``encode_packet``, the real protocol) puts each joint at its
configured target plus a common offset that sweeps a triangle of +-0.2 rad in 1 mrad steps,
the down ramp shifted by half a step, so no two packets within a sweep period (800 packets)
carry the same angles. The controller runs ``mode: feedforward_feedback`` with integral and
derivative gains 0, i.e. ``u = theta_d + Kp e`` (Kp from the config): the command is a pure
function of the packet's angles, moves with every packet (some 4-16 counts per 1 mrad on
frame 0x200) and stays away from the clamps. The bench predicts frame 0x200 of every packet
with the package's own code (decode_packet, the bridge's ChannelMap, ArAcController, RawCodec)
and takes the first frame whose four counts all lie within 1 count of the prediction. (Plain
``feedback`` with Kp only sits at u = Kp e near 0, which for the hand's flexion-only joints is
Ar = 1, a clamp: the commands would not move.) The floor's frame carries the first angle as a
float64, matched exactly.

Latency = ``time.time()`` just before the packet's ``sendto`` -> the kernel receive timestamp
(SO_TIMESTAMPNS, same clock) of that frame on the bench's python-can bus. The packet reaches
sensor_bridge's socket some tens of microseconds after the send time on loopback; that is in
both chains alike. The bench's bus is read in a process of its own, every ``--recorder-poll``
seconds (2 ms; the kernel stamps do not depend on when a frame is read), so the instrument
wakes as often for the nodes' 7-frame sets as for the floor's single frame and shares no GIL
with the sender. A packet with no matching frame within ``--timeout`` is missed; it enters
p50 and p99 as the timeout (50 ms), max is over the frames that came. The packets are paced
as a sensor sends them (``benchlib.pace``): when the machine holds the bench itself up for more
than a period, sending resumes at the rate from then on rather than in a catch-up burst
(which the graphs' best-effort queues would rightly drop); such stalls are counted per chain
and printed with the results.

Interleaving. Both graphs are started and sent packets until they answer (discovery), then
frozen with SIGSTOP. Each rate is measured in ``--blocks`` blocks (10) per chain, the chains
taking turns (floor, nodes, nodes, floor, ...): a graph is thawed (SIGCONT), sent
``--warmup`` s of packets that are not counted (its watchdog has tripped and its inputs went
stale while it was frozen), then its share of the counted packets, and frozen again. So
the floor and the nodes see the same minutes of a shared machine, and the one graph being
measured never competes with the other for the CPUs; the percentiles pool the blocks.

Sample size. At 500 Hz 10000 packets per chain are counted by default (20 s, 10 blocks), so
the p99 is the 100th slowest packet. On a shared machine a stall makes 20-40 consecutive
packets late in whichever chain is running; with 2200 packets one such burst sets the p99
on its own. The results say how many packets took longer than
2 ms and in how many bursts; ``--save DIR`` writes every packet's latency and plots it
against time, where a stall shows as a column and a spread tail as a band.
"""

import argparse
import math
import multiprocessing
import os
import random
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from typing import Dict, List, Optional, Sequence, Tuple

import benchlib
import can
import numpy as np

CONFIGS = ('one_dof', 'squse_hand')
RATES = (100.0, 500.0)
DEFAULT_CASES = tuple(f'{c}@{r:g}' for c in CONFIGS for r in RATES)
#: samples counted per rate (after the warm-up). At 500 Hz 10000, so that the p99 rests on
#: the 100 slowest packets: with 2200 it is the 22nd slowest, and one stall of a shared
#: machine (20-40 packets late in a row) sets it on its own (docs/benchmarks.md, latency).
DEFAULT_SAMPLES = {100.0: 550, 500.0: 10000}
#: slow packets less than this apart (s) count as one burst (a stall of the machine)
BURST_GAP = 0.02
NODES = ('valve_driver', 'ar_ac_controller', 'sensor_bridge')
SWEEP_AMPLITUDE = 0.2    # rad
SWEEP_STEPS = 400        # packets per ramp (1 mrad steps)
COMMAND_ID = 0x200
GOAL_P50_RATIO = 1.3
GOAL_P99_MS = 2.0


def sweep(k: int) -> float:
    """Return the common angle offset of packet ``k`` (rad); unique within 800 packets."""
    step = 2.0 * SWEEP_AMPLITUDE / SWEEP_STEPS
    i = k % (2 * SWEEP_STEPS)
    if i < SWEEP_STEPS:
        return -SWEEP_AMPLITUDE + step * i
    return SWEEP_AMPLITUDE - step * (i - SWEEP_STEPS + 0.5)


class Config:
    """One config: its joints and targets, and the frame 0x200 the nodes answer a packet with."""

    def __init__(self, name: str):
        benchlib.use_checkout()
        from agonist_ros.core.controller import ArAcController, ControllerConfig
        from agonist_ros.core.hand import HandModel
        from agonist_ros.core.params import config_path, load_parameters
        from agonist_ros.devices.can_codec import RawCodec
        from agonist_ros.devices.can_params import layout_from_parameters
        from agonist_ros.devices.channel_map import ChannelMap
        self.name = name
        self.path = config_path(name)
        params = load_parameters(self.path)
        self.joints = list(params['joints'])
        self.actuators = list(params['actuators'])
        params.update(self.controller_overrides())
        self.kp = [params[f'gains.{j}.p'] for j in self.joints]
        model = HandModel.from_parameters(params)
        self._ctl = ArAcController(model, ControllerConfig(
            mode='feedforward_feedback', **{k: params[k] for k in (
                'stale_timeout', 'stale_policy', 'antiwindup', 'd_filter_tau') if k in params}))
        self.targets = np.array([s.target if s.target is not None
                                 else min(max(0.0, s.theta_min), s.theta_max)
                                 for s in model.specs])
        self._ctl.step(0.0, self.targets, self.targets, 0.0)   # starts the delay clock
        bridge = load_parameters(self.path, 'sensor_bridge')
        defaults = {'channel': None, 'sign': 1.0, 'offset': 0.0, 'scale': 1.0}   # the node's
        self._map = ChannelMap.from_flat({
            f'map.{j}.{f}': bridge.get(f'map.{j}.{f}', k if d is None else d)
            for k, j in enumerate(self.joints) for f, d in defaults.items()},
            self.joints, prefix='map')
        driver = load_parameters(self.path, 'valve_driver')
        self._codec = RawCodec(layout_from_parameters(driver), len(self.actuators))
        self._t = 1000.0     # well past every activation delay

    def controller_overrides(self) -> Dict[str, object]:
        """Return the controller parameters the bench sets (its law: u = theta_d + Kp e)."""
        out: Dict[str, object] = {'mode': 'feedforward_feedback'}
        for j in self.joints:
            out[f'gains.{j}.i'] = 0.0
            out[f'gains.{j}.d'] = 0.0
        return out

    def packet(self, k: int) -> Tuple[bytes, np.ndarray]:
        """Return packet ``k`` and the counts of frame 0x200 the nodes should answer with."""
        from agonist_ros.devices.glove_wire import decode_packet, encode_packet
        data = encode_packet(k, k * 1e-3, (self.targets + sweep(k)).tolist())
        measured = self._map.apply(decode_packet(data))
        self._t += 1e-3
        r = self._ctl.step(self._t, self.targets, measured, self._t)
        frame = self._codec.encode_commands(r.pressures)[0]
        return data, np.frombuffer(bytes(frame.data), '<u2').astype(float)

    @staticmethod
    def floor_key(data: bytes) -> np.ndarray:
        """Return what the floor's frame carries for packet ``data``: its first angle."""
        from agonist_ros.devices.glove_wire import HEADER_SIZE
        return np.array(struct.unpack_from('<f', data, HEADER_SIZE), dtype=float)


def _record(group: str, port: int, poll: float, conn) -> None:
    """
    Read the bench bus in a process of its own: keep every 0x200 frame (stamp, payload).

    Every frame on the bench's group is read (in this process); only 0x200 is kept.

    Answers ``'get'`` on ``conn`` with every frame so far and stops on anything else. With
    ``poll`` > 0 it reads whatever arrived every ``poll`` seconds (a frame's time is the
    kernel's receive stamp, whenever it is read), else it wakes for every frame.
    """
    bus = can.Bus(interface='udp_multicast', channel=group, port=port, hop_limit=0,
                  receive_own_messages=False)
    # Only frame 0x200 is timed; keep() drops the others (the hand's nodes send 7 frames per
    # packet, the floor 1). Every frame's time is the kernel's stamp, so when this process
    # reads them does not enter the latency. No python-can filter: with one, recv(0.0)
    # returns None at the first frame it drops, and drain() would fall behind the queue.
    frames: List[Tuple[float, bytes]] = []
    lock = threading.Lock()
    running = threading.Event()
    running.set()

    def keep(msg):
        if msg.arbitration_id == COMMAND_ID:
            with lock:
                frames.append((msg.timestamp, bytes(msg.data)))

    def per_frame():
        while running.is_set():
            msg = bus.recv(timeout=0.05)
            if msg is not None:
                keep(msg)

    def drain():
        while running.is_set():
            time.sleep(poll)
            while True:
                msg = bus.recv(timeout=0.0)
                if msg is None:
                    break
                keep(msg)

    thread = threading.Thread(target=drain if poll > 0 else per_frame, daemon=True)
    thread.start()
    conn.send('ready')
    try:
        while conn.recv() == 'get':
            with lock:
                conn.send(list(frames))
    except EOFError:
        pass
    finally:
        running.clear()
        thread.join(timeout=2.0)
        bus.shutdown()


class Recorder:
    """
    The bench's own python-can bus, read in a process of its own (see :func:`_record`).

    Its own process, so that reading the frames (7 per packet for the hand's nodes) never
    holds the GIL the sender needs between its timestamp and its ``sendto``.
    """

    def __init__(self, group: str, port: int, poll: float = 0.0):
        ctx = multiprocessing.get_context('spawn')
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_record, args=(group, port, poll, child), daemon=True)
        self._proc.start()
        child.close()
        if not self._conn.poll(30.0) or self._conn.recv() != 'ready':
            self.close()
            raise RuntimeError('the bench bus reader did not start')

    def frames(self) -> List[Tuple[float, bytes]]:
        """Return every 0x200 frame received so far: (kernel receive time, payload)."""
        self._conn.send('get')
        return self._conn.recv()

    def close(self):
        """Stop the reader process."""
        try:
            self._conn.send('stop')
        except OSError:
            pass
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()
        self._conn.close()


class Graph:
    """Three processes (the nodes or the floor) on a private bus; SIGINT, then kill."""

    def __init__(self, chain: str, config: Config, executor: str, logdir: str, domain: int):
        benchlib.use_checkout()
        from agonist_ros.nodes.bringup import free_udp_port
        self.chain, self.config, self.logdir = chain, config, logdir
        self.group = f'239.74.{random.randint(1, 254)}.{random.randint(1, 254)}'
        self.port = random.randint(40000, 60000)
        self.glove_port = free_udp_port()
        self.env = dict(os.environ, AGONIST_EXECUTOR=executor, PYTHONUNBUFFERED='1',
                        ROS_DOMAIN_ID=str(domain))
        self.procs: Dict[str, Tuple[subprocess.Popen, object]] = {}

    def commands(self) -> Dict[str, List[str]]:
        cfg = self.config
        if self.chain == 'floor':
            script = os.path.join(benchlib.ROOT, 'bench', 'floor_relay.py')
            return {
                'floor_c': [sys.executable, script, 'c', '--group', self.group,
                            '--can-port', str(self.port)],
                'floor_b': [sys.executable, script, 'b', '--actuators',
                            str(len(cfg.actuators))],
                'floor_a': [sys.executable, script, 'a', '--glove-port',
                            str(self.glove_port), '--joints', str(len(cfg.joints))],
            }
        overrides = {
            'valve_driver': {'can.interface': 'udp_multicast', 'can.channel': self.group,
                             'can.port': self.port},
            'ar_ac_controller': cfg.controller_overrides(),
            'sensor_bridge': {'glove.host': '127.0.0.1', 'glove.port': self.glove_port},
        }
        out = {}
        for name in NODES:
            args = [sys.executable, '-m', f'agonist_ros.nodes.{name}', '--ros-args',
                    '--params-file', cfg.path]
            for k, v in overrides[name].items():
                args += ['-p', f'{name}:{k}:={v}']   # node-addressed: beats the YAML block
            out[name] = args
        return out

    def start(self) -> None:
        for name, args in self.commands().items():
            log = open(os.path.join(self.logdir, f'{self.chain}_{self.config.name}_{name}.log'),
                       'w')
            self.procs[name] = (subprocess.Popen(args, cwd=benchlib.ROOT, env=self.env,
                                                 stdout=log, stderr=subprocess.STDOUT), log)

    def freeze(self) -> None:
        """SIGSTOP every process: a frozen graph takes no CPU and wakes nothing."""
        self._signal(signal.SIGSTOP)

    def thaw(self) -> None:
        """SIGCONT every process."""
        self._signal(signal.SIGCONT)

    def _signal(self, sig: int) -> None:
        for proc, _ in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(sig)

    def check_alive(self) -> None:
        for name, (proc, _) in self.procs.items():
            if proc.poll() is not None:
                raise RuntimeError(f'{name} exited with {proc.returncode}:\n{self.logs()}')

    def cpu_seconds(self) -> float:
        """Return the CPU time (user + system) the three processes used so far, s."""
        total = 0
        for proc, _ in self.procs.values():
            try:
                with open(f'/proc/{proc.pid}/stat', encoding='ascii') as f:
                    fields = f.read().rsplit(')', 1)[1].split()
                total += int(fields[11]) + int(fields[12])   # utime, stime (clock ticks)
            except (OSError, IndexError, ValueError):
                return math.nan
        return total / os.sysconf('SC_CLK_TCK')

    def logs(self) -> str:
        out = []
        for name, (_, log) in self.procs.items():
            log.flush()
            with open(log.name, encoding='utf-8', errors='replace') as f:
                out.append(f'--- {name}\n' + f.read()[-2000:])
        return '\n'.join(out)

    def stop(self, timeout: float = 5.0) -> List[str]:
        """SIGINT every process, kill what is left after ``timeout``; return the killed."""
        self.thaw()
        for proc, _ in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        killed = []
        deadline = time.monotonic() + timeout
        for name, (proc, log) in self.procs.items():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                killed.append(name)
            log.close()
        return killed


def match(sends: np.ndarray, expected: np.ndarray, frames: Sequence[Tuple[float, bytes]],
          decode, tol: float, timeout: float) -> np.ndarray:
    """Return per packet: first matching frame time - send time (s), NaN if none in time."""
    lat = np.full(len(sends), math.nan)
    if not frames:
        return lat
    frames = sorted(frames)
    t = np.array([f[0] for f in frames])
    keys = np.array([decode(f[1]) for f in frames])
    lo = np.searchsorted(t, sends)
    hi = np.searchsorted(t, sends + timeout)
    for k in range(len(sends)):
        if hi[k] > lo[k]:
            seg = keys[lo[k]:hi[k]]
            hit = np.flatnonzero(np.abs(seg - expected[k]).max(axis=1) <= tol)
            if hit.size:
                lat[k] = t[lo[k] + hit[0]] - sends[k]
    return lat


class Session:
    """One running graph and the bench's sender and bus; sends packets, times the frames."""

    def __init__(self, chain: str, config: Config, executor: str, logdir: str,
                 timeout: float, recorder_poll: float = 0.0, domain: int = 0):
        benchlib.use_checkout()
        from agonist_ros.devices.glove_sender import GloveSender
        self.chain, self.config, self.timeout = chain, config, timeout
        self.graph = Graph(chain, config, executor, logdir, domain)
        self.recorder = Recorder(self.graph.group, self.graph.port, recorder_poll)
        self.sender = GloveSender('127.0.0.1', self.graph.glove_port)
        self.k = 0      # next sequence number (the sweep index)
        if chain == 'floor':
            self.decode = lambda data: np.array(struct.unpack('<d', data), dtype=float)
            self.tol = 0.0
        else:
            self.decode = lambda data: np.frombuffer(data, '<u2').astype(float)
            self.tol = 1.0

    def send(self, rate: float, count: int) -> np.ndarray:
        """Send ``count`` packets at ``rate``; return the latency of each (s, NaN = missed)."""
        packets = []
        for k in range(self.k, self.k + count):
            data, counts = self.config.packet(k)
            packets.append((data, Config.floor_key(data) if self.chain == 'floor' else counts))
        self.k += count
        sends = benchlib.pace(lambda i: self.sender.send_raw(packets[i][0]), rate, count,
                              clock=time.time)
        time.sleep(self.timeout + 0.05)
        self.sends = np.array(sends)
        self.expected = np.array([p[1] for p in packets])
        return match(self.sends, self.expected, self.recorder.frames(), self.decode, self.tol,
                     self.timeout)

    def wait_ready(self, limit: float = 30.0) -> float:
        """Send packets at 100 Hz until most are answered; return the seconds it took."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < limit:
            self.graph.check_alive()
            lat = self.send(100.0, 20)
            if np.isfinite(lat[-10:]).sum() >= 8:
                return time.monotonic() - t0
        raise RuntimeError(f'{self.chain} graph of {self.config.name} did not answer within '
                           f'{limit:g} s:\n{self.graph.logs()}')

    def close(self) -> List[str]:
        try:
            return self.graph.stop()
        finally:
            self.recorder.close()
            self.sender.close()


def run_case(config: Config, rates: Sequence[float], executor: str,
             samples: Dict[float, int], warmup: float, timeout: float, logdir: str,
             recorder_poll: float = 0.0, blocks: int = 4,
             domains: Tuple[int, int] = (0, 1)) -> Dict[Tuple[float, str], Dict[str, object]]:
    """
    Measure both chains of one config at every rate, in interleaved blocks.

    Both graphs are started (each in its own ROS domain), answered once, and frozen
    (SIGSTOP). Per rate, each of ``blocks`` blocks runs one chain then the other (the order
    alternates: floor-nodes, nodes-floor, ...): the chain's graph is thawed, sent ``warmup``
    s of packets not counted and its share of ``samples``, and frozen again. Slow drifts of a
    shared machine so land on both chains alike. Returns results per (rate, chain).
    """
    chains = ('floor', 'nodes')
    sessions = {}
    out: Dict[Tuple[float, str], Dict[str, object]] = {}
    killed: Dict[str, List[str]] = {chain: [] for chain in chains}
    try:
        for chain, domain in zip(chains, domains):
            session = sessions[chain] = Session(chain, config, executor, logdir, timeout,
                                                recorder_poll, domain)
            session.graph.start()
            session.ready = session.wait_ready()
            session.graph.freeze()
        for rate in rates:
            for chain, r in _measure_rate(sessions, rate, samples[rate], blocks, warmup,
                                          timeout).items():
                out[(rate, chain)] = r
    finally:
        for chain, session in sessions.items():
            killed[chain] = session.close()
    for (rate, chain), r in out.items():
        r['killed'] = killed[chain]
    return out


def _measure_rate(sessions: Dict[str, Session], rate: float, samples: int, blocks: int,
                  warmup: float, timeout: float) -> Dict[str, Dict[str, object]]:
    """Run the interleaved blocks of one rate (see :func:`run_case`); return results per chain."""
    chains = tuple(sessions)
    n_warm = int(round(warmup * rate))
    shares = [samples // blocks + (b < samples % blocks) for b in range(blocks)]
    lat = {chain: [] for chain in chains}
    sent = {chain: [] for chain in chains}   # send times (s, time.time) per block
    busy = {chain: [0.0, 0.0] for chain in chains}   # CPU s, wall s
    stalls = dict.fromkeys(chains, 0)   # bench sender held up > 2 periods
    for b, share in enumerate(shares):
        for chain in (chains if b % 2 == 0 else chains[::-1]):
            session = sessions[chain]
            session.graph.thaw()
            cpu0, wall0 = session.graph.cpu_seconds(), time.monotonic()
            lat[chain].append(session.send(rate, n_warm + share)[n_warm:])
            sent[chain].append(session.sends[n_warm:])
            stalls[chain] += benchlib.stalls(sent[chain][-1], rate)
            busy[chain][0] += session.graph.cpu_seconds() - cpu0
            busy[chain][1] += time.monotonic() - wall0
            session.graph.freeze()
            session.graph.check_alive()
    out = {}
    for chain in chains:
        values = np.concatenate(lat[chain])
        got = values[np.isfinite(values)]
        # A missed packet took longer than the timeout: it counts as the timeout in
        # p50 / p99 (so they are not flattered by dropping it); max is of the frames.
        stats = benchlib.percentiles(np.where(np.isfinite(values), values, timeout), 1e3)
        stats['max'] = benchlib.percentiles(got, 1e3)['max']
        out[chain] = {
            'n': len(values), 'missed': int(len(values) - got.size),
            'cpu': busy[chain][0] / busy[chain][1], 'ready_s': sessions[chain].ready,
            'stalls': stalls[chain],
            'sends': np.concatenate(sent[chain]), 'latencies': values,
            **stats}
    return out


def bursts(sends: np.ndarray, latencies: np.ndarray, limit: float,
           gap: float = BURST_GAP) -> Tuple[int, int, int]:
    """
    Return (slow packets, bursts, packets in the largest burst) for latencies over ``limit``.

    A missed packet (NaN) is slow. Slow packets sent less than ``gap`` s apart are one burst:
    a stall of the machine makes a run of consecutive packets late, a tail spread over the
    run makes many bursts of one.
    """
    slow = np.flatnonzero(~(latencies <= limit))
    if not slow.size:
        return 0, 0, 0
    groups = np.split(slow, np.flatnonzero(np.diff(sends[slow]) >= gap) + 1)
    return int(slow.size), len(groups), max(len(g) for g in groups)


def save(directory: str, results: Dict[Tuple[str, float, str], Dict[str, object]],
         timeout: float) -> List[str]:
    """
    Write every packet's send time and latency, and a plot of them; return the paths.

    ``latency.npz``: per case and chain, ``<config>@<rate>/<chain>/sends`` (s, ``time.time``
    just before the packet's send) and ``.../latency`` (s, NaN = no frame within the
    timeout), in send order over all blocks. ``latency.png``: one panel per case, latency
    against time since the case's first packet for both chains (missed packets drawn at the
    timeout), the goal's 2 ms line: a burst of slow packets (a stall of the machine) shows
    as a column, a tail spread over the run as a band.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    os.makedirs(directory, exist_ok=True)
    arrays = {}
    for (name, rate, chain), r in results.items():
        arrays[f'{name}@{rate:g}/{chain}/sends'] = r['sends']
        arrays[f'{name}@{rate:g}/{chain}/latency'] = r['latencies']
    npz = os.path.join(directory, 'latency.npz')
    np.savez_compressed(npz, **arrays)
    cases = sorted({(name, rate) for name, rate, _ in results}, key=lambda c: (c[1], c[0]))
    fig, axes = plt.subplots(len(cases), 1, figsize=(9, 2.8 * len(cases)), squeeze=False)
    for ax, (name, rate) in zip(axes[:, 0], cases):
        t0 = min(float(results[(name, rate, c)]['sends'][0]) for c in ('floor', 'nodes'))
        for chain, color in (('floor', 'tab:gray'), ('nodes', 'tab:blue')):
            r = results[(name, rate, chain)]
            t, lat = r['sends'] - t0, r['latencies'] * 1e3
            ok = np.isfinite(lat)
            ax.plot(t[ok], lat[ok], '.', ms=2, color=color, alpha=0.5,
                    label=f'{chain}: p50 {r["p50"]:.3f}, p99 {r["p99"]:.3f} ms'
                          + (f', {int((~ok).sum())} missed' if (~ok).any() else ''))
            if (~ok).any():
                ax.plot(t[~ok], np.full((~ok).sum(), timeout * 1e3), 'x', color=color)
        ax.axhline(GOAL_P99_MS, color='tab:red', lw=0.8, ls='--', label='goal: p99 2 ms')
        ax.set_yscale('log')
        lo, hi = ax.get_ylim()
        ax.set_yticks([v for v in (0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0) if lo <= v <= hi])
        ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_ylabel('latency ms')
        ax.set_title(f'{name} at {rate:g} Hz: glove packet -> CAN frame 0x200', fontsize=9)
        ax.legend(fontsize=7, loc='upper right')
        ax.grid(alpha=0.3, which='both')
    axes[-1, 0].set_xlabel('s since the first counted packet (blocks alternate floor / nodes)')
    fig.tight_layout()
    png = os.path.join(directory, 'latency.png')
    fig.savefig(png, dpi=80)
    plt.close(fig)
    return [npz, png]


def parse_cases(names: Sequence[str]) -> Dict[str, List[float]]:
    """``one_dof@500`` ... -> {config: [rates]} in the given order."""
    out: Dict[str, List[float]] = {}
    for name in names:
        config, _, rate = name.partition('@')
        if config not in CONFIGS or not rate:
            raise ValueError(f'case {name!r}: expected <config>@<rate>, config one of '
                             f'{list(CONFIGS)}')
        out.setdefault(config, []).append(float(rate))
    return out


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__.strip().split('\n')[0],
        epilog=__doc__.strip().split('\n', 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--cases', nargs='+', default=list(DEFAULT_CASES),
                        metavar='CONFIG@RATE',
                        help='cases to run (default: %(default)s); the two graphs of a '
                             'config run its rates in turn')
    parser.add_argument('--executor', choices=('single', 'events', 'multi'),
                        default='single', help='executor of every process, nodes and floor '
                        '(default single: what the nodes ship with)')
    parser.add_argument('--samples', type=int, default=None,
                        help='counted packets per rate (default 550 at 100 Hz, 10000 at 500 '
                             'Hz, 4.4 s worth otherwise)')
    parser.add_argument('--warmup', type=float, default=0.5,
                        help='seconds sent before each block, not counted (default 0.5)')
    parser.add_argument('--blocks', type=int, default=10,
                        help='blocks per rate and chain, the chains alternating (default 10); '
                             'the counted packets are split among them')
    parser.add_argument('--timeout', type=float, default=0.05,
                        help='s after which a packet without its frame is missed')
    parser.add_argument('--recorder-poll', type=float, default=0.002,
                        help='s between reads of the bench bus (default 0.002; 0 = a read per '
                             'frame); the frames keep their kernel receive stamps either way')
    parser.add_argument('--markdown', action='store_true',
                        help='print the machine and a markdown table (docs/benchmarks.md)')
    parser.add_argument('--logs', default=None,
                        help='directory for the logs of the processes (default: a temporary one)')
    parser.add_argument('--save', default=None, metavar='DIR',
                        help="write every packet's send time and latency (latency.npz) and a "
                             'plot of latency against time per case (latency.png) into DIR')
    return parser


def _print_setup(args, samples: Dict[float, int], rates: Sequence[float]) -> None:
    """Print the machine and how the run is made (``--markdown``)."""
    print('\n'.join(benchlib.machine()))
    base = int(os.environ['ROS_DOMAIN_ID'])
    print(f'- executor: {args.executor} in all six processes; ROS_DOMAIN_ID '
          f'{base} (floor) and {base + 1 if base < 232 else base - 1} (nodes), '
          'localhost discovery')
    print(f'- per rate and chain: {args.blocks} blocks, chains alternating, each after '
          f'{args.warmup:g} s not counted; '
          + ', '.join(f'{samples[r]} packets at {r:g} Hz' for r in rates)
          + f'; timeout {args.timeout * 1e3:g} ms; bench bus read '
          + (f'every {args.recorder_poll * 1e3:g} ms' if args.recorder_poll > 0
             else 'per frame'))
    print()


def _print_table(plan, results) -> None:
    """Print one row per config, rate and chain, then the verdict at 500 Hz per config."""
    print('| config | rate Hz | chain | samples | missed | p50 ms | p99 ms | max ms | '
          'p50 / floor | CPU s/s |')
    print('|---|---:|---|---:|---:|---:|---:|---:|---:|---:|')
    verdicts = []
    for name, config_rates in plan.items():
        for rate in config_rates:
            floor = results[(name, rate, 'floor')]
            for chain in ('floor', 'nodes'):
                r = results[(name, rate, chain)]
                ratio = r['p50'] / floor['p50']
                print(f'| {name} | {rate:g} | {chain} | {r["n"] - r["missed"]} | '
                      f'{r["missed"]} | {r["p50"]:.3f} | {r["p99"]:.3f} | {r["max"]:.3f} | '
                      f'{ratio:.2f} | {r["cpu"]:.2f} |')
            if rate == 500.0:
                r = results[(name, rate, 'nodes')]
                ratio = r['p50'] / floor['p50']
                ok = ratio <= GOAL_P50_RATIO and r['p99'] <= GOAL_P99_MS
                verdicts.append(
                    f'- {name} at 500 Hz: p50 {r["p50"]:.3f} ms = {ratio:.2f} x floor '
                    f'({"<=" if ratio <= GOAL_P50_RATIO else ">"} {GOAL_P50_RATIO}), p99 '
                    f'{r["p99"]:.3f} ms ({"<=" if r["p99"] <= GOAL_P99_MS else ">"} '
                    f'{GOAL_P99_MS:g} ms): {"met" if ok else "MISSED"}')
    print()
    print('\n'.join(verdicts))


def _print_notes(args, results, t_start: float, logdir: str) -> None:
    """Print the slow packets, the sender's stalls, the saved files and the run's cost."""
    killed = sorted({f'{k[2]}:{n}' for k, r in results.items() for n in r['killed']})
    slow = []
    for (name, rate, chain), r in results.items():
        if rate == 500.0:
            n, k, largest = bursts(r['sends'], r['latencies'], GOAL_P99_MS * 1e-3)
            slow.append(f'{name} {chain} {n} ({100.0 * n / r["n"]:.2f} %)'
                        + (f' in {k} burst{"s" if k > 1 else ""}, largest {largest}' if n else ''))
    if slow:
        print(f'- packets over {GOAL_P99_MS:g} ms at 500 Hz (missed ones included; the p99 '
              'is over 2 ms once they pass 1 %; a burst = slow packets sent less than '
              f'{BURST_GAP * 1e3:g} ms apart): ' + '; '.join(slow))
    held = [f'{name}@{rate:g} {chain} {r["stalls"]}'
            for (name, rate, chain), r in results.items() if r['stalls']]
    print('- bench sender held up for more than two periods (then paced on, no burst): '
          + (', '.join(held) if held else 'never'))
    if args.save:
        print('- per-packet latencies and their plot: '
              + ', '.join(save(args.save, results, args.timeout)))
    print(f'- total run time {time.monotonic() - t_start:.0f} s; processes killed after the '
          f'SIGINT timeout: {", ".join(killed) if killed else "none"}; logs in {logdir}')


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the cases and print the table (and the verdict against the goal)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.blocks < 1:
        parser.error(f'--blocks must be >= 1, got {args.blocks}')
    try:
        plan = parse_cases(args.cases)
    except ValueError as exc:
        parser.error(str(exc))
    benchlib.isolate_ros_graph()
    rates = sorted({r for rs in plan.values() for r in rs})
    samples = {r: args.samples or DEFAULT_SAMPLES.get(r, int(round(4.4 * r))) for r in rates}
    logdir = args.logs or tempfile.mkdtemp(prefix='agonist_latency_')
    os.makedirs(logdir, exist_ok=True)
    t_start = time.monotonic()
    if args.markdown:
        _print_setup(args, samples, rates)
    results = {}
    base = int(os.environ['ROS_DOMAIN_ID'])
    domains = (base, base + 1 if base < 232 else base - 1)
    for name, config_rates in plan.items():
        res = run_case(Config(name), config_rates, args.executor, samples, args.warmup,
                       args.timeout, logdir, args.recorder_poll, args.blocks, domains)
        for (rate, chain), r in res.items():
            results[(name, rate, chain)] = r
    _print_table(plan, results)
    _print_notes(args, results, t_start, logdir)
    return 0


if __name__ == '__main__':
    sys.exit(main())
