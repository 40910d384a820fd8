"""ament_python package definition for aac_ros (colcon build, or pip install)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "aac_ros"
EXECUTABLES = ("planner", "controller", "sim_arm", "recorder", "replay", "send_goal", "viz")

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.*"))),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py"))),
    ],
    python_requires=">=3.10",
    install_requires=[
        "setuptools",
        "numpy>=1.26",
        "scipy>=1.11",
        "pyyaml",
        "mcap>=1.1",
        "numba>=0.59",
        "threadpoolctl",
        "matplotlib",
        "rosbags",          # the benchmarks count what a bag holds with an independent reader
    ],
    extras_require={
        # Everything a fresh (non-ROS) machine needs; on a ROS machine these come from rosdep.
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces", "pin==4.1.0"],
        "test": ["pytest", "hypothesis", "example-robot-data", "catkin_pkg",
                 "colcon-common-extensions", "ros-jazzy-ament-package", "ruff>=0.6"],
    },
    zip_safe=True,
    maintainer="aac_ros maintainers",
    maintainer_email="maintainers@aac-ros.dev",
    description="Minimum Angular Acceleration Control for ROS 2 Jazzy",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [f"{exe} = {PACKAGE}.nodes.{exe}:main" for exe in EXECUTABLES]
        + ["aac-ros = aac_ros.cli:main"],
    },
)
