# Parameters of the sim_arm node (ROS 2 params file; load with --ros-args --params-file).
/**/sim_arm:  # any namespace
  ros__parameters:
    mode: lockstep            # lockstep (sim time, /clock, deterministic) | realtime (1 kHz wall)
    urdf_path: ""             # "" = the package's config/human_arm.urdf
    locked_joints: []         # joints fixed at their neutral angle (e.g. a gripper's fingers)
    publish_robot_description: true  # the URDF on /robot_description (latched)
    dt: 0.001                 # s
    integrator: rk4           # rk4 | gl4
    substeps: 1
    noise_c: 0.0              # additive acceleration noise c (the paper uses 10)
    seed: 0
    # shoulder flexion/abduction/rotation, elbow flexion/pronation, wrist flexion/deviation (rad)
    initial_positions: [0.3, 0.4, 0.0, 1.3, 0.0, 0.0, 0.0]  # overrides the default ([] = all zero)
    friction: 0.0             # N m s/rad
    joint_limit_stop: true
    # model mismatch and disturbances of the simulated arm (controller and planner keep the URDF)
    mass_scale: []            # factor on each body's mass and inertia ([] = 1, one value = all)
    payload_mass: 0.0         # kg, point mass at the hand
    payload_offset: [0.0, 0.0, 0.0]  # m, from the hand frame, hand axes
    coulomb_friction: []      # N m, Coulomb friction / stiction ([] = none, one value = all)
    push_frames: []           # pushes: frame of each (e.g. hand)
    push_forces: []           # pushes: 3 values each, N, world axes
    push_torques: []          # pushes: 3 values each, N m, world axes ([] = none)
    push_starts: []           # pushes: start, sim time s
    push_durations: []        # pushes: duration, s
    lockstep_max_rate: 0.0    # lockstep ticks per wall second at most (0 = as fast as possible)
    lockstep_timeout: 0.2     # s (wall): re-publish the state if its command has not arrived
    lockstep_recorder_window: 200   # steps ahead of what a running recorder has written (0 = do not wait)
    lockstep_recorder_timeout: 5.0  # s (wall): step on without a recorder that stopped advancing
    command_timeout: 0.05     # s, realtime: safe action (gravity compensation + damping) after this
    safe_damping: 10.0        # 1/s, realtime safe action tau = g(q) - d M(q) v
    joint_states_topic: /joint_states
    command_topic: /effort_controller/commands
    diagnostics_rate: 1.0     # Hz
    realtime_priority: 0      # SCHED_FIFO 1-99 for all threads (as ros2_control thread_priority); 0 = normal
    # cpu_affinity: [1]       # pin all threads to these CPUs (as ros2_control cpu_affinity); default none
