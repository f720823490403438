"""The topics of the node that owns the table's clock: ``plant_sim`` or the hardware node.

Both publish ``plant_sim/gaps`` (every sample), ``plant_sim/truth`` (a simulator's ground truth,
while it has subscribers) and ``/clock`` (lockstep), and take ``actuators/current_ref``,
``plant_sim/disturbance`` and ``plant_sim/workpiece`` (a simulator's inputs) and, in realtime,
the controller's latched ``controller/machine_state`` for their start gate
(:class:`amb_ros.common.StartGate`).  `TableTopics` is what they do alike on them; what differs
(a plant integrated here or a board read through `amb_hardware.interface.Hardware`, the
lifecycle, the start-up handshake) stays in each node.
"""

from __future__ import annotations

import time

import numpy as np
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64MultiArray

from amb_model import TableModel
from amb_msgs_py import (
    CURRENT_REF,
    CURRENTS,
    DISTURBANCE,
    GAPS,
    TRUTH,
    WORKPIECE,
    LayoutError,
)

from .common import (
    CONTROL_PUBLISHER_QOS,
    CONTROL_QOS,
    LATCHED_QOS,
    MONITOR_QOS,
    LoopStatistics,
    PublisherPin,
)
from .executor import LATE_AFTER_PERIODS

__all__ = ["REALTIME_COUNTERS", "TableTopics", "attach"]

_SUBSCRIBER_CHECK = 200  # samples between checks whether plant_sim/truth has subscribers
#: counters a realtime clock owner reports from the start, zero or not
REALTIME_COUNTERS = ("late_samples", "command_missing", "overruns")


class TableTopics:
    """Node mixin: the table's topics as ``plant_sim`` and the hardware node serve them alike.

    The node sets ``self._model`` (its `TableModel`, without workpiece) and ``lockstep`` (an
    attribute or a property), calls `_init_table_topics` with the values of the shared
    parameters (`amb_plant_sim.parameters`), creates its publishers with
    `_create_table_outputs` and its subscriptions with `_subscribe_table_inputs`, and defines
    ``_on_current_ref(msg, info)``, ``_on_disturbance(msg)`` and ``_on_workpiece(msg)`` on the
    helpers below, which unpack and check a message and count and log a refusal.
    """

    def _init_table_topics(self, values: dict) -> None:
        """The state of the shared topics from the shared parameters' ``values``."""
        model = self._model
        self._truth_decimation = int(values["truth_decimation"])
        self._clock_every = max(1, round(values["clock_period_s"] / model.sample_time_s))
        self._resend_timeout = float(values["resend_timeout_s"])
        self._start_resend_s = float(values["start_resend_s"])
        self._max_disturbance = values["max_disturbance_fraction"] * model.force_limit_q
        self._stats = LoopStatistics()
        if not self.lockstep:             # reported from the start, zero or not
            for name in REALTIME_COUNTERS:
                self._stats.count(name, 0)
        self._last_deadline = None        # realtime: the previous tick's deadline (overruns)
        self._command_seq = -1            # realtime: the newest current_ref taken
        self._controller_seen = False     # realtime: the controller's machine_state heard
        self._last_progress = time.monotonic()
        self._truth_wanted = True
        self._gaps_pub = self._truth_pub = self._clock_pub = self._currents_pub = None
        self._currents_payload = np.zeros(CURRENTS.size)   # serialize copies it
        self.resends = 0  # lockstep: samples published again for want of an answer
        #: (k, kind, value) of every input taken, with the sample whose step it acts on first
        self.input_log: list[tuple[int, str, object]] = []

    def _create_table_outputs(self, create_publisher, truth: bool) -> list:
        """``plant_sim/gaps``, ``plant_sim/currents``, ``plant_sim/truth`` if `truth`, ``/clock``
        in lockstep, made by ``create_publisher`` (a node's or a lifecycle node's); returns the publishers made."""
        self._gaps_pub = create_publisher(Float64MultiArray, "plant_sim/gaps",
                                          CONTROL_PUBLISHER_QOS)
        # the amplifiers' measured coil currents: the actuators' coil-fault residual
        self._currents_pub = create_publisher(Float64MultiArray, "plant_sim/currents",
                                              CONTROL_PUBLISHER_QOS)
        made = [self._gaps_pub, self._currents_pub]
        self._truth_pub = self._clock_pub = None
        if truth:
            self._truth_pub = create_publisher(Float64MultiArray, "plant_sim/truth", MONITOR_QOS)
            made.append(self._truth_pub)
        if self.lockstep:
            self._clock_pub = create_publisher(ClockMsg, "/clock", 10)
            made.append(self._clock_pub)
        return made

    def _subscribe_table_inputs(self, group, simulator_inputs: bool) -> None:
        """``actuators/current_ref`` (and ``plant_sim/disturbance``, if `simulator_inputs`) in
        the control path's callback group ``group``, ``plant_sim/workpiece`` (if
        `simulator_inputs`), ``controller/machine_state`` in realtime; the publisher pins of
        current_ref and machine_state; the parameters' post-set callback."""
        self.create_subscription(Float64MultiArray, "actuators/current_ref", self._on_current_ref,
                                 CONTROL_QOS, callback_group=group, raw=True)
        if simulator_inputs:
            self.create_subscription(Float64MultiArray, "plant_sim/disturbance",
                                     self._on_disturbance, CONTROL_QOS, callback_group=group,
                                     raw=True)
            self.create_subscription(Float64MultiArray, "plant_sim/workpiece", self._on_workpiece,
                                     LATCHED_QOS, raw=True)
        if not self.lockstep:
            self.create_subscription(Float64MultiArray, "controller/machine_state",
                                     self._on_machine_state, LATCHED_QOS, raw=True)
        self.add_post_set_parameters_callback(self._accept_parameters)
        self._current_ref_pin = PublisherPin(self, "actuators/current_ref", self._stats,
                                             "current_ref_foreign")
        self._machine_state_pin = PublisherPin(self, "controller/machine_state", self._stats,
                                               "machine_state_foreign")

    # -- what the tests and tools read ----------------------------------------------------------
    @property
    def statistics(self) -> LoopStatistics:
        """Rate, compute time and the counters /diagnostics reports."""
        return self._stats

    @property
    def model(self) -> TableModel:
        """The table model without workpiece (from the parameters)."""
        return self._model

    @property
    def sample_time_s(self) -> float:
        return self._model.sample_time_s

    # -- per sample -----------------------------------------------------------------------------
    def _publish_table_sample(self, gaps_m: np.ndarray, k: int, t: float, plant,
                              currents_a: np.ndarray | None = None, ref_seq: int = -2) -> None:
        """Sample k, taken at t (s): ``plant_sim/currents`` (`currents_a`, the measured coil
        currents, if given; with `ref_seq`, the
        seq of the reference applied over the period before t (-1: none yet, -2: not known); before the
        gaps, so the actuators have them before the command of sample k),
        ``plant_sim/gaps``; the ground truth of ``plant`` (None: a board, no truth) every
        truth_decimation samples while ``plant_sim/truth`` has subscribers; ``/clock`` every
        clock_period_s in lockstep."""
        wall = time.time()
        if currents_a is not None:
            self._publish_currents(currents_a, k, t, ref_seq, wall)
        self._gaps_pub.publish(GAPS.serialize(gaps_m, k, t, wall))
        if plant is not None:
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

    def _publish_currents(self, currents_a: np.ndarray, k: int, t: float, ref_seq: int,
                          wall: float | None = None) -> None:
        """``plant_sim/currents`` of sample k alone: the measured coil currents and the seq of
        the reference they followed (also for a sample whose gaps are not published, so that
        the coil-fault residual follows every period the board reported)."""
        values = self._currents_payload
        values[:-1] = currents_a
        values[-1] = ref_seq
        self._currents_pub.publish(CURRENTS.serialize(values, k, t,
                                                      time.time() if wall is None else wall))

    def _current_ref_sample(self, msg: bytes, info: dict):
        """The `CURRENT_REF` sample of a message, or None: from a publisher the pin refuses, or
        malformed (counted as ``current_ref_rejected`` and logged)."""
        if self._current_ref_pin.refused(info):
            return None
        try:
            return CURRENT_REF.unpack_serialized(msg)
        except LayoutError as err:
            self._stats.count("current_ref_rejected")
            self.get_logger().warning(f"current_ref dropped: {err}", throttle_duration_sec=1.0)
            return None

    def _count_period(self, deadline: float) -> float:
        """Realtime, once a period: the periods the pacing skipped since the previous one
        (``overruns``), a sample instant more than T_S / 2 after its ``deadline``
        (``late_samples``); returns how late it came (s)."""
        previous, self._last_deadline = self._last_deadline, deadline
        if previous is not None:          # the pacing skips whole missed periods: overruns
            skipped = round((deadline - previous) / self.sample_time_s) - 1
            if skipped > 0:
                self._stats.count("overruns", skipped)
        late = time.monotonic() - deadline
        if late > LATE_AFTER_PERIODS * self.sample_time_s:
            self._stats.count("late_samples")
        return late

    # -- inputs ---------------------------------------------------------------------------------
    def _on_machine_state(self, msg: bytes, info: dict) -> None:
        if self._machine_state_pin.refused(info):
            return
        self._controller_seen = True

    def _disturbance_force(self, msg: bytes) -> np.ndarray | None:
        """The disturbance F_q (5,) of a message (a new array), or None: malformed, or a
        component beyond max_disturbance_fraction x the force limit (counted as
        ``disturbance_rejected`` and logged)."""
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
            return None
        return force.copy()

    def _workpiece_model(self, msg: bytes) -> TableModel | None:
        """The table model with the workpiece of a message (mass 0: the table without one), or
        None: malformed or not a workpiece the table may carry (counted as
        ``workpiece_rejected`` and logged)."""
        try:
            w = WORKPIECE.unpack_serialized(msg).values
            return self._model if w[0] == 0.0 else self._model.with_payload(w[0], w[1:4], w[4:7])
        except (LayoutError, ValueError) as err:
            self._stats.count("workpiece_rejected")
            self.get_logger().warning(f"workpiece dropped: {err}")
            return None

    def _accept_parameters(self, parameters) -> None:
        for p in parameters:
            if p.name == "truth_decimation":
                self._truth_decimation = int(p.value)


def attach(loop, node) -> None:
    """Realtime: the node that owns the table's clock gets its period of T_S in ``loop``
    (`ControlLoop.set_periodic`, calling ``node.tick(deadline)``)."""
    if not node.lockstep:
        loop.set_periodic(node.sample_time_s, node.tick)
