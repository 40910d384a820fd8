# Parameters of the controller node.
/**/controller:  # any namespace
  ros__parameters:
    urdf_path: ""             # "" = /robot_description if published, else config/human_arm.urdf
    locked_joints: []         # joints fixed at their neutral angle (e.g. a gripper's fingers)
    joints: []                # command joint order; [] = URDF order
    dt: 0.001                 # s
    state_timeout: 0.5        # s (wall): "fault: no joint states" after this (changeable at run time)
    hold_p_angle: 200000.0    # holding regulator (steady-state DARE) weights
    hold_p_integral: 1000000.0
    hold_p_velocity: 500.0
    hold_q: 1.0
    hold_integral_limit: 0.01 # rad s, anti-windup of the hold integral
    torque_at_midstep: true   # rnea at the mid-step state of the ZOH model (see TorqueMap)
    wait_for_plan: false      # true: no command until the first plan is taken
    effort_scale: 1.0         # fraction (0, 1] of the URDF effort limits (changeable at run time)
    # safety (docs/safety.md): what the controller trusts
    state_position_margin: 0.2    # rad beyond the URDF position limits
    state_velocity_factor: 100.0  # x the URDF velocity limits (a filter for garbage)
    max_stamp_gap: 0.5            # s between joint-state stamps
    max_repeated_stamps: 10       # same stamp answered this often in a row, then "frozen"
    stamp_confirm_ticks: 3        # states that confirm a restarted / jumped clock
    max_policy_horizon: 60.0      # s
    max_policy_start_delay: 15.0  # s after the newest state stamp
    max_policy_lateness: 1.0      # s before it: a move the arm has not been following
    max_policy_gain: 1000000.0    # bound of |w2|
    max_policy_feedforward: 1000000000.0  # bound of |w1|, rad/s^2
    joint_states_topic: /joint_states
    command_topic: /effort_controller/commands
    policy_topic: /aac/policy
    diagnostics_rate: 1.0
    realtime_priority: 0      # SCHED_FIFO 1-99 for all threads (as ros2_control thread_priority); 0 = normal
    # cpu_affinity: [1]       # pin all threads to these CPUs (as ros2_control cpu_affinity); default none
