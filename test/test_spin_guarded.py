"""The executor net under every node's callbacks (aac_ros.nodes.runtime.spin_guarded): a
callback that raises is logged and the node goes on; shutdown ends the spin."""
from __future__ import annotations

import threading
import time

import pytest
import rclpy

from aac_ros.nodes.runtime import make_executor, spin_guarded


@pytest.mark.parametrize("events", [False, True], ids=["single", "events"])
def test_a_raising_callback_does_not_end_the_spin(events):
    rclpy.init()  # spin_guarded runs until the default context shuts down, as in run_nodes
    try:
        node = rclpy.create_node("spin_guarded_test", start_parameter_services=False)
        fired = []

        def explode():
            fired.append(time.monotonic())
            raise ValueError("bad value in a callback")

        node.create_timer(0.01, explode)
        executor = make_executor(prefer_events=events)
        executor.add_node(node)
        spinner = threading.Thread(target=spin_guarded, args=(executor, "test"), daemon=True)
        spinner.start()
        deadline = time.monotonic() + 30
        while len(fired) < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(fired) >= 20, "the timer stopped after its callback raised"
        assert spinner.is_alive()
    finally:
        rclpy.shutdown()
    spinner.join(10)
    assert not spinner.is_alive(), "spin_guarded did not return on shutdown"
    executor.shutdown()
    node.destroy_node()
