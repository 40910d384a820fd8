"""aac_ros: Minimum Angular Acceleration Control for ROS 2 Jazzy."""

__version__ = "0.1.0"
