"""Recording: real rclpy nodes in a private context publish, the Recorder writes MCAP, the file
reads back to exactly what was published, in the format ros2 bag / Foxglove expect."""

import os
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

from amb_analysis.recording import (
    FLOAT64_MULTI_ARRAY,
    McapRecorder,
    decode_float64_multiarray,
    read_recording,
)
from amb_msgs_py import STATE, TRUTH
from amb_ros.common import CONTROL_QOS, MONITOR_QOS

N_MESSAGES = 60


def spin_until(executor, condition, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.01)
    assert condition(), "timed out"


def truth_values(k):
    return np.sin(0.1 * k + np.arange(TRUTH.size)) * 1e-5


def test_recorder_writes_what_was_published(context, tmp_path):
    from amb_analysis.recording import Recorder

    namespace = f"rec_test{os.getpid()}"
    path = tmp_path / "run.mcap"
    recorder = Recorder(path, namespace=namespace, context=context, discover_period_s=0.2)
    source = rclpy.create_node("source", namespace=namespace, context=context)
    truth_pub = source.create_publisher(Float64MultiArray, "plant_sim/truth", MONITOR_QOS)
    state_pub = source.create_publisher(Float64MultiArray, "controller/state", CONTROL_QOS)
    extra_pub = source.create_publisher(Float64MultiArray, "cnc/feed", CONTROL_QOS)
    diag_pub = source.create_publisher(DiagnosticArray, "/diagnostics", 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(recorder)
    executor.add_node(source)
    try:
        # discovery matches publishers and subscriptions, and finds the extra topic
        spin_until(executor, lambda: truth_pub.get_subscription_count() > 0
                   and state_pub.get_subscription_count() > 0
                   and extra_pub.get_subscription_count() > 0)
        state_values = np.arange(STATE.size, dtype=float)
        for k in range(N_MESSAGES):
            truth_pub.publish(TRUTH.pack(truth_values(k), k, k * 5e-4, 1000.0 + k))
            if k % 10 == 0:
                state_pub.publish(STATE.pack(state_values + k, k, k * 5e-4, 1000.0 + k))
            executor.spin_once(timeout_sec=0.0)
        extra_pub.publish(Float64MultiArray(data=[1.0, 2.0, 3.0]))
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name="/x/plant_sim", message="ok",
                                  values=[KeyValue(key="rate_hz", value="2000.0")])
        diag_pub.publish(DiagnosticArray(status=[status]))
        truth_topic = f"/{namespace}/plant_sim/truth"
        spin_until(executor, lambda: recorder.output.counts.get(truth_topic, 0) == N_MESSAGES
                   and recorder.output.counts.get("/diagnostics", 0) >= 1
                   and recorder.output.counts.get(f"/{namespace}/cnc/feed", 0) == 1)
        assert "messages" in recorder.status_line()
        assert not recorder.missed
    finally:
        executor.shutdown(timeout_sec=0.0)
        recorder.destroy_node()  # finishes the file
        source.destroy_node()

    rec = read_recording(path)
    assert len(rec[truth_topic]) == N_MESSAGES
    truth = rec.samples("plant_sim/truth")
    np.testing.assert_array_equal(truth.seq, np.arange(N_MESSAGES))
    np.testing.assert_allclose(truth.t_sample, np.arange(N_MESSAGES) * 5e-4)
    np.testing.assert_array_equal(truth.values, np.array([truth_values(k)
                                                          for k in range(N_MESSAGES)]))
    assert truth.names == TRUTH.names and truth.units[0] == "m"
    np.testing.assert_array_equal(truth.column("dz"), truth.values[:, 2])
    state = rec.samples("controller/state")
    np.testing.assert_array_equal(state.seq, np.arange(0, N_MESSAGES, 10))
    assert state.names == STATE.names
    diag = rec["/diagnostics"].messages[0]
    assert diag.status[0].name == "/x/plant_sim"
    assert diag.status[0].values[0].key == "rate_hz"
    assert list(rec[f"/{namespace}/cnc/feed"].messages[0].data) == [1.0, 2.0, 3.0]


def test_file_format_is_ros2_mcap(tmp_path):
    """Profile ros2, ros2msg schemas with the definition text, cdr channels: what rosbag2 writes."""
    from mcap.reader import make_reader

    path = tmp_path / "fmt.mcap"
    msg = TRUTH.pack(truth_values(3), 3, 1.5e-3, 12.0)
    with McapRecorder(path) as out:
        out.write("/amb/plant_sim/truth", FLOAT64_MULTI_ARRAY, serialize_message(msg), 123, 123)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        (schema,) = summary.schemas.values()
        (channel,) = summary.channels.values()
        assert schema.name == "std_msgs/msg/Float64MultiArray" and schema.encoding == "ros2msg"
        text = schema.data.decode()
        assert "float64[]" in text and "MSG: std_msgs/MultiArrayDimension" in text
        assert channel.message_encoding == "cdr"
        (_, _, record), = list(reader.iter_messages())
        assert record.log_time == 123
    labels, values = decode_float64_multiarray(serialize_message(msg))
    assert labels == [TRUTH.label]
    np.testing.assert_array_equal(values, np.frombuffer(msg.data, dtype=float))
