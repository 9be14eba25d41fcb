# One-degree-of-freedom joint model (paper section 2.2, Tables 2, 3, 5).
# A symmetric hinge, -90 deg ... +90 deg (0 = straight), one antagonistic pair of
# low-pressure McKibben muscles. Angles in rad, pressures in MPa gauge, times in s.
/**:
  ros__parameters:
    joints: [hinge]                 # order of /joint_states names
    actuators: [flexor, extensor]   # order of /pressure_commands
    p_max: 0.2                      # MPa: muscles' rated pressure (Table 1); valves clamp to it

ar_ac_controller:
  ros__parameters:
    mode: feedback                  # paper section 5: u = PID(e), Ar by eq. 7
    rate_hz: 200.0
    stale_timeout: 0.1              # s without a fresh /joint_states -> stale policy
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
