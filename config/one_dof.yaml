# One-degree-of-freedom joint model (paper section 2.2, Tables 2, 3, 5).
# A symmetric hinge, -90 deg ... +90 deg (0 = straight), one antagonistic pair of
# low-pressure McKibben muscles. Angles in rad, pressures in MPa gauge, times in s.
/**:
  ros__parameters:
    joints: [hinge]                 # order of /joint_states names
    actuators: [flexor, extensor]   # order of /pressure_commands
    p_max: 0.2                      # MPa: muscles' rated pressure (Table 1); valves clamp to it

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
    # canopen.channel_map: ['2:1', '2:2']  # actuator -> "<node>:<0x6411 sub-index>"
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
    # angle = sign * scale * channel value (rad) + offset; defaults: channel = joint index,
    # sign 1, scale 1, offset 0. Set sign -1 if the glove counts flexion positive.
    map.hinge.channel: 0
    map.hinge.sign: 1.0
    map.hinge.offset: 0.0
    map.hinge.scale: 1.0

ar_ac_controller:
  ros__parameters:
    mode: feedback                  # paper section 5: u = PID(e), Ar by eq. 7
    rate_hz: 200.0
    stale_timeout: 0.1              # s without a fresh /joint_states -> stale policy
    future_tolerance: 0.05          # s: /joint_states stamped further ahead of this node's
                                    # clock are refused (a clock not in sync)
    joint.hinge.flexor: flexor
    joint.hinge.extensor: extensor
    joint.hinge.theta_min: -1.5707963267948966   # -90 deg (Table 2: 180 deg range)
    joint.hinge.theta_max: 1.5707963267948966    # +90 deg
    joint.hinge.ac: 0.15            # MPa, the activity of section 5 (tuned there)
    joint.hinge.delay: 0.0
    joint.hinge.target: -0.5235987755982988      # -30 deg, the step of Fig. 10
    gains.hinge.p: 0.51             # Table 5
    gains.hinge.i: 1.85
    gains.hinge.d: 0.03

plant_sim:
  ros__parameters:
    config: one_dof                 # which simulated plant (must match the topology above)
    seed: 0                         # actuator spread and sensor noise
    real_time_factor: 1.0           # simulated s per wall s
    step: 0.002                     # s of simulated time between clock checks
    feedback_rate_hz: 100.0         # regulator pressure-feedback frames
    layout.protocol: raw            # as valve_driver's (canopen: emulated CiA 401 modules)
    device_timeout: 0.25            # raw: s without a command frame -> the boards vent (0 = hold)

# Named postures (rad), each sent as one command, confirmed from /ar_ac_controller/state:
#   ros2 run agonist_ros send_targets --config one_dof --posture step_60
send_targets:
  ros__parameters:
    posture:
      straight:
        hinge: 0.0
      step_30:                      # -30 deg, Fig. 10
        hinge: -0.5235987755982988
      step_60:                      # -60 deg, Fig. 11
        hinge: -1.0471975511965976
