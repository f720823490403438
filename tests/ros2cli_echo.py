"""What ``ros2 topic echo TOPIC [--once]`` does on Jazzy, without ros2cli (it does not install here).

ros2topic/verb/echo.py: the QoS starts from the ``sensor_data`` preset (best effort, volatile,
keep last 5) and becomes reliable if every publisher of the topic is reliable, transient local
if every one is; the subscription reports lost messages ("A message was lost!!!") through the
``message_lost`` event; each message is turned into YAML and printed (here into a sink: what
costs the time is the formatting); ``--once`` ends after the first message.

Run as a process against a running graph::

    python tests/ros2cli_echo.py /amb/sensors/position --seconds 5   # prints a JSON summary
"""

from __future__ import annotations

import argparse
import io
import json
import time

import rclpy
import yaml
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.qos import (
    QoSDurabilityPolicy,
    QoSPresetProfiles,
    QoSProfile,
    QoSReliabilityPolicy,
)
from std_msgs.msg import Float64MultiArray


def echo_qos(node, topic: str) -> QoSProfile:
    """EchoVerb.choose_qos without --qos-* flags."""
    qos = QoSPresetProfiles.get_from_short_key("sensor_data")
    infos = node.get_publishers_info_by_topic(topic)
    if not infos:
        return qos
    reliable = sum(i.qos_profile.reliability == QoSReliabilityPolicy.RELIABLE for i in infos)
    latched = sum(i.qos_profile.durability == QoSDurabilityPolicy.TRANSIENT_LOCAL
                  for i in infos)
    qos.reliability = (QoSReliabilityPolicy.RELIABLE if reliable == len(infos)
                       else QoSReliabilityPolicy.BEST_EFFORT)
    qos.durability = (QoSDurabilityPolicy.TRANSIENT_LOCAL if latched == len(infos)
                      else QoSDurabilityPolicy.VOLATILE)
    return qos


def _as_yaml(msg: Float64MultiArray) -> str:
    """About the work of rosidl_runtime_py.message_to_yaml for a Float64MultiArray."""
    dims = [{"label": d.label, "size": d.size, "stride": d.stride} for d in msg.layout.dim]
    return yaml.dump({"layout": {"dim": dims, "data_offset": msg.layout.data_offset},
                      "data": [float(v) for v in msg.data]}, default_flow_style=False)


class Echo:
    """One ``ros2 topic echo`` subscription on ``node``; counts what it printed and lost."""

    def __init__(self, node, topic: str, discovery_timeout_s: float = 10.0,
                 reliability: str | None = None, depth: int | None = None):
        deadline = time.monotonic() + discovery_timeout_s
        while not node.get_publishers_info_by_topic(topic) and time.monotonic() < deadline:
            time.sleep(0.05)
        self.qos = echo_qos(node, topic)
        if reliability is not None or depth is not None:  # --qos-reliability / --qos-depth
            self.qos = QoSPresetProfiles.get_from_short_key("sensor_data")
            if reliability is not None:
                self.qos.reliability = QoSReliabilityPolicy.get_from_short_key(reliability)
            if depth is not None:
                self.qos.depth = depth
        self.printed = 0
        self.lost = 0
        self.lost_reports = 0
        self.first: Float64MultiArray | None = None
        self._sink = io.StringIO()
        node.create_subscription(
            Float64MultiArray, topic, self._on_message, self.qos,
            event_callbacks=SubscriptionEventCallbacks(message_lost=self._on_lost))

    def _on_message(self, msg) -> None:
        if self.first is None:
            self.first = msg
        self._sink.seek(0)
        print(_as_yaml(msg), end="---\n", file=self._sink)
        self.printed += 1

    def _on_lost(self, status) -> None:
        self.lost_reports += 1
        self.lost += status.total_count_change


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("topic")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--once", action="store_true")
    parser.add_argument("--qos-reliability", choices=("reliable", "best_effort"))
    parser.add_argument("--qos-depth", type=int)
    args = parser.parse_args(argv)
    rclpy.init()
    node = rclpy.create_node("ros2cli_echo_emulation")
    try:
        echo = Echo(node, args.topic, reliability=args.qos_reliability,
                    depth=args.qos_depth)
        deadline = time.monotonic() + args.seconds
        while time.monotonic() < deadline and not (args.once and echo.printed):
            rclpy.spin_once(node, timeout_sec=0.1)
        print(json.dumps({"topic": args.topic, "printed": echo.printed, "lost": echo.lost,
                          "lost_reports": echo.lost_reports,
                          "reliability": echo.qos.reliability.name,
                          "durability": echo.qos.durability.name, "depth": echo.qos.depth,
                          "first_seq": None if echo.first is None else echo.first.data[0]}))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
