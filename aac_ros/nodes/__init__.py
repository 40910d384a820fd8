"""Thin rclpy shells around :mod:`aac_ros.core`, one node per module."""
