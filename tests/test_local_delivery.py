"""In-process delivery of the fast ControlLoop (`amb_ros.executor.PublisherTap`), with real
rclpy nodes: between nodes of one loop every control message arrives once and in order, over
DDS while someone else subscribes (who then gets every message too) and within the process
otherwise; a message of another publisher on such a topic is marked as not this process's
publisher's, so `PublisherPin` refuses it; a lifecycle publisher that is not active delivers
nothing.
"""

import os
import time

import numpy as np
import pytest
import rclpy
from rclpy.lifecycle import LifecycleNode
from std_msgs.msg import Float64MultiArray

from amb_msgs_py.layouts import POSITION, LayoutError
from amb_ros import rclpy_private
from amb_ros.common import (
    CONTROL_PUBLISHER_QOS,
    CONTROL_QOS,
    LoopStatistics,
    PublisherPin,
)
from amb_ros.executor import ControlLoop, FastPathGroup, PublisherTap

pytestmark = pytest.mark.skipif(not rclpy_private.available()[0],
                                reason="the fast backend is not available for this rclpy")


class _Receiver:
    """A raw control-path subscription with a pin, as the graph's nodes have them."""

    def __init__(self, node, topic: str):
        self.node = node
        self.seqs: list[int] = []
        self.stats = LoopStatistics()
        self.pin = PublisherPin(node, topic, self.stats, "foreign")
        node.create_subscription(Float64MultiArray, topic, self._on_message, CONTROL_QOS,
                                 callback_group=FastPathGroup(), raw=True)

    def _on_message(self, msg: bytes, info: dict) -> None:
        if self.pin.refused(info):
            return
        try:
            self.seqs.append(POSITION.unpack_serialized(msg).seq)
        except LayoutError:
            pass


def _send(pub, seq: int) -> None:
    pub.publish(POSITION.serialize(np.zeros(POSITION.size), seq, seq * 5e-4, 0.0))


def _spin(loop, condition, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    loop.spin(until=lambda: condition() or time.monotonic() > deadline)
    return condition()


def test_messages_arrive_once_in_order_within_the_process_and_over_dds(context):
    namespace = f"amb_local_{os.getpid()}"
    source = rclpy.create_node("source", namespace=namespace, context=context)
    sink = rclpy.create_node("sink", namespace=namespace, context=context)
    pub = source.create_publisher(Float64MultiArray, "sensors/position", CONTROL_PUBLISHER_QOS)
    receiver = _Receiver(sink, "sensors/position")
    loop = ControlLoop([source, sink], context, backend="fast")
    echo = rclpy.create_node("echo", namespace=namespace, context=context)  # not in the loop
    try:
        assert _spin(loop, lambda: pub.get_subscription_count() >= 1), "no match within 20 s"
        echo_seqs: list[int] = []
        seq = 0
        for phase in ("local", "with a second subscriber", "local again"):
            if phase == "with a second subscriber":
                echo_sub = echo.create_subscription(      # deep, as a recorder's
                    Float64MultiArray, "sensors/position",
                    lambda m: echo_seqs.append(int(m.data[0])), CONTROL_PUBLISHER_QOS)
                assert _spin(loop, lambda: pub.get_subscription_count() >= 2)
            elif phase == "local again":
                echo.destroy_subscription(echo_sub)
                assert _spin(loop, lambda: pub.get_subscription_count() == 1)
            first = seq
            for _ in range(200):     # one at a time, as the lockstep ring does
                _send(pub, seq)
                seq += 1
                assert _spin(loop, lambda n=seq: len(receiver.seqs) == n, 5.0), phase
            assert receiver.seqs == list(range(seq)), phase
            over_dds = PublisherTap.of(pub).sent   # what the publisher last sent over DDS
            if phase == "local":
                assert not over_dds, "sent over DDS with nobody else subscribed"
            else:
                assert (seq - 1 in [POSITION.unpack_serialized(m).seq for m in over_dds]) == (
                    phase == "with a second subscriber"), phase
            if phase == "with a second subscriber":
                executor = rclpy.executors.SingleThreadedExecutor(context=context)
                executor.add_node(echo)
                deadline = time.monotonic() + 10.0
                while len(echo_seqs) < 200 and time.monotonic() < deadline:
                    executor.spin_once(timeout_sec=0.05)
                executor.remove_node(echo)
                assert echo_seqs == list(range(first, seq)), "the second subscriber lost some"
        assert not receiver.stats.counters.get("foreign")
    finally:
        loop.destroy()
        for node in (source, sink, echo):
            node.destroy_node()


def test_another_publisher_on_a_topic_delivered_within_the_process_is_refused(context):
    namespace = f"amb_local_foreign_{os.getpid()}"
    source = rclpy.create_node("source", namespace=namespace, context=context)
    sink = rclpy.create_node("sink", namespace=namespace, context=context)
    stray = rclpy.create_node("stray", namespace=namespace, context=context)  # not in the loop
    pub = source.create_publisher(Float64MultiArray, "sensors/position", CONTROL_PUBLISHER_QOS)
    stray_pub = stray.create_publisher(Float64MultiArray, "sensors/position", CONTROL_QOS)
    receiver = _Receiver(sink, "sensors/position")
    loop = ControlLoop([source, sink], context, backend="fast")
    try:
        assert _spin(loop, lambda: stray_pub.get_subscription_count() >= 1)
        for seq in range(20):
            _send(pub, seq)
            assert _spin(loop, lambda n=seq + 1: len(receiver.seqs) == n, 5.0)
        for seq in range(5):
            _send(stray_pub, 1000 + seq)
        _spin(loop, lambda: receiver.stats.counters.get("foreign", 0) >= 5, 5.0)
        _send(pub, 20)
        assert _spin(loop, lambda: len(receiver.seqs) == 21, 5.0)
        assert receiver.seqs == list(range(21))
        assert receiver.stats.counters.get("foreign", 0) == 5
    finally:
        loop.destroy()
        for node in (source, sink, stray):
            node.destroy_node()


def test_an_inactive_lifecycle_publisher_delivers_nothing(context):
    namespace = f"amb_local_lifecycle_{os.getpid()}"
    source = LifecycleNode("source", namespace=namespace, context=context)
    sink = rclpy.create_node("sink", namespace=namespace, context=context)
    pub = source.create_lifecycle_publisher(Float64MultiArray, "sensors/position",
                                            CONTROL_PUBLISHER_QOS)
    receiver = _Receiver(sink, "sensors/position")
    loop = ControlLoop([source, sink], context, backend="fast")
    try:
        assert _spin(loop, lambda: pub.get_subscription_count() >= 1)
        _send(pub, 0)                       # not active: dropped, as rclpy does
        _spin(loop, lambda: False, 0.5)
        assert receiver.seqs == []
        pub.on_activate(None)
        _send(pub, 1)
        assert _spin(loop, lambda: receiver.seqs == [1], 5.0), receiver.seqs
    finally:
        loop.destroy()
        for node in (source, sink):
            node.destroy_node()


def test_other_processes_messages_arrive_while_the_loop_never_waits(context):
    """A ring within the process that always has a message queued (composed lockstep's case:
    the loop never waits, so no wait says where a DDS message is): the messages of a publisher
    outside the loop still arrive, all of them in order, on a topic it alone publishes, and a
    stray publisher's on a topic delivered within the process are still taken and refused."""
    namespace = f"amb_local_busy_{os.getpid()}"
    ping = rclpy.create_node("ping", namespace=namespace, context=context)
    pong = rclpy.create_node("pong", namespace=namespace, context=context)
    outside = rclpy.create_node("outside", namespace=namespace, context=context)  # not in it
    ping_pub = ping.create_publisher(Float64MultiArray, "sensors/position",
                                     CONTROL_PUBLISHER_QOS)
    pong_pub = pong.create_publisher(Float64MultiArray, "controller/command",
                                     CONTROL_PUBLISHER_QOS)
    ring = []

    def on_ping(msg: bytes, info: dict) -> None:
        seq = POSITION.unpack_serialized(msg).seq
        ring.append(seq)
        _send(pong_pub, seq)

    def on_pong(msg: bytes) -> None:
        _send(ping_pub, POSITION.unpack_serialized(msg).seq + 1)

    stats = LoopStatistics()
    pin = PublisherPin(pong, "sensors/position", stats, "foreign")
    pong.create_subscription(Float64MultiArray, "sensors/position",
                             lambda m, i: None if pin.refused(i) else on_ping(m, i),
                             CONTROL_QOS, callback_group=FastPathGroup(), raw=True)
    ping.create_subscription(Float64MultiArray, "controller/command", on_pong, CONTROL_QOS,
                             callback_group=FastPathGroup(), raw=True)
    receiver = _Receiver(ping, "controller/reference")
    reference_pub = outside.create_publisher(Float64MultiArray, "controller/reference",
                                             CONTROL_PUBLISHER_QOS)
    stray_pub = outside.create_publisher(Float64MultiArray, "sensors/position", CONTROL_QOS)
    loop = ControlLoop([ping, pong], context, backend="fast")
    try:
        assert _spin(loop, lambda: reference_pub.get_subscription_count() >= 1
                     and stray_pub.get_subscription_count() >= 1), "no match within 20 s"
        _send(ping_pub, 0)                        # the ring runs from here on, never idle
        assert _spin(loop, lambda: len(ring) >= 5, 5.0)   # (and the pin follows ping_pub)
        sent = []
        deadline = time.monotonic() + 20.0

        def send_next() -> bool:                  # in one spin: a new spin rebuilds the loop
            if len(receiver.seqs) == len(sent) < 100:
                seq = len(sent)
                _send(reference_pub, seq)
                if seq % 10 == 5:
                    _send(stray_pub, 10_000 + seq)
                sent.append(seq)
            return (len(receiver.seqs) == 100 and stats.counters.get("foreign", 0) == 10
                    or time.monotonic() > deadline)
        loop.spin(until=send_next)
        assert stats.counters.get("foreign", 0) == 10, stats.counters
        assert receiver.seqs == list(range(100))
        assert len(ring) > 100 and ring == list(range(len(ring))), "the ring lost a message"
        assert max(ring) < 10_000, "a stray message went round the ring"
    finally:
        loop.destroy()
        for node in (ping, pong, outside):
            node.destroy_node()
