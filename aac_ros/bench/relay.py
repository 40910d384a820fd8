"""The floor of rclpy for ``aac-ros bench loop``: a relay in place of the controller.

It answers each ``/joint_states`` with a zero ``/effort_controller/commands`` (one zero per
joint) whose ``layout.data_offset`` is the state's stamp key (what sim_arm matches commands
by), and does nothing else: no policy, no state checks, no diagnostics. It runs like a node of
the product (:func:`aac_ros.nodes.runtime.run_node`, the controller's executor choice, the same
QoS, ``realtime_priority`` and ``cpu_affinity`` parameters), so that the bench can swap it for
the controller and measure how much of the loop's time is rclpy and DDS alone.

Run: ``python -m aac_ros.bench.relay --ros-args -p use_sim_time:=true``.
"""
from __future__ import annotations

import sys
from collections.abc import Sequence

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from aac_ros import topics
from aac_ros.nodes.common import STATE_PUB_QOS, STATE_QOS, stamp_key
from aac_ros.nodes.params import declare_cpu_affinity, declare_realtime_priority
from aac_ros.nodes.runtime import run_node


class Relay(Node):
    """Zero command per joint state, stamp key copied; see the module docstring."""

    PREFER_EVENTS_EXECUTOR = True  # as the controller

    def __init__(self) -> None:
        super().__init__("relay")
        declare_realtime_priority(self)
        declare_cpu_affinity(self)
        self._pub = self.create_publisher(Float64MultiArray, topics.COMMANDS,
                                          STATE_PUB_QOS)
        self._msg = Float64MultiArray()
        self.create_subscription(JointState, topics.JOINT_STATES, self._on_state, STATE_QOS)

    def _on_state(self, msg: JointState) -> None:
        out = self._msg
        if len(out.data) != len(msg.position):
            out.data = [0.0] * len(msg.position)
        out.layout.data_offset = stamp_key(msg.header.stamp)
        self._pub.publish(out)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the relay until SIGINT/SIGTERM (exit codes as every node)."""
    return run_node(Relay, argv, prog="relay")


if __name__ == "__main__":
    sys.exit(main())
