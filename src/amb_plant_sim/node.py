"""``plant_sim`` node: coil current references (and disturbance forces) in, gap signals out.

A thin adapter over :class:`amb_plant_sim.plant.Plant`, in one of two timing modes:

- ``lockstep``: sample k is published, and the plant integrates [t_k, t_k+1] only when the current
  references for sample k have arrived (the plant model holds the one sample of computation
  delay).  It publishes ``/clock``; the other nodes run on sim time.  If no answer comes for
  ``resend_timeout_s`` of wall time (start-up, a lost message) sample k is published again;
  the nodes answer a repeated sample with their cached output, so nothing is integrated twice.
- ``realtime``: paced by the wall clock at T_S; each period the plant integrates with the newest
  current references that arrived (the graph's own latency is the computation delay).  Start-up
  handshake, in two steps:

  1. the start gate (:class:`amb_ros.common.StartGate`, the same one that holds lockstep's
     sample 0 for a recorder): the table stays as it lies (its state frozen, like a rotor
     resting or held before the amplifiers are enabled) and nothing is published until every
     node of the control path is matched (sensors on ``plant_sim/gaps``, controller and
     actuators on ``sensors/position``, actuators on ``controller/command``, a publisher on each)
     and the controller has said that it runs (its latched ``controller/machine_state``);
  2. the first answers: the first ``start_answers`` samples are each published only once the
     previous one was answered (at most one per period; the held sample is sent again every
     ``start_resend_s`` until it is), so every node of the path has been seen to take and
     answer samples (a node whose subscription is matched but whose loop does not spin yet
     would lose the first samples of a 2 kHz stream from its queue of 5, and the controller
     would fault on the gap); only then does the wall clock pace the samples.

  A table that starts levitating starts with the coil currents that hold it at the operating
  point.  Periods the pacing had to skip (the loop overran by more than a period) are counted
  as ``overruns``; they and the late samples are in ``/diagnostics`` and the status line.
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64MultiArray

from amb_model import TableModel, holding_force_q
from amb_model import force_law as fl
from amb_model.schema import ParamSpec
from amb_msgs_py import CURRENT_REF, DISTURBANCE, GAPS, TRUTH, WORKPIECE, LayoutError
from amb_plant_sim.plant import Plant, PlantOptions
from amb_ros import params
from amb_ros.common import (
    CONTROL_PUBLISHER_QOS,
    CONTROL_QOS,
    DEFAULT_NAMESPACE,
    LATCHED_QOS,
    MONITOR_QOS,
    STEADY,
    Diagnostics,
    LoopStatistics,
    PublisherPin,
    StartGate,
    run_node,
)
from amb_ros.executor import FastPathGroup

TIMING_MODES = ("lockstep", "realtime")
_SUBSCRIBER_CHECK = 200  # samples between checks whether plant_sim/truth has subscribers
_LATENESS_KEPT = 100_000  # realtime sample instants kept for the lateness percentiles (50 s)
NODE_PARAMETERS = (
    ParamSpec("timing_mode", "string", "", "lockstep: integrate one sample per received command, "
              "publish /clock; realtime: paced by the wall clock at T_S", default="lockstep",
              choices=TIMING_MODES),
    ParamSpec("clock_period_s", "double", "s", "lockstep: period of /clock in simulated time",
              default=0.05, min=0.0005, max=1.0),
    ParamSpec("resend_timeout_s", "double", "s", "lockstep: publish the current sample again "
              "when no command came for this long (wall clock)", default=0.2, min=0.01, max=10.0),
    ParamSpec("truth_decimation", "integer", "samples", "publish plant_sim/truth every N samples",
              default=1, min=1, max=10000, read_only=False),
    ParamSpec("initial_state", "string", "", "levitating: start at the operating point; landed: "
              "resting on the safety bearings", default="levitating",
              choices=("levitating", "landed")),
    ParamSpec("seed", "integer", "", "seed of the sensor noise", default=0, min=0),
    ParamSpec("wait_for_recorder", "bool", "", "lockstep: hold the first sample until one more "
              "subscriber than the graph's own (a recorder) is matched on every control-path "
              "topic, so that the recording starts at sample 0 (amb run --record sets it)",
              default=False),
    ParamSpec("start_answers", "integer", "samples", "realtime: samples published one by one, "
              "each once the previous was answered, before the wall clock paces them (the "
              "second step of the start-up handshake)", default=20, min=1, max=100000),
    ParamSpec("start_resend_s", "double", "s", "realtime start-up: the held sample is sent "
              "again after this long without its answer (keep it below the controller's "
              "position_silence_s, whose watchdog a repeated sample feeds)", default=0.01,
              min=0.001, max=1.0),
    ParamSpec("max_disturbance_fraction", "double", "1", "plant_sim/disturbance is refused (the "
              "previous force stays) where a component exceeds this multiple of the table's "
              "force limit in that DOF: a force the bearings cannot counter is not machining",
              default=2.0, min=0.01, max=100.0),
)


class PlantSimNode(params.RefusalsLogged, Node):
    """The simulated table: what the real table's power amplifiers and sensors would be."""

    def __init__(self, fast_path: bool = True, **kwargs):
        kwargs.setdefault("namespace", DEFAULT_NAMESPACE)
        super().__init__("plant_sim", **kwargs)
        self._model = params.declare_table(self)
        values = params.declare(self, NODE_PARAMETERS)
        self._timing = values["timing_mode"]
        if self._timing not in TIMING_MODES:
            raise ValueError(f"timing_mode: expected one of {', '.join(TIMING_MODES)}, "
                             f"got {self._timing!r}")
        if values["initial_state"] not in ("levitating", "landed"):
            raise ValueError("initial_state: expected levitating or landed, "
                             f"got {values['initial_state']!r}")
        lockstep = self._timing == "lockstep"
        # In realtime the graph's latency is the computation delay; in lockstep the model holds it.
        options = PlantOptions(seed=int(values["seed"]),
                               command_delay_samples=None if lockstep else 0)
        self._plant = Plant(self._model, options)
        self._plant.reset(landed=values["initial_state"] == "landed")
        self._truth_decimation = int(values["truth_decimation"])
        self._clock_every = max(1, round(values["clock_period_s"] / self._model.sample_time_s))
        self._resend_timeout = float(values["resend_timeout_s"])
        levitating = values["initial_state"] == "levitating"
        self._current_ref = holding_currents(self._model) if levitating else np.zeros(10)
        self._command_seq = -1
        self._running = lockstep          # realtime: after the start-up handshake
        self._controller_seen = False
        self._start_answers = int(values["start_answers"])
        self._start_resend_s = float(values["start_resend_s"])
        self._answered = 0                # realtime start-up: samples answered one by one
        self._held_since = None           # ... when the held sample was last sent
        self._last_deadline = None        # realtime: the previous tick's deadline (overruns)
        self._f_dist = np.zeros(5)
        self._max_disturbance = values["max_disturbance_fraction"] * self._model.force_limit_q
        self._stats = LoopStatistics()
        if not lockstep:                  # reported from the start, zero or not
            for name in ("late_samples", "command_missing", "overruns"):
                self._stats.count(name, 0)
        self._last_progress = time.monotonic()
        self._truth_wanted = True
        self.resends = 0  # lockstep: samples published again for want of an answer
        # realtime: how late each sample instant came after its deadline (s), the last ones
        self._lateness = np.zeros(_LATENESS_KEPT)
        self._ticks = 0
        #: (k, kind, value) of every input taken, with the sample whose step it acts on first
        self.input_log: list[tuple[int, str, object]] = []

        group = FastPathGroup() if fast_path else None
        self._gaps_pub = self.create_publisher(Float64MultiArray, "plant_sim/gaps",
                                               CONTROL_PUBLISHER_QOS)
        self._truth_pub = self.create_publisher(Float64MultiArray, "plant_sim/truth", MONITOR_QOS)
        self._clock_pub = self.create_publisher(ClockMsg, "/clock", 10) if lockstep else None
        self.create_subscription(Float64MultiArray, "actuators/current_ref", self._on_current_ref,
                                 CONTROL_QOS, callback_group=group, raw=True)
        self.create_subscription(Float64MultiArray, "plant_sim/disturbance", self._on_disturbance,
                                 CONTROL_QOS, callback_group=group, raw=True)
        self.create_subscription(Float64MultiArray, "plant_sim/workpiece", self._on_workpiece,
                                 LATCHED_QOS, raw=True)
        if not lockstep:
            self.create_subscription(Float64MultiArray, "controller/machine_state",
                                     self._on_machine_state, LATCHED_QOS, raw=True)
        self.add_post_set_parameters_callback(self._accept_parameters)
        if lockstep:
            self.create_timer(self._resend_timeout, self._resend_if_stalled, clock=STEADY)
        self._current_ref_pin = PublisherPin(self, "actuators/current_ref", self._stats,
                                             "current_ref_foreign")
        self._machine_state_pin = PublisherPin(self, "controller/machine_state", self._stats,
                                               "machine_state_foreign")
        self._diagnostics = Diagnostics(self, self._stats)
        self._wait_for_recorder = bool(values["wait_for_recorder"]) and lockstep
        # One start gate for both timings: lockstep waits for a recorder (one more subscriber on
        # every control-path topic) if asked to; realtime for the control path and the
        # controller's word that it runs.
        if self._wait_for_recorder:
            self.start_gate = StartGate(self, extra_subscribers=1, period_s=0.01)
            self._start_timer = self.create_timer(0.01, self._start_when_recorded, clock=STEADY)
        elif lockstep:
            self.start_gate = None
            self._publish_sample()
        else:
            self.start_gate = StartGate(self, condition=lambda: self._controller_seen,
                                        condition_text="the controller's machine_state")

    def _start_when_recorded(self) -> None:
        if not self.start_gate.poll():
            return
        self._start_timer.cancel()
        self._wait_for_recorder = False
        self.get_logger().info("recorder matched on the control path: the first sample")
        self._last_progress = time.monotonic()
        self._publish_sample()

    @property
    def statistics(self) -> LoopStatistics:
        """Rate, compute time and the counters /diagnostics reports."""
        return self._stats

    @property
    def plant(self) -> Plant:
        """The simulated table (its state is the ground truth)."""
        return self._plant

    @property
    def model(self) -> TableModel:
        """The table model without workpiece (from the parameters)."""
        return self._model

    @property
    def sample_time_s(self) -> float:
        return self._model.sample_time_s

    @property
    def lockstep(self) -> bool:
        return self._timing == "lockstep"

    # -- lockstep -------------------------------------------------------------------------------
    def _on_current_ref(self, msg: bytes, info: dict) -> None:
        if self._current_ref_pin.refused(info):
            return
        try:
            sample = CURRENT_REF.unpack_serialized(msg)
        except LayoutError as err:
            self._stats.count("current_ref_rejected")
            self.get_logger().warning(f"current_ref dropped: {err}", throttle_duration_sec=1.0)
            return
        if self.lockstep:
            if sample.seq != self._plant.k:
                self._stats.count("current_ref_stale")
                return
            self._advance(sample.values)
        elif sample.seq > self._command_seq:
            self._current_ref = sample.values.copy()
            self._command_seq = sample.seq
        else:
            self._stats.count("current_ref_stale")

    def _resend_if_stalled(self) -> None:
        if self._wait_for_recorder:      # nothing sent yet
            return
        if time.monotonic() - self._last_progress >= self._resend_timeout:
            self._stats.count("resent")
            self.resends += 1
            self._publish_sample()

    # -- realtime -------------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        """Lockstep, or realtime after the start-up handshake."""
        return self._running

    def _on_machine_state(self, msg: bytes, info: dict) -> None:
        if self._machine_state_pin.refused(info):
            return
        self._controller_seen = True

    def _start_up(self) -> None:
        """Realtime before the clock runs: the start gate, then the first answers one by one."""
        if not self.start_gate.poll():
            return
        now = time.monotonic()
        if self._held_since is None:      # the gate has just opened: the first sample
            self.get_logger().info("control path matched and the controller runs: sample 0 "
                                   f"is held until answered ({self._start_answers} samples "
                                   "one by one, then the wall clock)")
            self._held_since = now
            self._publish_sample()
            return
        if self._command_seq < self._plant.k:   # the held sample is not answered yet
            if now - self._held_since >= self._start_resend_s:
                self._stats.count("start_resent")
                self._held_since = now
                self._publish_sample()
            return
        self._answered += 1
        if self._answered >= self._start_answers:
            self._running = True
            self._stats.count("started")
            self.get_logger().info(f"{self._answered} samples answered one by one: the table's "
                                   "clock starts")
        self._held_since = now
        self._advance(self._current_ref)  # integrates with the answer, sends the next sample

    def tick(self, deadline: float) -> None:
        """One realtime period (called by the ControlLoop's pacing)."""
        if not self._running:
            self._start_up()
            self._last_deadline = None
            return
        previous, self._last_deadline = self._last_deadline, deadline
        if previous is not None:          # the pacing skips whole missed periods: overruns
            skipped = round((deadline - previous) / self.sample_time_s) - 1
            if skipped > 0:
                self._stats.count("overruns", skipped)
        late = time.monotonic() - deadline
        self._lateness[self._ticks % _LATENESS_KEPT] = late
        self._ticks += 1
        if late > 0.5 * self.sample_time_s:
            self._stats.count("late_samples")
        if self._command_seq < self._plant.k - 1:
            self._stats.count("command_missing")
        self._advance(self._current_ref)

    def reset_lateness(self) -> None:
        """Forget the sample instants so far (a benchmark's warm-up)."""
        self._ticks = 0

    def lateness_us(self) -> dict:
        """Realtime: how late the sample instants came after their deadlines (us; p50, p99,
        max over the last ticks; periods the pacing skipped are not in it)."""
        n = min(self._ticks, _LATENESS_KEPT)
        if n == 0:
            return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
        window = self._lateness[:n] * 1e6
        p50, p99 = np.percentile(window, [50, 99])
        return {"p50": float(p50), "p99": float(p99), "max": float(window.max()), "n": n}

    # -- common ---------------------------------------------------------------------------------
    def _advance(self, current_ref: np.ndarray) -> None:
        t0 = time.perf_counter()
        self._plant.step(current_ref, self._f_dist)
        self._stats.record_compute(time.perf_counter() - t0)
        self._last_progress = time.monotonic()
        self._publish_sample()

    def _publish_sample(self) -> None:
        plant = self._plant
        k, t = plant.k, plant.t
        wall = time.time()
        self._gaps_pub.publish(GAPS.serialize(plant.sample(), k, t, wall))
        if k and k % _SUBSCRIBER_CHECK == 0:  # ground truth is for analysis: none unless wanted
            self._truth_wanted = self._truth_pub.get_subscription_count() > 0
        if self._truth_wanted and k % self._truth_decimation == 0:
            truth = np.concatenate((plant.q, plant.dq, plant.coil_current))
            self._truth_pub.publish(TRUTH.serialize(truth, k, t, wall))
        if self._clock_pub is not None and k % self._clock_every == 0:
            msg = ClockMsg()
            msg.clock.sec = int(t)
            msg.clock.nanosec = round((t - int(t)) * 1e9)
            self._clock_pub.publish(msg)

    def _on_disturbance(self, msg: bytes) -> None:
        try:
            force = DISTURBANCE.unpack_serialized(msg).values
            over = np.flatnonzero(np.abs(force) > self._max_disturbance)
            if over.size:
                j = int(over[0])
                raise ValueError(f"{DISTURBANCE.names[j]} = {force[j]:.4g} beyond "
                                 f"max_disturbance_fraction x the force limit "
                                 f"({self._max_disturbance[j]:.4g})")
        except (LayoutError, ValueError) as err:
            self._stats.count("disturbance_rejected")
            self.get_logger().warning(f"disturbance dropped: {err}", throttle_duration_sec=1.0)
            return
        self._f_dist = force.copy()
        self.input_log.append((self._plant.k, "disturbance", self._f_dist))

    def _on_workpiece(self, msg: bytes) -> None:
        """A workpiece is put on (or taken off) the simulated table."""
        try:
            w = WORKPIECE.unpack_serialized(msg).values
            model = self._model if w[0] == 0.0 else self._model.with_payload(w[0], w[1:4], w[4:7])
        except (LayoutError, ValueError) as err:
            self._stats.count("workpiece_rejected")
            self.get_logger().warning(f"workpiece dropped: {err}")
            return
        self._plant.set_model(model)
        self.input_log.append((self._plant.k, "workpiece", model))
        self.get_logger().info(f"workpiece on the table: {w[0]:.0f} kg")

    def _accept_parameters(self, parameters) -> None:
        for p in parameters:
            if p.name == "truth_decimation":
                self._truth_decimation = int(p.value)


def holding_currents(model: TableModel) -> np.ndarray:
    """Coil currents (10,) (A) that hold the rotor at rest at the operating point: the holding
    force (8) allocated by J_BAF (3) and the inverse of the force law at the operating gaps."""
    current, _ = fl.current_for_force_increment(model.J_BAF @ holding_force_q(model),
                                                model.d_op_m, model.a, model.h0, model.k1,
                                                model.k2)
    return np.clip(current, -model.current_limit_a, model.current_limit_a)


def attach(loop, node: PlantSimNode) -> None:
    """Give a realtime plant its wall-clock pacing in ``loop``."""
    if not node.lockstep:
        loop.set_periodic(node.sample_time_s, node.tick)


def main(args=None) -> int:
    return run_node(PlantSimNode, args, on_loop=attach)


if __name__ == "__main__":
    raise SystemExit(main())
