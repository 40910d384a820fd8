# The paper's point-to-point study (Flash & Hogan 1985 style): AAC vs CTC vs CTC/MJ.
# Read by `aac-ros experiment flash-hogan` (aac_ros/experiments/flash_hogan.py). Plain YAML (not a
# node parameter file). Units: m, s, rad.
#
# TARGET LAYOUT IS APPROXIMATE. No digitised coordinates of Flash & Hogan (1985) or of the
# figure the paper digitised (its ref. [21]) are public, so these six targets only follow the
# usual layout: a horizontal plane below the shoulder (table height), hand 25-45 cm in front of
# the shoulder, spread ~40 cm from left to right, T2 far left and T6 near right so that T2->T6
# crosses the workspace diagonally. Frame: the model's root frame = shoulder centre, x forward,
# y left (towards the body midline for this right arm), z up.
flash_hogan:
  table_height: -0.25          # z of the target plane relative to the shoulder, m
  targets:                     # [x forward, y left] in the plane, m
    T1: [0.32, 0.05]
    T2: [0.45, 0.20]
    T3: [0.45, -0.05]
    T4: [0.38, -0.18]
    T5: [0.27, 0.20]
    T6: [0.27, -0.12]
  # start -> end, flight time (s): roughly 0.5 s + 1 s per metre, within 0.5-0.9 s
  moves:
    - [T1, T2, 0.60]
    - [T2, T3, 0.65]
    - [T3, T4, 0.60]
    - [T4, T5, 0.85]
    - [T5, T1, 0.55]
    - [T2, T6, 0.90]
  window: 0.3                  # task window after the flight, s (where the task error counts)
  dt: 0.001                    # control and simulation step, s
  integrator: rk4              # Simulator integrator (rk4 | gl4)
  # Posture preferred by IK (rad, joint order of config/human_arm.urdf: shoulder flexion,
  # abduction, rotation, elbow flexion, pronation, wrist flexion, deviation): arm forward and
  # down, elbow bent. Each start posture is the IK solution nearest to it.
  start_posture: [0.6, 0.2, 0.6, 1.4, 0.0, 0.0, 0.0]
  # Noise c (paper's c dB on the acceleration, rad/s^2 per sqrt(s)); the first level is the one
  # Table I (table1.md and results.json "controllers") reports: the paper's c = 10. The others
  # are reported under "by_noise".
  noise_levels: [10.0, 1.0]
  eval_trials: 10              # evaluation seeds per move (same seeds for every controller)
  train_trials: 2              # training seeds per move for the gain search (disjoint from eval)
  # AAC weights (paper): q = I in flight; in the task window p = 2e5 on the angles and 500 on
  # the integrals and the velocities; p = 0 in flight.
  aac:
    p_angle: 2.0e5
    p_integral: 500.0
    p_velocity: 500.0
    q: 1.0
    torque_at_midstep: true    # tau = rnea at the mid-step ZOH state, as the controller node does
    # AAC Pareto front: q = scale * I (small scales = stiff AAC, to reach CTC/MJ's error)
    pareto_q_scales: [1.0e-5, 1.0e-4, 0.001, 0.01, 0.1, 1.0, 10.0, 100.0]
  ctc:
    integral: window           # window (integrate in the task window only) | full (eq. 32)
    integral_limit: null       # anti-windup clamp |e_bar| (rad s), null = none
    max_saturation_fraction: 0.01   # reject gains saturating > 1 % of (tick, joint) pairs
    velocity_blowup: 50.0      # rad/s: any |v| above this = unstable (reject)
    # hierarchical grid search (isotropic gains, log grids; Ki may contain 0)
    kp_grid: [10.0, 100.0, 1000.0, 10000.0, 100000.0]
    kv_grid: [3.0, 10.0, 30.0, 100.0, 300.0]
    ki_grid: [0.0, 100.0, 10000.0]
    levels: 1                  # refinement levels (3x3x3 around the best, spacing halved)
    start_gains: [100.0, 20.0, 0.0]   # evaluated first; the search never returns worse
    # Table-I level only: re-tune with these saturation caps (null = none) and report the
    # energy and error ratios to AAC (results.json saturation_sensitivity, table1.md)
    saturation_sensitivity: [0.001, 0.01, 0.1, null]
  quick:                       # --quick: a smoke run (tests)
    moves: [[T1, T2, 0.60], [T2, T6, 0.90]]
    noise_levels: [10.0, 1.0]
    eval_trials: 3
    train_trials: 1
    kp_grid: [100.0, 1000.0]
    kv_grid: [10.0, 60.0]
    ki_grid: [0.0]
    levels: 0
    pareto_q_scales: [0.01, 1.0, 100.0]
    saturation_sensitivity: [0.01, null]
