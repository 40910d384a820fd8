"""Replay node: republish a bag with its original timing, byte for byte.

Run with ``aac-ros run replay --ros-args -p bag_path:=DIR -p rate:=2.0`` (or ``ros2 run
aac_ros replay``). Parameters (defaults in ``config/replay.yaml``):

``bag_path`` (string, required)
    The bag directory (``metadata.yaml`` + ``.mcap``).
``rate`` (> 0)
    Playback speed factor: message ``k`` is published ``(t_k − t_0) / rate`` seconds after
    the first, ``t`` being the recorded log times.
``topics`` / ``exclude`` (string arrays)
    Names or regular expressions (full match); empty ``topics`` = all recorded topics.
``publish_clock`` (bool), ``clock_frequency`` (Hz), ``clock_topic``
    Also publish ``rosgraph_msgs/Clock`` with the recorded log time (at most
    ``clock_frequency`` times per bag second; 0 = before every message). A recorded clock
    topic is then not replayed.
``loop`` (bool)
    Start over at the end (until SIGINT).
``wait_for_subscribers`` (int), ``wait_timeout`` (s), ``start_delay`` (s)
    Before the first message, wait until every replayed topic has that many subscribers
    (at most ``wait_timeout``; 0 = no wait), then ``start_delay`` more (discovery).
``ack_timeout`` (s), ``queue_depth``
    Wait at the end for reliable subscribers to acknowledge; publisher history depth.

Each topic gets a publisher of its recorded type whose reliability and durability are the
recorded ``offered_qos_profiles`` (when all publishers agreed; else reliable, volatile), so a
latched topic is replayed latched. The recorded CDR bytes go out unchanged:
``Publisher.publish(bytes)`` publishes serialized data (``publish_raw``).

Timing uses the steady clock, not the node's ROS clock, so replay works whether or not
``use_sim_time`` is set and while this node itself publishes ``/clock``.

Exit code 0 when the bag has been replayed; 2 with one line on stderr for a missing,
corrupt or truncated bag or a bad parameter; 130 on SIGINT.
"""
from __future__ import annotations

import re
import sys
from collections.abc import Sequence
from typing import Any

import rclpy
import yaml
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.exceptions import NotInitializedException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from aac_ros import topics
from aac_ros.bag import schema
from aac_ros.bag.reader import Bag, iter_bag, open_bag
from aac_ros.errors import UserError
from aac_ros.nodes.recorder import declare_parameters, default_params_args
from aac_ros.paths import ensure_ament_prefix

NODE_NAME = "replay"

PARAMETERS: dict[str, tuple[Any, str]] = {
    "bag_path": ("", "bag directory to replay (required)"),
    "rate": (1.0, "playback speed factor (> 0): 2.0 plays twice as fast"),
    "topics": ([""], "topics to replay: names or regular expressions (full match); "
                     "empty = all"),
    "exclude": ([""], "topics not to replay: names or regular expressions (full match)"),
    "publish_clock": (False, "publish rosgraph_msgs/Clock with the recorded log time"),
    "clock_topic": (topics.CLOCK, "topic of the published clock"),
    "clock_frequency": (100.0, "maximum clock messages per second of bag time "
                               "(0 = before every message)"),
    "loop": (False, "replay the bag again and again until SIGINT"),
    "start_delay": (1.0, "s to wait before the first message (lets subscribers discover us)"),
    "wait_for_subscribers": (0, "before starting, wait until every replayed topic has at "
                                "least this many subscribers (0 = do not wait)"),
    "wait_timeout": (10.0, "s to wait for wait_for_subscribers at most (then start anyway)"),
    "ack_timeout": (5.0, "s to wait at the end for reliable subscribers to acknowledge"),
    "queue_depth": (1000, "history depth of each replay publisher"),
}


def recorded_qos(offered: str, depth: int) -> QoSProfile:
    """Publisher QoS from a topic's recorded ``offered_qos_profiles`` (YAML string).

    If all recorded profiles agree on reliability and durability they are used, else (or
    when none were recorded) reliable + volatile, like rosbag2's player; keep-last ``depth``.
    """
    reliability, durability = ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE
    try:
        profiles = yaml.safe_load(offered) if offered else []
    except yaml.YAMLError:
        profiles = []
    if isinstance(profiles, list) and profiles and all(isinstance(p, dict) for p in profiles):
        rel = {str(p.get("reliability", "")).lower() for p in profiles}
        dur = {str(p.get("durability", "")).lower() for p in profiles}
        if rel == {"best_effort"} or rel == {"2"}:
            reliability = ReliabilityPolicy.BEST_EFFORT
        if dur == {"transient_local"} or dur == {"1"}:
            durability = DurabilityPolicy.TRANSIENT_LOCAL
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                      durability=durability)


class Replay(Node):
    """Publishes a bag's messages with their recorded timing; see the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        p = declare_parameters(self, PARAMETERS)
        if not p["bag_path"]:
            raise UserError("parameter bag_path is required (-p bag_path:=DIR)")
        if not p["rate"] > 0:
            raise UserError(f"parameter rate must be > 0, got {p['rate']}")
        for name in ("start_delay", "ack_timeout", "clock_frequency", "wait_timeout",
                     "wait_for_subscribers"):
            if p[name] < 0:
                raise UserError(f"parameter {name} must be >= 0, got {p[name]}")
        if p["queue_depth"] <= 0:
            raise UserError(f"parameter queue_depth must be > 0, got {p['queue_depth']}")
        self.params = p
        self.bag: Bag = open_bag(p["bag_path"])
        include = [self._regex(x, "topics") for x in p["topics"]]
        exclude = [self._regex(x, "exclude") for x in p["exclude"]]
        self.publishers_by_topic: dict[str, Any] = {}
        for name, info in sorted(self.bag.topics.items()):
            if include and not any(r.fullmatch(name) for r in include):
                continue
            if any(r.fullmatch(name) for r in exclude):
                continue
            if p["publish_clock"] and name == p["clock_topic"]:
                continue
            try:
                msg_class = schema.message_class(info.type)
            except UserError as exc:
                self.get_logger().warning(f"not replaying {name}: {exc}")
                continue
            self.publishers_by_topic[name] = self.create_publisher(
                msg_class, name, recorded_qos(info.offered_qos_profiles, p["queue_depth"]))
        self.clock_pub = None
        if p["publish_clock"]:
            from rosgraph_msgs.msg import Clock as ClockMsg

            self.clock_pub = self.create_publisher(ClockMsg, p["clock_topic"], 10)
            self._clock_msg = ClockMsg()
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.published = 0

    @staticmethod
    def _regex(pattern: str, what: str) -> re.Pattern[str]:
        try:
            return re.compile(pattern)
        except re.error as exc:
            raise UserError(f"parameter {what}: bad regular expression {pattern!r} ({exc})")

    def _publish_clock(self, stamp_ns: int) -> None:
        self._clock_msg.clock.sec, self._clock_msg.clock.nanosec = divmod(stamp_ns, 10**9)
        self.clock_pub.publish(self._clock_msg)

    def play_once(self) -> bool:
        """Publish every selected message at its time; ``False`` if interrupted."""
        rate = float(self.params["rate"])
        clock_period_ns = (int(1e9 / self.params["clock_frequency"])
                           if self.params["clock_frequency"] > 0 else 0)
        last_clock_ns: int | None = None
        publishers = self.publishers_by_topic
        steady, context = self.steady, self.context
        first_ns: int | None = None
        start = steady.now()
        for msg in iter_bag(self.bag, topics=list(publishers)):
            if first_ns is None:
                first_ns = msg.log_time_ns
            target = start + Duration(nanoseconds=int((msg.log_time_ns - first_ns) / rate))
            if target > steady.now() and not steady.sleep_until(target, context):
                return False
            if self.clock_pub is not None and (
                    last_clock_ns is None or msg.log_time_ns - last_clock_ns >= clock_period_ns):
                self._publish_clock(msg.log_time_ns)
                last_clock_ns = msg.log_time_ns
            publishers[msg.topic].publish(msg.data)
            self.published += 1
        return context.ok()

    def wait_for_subscribers(self) -> bool:
        """Wait (``wait_timeout`` at most) until every publisher has ``wait_for_subscribers``
        subscriptions; ``False`` if interrupted."""
        wanted = self.params["wait_for_subscribers"]
        if wanted <= 0:
            return True
        deadline = self.steady.now() + Duration(
            nanoseconds=int(self.params["wait_timeout"] * 1e9))
        step = Duration(nanoseconds=20_000_000)
        while any(p.get_subscription_count() < wanted
                  for p in self.publishers_by_topic.values()):
            if self.steady.now() > deadline:
                missing = sorted(t for t, p in self.publishers_by_topic.items()
                                 if p.get_subscription_count() < wanted)
                self.get_logger().warning(f"starting without {wanted} subscriber(s) on "
                                          f"{', '.join(missing)}")
                return True
            if not self.steady.sleep_for(step, self.context):
                return False
        return True

    def run(self) -> bool:
        """Wait for subscribers and ``start_delay``, replay (``loop``: repeatedly), wait for
        acks; ``False`` if interrupted."""
        if not self.wait_for_subscribers():
            return False
        delay = Duration(nanoseconds=int(self.params["start_delay"] * 1e9))
        if delay.nanoseconds and not self.steady.sleep_for(delay, self.context):
            return False
        while True:
            if not self.play_once():
                return False
            if not self.params["loop"]:
                break
        timeout = Duration(nanoseconds=int(self.params["ack_timeout"] * 1e9))
        for pub in self.publishers_by_topic.values():
            if pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE:
                pub.wait_for_all_acked(timeout)
        self.get_logger().info(f"replayed {self.published} messages from {self.bag.path}")
        return True


def main(args: Sequence[str] | None = None) -> int:
    """Replay a bag; returns the exit code (0 done, 2 bad bag/parameter, 130 interrupted)."""
    ensure_ament_prefix()
    rclpy.init(args=default_params_args(args, "replay.yaml"))
    node: Replay | None = None
    code = 0
    try:
        node = Replay()
        code = 0 if node.run() else 130
    except UserError as exc:
        print(f"{NODE_NAME}: error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException, NotInitializedException):
        code = 130
    except Exception:  # noqa: BLE001 - e.g. RCLError from a publish racing SIGINT's shutdown
        if node is None or node.context.ok():
            raise
        code = 130
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
