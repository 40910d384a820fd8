# Parameters of the aac_ros replay node (aac_ros/nodes/replay.py), loaded as the first params
# file; --ros-args -p NAME:=VALUE overrides them (bag_path is required).
#   topics:  string array of names or regular expressions (full match); not set = all topics
#   exclude: string array of names or regular expressions (full match); not set = none
/**/replay:  # any namespace
  ros__parameters:
    bag_path: ""            # the bag directory (metadata.yaml + .mcap); required
    rate: 1.0               # playback speed factor (> 0)
    publish_clock: false    # publish rosgraph_msgs/Clock with the recorded log time
    clock_topic: /clock
    clock_frequency: 100.0  # Hz of bag time, at most; 0 = before every message
    loop: false             # replay again and again until SIGINT
    wait_for_subscribers: 0 # wait until every replayed topic has this many subscribers (0 = no)
    wait_timeout: 10.0      # s, at most, for wait_for_subscribers
    start_delay: 1.0        # s before the first message, for discovery
    ack_timeout: 5.0        # s to wait at the end for reliable subscribers
    queue_depth: 1000       # history depth of each replay publisher
