# Parameters of the aac_ros recorder node (aac_ros/nodes/recorder.py), loaded as the first
# params file; --ros-args -p NAME:=VALUE overrides them.
#   topics:  string array of names or regular expressions (full match); not set = all topics
#   exclude: string array of names or regular expressions (full match); not set = none
#   e.g. -p "topics:=['/joint_states', '/aac/.*']" -p "exclude:=['/rosout']"
/**/recorder:  # any namespace
  ros__parameters:
    bag_path: ""              # "" = aac_ros_<YYYY_MM_DD-HH_MM_SS> in the working directory
    include_hidden: false     # record topics with a name part starting with "_"
    chunk_size: 1048576       # bytes per MCAP chunk; a killed recorder loses at most one chunk
    compression: none         # MCAP chunk compression: none, zstd, lz4
    fsync: false              # fsync after every chunk
    queue_depth: 1000         # history depth of each recording subscription
    poll_period: 0.5          # s, steady clock: graph poll for new topics
    diagnostics_period: 1.0   # s, steady clock: counts on /diagnostics (0 = off)
    diagnostics_topic: /diagnostics
    realtime_priority: 0      # SCHED_FIFO 1-99 (e.g. below a FIFO control loop); 0 = normal
