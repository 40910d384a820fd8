"""Test isolation: every pytest run gets its own ROS domain, discovery stays on localhost.

Processes started by tests inherit this environment (see ``ros_env``).
"""
from __future__ import annotations

import os
import sys

import pytest

from aac_ros.paths import ensure_ament_prefix

# A unique domain per test run (pid-derived); explicit ROS_DOMAIN_ID from the caller wins.
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 200))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "1")
ensure_ament_prefix()


@pytest.fixture
def ros_env() -> dict[str, str]:
    """Environment for subprocesses: this run's ROS domain, localhost discovery, the venv's
    ament index."""
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture
def python() -> str:
    """The interpreter running the tests (the venv's), for starting node processes."""
    return sys.executable
