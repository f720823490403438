"""A minimal CNC node: lift the table off, wait for ready, move it up 20 um, then land.

It uses rclpy, std_msgs and std_srvs only, nothing of this project: the README's interface
section (topics, exact labels, QoS, services) is all it needs.

Run next to `amb run --landed` (same ROS_DOMAIN_ID):  python examples/minimal_cnc.py
"""

import time

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger

STATES = ("landed", "lifting", "levitating", "ready", "landing", "fault")  # machine_state[3]
REFERENCE_LABEL = ("seq[1],t_sample[s],t_origin_wall[s],"
                   "dx[m],dy[m],dz[m],phi_x[rad],phi_y[rad]")  # controller/reference
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)


def reference(dx, dy, dz, phi_x, phi_y) -> Float64MultiArray:
    """A pose target: the 3-element header (seq, t_sample, t_origin_wall) and five values."""
    msg = Float64MultiArray(data=[0.0, 0.0, time.time(), dx, dy, dz, phi_x, phi_y])
    msg.layout.dim = [MultiArrayDimension(label=REFERENCE_LABEL, size=8, stride=8)]
    return msg


class MinimalCnc(Node):
    def __init__(self):
        super().__init__("cnc", namespace="amb")
        self.state, self.moved, self.done = None, False, False
        self.create_subscription(Float64MultiArray, "controller/machine_state",
                                 self.on_machine_state, LATCHED)
        self.target = self.create_publisher(Float64MultiArray, "controller/reference", RELIABLE)
        self.levitate = self.create_client(Trigger, "controller/levitate")
        self.land = self.create_client(Trigger, "controller/land")
        self.levitate.wait_for_service(timeout_sec=30.0)
        self.levitate.call_async(Trigger.Request())

    def on_machine_state(self, msg):
        state, ready = STATES[int(msg.data[3])], msg.data[4] == 1.0  # after the header
        if state != self.state:
            print("table:", state, "(ready)" if ready else "", flush=True)
            self.state = state
        if ready and not self.moved:  # ready for machining: here the CNC program would run
            self.moved = True
            self.target.publish(reference(0.0, 0.0, 20e-6, 0.0, 0.0))
            self.create_timer(1.0, lambda: self.land.call_async(Trigger.Request()))
        if self.moved and state == "landed":
            self.done = True


def main():
    rclpy.init()
    node = MinimalCnc()
    try:
        while rclpy.ok() and not node.done:
            rclpy.spin_once(node, timeout_sec=0.1)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
