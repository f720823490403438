"""``sensors`` node: raw gap signals S1..S6 in, q = J_SB x_s (2) and its velocity out.

A thin adapter over :class:`amb_sensors.core.SensorTransform`, which also finds a faulty
sensor and leaves it out (`amb_sensors.fault`): ``/diagnostics`` of this node says WARN
``degraded: ...`` with the excluded sensors and the reason, ERROR when the pose is no longer
observable, and the parity residual (um).  The velocity is a backward
difference for monitoring and third-party controllers; the project's controller estimates its own
velocity with an observer that knows the command (see the README).
"""

from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from amb_msgs_py import (
    GAPS,
    MACHINE_STATE,
    MACHINE_STATES,
    POSITION,
    SENSOR_HEALTH,
    Arrival,
    LayoutError,
    SequenceMonitor,
)
from amb_ros import params
from amb_ros.common import (
    CONTROL_PUBLISHER_QOS,
    CONTROL_QOS,
    DEFAULT_NAMESPACE,
    LATCHED_QOS,
    Diagnostics,
    LoopStatistics,
    PublisherPin,
    run_node,
)
from amb_ros.executor import FastPathGroup
from amb_sensors.core import SensorTransform
from amb_sensors.fault import SENSOR_NAMES


class SensorsNode(params.RefusalsLogged, Node):
    def __init__(self, fast_path: bool = True, **kwargs):
        kwargs.setdefault("namespace", DEFAULT_NAMESPACE)
        super().__init__("sensors", **kwargs)
        self._model = params.declare_table(self)
        self._core = SensorTransform(self._model)
        self._stats = LoopStatistics()
        self._monitor = SequenceMonitor()
        self._last = None
        self._payload = np.zeros(POSITION.size)
        self._pub = self.create_publisher(Float64MultiArray, "sensors/position",
                                          CONTROL_PUBLISHER_QOS)
        self.create_subscription(Float64MultiArray, "plant_sim/gaps", self._on_gaps, CONTROL_QOS,
                                 callback_group=FastPathGroup() if fast_path else None, raw=True)
        self._gaps_pin = PublisherPin(self, "plant_sim/gaps", self._stats, "gaps_foreign")
        self._health = self._core.health
        self._health_pub = self.create_publisher(Float64MultiArray, "sensors/health",
                                                 LATCHED_QOS)
        self._publish_health(0, 0.0, time.time())
        self._diagnostics = Diagnostics(self, self._stats, self._diagnostic_status)
        # a repaired sensor is taken back only with the table down (landed, or in fault, where
        # the controller does not use the pose): re-admitted while levitating, a sensor that is
        # still faulty would move the pose until it is found again
        self._machine_state: str | None = None
        self.create_subscription(Float64MultiArray, "controller/machine_state",
                                 self._on_machine_state, LATCHED_QOS, raw=True)
        self.create_service(Trigger, "~/reset_sensor_faults", self._reset_sensor_faults)

    def _on_machine_state(self, msg: bytes) -> None:
        try:
            self._machine_state = MACHINE_STATES[int(
                MACHINE_STATE.unpack_serialized(msg).values[0])]
        except (LayoutError, IndexError, ValueError):
            self._stats.count("machine_state_rejected")

    def _reset_sensor_faults(self, request, response: Trigger.Response) -> Trigger.Response:
        """All six sensors in use again (after a repair), with the table down."""
        health = self._core.health
        if not health.degraded:
            response.success, response.message = True, "no sensor was left out"
            return response
        if self._machine_state not in (None, "landed", "fault"):
            response.success = False
            response.message = (f"refused: the table is {self._machine_state}; land it "
                                "first (a sensor that is still faulty would move the pose)")
            return response
        self._core.reset_faults()
        self._stats.count("sensor_faults_reset")
        seq = self._monitor.last or 0
        self.get_logger().warning(f"sensor faults reset ({health.reason} before): all six "
                                  f"sensors in use again from seq {seq + 1}")
        self._health = self._core.health
        self._publish_health(seq, seq * self._model.sample_time_s, time.time())
        response.success = True
        response.message = f"all six sensors in use again (before: {health.reason})"
        return response

    @property
    def statistics(self) -> LoopStatistics:
        """Rate, compute time and the counters /diagnostics reports."""
        return self._stats

    def _on_gaps(self, msg: bytes, info: dict) -> None:
        if self._gaps_pin.refused(info):
            return
        try:
            sample = GAPS.unpack_serialized(msg)
        except LayoutError as err:
            self._stats.count("gaps_rejected")
            self.get_logger().warning(f"gaps message dropped: {err}", throttle_duration_sec=1.0)
            return
        previous = self._monitor.last
        arrival = self._monitor.check(sample.seq)
        if arrival is Arrival.REPEATED:
            if self._last is not None:
                self._pub.publish(self._last)
            return
        if arrival is Arrival.OUT_OF_ORDER:
            self._stats.count("gaps_out_of_order")
            return
        since = 1 if previous is None else sample.seq - previous
        if arrival is Arrival.GAP:
            self._stats.count("gaps_missed", since - 1)
        t0 = time.perf_counter()
        q, dq = self._core.update(sample.values, samples_since_last=since)
        if self._core.health is not self._health:   # before the position of this sample
            self._health_changed(sample)
        payload = self._payload          # serialize copies it: one buffer serves every sample
        payload[:5] = q
        payload[5:] = dq
        self._last = POSITION.serialize(payload, sample.seq, sample.t_sample,
                                        sample.t_origin_wall)
        self._pub.publish(self._last)
        self._stats.record_compute(time.perf_counter() - t0)


    @property
    def health(self):
        """The sensors' `SensorHealth` (excluded sensors, observable, reason)."""
        return self._core.health

    def _health_changed(self, sample) -> None:
        health = self._health = self._core.health
        self._stats.count("sensor_health_changes")
        # one call site per severity: rclpy refuses another severity at the same one
        if health.observable:
            self.get_logger().warning(f"seq {sample.seq}: {health.reason}")
        else:
            self.get_logger().error(f"seq {sample.seq}: {health.reason}")
        self._publish_health(sample.seq, sample.t_sample, sample.t_origin_wall)

    def _publish_health(self, seq: int, t_sample: float, t_origin_wall: float) -> None:
        health = self._core.health
        values = np.zeros(SENSOR_HEALTH.size)
        values[list(health.excluded)] = 1.0
        values[SENSOR_HEALTH.index("observable")] = health.observable
        values[SENSOR_HEALTH.index("inconsistent")] = health.inconsistent
        values[SENSOR_HEALTH.index("degraded")] = health.degraded
        self._health_pub.publish(SENSOR_HEALTH.serialize(values, seq, t_sample, t_origin_wall))

    def _diagnostic_status(self):
        health = self._core.health
        detector = self._core.detector
        extra = [("sensors_excluded",
                  " ".join(SENSOR_NAMES[i] for i in health.excluded)),
                 ("degraded", str(health.degraded).lower()),
                 ("pose_observable", str(health.observable).lower())]
        if detector is not None:
            extra.append(("parity_residual_um", f"{detector.residual_m * 1e6:.3f}"))
        if not health.observable:
            return DiagnosticStatus.ERROR, f"pose unobservable: {health.reason}", extra
        if health.degraded:
            return DiagnosticStatus.WARN, f"degraded: {health.reason}", extra
        return DiagnosticStatus.OK, "running", extra


def main(args=None) -> int:
    return run_node(SensorsNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
