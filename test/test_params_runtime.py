"""Run-time parameter changes (``ros2 param set``): refused with a reason, or applied.

Unit level: :func:`aac_ros.nodes.params.declare` on an in-process node (read-only by default,
runtime parameters checked as at start-up, atomic sets rolled back, ``use_sim_time`` fixed).

Over real DDS: ``sim_arm``, ``planner`` and ``recorder`` as separate processes; this process
calls their ``/<node>/set_parameters`` and ``/<node>/get_parameters`` services as the ros2 CLI
does, and sends goals with the harness's probe to see that a change takes effect.
"""
from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest
import rclpy
import rclpy.executors
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
from rclpy.parameter import Parameter, parameter_value_to_python

from aac_ros.nodes.params import USE_SIM_TIME_REASON, declare, positive, set_attribute
from aac_ros.errors import UserError
from aac_ros.topics import DIAGNOSTICS, DIAG_SIM_ARM
from ros_harness import Stack, goal_ack, model, reason_of

# ---------------------------------------------------------------------------------------------
# unit level: one in-process node
# ---------------------------------------------------------------------------------------------

_names = itertools.count()


@pytest.fixture
def node():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    n = rclpy.create_node(f"params_unit_{next(_names)}", context=ctx,
                          start_parameter_services=False)
    try:
        yield n
    finally:
        n.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _set(node, **values):
    return node.set_parameters([Parameter(k, value=v) for k, v in values.items()])


class Holder:
    horizon = 0.0
    calls = 0


def test_unit_read_only_by_default_and_runtime_checked_then_applied(node):
    h = Holder()
    topic = declare(node, "topic", "/a", "a topic")
    h.horizon = declare(node, "horizon", 2.0, "a horizon, s", check=positive,
                        on_change=set_attribute(h, "horizon"))
    assert (topic, h.horizon) == ("/a", 2.0)

    [r] = _set(node, topic="/b")
    assert not r.successful and "topic" in r.reason and "read-only" in r.reason
    assert node.get_parameter("topic").value == "/a"
    assert node.describe_parameter("topic").read_only
    assert not node.describe_parameter("horizon").read_only

    for bad, fragment in ((-1.0, "must be > 0"), ("long", "must be a number"),
                          (math.inf, "must be finite"), (True, "must be a number")):
        [r] = _set(node, horizon=bad)
        assert not r.successful, bad
        assert "'horizon'" in r.reason and fragment in r.reason, r.reason
        assert h.horizon == 2.0 and node.get_parameter("horizon").value == 2.0

    [r] = _set(node, horizon=3)  # an integer for a float: coerced, as at start-up
    assert r.successful and h.horizon == 3.0 and isinstance(h.horizon, float)
    assert node.get_parameter("horizon").value == 3


def test_unit_atomic_set_is_checked_first_and_rolled_back(node):
    h = Holder()
    h.horizon = declare(node, "horizon", 2.0, "s", check=positive,
                        on_change=set_attribute(h, "horizon"))

    def refuse_big(v):
        if v > 10:
            raise ValueError("too big for the horizon")
        h.calls += 1

    declare(node, "other", 1.0, "s", on_change=refuse_big)
    r = node.set_parameters_atomically([Parameter("horizon", value=5.0),
                                        Parameter("other", value=20.0)])
    assert not r.successful and "'other'" in r.reason and "too big" in r.reason
    assert h.horizon == 2.0, "the change applied before the refusal was not rolled back"
    assert node.get_parameter("horizon").value == 2.0
    r = node.set_parameters_atomically([Parameter("horizon", value=5.0),
                                        Parameter("other", value=4.0)])
    assert r.successful and h.horizon == 5.0 and h.calls >= 1


def test_unit_use_sim_time_and_foreign_parameters_are_refused(node):
    declare(node, "x", 1.0, "x")  # installs the guard
    [r] = _set(node, use_sim_time=True)
    assert not r.successful and r.reason == USE_SIM_TIME_REASON
    assert node.get_parameter("use_sim_time").value is False
    # declared by other means after the guard: still declared fine, but not changeable
    node.declare_parameter("foreign", 1)
    [r] = _set(node, foreign=2)
    assert not r.successful and "'foreign'" in r.reason and "restart" in r.reason
    assert node.get_parameter("foreign").value == 1


def test_unit_start_up_errors_unchanged_and_misuse_caught(node):
    with pytest.raises(ValueError, match="on_change"):
        declare(node, "loose", 1.0, "changeable but nothing applies it", read_only=False)
    declare(node, "ro", 1.0, "explicitly read-only", read_only=True)  # the old spelling
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    bad = rclpy.create_node("params_unit_bad", context=ctx, start_parameter_services=False,
                            parameter_overrides=[Parameter("horizon", value=-2.0)])
    try:
        with pytest.raises(UserError, match=r"params_unit_bad: parameter 'horizon' must be "
                                            r"> 0, got -2\.0"):
            declare(bad, "horizon", 1.0, "s", check=positive, on_change=lambda v: None)
    finally:
        bad.destroy_node()
        rclpy.try_shutdown(context=ctx)


# ---------------------------------------------------------------------------------------------
# real DDS: the nodes as processes, the parameter services called from here
# ---------------------------------------------------------------------------------------------

class ParamClient:
    """Calls the parameter services of other nodes, as ``ros2 param set/get`` does."""

    def __init__(self) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("params_test_client", context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._clients: dict[tuple, object] = {}

    def _call(self, srv_type, name: str, request):
        key = (srv_type, name)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, name)
        client = self._clients[key]
        assert client.wait_for_service(timeout_sec=60.0), f"no service {name}"
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=30.0)
        assert future.done(), f"{name}: no response"
        return future.result()

    def set(self, node: str, **values) -> list:
        req = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                for k, v in values.items()])
        return list(self._call(SetParameters, f"/{node}/set_parameters", req).results)

    def set_one(self, node: str, name: str, value):
        [result] = self.set(node, **{name: value})
        return result

    def set_atomically(self, node: str, **values):
        req = SetParametersAtomically.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        return self._call(SetParametersAtomically, f"/{node}/set_parameters_atomically",
                          req).result

    def get(self, node: str, *names: str) -> list:
        resp = self._call(GetParameters, f"/{node}/get_parameters",
                          GetParameters.Request(names=list(names)))
        return [parameter_value_to_python(v) for v in resp.values]

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    out = tmp_path_factory.mktemp("params")
    # the probe answers every state (stand-in controller), paced: sim time advances
    s = Stack(out, nodes=("sim_arm", "planner", "recorder"),
              params={"sim_arm": {"lockstep_max_rate": 200.0},
                      "recorder": {"topics": [DIAGNOSTICS]}},
              probe_kw={"answer": True, "commands": False, "policies": False})
    client = None
    try:
        assert s.probe.wait_planner_ready(), f"planner not ready\n{s.logs()}"
        client = ParamClient()
        yield s, client
    finally:
        if client is not None:
            client.close()
        s.close()


def _goal(stack, goal_id: str, duration: float = 1.0):
    """A one-point goal (mid-range posture) reached ``duration`` s from now; its ack."""
    m = model()
    target = 0.5 * (np.asarray(m.position_lower) + np.asarray(m.position_upper))
    since = stack.probe.send_goal(m.joint_names, [target], [duration], goal_id)
    ack = goal_ack(stack.probe, goal_id, timeout=60.0, since=since)
    assert ack is not None, f"no acknowledgement of {goal_id}\n{stack.logs()}"
    return ack


@pytest.mark.parametrize("node_name, name, value", [
    ("planner", "dt", 0.002),
    ("planner", "urdf_path", "/tmp/other.urdf"),
    ("planner", "goal_topic", "/elsewhere"),
    ("sim_arm", "mode", "realtime"),
    ("sim_arm", "friction", 1.0),
    ("recorder", "chunk_size", 4096),  # declared without declare(): refused by the guard
])
def test_read_only_parameter_is_refused_with_a_reason(stack, node_name, name, value):
    s, client = stack
    [before] = client.get(node_name, name)
    r = client.set_one(node_name, name, value)
    assert not r.successful, f"{node_name}: {name} = {value!r} was accepted"
    assert name in r.reason
    assert client.get(node_name, name) == [before]


@pytest.mark.parametrize("node_name, name, value, fragment", [
    ("planner", "max_horizon", -1.0, "must be in [0.001, 3600] s"),
    # a time beyond a ROS duration's range: refused, not a planner that can no longer answer
    ("planner", "delivery_timeout", 1e300, "must be in [0, 60] s"),
    ("planner", "max_start_delay", 1e10, "must be in [0, 3600] s"),
    ("planner", "max_horizon", "long", "must be a number"),
    ("planner", "p_angle", -5.0, "must be >= 0"),
    ("planner", "q", 0, "must be > 0"),
    ("planner", "plan_decimation", 2.5, "must be an integer"),
    ("sim_arm", "safe_damping", "strong", "must be a number"),
    ("sim_arm", "command_timeout", 0.0, "must be in [0.001, 60] s"),
    ("sim_arm", "lockstep_max_rate", 1e300, "must be in [0, 1e+06] Hz"),
])
def test_runtime_parameter_with_a_bad_value_is_refused(stack, node_name, name, value,
                                                       fragment):
    s, client = stack
    [before] = client.get(node_name, name)
    r = client.set_one(node_name, name, value)
    assert not r.successful
    assert f"'{name}'" in r.reason and fragment in r.reason, r.reason
    assert client.get(node_name, name) == [before]


def test_use_sim_time_cannot_change_on_a_running_node(stack):
    s, client = stack
    for node_name in ("planner", "sim_arm", "recorder"):
        [before] = client.get(node_name, "use_sim_time")
        r = client.set_one(node_name, "use_sim_time", not before)
        assert not r.successful and r.reason == USE_SIM_TIME_REASON, (node_name, r.reason)
        assert client.get(node_name, "use_sim_time") == [before]


def test_max_horizon_change_takes_effect_for_the_next_goal(stack):
    s, client = stack
    assert _goal(s, "horizon-default").values["result"] == "accepted"
    r = client.set_one("planner", "max_horizon", 0.5)
    assert r.successful, r.reason
    assert client.get("planner", "max_horizon") == [0.5]
    ack = _goal(s, "horizon-short")
    assert ack.values["result"] == "rejected" and reason_of(ack) == "horizon", ack
    assert "max_horizon" in ack.message
    r = client.set_one("planner", "max_horizon", 10.0)
    assert r.successful, r.reason
    assert client.get("planner", "max_horizon") == [10.0]
    assert _goal(s, "horizon-back").values["result"] == "accepted"


def test_atomic_weights_change_is_all_or_nothing(stack):
    s, client = stack
    before = client.get("planner", "p_angle", "q")
    r = client.set_atomically("planner", p_angle=1.0e5, q=-1.0)
    assert not r.successful and "'q'" in r.reason
    assert client.get("planner", "p_angle", "q") == before
    r = client.set_atomically("planner", p_angle=1.0e5, q=2.0)
    assert r.successful, r.reason
    assert client.get("planner", "p_angle", "q") == [1.0e5, 2.0]
    assert _goal(s, "new-weights").values["result"] == "accepted"


def test_sim_pacing_change_takes_effect(stack):
    """lockstep_max_rate is an upper bound on the tick rate: a slower machine only lowers it."""
    s, client = stack
    r = client.set_one("sim_arm", "lockstep_max_rate", 20.0)
    assert r.successful, r.reason
    assert client.get("sim_arm", "lockstep_max_rate") == [20.0]
    try:
        since = time.perf_counter()  # the probe's receive times (Status.wall)
        rates = []
        for _ in range(2):  # the first report after the change may still include fast ticks
            st = s.probe.wait_status(lambda st: st.name == DIAG_SIM_ARM, 30.0, since)
            assert st is not None, s.logs()
            since = st.wall + 1e-6
            rates.append(float(st.values["rate_hz"]))
        assert 0 < rates[-1] <= 20.0 * 1.2, rates
    finally:
        assert client.set_one("sim_arm", "lockstep_max_rate", 200.0).successful
