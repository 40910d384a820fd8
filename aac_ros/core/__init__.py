"""Pure numpy/scipy/pinocchio core of aac_ros. Never imports rclpy."""
