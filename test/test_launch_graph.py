"""
``ros2 launch agonist_ros sim.launch.py`` / ``hardware.launch.py`` as separate processes.

The launch file runs through ``launch_emulation``; each of its Nodes is started from the
colcon install with the command line launch_ros builds for it (``ros_arguments`` before the
node name and the parameter files) and its ``additional_env``. The graph must then do what
the lab sees after a launch: the joint at the config's -30 deg target (feedback mode)
through the CAN bus and the sensor the config names, with no override the nodes ignored.
"""

import math
import pathlib
import random

from graph_rig import graph_domain, Observer, Processes, settled_error, since, wait_for
import launch_emulation
import pytest

pytestmark = pytest.mark.graph

DEG = math.pi / 180.0


def shared_memory_maps(pid: int) -> list:
    """Return the Fast DDS shared-memory segments process ``pid`` has mapped."""
    with open(f'/proc/{pid}/maps', encoding='utf-8') as f:
        return sorted({line.split()[-1] for line in f if '/dev/shm/fastrtps' in line})


@pytest.mark.parametrize('config, discovery', [('one_dof', 'LOCALHOST'),
                                               ('one_dof_tracker', 'LOCALHOST'),
                                               ('one_dof', 'SUBNET')])
def test_sim_launch_holds_minus_30_deg_with_the_configured_sensor(
        config, discovery, colcon_install, installed_env, tmp_path, monkeypatch, request):
    """
    The launched graph holds -30 deg, on the sensor the config names.

    With the subnet discovery range (the lab PC's default) the launch's default
    ``dds_transport:=udpv4`` is in effect: no node maps a Fast DDS shared-memory segment.
    (With ``LOCALHOST``, rmw_fastrtps adds shared memory itself.)
    """
    if config == 'one_dof_tracker':
        request.getfixturevalue('atc3dg_standin')     # skips, with the reason, without cc
        # the launch builds the stand-in into $XDG_CACHE_HOME/agonist_ros: this test's own
        monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))
    group = f'239.75.{random.randint(1, 254)}.{random.randint(1, 254)}'
    run = launch_emulation.run('sim.launch.py', share_dir=colcon_install / 'share/agonist_ros',
                               config=config, can_group=group)
    wiring = pathlib.Path(run.nodes['valve_driver'].kwargs['parameters'][-1])
    domain = graph_domain()
    env = dict(installed_env, ROS_DOMAIN_ID=str(domain), ROS_HOME=str(tmp_path / 'ros_home'),
               ROS_AUTOMATIC_DISCOVERY_RANGE=discovery)
    obs = Observer(domain)
    procs = launch_emulation.Processes(run, colcon_install, env, tmp_path)
    try:
        names = {f'/{name}' for name in run.nodes}
        assert wait_for(lambda: names <= {s.name for _, s in obs.diags}, 30.0), \
            f'not all of {sorted(names)} report in /diagnostics\n' + procs.text(tail=3000)
        ok = wait_for(lambda: settled_error(obs, -30 * DEG) < 1.0 * DEG, 40.0)
        assert ok, (f'{config}: true angle {math.degrees(settled_error(obs, -30 * DEG)):.2f} '
                    'deg off -30 deg\n' + procs.text(tail=3000))

        def measured_error():
            # the measurement the controller closes the loop on: the configured sensor's
            values = [s['hinge'] for _, s in obs.states[-50:] if 'hinge' in s]
            return abs(sum(values) / len(values) + 30 * DEG) if values else math.inf

        assert wait_for(lambda: measured_error() < 1.5 * DEG, 5.0), \
            f'/joint_states {math.degrees(measured_error()):.2f} deg off -30 deg'
        backend = 'atc3dg' if config == 'one_dof_tracker' else 'glove_stream'

        def reported():
            return any(kv.key == 'backend' and kv.value == backend
                       for _, s in since(obs.diags, 0.0) if s.name.endswith('sensor_bridge')
                       for kv in s.values)

        assert wait_for(reported, 5.0), procs.text(tail=3000)    # /diagnostics at 1 Hz
        text = procs.text()
        assert 'has no effect' not in text and 'Traceback' not in text, text
        assert procs.running(), procs.text(tail=3000)
        if discovery == 'SUBNET':
            maps = {name: shared_memory_maps(proc.pid) for name, (proc, _) in procs.procs.items()}
            assert not any(maps.values()), f'shared memory mapped with udpv4: {maps}'
    finally:
        procs.stop()
        obs.close()
    assert not wiring.parent.exists(), 'the launch left its parameters file behind'


def test_hardware_launch_arguments_and_overlay_reach_the_nodes(colcon_install, installed_env,
                                                               tmp_path):
    """
    hardware.launch.py against a simulated rig: its arguments and overlay decide the devices.

    plant_sim plays the rig (regulators on a udp_multicast group, the glove stream); the
    launch gets the bus and the glove port only through ``can_interface``, ``can_channel``,
    ``glove_host``, ``glove_port`` and an ``overlay`` with ``can.port`` (the config says
    socketcan can0 and port 50000), and the joint must reach the config's -30 deg.
    """
    domain = graph_domain()
    env = dict(installed_env, ROS_DOMAIN_ID=str(domain), ROS_HOME=str(tmp_path / 'ros_home'))
    rig = Processes(colcon_install, env, tmp_path)
    overlay = tmp_path / 'lab_bus.yaml'
    overlay.write_text(f'valve_driver:\n  ros__parameters:\n    can.port: {rig.port}\n')
    run = launch_emulation.run(
        'hardware.launch.py', share_dir=colcon_install / 'share/agonist_ros', config='one_dof',
        overlay=str(overlay), can_interface='udp_multicast', can_channel=rig.group,
        glove_host='127.0.0.1', glove_port=str(rig.glove_port), mode='feedback')
    obs = Observer(domain)
    rig.start('plant_sim')
    (tmp_path / 'launch').mkdir()
    procs = launch_emulation.Processes(run, colcon_install, env, tmp_path / 'launch')
    try:
        ok = wait_for(lambda: settled_error(obs, -30 * DEG) < 1.0 * DEG, 40.0)
        assert ok, (f'true angle {math.degrees(settled_error(obs, -30 * DEG)):.2f} deg off '
                    '-30 deg\n' + procs.text(tail=3000) + rig.logs())
        text = procs.text()
        assert f"udp_multicast '{rig.group}'" in text, text
        assert 'has no effect' not in text and 'Traceback' not in text, text
    finally:
        procs.stop()
        rig.stop()
        obs.close()
