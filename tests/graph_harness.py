"""A node graph in the test process: real rclpy nodes, private context, own domain id.

The four nodes and a ``probe`` node (the test's clients, publishers and recorders) run on one
:class:`ControlLoop`, driven from the test thread with ``run_until`` — no mocks, no threads.
"""

from __future__ import annotations

import itertools
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rclpy
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.parameter import Parameter, parameter_value_to_python
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from amb_bringup.run import NODE_MODULES, RunOptions, make_node, make_nodes
from amb_msgs_py import DISTURBANCE, REFERENCE, STATE, TRUTH
from amb_ros.common import CONTROL_QOS, MONITOR_QOS
from amb_ros.executor import ControlLoop, FastPathGroup

_namespaces = itertools.count()


@dataclass
class Recording:
    seq: list = field(default_factory=list)
    t: list = field(default_factory=list)
    values: list = field(default_factory=list)

    def array(self) -> np.ndarray:
        return np.array(self.values)


class Graph:
    def __init__(self, config: Path, timing: str = "lockstep", composed_fast_path: bool = True,
                 initial_state: str = "levitating", record_dir: Path | None = None):
        self.namespace = f"amb_test{os.getpid()}_{next(_namespaces)}"
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
                   args=["--ros-args", "--params-file", str(config)])
        self.record_dir = record_dir or Path(tempfile.mkdtemp(prefix="amb_records_"))
        self.options = RunOptions(config=config, namespace=self.namespace, timing=timing,
                                  initial_state=initial_state, record_dir=self.record_dir)
        self._fast_path = composed_fast_path
        self.nodes = make_nodes(self.options, self.context, fast_path=composed_fast_path)
        self.plant_node, self.sensors, self.controller, self.actuators = self.nodes
        self.probe = rclpy.create_node("probe", namespace=self.namespace, context=self.context)
        self.truth = Recording()
        self.state = Recording()
        group = FastPathGroup()
        self.probe.create_subscription(Float64MultiArray, "plant_sim/truth",
                                       lambda m: self._record(self.truth, TRUTH, m),
                                       MONITOR_QOS, callback_group=group, raw=True)
        self.probe.create_subscription(Float64MultiArray, "controller/state",
                                       lambda m: self._record(self.state, STATE, m),
                                       MONITOR_QOS, callback_group=group, raw=True)
        self._reference_pub = self.probe.create_publisher(Float64MultiArray,
                                                          "controller/reference", CONTROL_QOS)
        self._disturbance_pub = self.probe.create_publisher(Float64MultiArray,
                                                            "plant_sim/disturbance", CONTROL_QOS)
        controller = f"/{self.namespace}/controller"
        self._set_params = self.probe.create_client(SetParameters, f"{controller}/set_parameters")
        self._get_params = self.probe.create_client(GetParameters, f"{controller}/get_parameters")
        self.loop = ControlLoop(self.nodes + [self.probe], self.context)

    @staticmethod
    def _record(rec: Recording, layout, msg) -> None:
        sample = layout.unpack_serialized(msg)
        rec.seq.append(sample.seq)
        rec.t.append(sample.t_sample)
        rec.values.append(sample.values.copy())

    @property
    def k(self) -> int:
        """Samples the plant has integrated."""
        return self.plant_node.plant.k

    def run_until(self, condition, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        self.loop.spin(until=lambda: condition() or time.monotonic() > deadline)
        if not condition():
            raise TimeoutError(f"condition not met within {timeout_s} s (plant at k={self.k})")

    def run_samples(self, n: int, timeout_s: float = 60.0) -> None:
        target = self.k + n
        self.run_until(lambda: self.k >= target, timeout_s)

    def call(self, client, request, timeout_s: float = 10.0):
        if not client.wait_for_service(timeout_sec=0.0):
            self.run_until(lambda: client.service_is_ready(), timeout_s)
        future = client.call_async(request)
        self.run_until(future.done, timeout_s)
        return future.result()

    def set_controller_parameters(self, **values):
        """What ``ros2 param set /<ns>/controller NAME VALUE`` does: one SetParameters call."""
        request = SetParameters.Request(parameters=[
            Parameter(name, value=value).to_parameter_msg() for name, value in values.items()])
        return self.call(self._set_params, request).results

    def get_controller_parameter(self, name: str):
        response = self.call(self._get_params, GetParameters.Request(names=[name]))
        return parameter_value_to_python(response.values[0])

    def trigger(self, service: str) -> Trigger.Response:
        client = self.probe.create_client(Trigger, f"/{self.namespace}/controller/{service}")
        return self.call(client, Trigger.Request())

    def publish_reference(self, q_ref) -> None:
        self._reference_pub.publish(REFERENCE.pack(np.asarray(q_ref, float), self.k, 0.0,
                                                   time.time()))

    def publish_disturbance(self, f_q) -> None:
        self._disturbance_pub.publish(DISTURBANCE.pack(np.asarray(f_q, float), self.k, 0.0,
                                                       time.time()))

    def restart(self, name: str, pause_s: float = 0.0) -> None:
        """Destroy node `name` (a key of NODE_MODULES), keep the others spinning for `pause_s`
        of wall time, then start a fresh one with the same parameters (a process restarted
        while the rest of the graph runs on)."""
        index = list(NODE_MODULES).index(name)
        self.nodes[index].destroy_node()
        others = [n for i, n in enumerate(self.nodes) if i != index]
        self.loop.destroy()
        self.loop = ControlLoop(others + [self.probe], self.context)
        self._pace()
        deadline = time.monotonic() + pause_s
        self.loop.spin(until=lambda: time.monotonic() > deadline)
        self.nodes[index] = make_node(name, self.options, self.context, self._fast_path)
        self.plant_node, self.sensors, self.controller, self.actuators = self.nodes
        self.loop.destroy()
        self.loop = ControlLoop(self.nodes + [self.probe], self.context)
        self._pace()

    def _pace(self) -> None:
        """Realtime: the plant's clock paces the loop (what `amb run --composed` does)."""
        if self.options.timing == "realtime":
            self.loop.set_periodic(self.plant_node.sample_time_s, self.plant_node.tick)

    def close(self) -> None:
        self.loop.destroy()
        for node in self.nodes + [self.probe]:
            node.destroy_node()
        rclpy.shutdown(context=self.context)
