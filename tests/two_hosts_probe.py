"""The other host's view of a graph (run by tests/test_two_hosts.py inside a network namespace).

Waits for ``ready`` on the latched ``controller/machine_state``, watches the ground truth for a
while, then does what ``ros2 param set`` and ``ros2 param get`` do against the controller (one
SetParameters / GetParameters request each) and prints one JSON line::

    python tests/two_hosts_probe.py NAMESPACE [TIMEOUT_S]
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import rclpy
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)


def main(namespace: str, timeout_s: float = 120.0) -> dict:
    rclpy.init()
    node = rclpy.create_node("other_host_probe", namespace=namespace)
    out: dict = {"ready": False}
    truth: list[np.ndarray] = []
    ready = [False]

    def on_machine_state(msg):  # header (3), then state, ready, landing_currents, fault
        ready[0] = msg.data[4] == 1.0

    node.create_subscription(Float64MultiArray, "controller/machine_state", on_machine_state,
                             LATCHED)
    node.create_subscription(Float64MultiArray, "plant_sim/truth",
                             lambda m: truth.append(np.asarray(m.data[3:8])), RELIABLE)
    deadline = time.monotonic() + timeout_s

    def spin_until(condition) -> bool:
        while not condition():
            if time.monotonic() > deadline:
                return False
            rclpy.spin_once(node, timeout_sec=0.05)
        return True

    def call(client, request):
        if not spin_until(client.service_is_ready):
            raise TimeoutError(f"{client.srv_name} not reachable")
        future = client.call_async(request)
        if not spin_until(future.done):
            raise TimeoutError(f"{client.srv_name}: no answer")
        return future.result()

    try:
        out["ready"] = spin_until(lambda: ready[0])
        if out["ready"]:
            n0 = len(truth)
            spin_until(lambda: len(truth) >= n0 + 200)
            q = np.array(truth[n0:])
            out["truth_samples"] = int(q.shape[0])
            out["max_abs_translation_m"] = float(np.abs(q[:, :3]).max()) if q.size else None
            controller = f"/{namespace}/controller"
            set_client = node.create_client(SetParameters, f"{controller}/set_parameters")
            get_client = node.create_client(GetParameters, f"{controller}/get_parameters")
            results = []
            for value in (0.006, 0.001):  # accepted; under the bound T_i + T_F + T_S: refused
                answer = call(set_client, SetParameters.Request(
                    parameters=[Parameter("t_sigma", value=value).to_parameter_msg()]))
                results.append({"value": value, "successful": answer.results[0].successful,
                                "reason": answer.results[0].reason})
            out["set"] = results
            got = call(get_client, GetParameters.Request(names=["t_sigma"]))
            out["t_sigma"] = parameter_value_to_python(got.values[0])
    except TimeoutError as err:
        out["error"] = str(err)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], float(sys.argv[2]) if len(sys.argv) > 2 else 120.0)),
          flush=True)
