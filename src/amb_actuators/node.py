"""``actuators`` node: generalised force command in, ten coil current references out.

A thin adapter over :class:`amb_actuators.composition.ActuatorSide`, the composition every
offline loop runs: F_A = J_BAF F_q (3), each actuator force turned into a current reference by
inverting the force law (8) at the pose of the command's own position sample, current limits
applied; the open-loop landing currents of :class:`amb_actuators.landing.LandingCurrents` when a
command asks for them (the controller no longer trusts its estimate) or when the controller falls
silent (no command for ``command_timeout_samples`` position samples; counted in samples, so a
stalled lockstep graph, where no samples come, never fires it).

A failed coil pair (README "A failed coil pair"): the currents measured at each sample
(``plant_sim/currents``) feed the composition's current residual; a pair found failed is left
out of the allocation, ``actuators/health`` (latched, on change) says which and whether the
others still hold the table, and /diagnostics WARN ``degraded: ...`` (ERROR when they cannot).
"""

from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

import amb_kernel
from amb_actuators.coil_fault import CoilFaultSettings
from amb_actuators.composition import BACK, ActuatorSide
from amb_actuators.landing import LandingCurrents
from amb_model.schema import ParamSpec
from amb_msgs_py import (
    ACTUATORS,
    COIL_FAULT_CODES,
    COIL_HEALTH,
    COMMAND,
    CURRENT_REF,
    CURRENTS,
    POSITION,
    WORKPIECE,
    LayoutError,
)
from amb_ros import params
from amb_ros.common import (
    CONTROL_PUBLISHER_QOS,
    CONTROL_QOS,
    DEFAULT_NAMESPACE,
    LATCHED_QOS,
    DeferredWork,
    Diagnostics,
    LoopStatistics,
    PublisherPin,
    StreamWatch,
    run_node,
)
from amb_ros.executor import FastPathGroup

NODE_PARAMETERS = (
    ParamSpec("command_timeout_samples", "integer", "samples", "no command for this many sample "
              "periods: the controller counts as silent and the landing currents take over "
              "(counted in position samples, never on a wall clock)",
              default=4, min=1, max=10000),
    ParamSpec("position_silence_s", "double", "s", "realtime only: no position sample for this "
              "long (wall clock) and the sensors count as silent: the landing currents take over (lockstep counts samples "
              "only: a stalled node stops simulated time)", default=0.03, min=0.001, max=1.0),
    ParamSpec("coil_fault_residual_fraction", "double", "1", "a coil pair whose measured "
              "current differs from the current-loop model of its reference by more than this "
              "share of its current limit ...", default=0.03, min=0.001, max=1.0),
    ParamSpec("coil_fault_samples", "integer", "samples", "... for this many samples in a row "
              "has failed: it is left out of the allocation (latched until restart)",
              default=4, min=1, max=1000),
    ParamSpec("coil_fault_realtime_spread_samples", "integer", "samples", "realtime only, "
              "for a board that does not say which reference its coils followed (ref_seq -2 "
              "in plant_sim/currents): an answer that comes late adds periods of delay, so "
              "the measured current is compared with the current-loop model over this many "
              "samples of delay either side of the nominal one (lockstep: 1)",
              default=20, min=1, max=200),
)


class ActuatorsNode(params.RefusalsLogged, Node):
    def __init__(self, fast_path: bool = True, **kwargs):
        kwargs.setdefault("namespace", DEFAULT_NAMESPACE)
        super().__init__("actuators", **kwargs)
        self._table = params.declare_table(self)
        values = params.declare(self, NODE_PARAMETERS)
        realtime = not self.get_parameter("use_sim_time").value
        coil = CoilFaultSettings(
            residual_fraction=float(values["coil_fault_residual_fraction"]),
            samples=int(values["coil_fault_samples"]),
            delay_spread=int(values["coil_fault_realtime_spread_samples"]) if realtime else 1)
        self._side = ActuatorSide(self._table, int(values["command_timeout_samples"]),
                                  coil_fault_settings=coil)
        self.get_logger().info(amb_kernel.status())   # C kernel or numpy for the allocator
        self._stats = LoopStatistics()
        # realtime: the log lines of a per-sample callback after the sample, not in it
        self._deferred = DeferredWork(self, realtime=not self.get_parameter("use_sim_time").value)
        self._counted: dict[str, int] = {}
        group = FastPathGroup() if fast_path else None
        self._pub = self.create_publisher(Float64MultiArray, "actuators/current_ref",
                                          CONTROL_PUBLISHER_QOS)
        self.create_subscription(Float64MultiArray, "sensors/position", self._on_position,
                                 CONTROL_QOS, callback_group=group, raw=True)
        self.create_subscription(Float64MultiArray, "controller/command", self._on_command,
                                 CONTROL_QOS, callback_group=group, raw=True)
        self.create_subscription(Float64MultiArray, "controller/workpiece", self._on_workpiece,
                                 LATCHED_QOS, raw=True)
        self.create_subscription(Float64MultiArray, "plant_sim/currents", self._on_currents,
                                 CONTROL_QOS, callback_group=group, raw=True)
        self._health_pub = self.create_publisher(Float64MultiArray, "actuators/health",
                                                 LATCHED_QOS)
        self._publish_health(0, 0.0, time.time())
        self._position_pin = PublisherPin(self, "sensors/position", self._stats,
                                          "position_foreign")
        self._command_pin = PublisherPin(self, "controller/command", self._stats,
                                         "command_foreign")
        self._diagnostics = Diagnostics(self, self._stats, self._diagnostic_status)
        # realtime: the position samples' silence on the wall clock (the coils must not hold
        # the last current while nobody measures); both timings: their process gone
        self._positions = StreamWatch(self, "sensors/position", self._table.sample_time_s,
                                      values["position_silence_s"], self._on_position_silence,
                                      self._on_stream_lost)

    def destroy_node(self) -> None:
        if hasattr(self, "_deferred"):
            self._deferred.run_all()   # no log line left behind
        super().destroy_node()

    @property
    def statistics(self) -> LoopStatistics:
        """Rate, compute time and the counters /diagnostics reports."""
        return self._stats

    @property
    def landing(self) -> bool:
        """True while the node drives the landing currents."""
        return self._side.landing_active

    @property
    def landing_currents(self) -> LandingCurrents:
        """The landing currents the node drives (or would drive now)."""
        return self._side.landing

    def _drop(self, topic: str, err: Exception) -> None:
        self._stats.count(f"{topic}_rejected")
        self.get_logger().warning(f"{topic} message dropped: {err}", throttle_duration_sec=1.0)

    def _publish(self, currents, sample) -> None:
        self._pub.publish(CURRENT_REF.serialize(currents, sample.seq, sample.t_sample,
                                                sample.t_origin_wall))

    def _sync_counts(self) -> None:
        for name, n in self._side.counts.items():
            if n != self._counted.get(name, 0):
                self._stats.count(name, n - self._counted.get(name, 0))
                self._counted[name] = n

    def _on_position(self, msg: bytes, info: dict) -> None:
        if self._position_pin.refused(info):
            return
        try:
            sample = POSITION.unpack_serialized(msg)
        except LayoutError as err:
            self._drop("position", err)
            return
        self._positions.arrived(sample.seq)
        currents, fired = self._side.on_position(sample.seq, sample.values[:5])
        if fired:
            self.get_logger().error(f"driving the landing currents: {fired}")
            self._sync_counts()
        if currents is not None:
            self._publish(currents, sample)

    def _on_position_silence(self, due_seq: int) -> None:
        currents, fired = self._side.check_silence(due_seq)
        if fired:
            self.get_logger().error(f"driving the landing currents: no position sample, {fired}")
            self._sync_counts()
        if currents is not None:
            self._pub.publish(CURRENT_REF.serialize(currents, due_seq,
                                                    due_seq * self._table.sample_time_s,
                                                    time.time()))

    def _on_stream_lost(self, topic: str) -> None:
        self._stats.count("position_stream_lost")
        self.get_logger().error(f"no publisher on {topic} any more"
                                + ("" if self._positions.realtime else
                                   " (lockstep: simulated time has stopped with it)"))

    def _on_command(self, msg: bytes, info: dict) -> None:
        if self._command_pin.refused(info):
            return
        try:
            sample = COMMAND.unpack_serialized(msg)
        except LayoutError as err:
            self._drop("command", err)
            return
        t0 = time.perf_counter()
        values = sample.values
        currents, note = self._side.on_command(sample.seq, values[:5], values[5] != 0.0)
        if currents is not None:
            self._publish(currents, sample)
        self._stats.record_compute(time.perf_counter() - t0)
        if note == BACK:
            self._deferred.call(lambda: self.get_logger().warning(note))
        elif note:
            self._deferred.call(lambda: self.get_logger().error(
                f"driving the landing currents: {note}"))
        self._sync_counts()

    @property
    def coil_health(self):
        """`amb_actuators.coil_fault.CoilHealth`: the pairs left out, whether the others hold."""
        return self._side.coil_health

    def _on_currents(self, msg: bytes) -> None:
        try:
            sample = CURRENTS.unpack_serialized(msg)
        except LayoutError as err:
            self._drop("currents", err)
            return
        values = sample.values
        health = self._side.on_currents(sample.seq, values[:10], int(values[10]))
        if health is not None:
            # one call site per severity: rclpy refuses another severity at the same one
            seq, reason = sample.seq, health.reason
            if health.levitation_possible:
                self._deferred.call(lambda: self.get_logger().warning(f"seq {seq}: {reason}"))
            else:
                self._deferred.call(lambda: self.get_logger().error(f"seq {seq}: {reason}"))
            self._sync_counts()
            self._publish_health(sample.seq, sample.t_sample, sample.t_origin_wall)

    def _publish_health(self, seq: int, t_sample: float, t_origin_wall: float) -> None:
        health = self._side.coil_health
        values = np.zeros(COIL_HEALTH.size)
        for j, kind in health.failed:
            values[j] = COIL_FAULT_CODES.index(kind)
        values[COIL_HEALTH.index("levitation_possible")] = health.levitation_possible
        values[COIL_HEALTH.index("degraded")] = health.degraded
        self._health_pub.publish(COIL_HEALTH.serialize(values, seq, t_sample, t_origin_wall))

    def _diagnostic_status(self):
        health = self._side.coil_health
        extra = [("coils_failed",
                  " ".join(f"{ACTUATORS[j]}:{kind}" for j, kind in health.failed)),
                 ("degraded", str(health.degraded).lower()),
                 ("levitation_possible", str(health.levitation_possible).lower()),
                 ("current_residual_a", " ".join(
                     f"{r:.2f}" for r in self._side.coil_monitor.residual_a))]
        if not health.levitation_possible:
            return DiagnosticStatus.ERROR, f"cannot levitate: {health.reason}", extra
        if health.degraded:
            return DiagnosticStatus.WARN, f"degraded: {health.reason}", extra
        return DiagnosticStatus.OK, "running", extra

    def _on_workpiece(self, msg: bytes) -> None:
        """The landing currents are sized for the weight the table carries."""
        try:
            w = WORKPIECE.unpack_serialized(msg).values
            model = self._table if w[0] == 0.0 else self._table.with_payload(w[0], w[1:4], w[4:7])
        except (LayoutError, ValueError) as err:
            self._drop("workpiece", err)
            return
        self._side.set_model(model)


def main(args=None) -> int:
    return run_node(ActuatorsNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
