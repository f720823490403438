"""``amb cnc-demo``: an example CNC node that machines a workpiece on the levitated table.

It uses only the table's public interface (topics, services, parameters; README "For CNC
integrators"): puts a 900 kg workpiece on the simulated table and tells the controller about it,
asks for lift-off, waits for ``ready``, drills (30 mm drill) and mills (the force models of
:mod:`amb_plant_sim.machining`, published on ``plant_sim/disturbance`` as the cutting process
would push), switches T_sigma and the mode in the middle, lands, and prints what happens.
"""

from __future__ import annotations

import time

import numpy as np
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from amb_loop.operation import Payload, demo_program
from amb_msgs_py import (
    DISTURBANCE,
    MACHINE_STATE,
    MACHINE_STATES,
    POSITION,
    VIBRATION,
    WORKPIECE,
    LayoutError,
)
from amb_ros.common import CONTROL_QOS, LATCHED_QOS, MONITOR_QOS
from amb_ros.executor import FastPathGroup


class CncDemo(Node):
    """The demo program as a small state machine driven by the table's sample clock."""

    def __init__(self, namespace: str = "amb", t_sigma_switch_s: float = 0.008,
                 mode_switch: str = "decoupled", drill_s: float = 1.0, mill_s: float = 1.0,
                 payload: Payload = Payload(), out=print, **kwargs):
        super().__init__("cnc_demo", namespace=namespace, **kwargs)
        self._out = out
        self._payload = payload
        self._program = demo_program(0.0, drill_s=drill_s, mill_s=mill_s)
        self._switch = (t_sigma_switch_s, mode_switch)
        self._phase = "load"
        self._t = 0.0
        self._t_phase = 0.0
        self._machining_t0 = None
        self._switched = False
        self.state = None
        self.ready = False
        self.peak_m = np.zeros(5)
        self.worst_zone = 0
        self.finished = False
        self.failed: str | None = None
        self._workpiece_pubs = [self.create_publisher(Float64MultiArray, topic, LATCHED_QOS)
                                for topic in ("plant_sim/workpiece", "controller/workpiece")]
        self._force_pub = self.create_publisher(Float64MultiArray, "plant_sim/disturbance",
                                                CONTROL_QOS)
        self.create_subscription(Float64MultiArray, "sensors/position", self._on_position,
                                 CONTROL_QOS, callback_group=FastPathGroup(), raw=True)
        self.create_subscription(Float64MultiArray, "controller/machine_state",
                                 self._on_machine_state, LATCHED_QOS, raw=True)
        self.create_subscription(Float64MultiArray, "controller/vibration", self._on_vibration,
                                 MONITOR_QOS, raw=True)
        self._param_client = self.create_client(SetParameters, "controller/set_parameters")
        self._trigger_clients = {name: self.create_client(Trigger, f"controller/{name}")
                          for name in ("levitate", "land", f"set_mode_{mode_switch}")}

    def _say(self, text: str) -> None:
        self._out(f"[cnc t={self._t:7.3f} s] {text}")

    def _call(self, name: str) -> None:
        future = self._trigger_clients[name].call_async(Trigger.Request())
        future.add_done_callback(lambda f: self._say(
            f"{name}: {'accepted' if f.result().success else 'REFUSED'}: {f.result().message}"))

    def _set(self, name: str, value) -> None:
        request = SetParameters.Request(parameters=[Parameter(name, value=value)
                                                    .to_parameter_msg()])
        future = self._param_client.call_async(request)
        future.add_done_callback(lambda f: self._say(
            f"set {name} = {value}: " + ("ok" if f.result().results[0].successful
                                         else f"refused: {f.result().results[0].reason}")))

    def _goto(self, phase: str) -> None:
        self._phase, self._t_phase = phase, self._t

    # -- inputs ---------------------------------------------------------------------------------
    def _on_machine_state(self, msg: bytes) -> None:
        try:
            values = MACHINE_STATE.unpack_serialized(msg).values
        except LayoutError:
            return
        state = MACHINE_STATES[int(values[0])]
        ready = bool(values[1])
        if state != self.state or ready != self.ready:
            self._say(f"table: {state}{' (ready)' if ready else ''}")
        self.state, self.ready = state, ready
        if state == "fault" and self.failed is None:
            self.failed = "the table went into fault"

    def _on_vibration(self, msg: bytes) -> None:
        try:
            values = VIBRATION.unpack_serialized(msg).values
        except LayoutError:
            return
        if self._phase == "machining":
            self.worst_zone = max(self.worst_zone, int(values[10:15].max()))

    def _on_position(self, msg: bytes) -> None:
        try:
            sample = POSITION.unpack_serialized(msg)
        except LayoutError:
            return
        self._t = sample.t_sample
        elapsed = self._t - self._t_phase
        if self._phase == "load" and elapsed >= 0.02 and self._trigger_clients["levitate"].service_is_ready():
            p = self._payload
            values = np.array((p.mass_kg, *p.cog_m, *p.inertia_kgm2))
            for pub in self._workpiece_pubs:
                pub.publish(WORKPIECE.serialize(values, sample.seq, self._t, time.time()))
            self._say(f"workpiece loaded: {p.mass_kg:.0f} kg at cog {p.cog_m} m")
            self._goto("lift")
        elif self._phase == "lift" and elapsed >= 0.05:
            self._call("levitate")
            self._goto("wait_ready")
        elif self._phase == "wait_ready" and self.ready:
            self._say("ready: machining starts (drill, then mill)")
            self._machining_t0 = self._t
            self._goto("machining")
        elif self._phase == "machining":
            t = self._t - self._machining_t0
            force = self._program.force_q(t)
            self._force_pub.publish(DISTURBANCE.serialize(force, sample.seq, self._t, time.time()))
            self.peak_m = np.maximum(self.peak_m, np.abs(sample.values[:5]))
            if not self._switched and t >= self._program.steps[1].start_s + 0.3:
                self._switched = True
                t_sigma, mode = self._switch
                self._say(f"mid-program: T_sigma -> {t_sigma * 1e3:g} ms, mode -> {mode}")
                self._set("t_sigma", t_sigma)
                self._call(f"set_mode_{mode}")
            if t > self._program.end_s:
                self._force_pub.publish(DISTURBANCE.serialize(np.zeros(5), sample.seq, self._t,
                                                              time.time()))
                self._say("machining done; peak displacement "
                          + ", ".join(f"{v * 1e6:.1f}" for v in self.peak_m)
                          + " um|urad; worst vibration zone " + "ABCD"[self.worst_zone])
                self._goto("settle")
        elif self._phase == "settle" and elapsed >= 0.2:
            self._call("land")
            self._goto("wait_landed")
        elif self._phase == "wait_landed" and self.state == "landed" and elapsed > 0.05:
            self._say("landed: demo finished")
            self.finished = True
            self._goto("done")
        if self.failed and not self.finished:
            self._say(f"demo stopped: {self.failed}")
            self.finished = True
            self._goto("done")


def add_cnc_demo_parser(subparsers) -> None:
    from amb_bringup.run import DEFAULT_CONFIG, RunOptions, run

    p = subparsers.add_parser("cnc-demo", help="example CNC node: load, lift, drill, mill, land",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(DEFAULT_CONFIG))
    p.add_argument("--namespace", default="amb")
    p.add_argument("--processes", action="store_true",
                   help="one process per node (default: all nodes in this process)")
    p.add_argument("--timing", choices=("lockstep", "realtime"), default="lockstep")

    def handler(args) -> int:
        from pathlib import Path
        demo_nodes: list[CncDemo] = []

        def extra(context):
            demo_nodes.append(CncDemo(args.namespace, context=context))
            return demo_nodes

        code = run(RunOptions(config=Path(args.config), namespace=args.namespace,
                              timing=args.timing, composed=not args.processes, status=False,
                              initial_state="landed"),
                   extra_nodes=extra, until=lambda: bool(demo_nodes) and demo_nodes[0].finished)
        demo = demo_nodes[0] if demo_nodes else None
        if demo is None or not demo.finished or demo.failed:
            return code or 1
        return code

    p.set_defaults(func=handler)
