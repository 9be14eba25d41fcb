# SQUSE robot hand type-G (paper section 2.3, Table 4): 17 DOF, 25 actuators
# (21 in the fingers, 4 in the wrist), every joint moved by an antagonistic pair.
#
# What the paper gives: the joints (DIP/PIP/MP of index, middle, ring; PIP/MP of the little
# finger; IP/MP/CMC of the thumb plus a second CMC pair for inner/outer rotation; two wrist
# pairs), the actuator counts of Table 4, and for the index finger one flexor per joint with
# ONE shared extensor (section 3.5, Fig. 6).
# What is assumed here: the middle, ring and little fingers and the thumb's IP/MP/CMC flexion
# are routed like the index finger (one shared extensor per chain; the master holding Ac is
# the most proximal joint); this is the only routing that matches the counts of Table 4
# (4+4+4+3+4+2 = 21 finger actuators). All angle ranges are assumed (0 = extended,
# flexion negative); the finger MP delays of 0.5 s follow section 6.2.
/**:
  ros__parameters:
    joints:
      - index_dip
      - index_pip
      - index_mp
      - middle_dip
      - middle_pip
      - middle_mp
      - ring_dip
      - ring_pip
      - ring_mp
      - little_pip
      - little_mp
      - thumb_ip
      - thumb_mp
      - thumb_cmc
      - thumb_cmc_rot
      - wrist_flex
      - wrist_dev
    actuators:
      - index_dip_f
      - index_pip_f
      - index_mp_f
      - index_e
      - middle_dip_f
      - middle_pip_f
      - middle_mp_f
      - middle_e
      - ring_dip_f
      - ring_pip_f
      - ring_mp_f
      - ring_e
      - little_pip_f
      - little_mp_f
      - little_e
      - thumb_ip_f
      - thumb_mp_f
      - thumb_cmc_f
      - thumb_e
      - thumb_cmc_in
      - thumb_cmc_out
      - wrist_flex_f
      - wrist_flex_e
      - wrist_dev_f
      - wrist_dev_e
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
    # canopen.node_ids: [2, 3, 4, 5]          # module node IDs (8 outputs each in the generic EDS)
    # canopen.eds: ['']                  # '' = config/cia401_analog_io.eds, or a vendor's
    # canopen.channel_map: ['']          # '' = actuators fill the outputs in order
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
    # .sign, .offset, .scale); defaults: channel = joint index in `joints`, sign 1, scale 1,
    # offset 0 -- set them from the glove calibration.

ar_ac_controller:
  ros__parameters:
    mode: feedforward
    rate_hz: 200.0
    stale_timeout: 0.1
    future_tolerance: 0.05          # s: /joint_states stamped further ahead of this node's
                                    # clock are refused (a clock not in sync)
    # index_dip: shares extensor index_e (eq. 13)
    joint.index_dip.flexor: index_dip_f
    joint.index_dip.extensor: index_e
    joint.index_dip.theta_min: -1.5707963267948966
    joint.index_dip.theta_max: 0.0
    joint.index_dip.delay: 0.0
    joint.index_dip.target: -0.4363323129985824   # -25 deg (example posture)
    gains.index_dip.p: 0.51
    gains.index_dip.i: 1.85
    gains.index_dip.d: 0.03
    # index_pip
    joint.index_pip.flexor: index_pip_f
    joint.index_pip.extensor: index_e
    joint.index_pip.theta_min: -1.5707963267948966
    joint.index_pip.theta_max: 0.0
    joint.index_pip.delay: 0.0
    joint.index_pip.target: -0.5235987755982988   # -30 deg (example posture)
    gains.index_pip.p: 0.51
    gains.index_pip.i: 1.85
    gains.index_pip.d: 0.03
    # index_mp: group master, Ac given here
    joint.index_mp.flexor: index_mp_f
    joint.index_mp.extensor: index_e
    joint.index_mp.theta_min: -1.5707963267948966
    joint.index_mp.theta_max: 0.0
    joint.index_mp.ac: 0.2
    joint.index_mp.delay: 0.5
    joint.index_mp.target: -0.6981317007977318   # -40 deg (example posture)
    gains.index_mp.p: 0.51
    gains.index_mp.i: 1.85
    gains.index_mp.d: 0.03
    # middle_dip: shares extensor middle_e (eq. 13)
    joint.middle_dip.flexor: middle_dip_f
    joint.middle_dip.extensor: middle_e
    joint.middle_dip.theta_min: -1.5707963267948966
    joint.middle_dip.theta_max: 0.0
    joint.middle_dip.delay: 0.0
    joint.middle_dip.target: -0.4363323129985824   # -25 deg (example posture)
    gains.middle_dip.p: 0.51
    gains.middle_dip.i: 1.85
    gains.middle_dip.d: 0.03
    # middle_pip
    joint.middle_pip.flexor: middle_pip_f
    joint.middle_pip.extensor: middle_e
    joint.middle_pip.theta_min: -1.5707963267948966
    joint.middle_pip.theta_max: 0.0
    joint.middle_pip.delay: 0.0
    joint.middle_pip.target: -0.5235987755982988   # -30 deg (example posture)
    gains.middle_pip.p: 0.51
    gains.middle_pip.i: 1.85
    gains.middle_pip.d: 0.03
    # middle_mp: group master, Ac given here
    joint.middle_mp.flexor: middle_mp_f
    joint.middle_mp.extensor: middle_e
    joint.middle_mp.theta_min: -1.5707963267948966
    joint.middle_mp.theta_max: 0.0
    joint.middle_mp.ac: 0.2
    joint.middle_mp.delay: 0.5
    joint.middle_mp.target: -0.6981317007977318   # -40 deg (example posture)
    gains.middle_mp.p: 0.51
    gains.middle_mp.i: 1.85
    gains.middle_mp.d: 0.03
    # ring_dip: shares extensor ring_e (eq. 13)
    joint.ring_dip.flexor: ring_dip_f
    joint.ring_dip.extensor: ring_e
    joint.ring_dip.theta_min: -1.5707963267948966
    joint.ring_dip.theta_max: 0.0
    joint.ring_dip.delay: 0.0
    joint.ring_dip.target: -0.4363323129985824   # -25 deg (example posture)
    gains.ring_dip.p: 0.51
    gains.ring_dip.i: 1.85
    gains.ring_dip.d: 0.03
    # ring_pip
    joint.ring_pip.flexor: ring_pip_f
    joint.ring_pip.extensor: ring_e
    joint.ring_pip.theta_min: -1.5707963267948966
    joint.ring_pip.theta_max: 0.0
    joint.ring_pip.delay: 0.0
    joint.ring_pip.target: -0.5235987755982988   # -30 deg (example posture)
    gains.ring_pip.p: 0.51
    gains.ring_pip.i: 1.85
    gains.ring_pip.d: 0.03
    # ring_mp: group master, Ac given here
    joint.ring_mp.flexor: ring_mp_f
    joint.ring_mp.extensor: ring_e
    joint.ring_mp.theta_min: -1.5707963267948966
    joint.ring_mp.theta_max: 0.0
    joint.ring_mp.ac: 0.2
    joint.ring_mp.delay: 0.5
    joint.ring_mp.target: -0.6981317007977318   # -40 deg (example posture)
    gains.ring_mp.p: 0.51
    gains.ring_mp.i: 1.85
    gains.ring_mp.d: 0.03
    # little_pip: shares extensor little_e (assumed)
    joint.little_pip.flexor: little_pip_f
    joint.little_pip.extensor: little_e
    joint.little_pip.theta_min: -1.5707963267948966
    joint.little_pip.theta_max: 0.0
    joint.little_pip.delay: 0.0
    joint.little_pip.target: -0.5235987755982988   # -30 deg (example posture)
    gains.little_pip.p: 0.51
    gains.little_pip.i: 1.85
    gains.little_pip.d: 0.03
    # little_mp: group master
    joint.little_mp.flexor: little_mp_f
    joint.little_mp.extensor: little_e
    joint.little_mp.theta_min: -1.5707963267948966
    joint.little_mp.theta_max: 0.0
    joint.little_mp.ac: 0.2
    joint.little_mp.delay: 0.5
    joint.little_mp.target: -0.6981317007977318   # -40 deg (example posture)
    gains.little_mp.p: 0.51
    gains.little_mp.i: 1.85
    gains.little_mp.d: 0.03
    # thumb_ip: shares extensor thumb_e (assumed)
    joint.thumb_ip.flexor: thumb_ip_f
    joint.thumb_ip.extensor: thumb_e
    joint.thumb_ip.theta_min: -1.5707963267948966
    joint.thumb_ip.theta_max: 0.0
    joint.thumb_ip.delay: 0.0
    joint.thumb_ip.target: -0.3490658503988659   # -20 deg (example posture)
    gains.thumb_ip.p: 0.51
    gains.thumb_ip.i: 1.85
    gains.thumb_ip.d: 0.03
    # thumb_mp
    joint.thumb_mp.flexor: thumb_mp_f
    joint.thumb_mp.extensor: thumb_e
    joint.thumb_mp.theta_min: -1.5707963267948966
    joint.thumb_mp.theta_max: 0.0
    joint.thumb_mp.delay: 0.0
    joint.thumb_mp.target: -0.3490658503988659   # -20 deg (example posture)
    gains.thumb_mp.p: 0.51
    gains.thumb_mp.i: 1.85
    gains.thumb_mp.d: 0.03
    # thumb_cmc: group master
    joint.thumb_cmc.flexor: thumb_cmc_f
    joint.thumb_cmc.extensor: thumb_e
    joint.thumb_cmc.theta_min: -1.0471975511965976
    joint.thumb_cmc.theta_max: 0.0
    joint.thumb_cmc.ac: 0.2
    joint.thumb_cmc.delay: 0.0
    joint.thumb_cmc.target: -0.3490658503988659   # -20 deg (example posture)
    gains.thumb_cmc.p: 0.51
    gains.thumb_cmc.i: 1.85
    gains.thumb_cmc.d: 0.03
    # thumb_cmc_rot: inner/outer rotation pair
    joint.thumb_cmc_rot.flexor: thumb_cmc_in
    joint.thumb_cmc_rot.extensor: thumb_cmc_out
    joint.thumb_cmc_rot.theta_min: -0.7853981633974483
    joint.thumb_cmc_rot.theta_max: 0.7853981633974483
    joint.thumb_cmc_rot.ac: 0.15
    joint.thumb_cmc_rot.delay: 0.0
    joint.thumb_cmc_rot.target: 0.17453292519943295   # 10 deg (example posture)
    gains.thumb_cmc_rot.p: 0.51
    gains.thumb_cmc_rot.i: 1.85
    gains.thumb_cmc_rot.d: 0.03
    # wrist_flex: wrist pair 1
    joint.wrist_flex.flexor: wrist_flex_f
    joint.wrist_flex.extensor: wrist_flex_e
    joint.wrist_flex.theta_min: -1.0471975511965976
    joint.wrist_flex.theta_max: 1.0471975511965976
    joint.wrist_flex.ac: 0.15
    joint.wrist_flex.delay: 0.0
    joint.wrist_flex.target: 0.0   # 0 deg (example posture)
    gains.wrist_flex.p: 0.51
    gains.wrist_flex.i: 1.85
    gains.wrist_flex.d: 0.03
    # wrist_dev: wrist pair 2 (radial/ulnar)
    joint.wrist_dev.flexor: wrist_dev_f
    joint.wrist_dev.extensor: wrist_dev_e
    joint.wrist_dev.theta_min: -0.5235987755982988
    joint.wrist_dev.theta_max: 0.5235987755982988
    joint.wrist_dev.ac: 0.15
    joint.wrist_dev.delay: 0.0
    joint.wrist_dev.target: 0.0   # 0 deg (example posture)
    gains.wrist_dev.p: 0.51
    gains.wrist_dev.i: 1.85
    gains.wrist_dev.d: 0.03

plant_sim:
  ros__parameters:
    config: squse_hand              # which simulated plant (must match the topology above)
    seed: 0                         # actuator spread and sensor noise
    real_time_factor: 1.0           # simulated s per wall s
    step: 0.002                     # s of simulated time between clock checks
    feedback_rate_hz: 100.0         # regulator pressure-feedback frames
    layout.protocol: raw            # as valve_driver's (canopen: emulated CiA 401 modules)
    device_timeout: 0.25            # raw: s without a command frame -> the boards vent (0 = hold)

# Named postures (rad) of the fingers and the thumb (the wrist keeps its target), each sent
# as one command, confirmed from /ar_ac_controller/state:
#   ros2 run agonist_ros send_targets --config squse_hand --posture power_grasp
send_targets:
  ros__parameters:
    posture:
      open:                     # all fingers and the thumb extended
        index_dip: 0.0
        index_pip: 0.0
        index_mp: 0.0
        middle_dip: 0.0
        middle_pip: 0.0
        middle_mp: 0.0
        ring_dip: 0.0
        ring_pip: 0.0
        ring_mp: 0.0
        little_pip: 0.0
        little_mp: 0.0
        thumb_ip: 0.0
        thumb_mp: 0.0
        thumb_cmc: 0.0
        thumb_cmc_rot: 0.0
      power_grasp:              # fingers wrapped round a handle, the thumb over them
        index_dip: -0.8726646259971648
        index_pip: -1.2217304763960306
        index_mp: -1.0471975511965976
        middle_dip: -0.8726646259971648
        middle_pip: -1.2217304763960306
        middle_mp: -1.0471975511965976
        ring_dip: -0.8726646259971648
        ring_pip: -1.2217304763960306
        ring_mp: -1.0471975511965976
        little_pip: -1.2217304763960306
        little_mp: -1.0471975511965976
        thumb_ip: -0.6981317007977318
        thumb_mp: -0.6981317007977318
        thumb_cmc: -0.7853981633974483
        thumb_cmc_rot: 0.5235987755982988
      pinch:                    # index tip against the thumb tip, the other fingers open
        index_dip: -0.5235987755982988
        index_pip: -0.7853981633974483
        index_mp: -0.6108652381980153
        middle_dip: 0.0
        middle_pip: 0.0
        middle_mp: 0.0
        ring_dip: 0.0
        ring_pip: 0.0
        ring_mp: 0.0
        little_pip: 0.0
        little_mp: 0.0
        thumb_ip: -0.3490658503988659
        thumb_mp: -0.5235987755982988
        thumb_cmc: -0.6981317007977318
        thumb_cmc_rot: 0.5235987755982988
      point:                    # index extended, the other fingers flexed, the thumb over them
        index_dip: 0.0
        index_pip: 0.0
        index_mp: 0.0
        middle_dip: -0.8726646259971648
        middle_pip: -1.2217304763960306
        middle_mp: -1.0471975511965976
        ring_dip: -0.8726646259971648
        ring_pip: -1.2217304763960306
        ring_mp: -1.0471975511965976
        little_pip: -1.2217304763960306
        little_mp: -1.0471975511965976
        thumb_ip: -0.6981317007977318
        thumb_mp: -0.6981317007977318
        thumb_cmc: -0.7853981633974483
        thumb_cmc_rot: 0.3490658503988659
