"""The controller node's policy hand-over, in process (a real rclpy node, no peers).

* A policy arriving on ``/aac/policy`` is parsed and checked in the parser thread, never in
  the executor thread that runs the 1 kHz state callback.
* At most one message waits for the parser: while it is busy, a newer message replaces the
  waiting one (counted as superseded), so a flood neither queues up memory nor delays the
  newest; the results reach the safety layer in arrival order.
* A message longer than the byte cap is refused in the callback, unparsed.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

from aac_ros.core.policy import Policy
from aac_ros.core.safety import PolicyRejected
from aac_ros.paramdoc import _create


@pytest.fixture
def controller():
    from aac_ros.nodes.controller import Controller

    ctx = rclpy.Context()
    rclpy.init(args=["--ros-args", "--log-level", "fatal", "-p", "max_policy_horizon:=1.0"],
               context=ctx)
    node = _create(Controller, ctx)
    try:
        yield node
    finally:
        node.close()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _raw(node, plan_id: int, steps: int = 50) -> bytes:
    """A valid policy for the node's arm (hold at mid-range), as CDR bytes."""
    n = node.n
    mid = 0.5 * (node.model.position_lower + node.model.position_upper)
    policy = Policy(plan_id, 0, 0, 1e-3, np.zeros((steps, n)), np.zeros((steps, n, 3 * n)),
                    np.tile(mid, (steps, 1)), np.ones(steps), mid)
    return serialize_message(Float64MultiArray(data=policy.to_array("full").tolist()))


def _wait(predicate, timeout: float = 30.0) -> bool:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


def test_policies_are_parsed_off_the_executor_thread_one_waiting_at_most(controller):
    node = controller
    calls: list[tuple[str, int]] = []
    release = threading.Event()
    parse = node.safe.parse_policy

    def spy(data):
        calls.append((threading.current_thread().name, int(data[1])))
        if len(calls) == 1:
            release.wait(30)  # the parser is busy with the first message
        return parse(data)

    node.safe.parse_policy = spy
    node._on_policy(_raw(node, 1))
    assert _wait(lambda: len(calls) == 1)
    for plan_id in (2, 3, 4):  # arrive while the parser is busy: 4 replaces 2 and 3
        node._on_policy(_raw(node, plan_id))
    assert node.superseded_policies == 2
    release.set()
    assert _wait(lambda: len(node._parsed) == 2), (calls, node._parsed)
    assert [plan for _, plan in calls] == [1, 4]
    main = threading.current_thread().name
    assert all(name != main and name.startswith("policy_parser") for name, _ in calls), calls
    assert [p.plan_id for p in node._parsed] == [1, 4]  # in arrival order, both accepted


def test_a_message_beyond_the_byte_cap_is_refused_unparsed(controller):
    node = controller
    calls = []
    node.safe.parse_policy = lambda data: calls.append(data)
    cap = node.safe.limits.max_policy_values  # 1 s of full rows here
    node._on_policy(serialize_message(Float64MultiArray(data=[0.0] * (cap + 1))))
    [rejected] = node._parsed
    assert isinstance(rejected, PolicyRejected) and rejected.reason == "size", rejected
    assert str(8 * (cap + 1)) in str(rejected)
    time.sleep(0.2)
    assert calls == [] and node._waiting_policy is None


def test_a_message_of_layout_beyond_the_byte_cap_is_refused_unread(controller):
    """The cap applies to the whole message: one made of ``layout.dim`` entries (no values)
    is refused before its layout is walked."""
    from std_msgs.msg import MultiArrayDimension

    node = controller
    cap_bytes = 8 * node.safe.limits.max_policy_values
    label = "x" * 1000
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=1, stride=1)
                      for _ in range(cap_bytes // 1000 + 10)]
    node._on_policy(serialize_message(msg))
    [rejected] = node._parsed
    assert isinstance(rejected, PolicyRejected) and rejected.reason == "size", rejected
    assert node._waiting_policy is None
