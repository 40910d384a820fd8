# Goal sequence of `aac-ros demo` (also accepted by `send_goal FILE`). Plain YAML, not a params
# file. Layout (docs/nodes.md): each goal has an id, optional joints (default: all; unnamed
# joints keep their current angle), a start_delay after "now" (s), a settle time after its task
# window (s), and points with time (s from the start) and positions (rad) / positions_deg /
# target (a named Flash-Hogan hand target of config/flash_hogan.yaml, solved by IK).
goals:
  - id: reach-T1            # from the initial posture to the hand target T1
    start_delay: 0.3
    settle: 0.3
    points:
      - {time: 0.8, target: T1}
  - id: T1-T2
    start_delay: 0.3
    settle: 0.3
    points:
      - {time: 0.6, target: T2}
  - id: T2-T3
    start_delay: 0.3
    settle: 0.3
    points:
      - {time: 0.65, target: T3}
  - id: elbow-wrist         # a joint-space reach of two joints, the others hold
    start_delay: 0.3
    settle: 0.3
    joints: [elbow_flexion, wrist_flexion]
    points:
      - {time: 0.7, positions_deg: [80.0, 20.0]}
