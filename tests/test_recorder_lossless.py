"""The recorder loses nothing: every sample of every control-path topic is in the file, the file is
readable up to its last flush when the recorder is killed, and its summary says what is missing.

The files are checked with the ``mcap`` package's own readers (and ``mcap_ros2``'s decoder), not
with this project's reading code.
"""

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from graph_harness import Graph
from mcap.reader import NonSeekingReader, make_reader
from mcap_ros2.decoder import DecoderFactory
from std_msgs.msg import Float64MultiArray

from amb_analysis.recording import SUMMARY_METADATA, Recorder, read_recording
from amb_ros.common import MONITOR_QOS
from amb_ros.executor import ControlLoop

CONTROL_PATH = ("plant_sim/gaps", "sensors/position", "controller/command",
                "actuators/current_ref")


def _seqs_by_topic(path: Path, complete: bool = True) -> dict[str, list[int]]:
    """seq (data[0]) of every Float64MultiArray message per topic, read by the mcap package."""
    out: dict[str, list[int]] = {}
    with open(path, "rb") as fh:
        if complete:
            messages = make_reader(fh, decoder_factories=[DecoderFactory()]) \
                .iter_decoded_messages(log_time_order=False)
        else:  # no summary: the mcap package's streaming reader, up to where the file ends
            messages = NonSeekingReader(fh, decoder_factories=[DecoderFactory()]) \
                .iter_decoded_messages(log_time_order=False)
        with contextlib.suppress(Exception) if not complete else contextlib.nullcontext():
            for schema, channel, _, decoded in messages:
                if schema.name == "std_msgs/msg/Float64MultiArray" and len(decoded.data):
                    out.setdefault(channel.topic, []).append(int(decoded.data[0]))
    return out


def _summary(path: Path) -> dict[str, str]:
    with open(path, "rb") as fh:
        for metadata in make_reader(fh).iter_metadata():
            if metadata.name == SUMMARY_METADATA:
                return dict(metadata.metadata)
    raise AssertionError(f"{path}: no {SUMMARY_METADATA} metadata record")


def _wait(condition, timeout_s: float = 60.0, poll_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True


def test_every_sample_of_the_control_path_is_recorded(rtp1_config, tmp_path):
    """The graph in this process, the recorder on the same loop: the file holds every sample
    from the first to the last, each once, apart from the plant's re-sends."""
    path = tmp_path / "graph.mcap"
    graph = Graph(rtp1_config)
    recorder = None
    try:
        recorder = Recorder(path, namespace=graph.namespace, context=graph.context,
                            fast_path=True)
        # Matched before the first sample is published (the graph runs only while we spin).
        subs = {s.topic_name: s for s in recorder.subscriptions}
        topics = [f"/{graph.namespace}/{t}" for t in CONTROL_PATH]
        assert _wait(lambda: all(subs[t].get_publisher_count() >= 1 for t in topics), 30)
        graph.loop.destroy()
        graph.loop = ControlLoop(graph.nodes + [graph.probe, recorder], graph.context)
        graph.run_samples(3000)
        recorder.drain()
        published_to = graph.k
        resends = graph.plant_node.resends
        recorder.close()
    finally:
        graph.close()
        if recorder is not None:
            recorder.destroy_node()

    seqs = _seqs_by_topic(path)
    for topic in topics:
        got = np.array(seqs[topic])
        distinct = np.unique(got)
        assert distinct[0] == 0, f"{topic}: the first sample is missing"
        np.testing.assert_array_equal(distinct, np.arange(distinct[-1] + 1),
                                      err_msg=f"{topic}: samples missing")
        assert distinct[-1] >= published_to - 1, f"{topic}: the last samples are missing"
        # Sample 0 is first published as the plant starts, before the recorder exists; what
        # came twice is only what the plant re-sent for want of an answer.
        assert distinct.size <= got.size <= distinct.size + resends, f"{topic}: repeats"
    summary = _summary(path)
    assert summary["dropped"] == "0"
    assert summary[f"{topics[0]}.missing"] == "0"
    state = np.array(seqs[f"/{graph.namespace}/controller/state"])
    assert np.all(np.diff(np.unique(state)) == np.diff(np.unique(state)).min())  # decimated
    assert f"/{graph.namespace}/controller/machine_state" in seqs  # latched, recorded too


def _children_of(namespace: str) -> dict[str, int]:
    """node module -> pid of the node processes of an `amb run` namespace."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        text = b" ".join(cmdline).decode(errors="replace")
        if f"__ns:=/{namespace}" in text and "-m" in text:
            module = cmdline[cmdline.index(b"-m") + 1].decode()
            out[module] = int(entry.name)
    return out


def _reap(proc, namespace: str) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    for pid in _children_of(namespace).values():
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


class _StateWatch:
    """A subscriber of controller/state in its own context: the seq the graph has reached."""

    def __init__(self, namespace: str):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
        self.node = rclpy.create_node("watch", namespace=namespace, context=self.context)
        self.seq = -1
        self.node.create_subscription(Float64MultiArray, "controller/state", self._on,
                                      MONITOR_QOS)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on(self, msg) -> None:
        self.seq = int(msg.data[0])

    def spin_until(self, condition, timeout_s: float = 60.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.05)
        return True

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=0.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def _amb_run(config, namespace: str, path: Path, tmp_path: Path):
    cmd = [sys.executable, "-m", "amb_bringup.cli", "run", "--config", str(config),
           "--namespace", namespace, "--no-status", "--record", str(path),
           "--record-dir", str(tmp_path / "records")]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_a_killed_node_leaves_a_complete_file_that_says_what_is_missing(rtp1_config, tmp_path):
    """One process per node; the controller is killed (SIGKILL): `amb run` ends, the file is
    finished, every control-path sample before the kill is in it, machine_state too."""
    namespace = f"amb_rec_{os.getpid()}_node"
    path = tmp_path / "killed_node.mcap"
    proc = _amb_run(rtp1_config, namespace, path, tmp_path)
    watch = _StateWatch(namespace)
    try:
        assert watch.spin_until(lambda: watch.seq >= 2000, 120), "the graph did not run"
        seen = watch.seq
        os.kill(_children_of(namespace)["amb_controller.node"], signal.SIGKILL)
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 3, stderr  # NODE_DIED
        assert "recording" in stderr and "nothing dropped" in stderr, stderr
    finally:
        watch.close()
        _reap(proc, namespace)

    seqs = _seqs_by_topic(path)
    for topic in CONTROL_PATH:
        distinct = np.unique(seqs[f"/{namespace}/{topic}"])
        np.testing.assert_array_equal(distinct, np.arange(distinct[0], distinct[-1] + 1),
                                      err_msg=f"{topic}: samples missing")
        assert distinct[-1] >= seen, f"{topic}: samples before the kill missing"
    assert f"/{namespace}/controller/machine_state" in seqs
    assert _summary(path)["dropped"] == "0"
    assert read_recording(path).complete


def test_a_killed_amb_run_leaves_a_file_readable_up_to_its_last_flush(rtp1_config, tmp_path):
    """`amb run --record` itself killed (SIGKILL, no clean-up at all): the file has no summary,
    but the mcap package's streaming reader reads it, and it holds every control-path sample
    up to one the graph had reached seconds before the kill (the recorder flushes every
    0.5 s)."""
    namespace = f"amb_rec_{os.getpid()}_run"
    path = tmp_path / "killed_run.mcap"
    proc = _amb_run(rtp1_config, namespace, path, tmp_path)
    watch = _StateWatch(namespace)
    try:
        assert watch.spin_until(lambda: watch.seq >= 2000, 120), "the graph did not run"
        seen = watch.seq
        watch.spin_until(lambda: False, 3.0)  # six flush periods
        # the watch goes first: destroying its subscription while DDS takes the killed peer's
        # endpoints down crashed this process once (SIGSEGV in destroy_node, 2026-12-23)
        watch.close()
        watch = None
        proc.kill()
        proc.wait(timeout=30)
    finally:
        if watch is not None:
            watch.close()
        _reap(proc, namespace)

    seqs = _seqs_by_topic(path, complete=False)
    for topic in CONTROL_PATH:
        distinct = np.unique(seqs[f"/{namespace}/{topic}"])
        np.testing.assert_array_equal(distinct, np.arange(distinct[0], distinct[-1] + 1),
                                      err_msg=f"{topic}: samples missing")
        assert distinct[-1] >= seen, f"{topic}: the samples of the last seconds are missing"
    rec = read_recording(path)
    assert not rec.complete
    assert rec.samples("sensors/position").seq[-1] >= seen


@pytest.mark.parametrize("reliable", [True, False], ids=["reliable", "best_effort"])
def test_a_topic_found_later_gets_its_publishers_qos(reliable, tmp_path):
    """Discovered topics (not the amb ones) are subscribed as their publishers offer, so a
    best-effort publisher is recorded too."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    namespace = f"rec_disc{os.getpid()}_{int(reliable)}"
    source = rclpy.create_node("source", namespace=namespace, context=context)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE if reliable
                     else ReliabilityPolicy.BEST_EFFORT)
    pub = source.create_publisher(Float64MultiArray, "cnc/feed", qos)
    recorder = Recorder(tmp_path / "d.mcap", namespace=namespace, context=context,
                        discover_period_s=0.1)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(recorder)
    try:
        deadline = time.monotonic() + 30
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        for k in range(5):
            pub.publish(Float64MultiArray(data=[float(k)]))
        topic = f"/{namespace}/cnc/feed"
        while recorder.output.counts.get(topic, 0) < 5 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert recorder.output.counts.get(topic, 0) == 5
    finally:
        executor.shutdown(timeout_sec=0.0)
        recorder.destroy_node()
        source.destroy_node()
        rclpy.shutdown(context=context)
