# Parameters of the controller node.
controller:
  ros__parameters:
    urdf_path: ""             # "" = config/human_arm.urdf
    joints: []                # command joint order; [] = URDF order
    dt: 0.001                 # s
    state_timeout: 0.5        # s (wall): "fault: no joint states" after this
    hold_p_angle: 200000.0    # holding regulator (steady-state DARE) weights
    hold_p_integral: 1000000.0
    hold_p_velocity: 500.0
    hold_q: 1.0
    hold_integral_limit: 0.01 # rad s, anti-windup of the hold integral
    torque_at_midstep: true   # rnea at the mid-step state of the ZOH model (see TorqueMap)
    effort_scale: 1.0         # fraction of the URDF effort limits used for saturation
    joint_states_topic: /joint_states
    command_topic: /effort_controller/commands
    policy_topic: /aac/policy
    diagnostics_rate: 1.0
    realtime_priority: 0      # SCHED_FIFO 1-99 for all threads (as ros2_control thread_priority); 0 = normal
    # cpu_affinity: [1]       # pin all threads to these CPUs (as ros2_control cpu_affinity); default none
