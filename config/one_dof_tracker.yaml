# One-degree-of-freedom joint measured as in the paper's 1-DOF experiments: by a 3D Guidance
# electromagnetic tracker (trakSTAR / driveBAY, Ascension / NDI), one sensor on each link of
# the hinge. The joint, muscles, valves and controller are those of config/one_dof.yaml.
# Angles in rad, pressures in MPa gauge, times in s.
/**:
  ros__parameters:
    joints: [hinge]                 # order of /joint_states names
    actuators: [flexor, extensor]   # order of /pressure_commands
    p_max: 0.2                      # MPa: muscles' rated pressure (Table 1); valves clamp to it
    # Which tracker sensor sits where (sensor IDs as the API numbers them, 0 = the first
    # sensor port of the unit): read by sensor_bridge and by plant_sim's simulated tracker.
    tracker.hinge.proximal: 0       # on the fixed (proximal) link
    tracker.hinge.distal: 1         # on the moving (distal) link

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
    layout.protocol: raw            # or canopen (CiA 401 modules: canopen.*, docs/hardware.md)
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
    # Lab PC: the vendor's ATC3DG library (README, "The 3D Guidance tracker").
    backend: atc3dg
    tracker.library: libATC3DG.so   # a name the loader finds, or a path (ATC3DG64.DLL on Windows)
    tracker.measurement_rate: 80.0  # Hz
    tracker.transmitter: -1         # -1: the first attached transmitter
    tracker.max_quality: 65535      # 65535: no quality check (read sensor.<id>.quality first)
    tracker.read: asynchronous
    tracker.quaternion_convention: frame_to_sensor
    jump_guard.max_step: 0.5        # rad between two samples; larger steps are refused
    stale_timeout: 0.1              # s without a sample -> stale: diagnostics ERROR
    startup_grace: 5.0              # s with no sample at all since start -> ERROR (WARN
                                    # before, nothing logged: a quiet start)
    # The calibration of the SIMULATED rig (plant_sim block below), as calibrate_tracker
    # measured it against plant_sim. On the lab rig run calibrate_tracker and pass the file it
    # writes after this one (--params-file ... --params-file hinge_calibration.yaml).
    tracker.hinge.axis: [0.000542, -0.000114, -1.0]
    tracker.hinge.zero: [0.707239, 0.000163, 0.706975, 0.000108]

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
    # The simulated tracker: sensor poses to the ATC3DG stand-in (sim/tracker_standin.py).
    sensor.output: atc3dg
    tracker.rate_hz: 80.0
    # the rig turned 20 deg about (1, 1, 0) in the transmitter's frame
    tracker.base: [0.984807753012208, 0.122787803968973, 0.122787803968973, 0.0]
    tracker.hinge.hinge_axis: [0.0, 1.0, 0.0]    # in the base link's frame
    tracker.hinge.proximal_mounting: [0.7071067811865476, 0.7071067811865476, 0.0, 0.0]
    tracker.hinge.distal_mounting: [0.5, 0.5, 0.5, 0.5]
