# Parameters of the planner node (the paper's weights, section VI).
/**/planner:  # any namespace
  ros__parameters:
    urdf_path: ""
    locked_joints: []         # joints fixed at their neutral angle (e.g. a gripper's fingers)
    dt: 0.001                 # s
    task_window: 0.3          # s after each target time
    p_angle: 200000.0
    p_integral: 500.0
    p_velocity: 500.0
    q: 1.0
    noise_c: 0.0              # noise assumed by the planner (changes the value, not the gains)
    discount: 0.0             # lambda, s (0 = none)
    max_horizon: 10.0         # s, last time + task window
    start_tolerance: 0.1      # s, accepted start in the past
    max_start_delay: 10.0     # s, latest accepted start after now (later: start_too_late)
    plan_decimation: 10       # /aac/plan: every 10th step (10 ms)
    goal_topic: /aac/goal
    goal_point_topic: /aac/goal_point   # hand goals (geometry_msgs/PointStamped, root frame)
    point_goal_duration: 1.0  # s from a hand goal's start to reaching the point
    joint_states_topic: /joint_states
    policy_topic: /aac/policy
    plan_topic: /aac/plan
    diagnostics_rate: 1.0
    delivery_timeout: 1.0     # s: wait for every reader to acknowledge the previous policy/plan
    replan_rate: 0.0          # Hz of ROS time: re-plan from the newest joint state during a move (0 = off)
