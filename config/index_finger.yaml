# Index finger of the SQUSE type-G hand (paper sections 3.5 and 6, Fig. 6).
# DIP, PIP and MP each have a flexor (P1, P2, P3f); ONE extensor (Pe) spans all three,
# so the joints form one tendon group solved by eq. 13-17 with Ac3 given on MP.
# 0 = extended, flexion negative. Ranges 0 ... -90 deg are assumed (the paper gives none).
/**:
  ros__parameters:
    joints: [dip, pip, mp]
    actuators: [p1, p2, p3f, pe]
    p_max: 0.2

valve_driver:
  ros__parameters:
    # Lab PC: the regulators on SocketCAN can0 at 1 Mbit/s. Simulation overrides the bus:
    # can.interface:=virtual (one process) or udp_multicast (processes on this host only).
    can.interface: socketcan
    can.channel: can0
    can.bitrate: 1000000            # bit/s (socketcan takes it from `ip link set can0 ...`)
    # Raw regulator layout (docs/can_protocol.md): command frame k on 0x200 + k, four
    # little-endian u16 channels per frame, 65535 counts = 0.2 MPa.
    layout.command_base_id: 512     # 0x200
    layout.feedback_base_id: 640    # 0x280; -1 = the regulators send no pressure feedback
    layout.channels_per_frame: 4
    layout.full_scale_mpa: 0.2
    layout.byte_order: little
    layout.is_extended_id: false
    # Regulator protocol: raw (the layout above) or canopen (CiA 401 analogue-output
    # modules, docs/hardware.md). plant_sim needs the same layout.protocol/canopen.*.
    layout.protocol: raw
    # canopen.node_ids: [2]          # module node IDs (8 outputs each in the generic EDS)
    # canopen.eds: ['']                  # '' = config/cia401_analog_io.eds, or a vendor's
    # canopen.channel_map: ['2:1', '2:2', '2:3', '2:4']  # actuator -> "<node>:<0x6411 sub-index>"
    # canopen.counts_per_mpa: 163835.0   # 0-10 V = 32767 counts = 0-0.2 MPa
    # canopen.consumer_timeout: 0.1      # s: the modules vent by themselves after this
    safe_pressure: 0.0              # MPa on watchdog / ~/stop / deactivate / exit (vent)
    command_timeout: 0.1            # s without a valid /pressure_commands -> safe pressure
    reject_stale_commands: true     # refuse a command published >= command_timeout ago
    rate_hz: 100.0                  # setpoints resent at this rate (a command goes out at once)
    feedback_timeout: 0.2           # s: older regulator feedback is NaN on /pressure_states;
                                    #   while commanding WARN, after 5x ERROR
    feedback_tolerance: 0.01        # MPa: feedback above p_max + this is counted and WARNed
    stop_latch_file: ''             # '' = $ROS_HOME/agonist_ros/valve_driver.stop_latch: a
                                    #   ~/stop survives a crash and a restart until ~/reset

sensor_bridge:
  ros__parameters:
    # Lab PC: the ShapeHand exporter streams UDP to this PC (docs/sensor_stream.md).
    backend: glove_stream
    glove.host: 0.0.0.0             # listen on every interface (127.0.0.1 = this host only)
    glove.port: 50000
    jump_guard.max_step: 0.5        # rad between two samples; larger steps are refused
    stale_timeout: 0.1              # s without a sample -> stale: diagnostics ERROR, and
                                    # the stream may be taken by another sender
    startup_grace: 5.0              # s with no sample at all since start -> ERROR (WARN
                                    # before, nothing logged: a quiet start)
    # angle = sign * scale * channel value (rad) + offset, per joint (map.<joint>.channel,
    # .sign, .offset, .scale); defaults: channel = joint index, sign 1, scale 1, offset 0.
    map.dip.channel: 0
    map.pip.channel: 1
    map.mp.channel: 2

ar_ac_controller:
  ros__parameters:
    mode: feedforward               # the paper's section 6 experiment (eq. 8-17 only)
    rate_hz: 200.0
    stale_timeout: 0.1
    future_tolerance: 0.05          # s: /joint_states stamped further ahead of this node's
                                    # clock are refused (a clock not in sync)
    joint.dip.flexor: p1
    joint.dip.extensor: pe
    joint.dip.theta_min: -1.5707963267948966
    joint.dip.theta_max: 0.0
    joint.dip.target: -0.4363323129985824        # -25 deg (section 6.2)
    joint.pip.flexor: p2
    joint.pip.extensor: pe
    joint.pip.theta_min: -1.5707963267948966
    joint.pip.theta_max: 0.0
    joint.pip.target: -0.5235987755982988        # -30 deg
    joint.mp.flexor: p3f
    joint.mp.extensor: pe
    joint.mp.theta_min: -1.5707963267948966
    joint.mp.theta_max: 0.0
    joint.mp.ac: 0.2                # MPa, Ac3 (section 6.2); DIP/PIP Ac follow by eq. 14-15
    joint.mp.delay: 0.5             # s: P3f and Pe start 0.5 s late (section 6.2)
    joint.mp.target: -0.6981317007977318         # -40 deg
    gains.dip.p: 0.51               # Table 5 gains, used in feedback modes
    gains.dip.i: 1.85
    gains.dip.d: 0.03
    gains.pip.p: 0.51
    gains.pip.i: 1.85
    gains.pip.d: 0.03
    gains.mp.p: 0.51
    gains.mp.i: 1.85
    gains.mp.d: 0.03

plant_sim:
  ros__parameters:
    config: index_finger            # which simulated plant (must match the topology above)
    seed: 0                         # actuator spread and sensor noise
    real_time_factor: 1.0           # simulated s per wall s
    step: 0.002                     # s of simulated time between clock checks
    feedback_rate_hz: 100.0         # regulator pressure-feedback frames
    layout.protocol: raw            # as valve_driver's (canopen: emulated CiA 401 modules)
    device_timeout: 0.25            # raw: s without a command frame -> the boards vent (0 = hold)

# Named postures (rad), each sent as one command, confirmed from /ar_ac_controller/state:
#   ros2 run agonist_ros send_targets --config index_finger --posture power_grasp
# trial_runner --protocol finger_posture --posture NAME steps to one of them.
send_targets:
  ros__parameters:
    posture:
      open:                         # full extension
        dip: 0.0
        pip: 0.0
        mp: 0.0
      paper_6_2:                    # section 6.2: DIP -25, PIP -30, MP -40 deg
        dip: -0.4363323129985824
        pip: -0.5235987755982988
        mp: -0.6981317007977318
      power_grasp:                  # DIP -50, PIP -70, MP -60 deg
        dip: -0.8726646259971648
        pip: -1.2217304763960306
        mp: -1.0471975511965976
      hook:                         # DIP -60, PIP -75, MP 0 deg (carrying a handle)
        dip: -1.0471975511965976
        pip: -1.3089969389957472
        mp: 0.0
      pinch:                        # DIP -15, PIP -35, MP -30 deg (tip against the thumb)
        dip: -0.2617993877991494
        pip: -0.6108652381980153
        mp: -0.5235987755982988
