"""``plant_sim`` node: coil current references (and disturbance forces) in, gap signals out.

A thin adapter over :class:`amb_plant_sim.plant.Plant`, in one of two timing modes:

- ``lockstep``: sample k is published, and the plant integrates [t_k, t_k+1] only when the current
  references for sample k have arrived (the plant model holds the one sample of computation
  delay).  It publishes ``/clock``; the other nodes run on sim time.  If no answer comes for
  ``resend_timeout_s`` of wall time (start-up, a lost message) sample k is published again;
  the nodes answer a repeated sample with their cached output, so nothing is integrated twice.
- ``realtime``: paced by the wall clock at T_S; at each instant the newest current references
  that arrived are queued to act over the period that starts there, and the sample published
  then shows the period that ended there, as in lockstep (the model's one sample of
  computation delay: the answer to sample k, arrived before t_k+1, acts over [t_k+1, t_k+2];
  one that arrives later leaves the answer before it on the coils a period longer).  Until
  2026-12-24 the realtime plant applied the references at once and published the end of the
  period at its start: the graph then ran a sample faster than the model, lockstep and the UDP
  board.  Start-up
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

import amb_kernel
from amb_model import holding_currents
from amb_model.schema import ParamSpec
from amb_plant_sim import parameters as shared
from amb_plant_sim.plant import Plant, PlantOptions
from amb_ros import params
from amb_ros.common import DEFAULT_NAMESPACE, STEADY, Diagnostics, StartGate, run_node
from amb_ros.executor import FastPathGroup
from amb_ros.table_topics import TableTopics, attach

_LATENESS_KEPT = 100_000  # realtime sample instants kept for the lateness percentiles (50 s)
NODE_PARAMETERS = (
    shared.TIMING_MODE,
    shared.CLOCK_PERIOD,
    shared.RESEND_TIMEOUT,
    shared.TRUTH_DECIMATION,
    shared.INITIAL_STATE,
    shared.SEED,
    ParamSpec("wait_for_recorder", "bool", "", "lockstep: hold the first sample until one more "
              "subscriber than the graph's own (a recorder) is matched on every control-path "
              "topic, so that the recording starts at sample 0 (amb run --record sets it)",
              default=False),
    shared.START_ANSWERS,
    shared.START_RESEND,
    shared.MAX_DISTURBANCE_FRACTION,
    ParamSpec("sensor_noise", "bool", "", "the table config's sensor noise and quantisation "
              "on S1..S6; false: neither, for frequency responses of couplings far below the "
              "noise (as `amb sim` without noise and the offline matrix figures)", default=True),
)


class PlantSimNode(params.RefusalsLogged, TableTopics, Node):
    """The simulated table: what the real table's power amplifiers and sensors would be."""

    def __init__(self, fast_path: bool = True, **kwargs):
        kwargs.setdefault("namespace", DEFAULT_NAMESPACE)
        super().__init__("plant_sim", **kwargs)
        self._model = params.declare_table(self)
        values = params.declare(self, NODE_PARAMETERS)
        shared.check_choices(values, NODE_PARAMETERS)
        self._timing = values["timing_mode"]
        lockstep = self._timing == "lockstep"
        options = PlantOptions(seed=int(values["seed"]),
                               **({} if values["sensor_noise"] else
                                  {"noise_std_m": 0.0, "quantisation_m": 0.0}))
        self._plant = Plant(self._model, options)
        self.get_logger().info(amb_kernel.status())   # C kernel or numpy for the plant's step
        self._plant.reset(landed=values["initial_state"] == "landed")
        self._init_table_topics(values)
        levitating = values["initial_state"] == "levitating"
        self._current_ref = holding_currents(self._model) if levitating else np.zeros(10)
        self._running = lockstep          # realtime: after the start-up handshake
        self._start_answers = int(values["start_answers"])
        self._answered = 0                # realtime start-up: samples answered one by one
        self._held_since = None           # ... when the held sample was last sent
        self._f_dist = np.zeros(5)
        # realtime: how late each sample instant came after its deadline (s), the last ones
        self._lateness = np.zeros(_LATENESS_KEPT)
        self._ticks = 0

        group = FastPathGroup() if fast_path else None
        self._create_table_outputs(self.create_publisher, truth=True)
        self._subscribe_table_inputs(group, simulator_inputs=True)
        if lockstep:
            self.create_timer(self._resend_timeout, self._resend_if_stalled, clock=STEADY)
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
    def plant(self) -> Plant:
        """The simulated table (its state is the ground truth)."""
        return self._plant

    @property
    def lockstep(self) -> bool:
        return self._timing == "lockstep"

    # -- lockstep -------------------------------------------------------------------------------
    def _on_current_ref(self, msg: bytes, info: dict) -> None:
        sample = self._current_ref_sample(msg, info)
        if sample is None:
            return
        if self.lockstep:
            if sample.seq != self._plant.k:
                self._stats.count("current_ref_stale")
                return
            self._advance(sample.values, sample.seq)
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
        self._advance(self._current_ref, self._command_seq)  # with the answer; the next sample

    def tick(self, deadline: float) -> None:
        """One realtime period (called by the ControlLoop's pacing)."""
        if not self._running:
            self._start_up()
            self._last_deadline = None
            return
        self._lateness[self._ticks % _LATENESS_KEPT] = self._count_period(deadline)
        self._ticks += 1
        if self._command_seq < self._plant.k:   # no answer to the newest sample yet
            self._stats.count("command_missing")
        self._advance(self._current_ref, self._command_seq)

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
    def _advance(self, current_ref: np.ndarray, seq: int) -> None:
        """One period with `current_ref`, the answer to sample `seq`, queued: it acts d =
        command delay samples later; the plant says which acted (`Plant.applied_seq`, in
        plant_sim/currents)."""
        t0 = time.perf_counter()
        self._plant.step(current_ref, self._f_dist, seq)
        self._stats.record_compute(time.perf_counter() - t0)
        self._last_progress = time.monotonic()
        self._publish_sample()

    def _publish_sample(self) -> None:
        plant = self._plant
        self._publish_table_sample(plant.sample(), plant.k, plant.t, plant,
                                   plant.coil_current, plant.applied_seq)

    def _on_disturbance(self, msg: bytes) -> None:
        force = self._disturbance_force(msg)
        if force is None:
            return
        self._f_dist = force
        self.input_log.append((self._plant.k, "disturbance", self._f_dist))

    def _on_workpiece(self, msg: bytes) -> None:
        """A workpiece is put on (or taken off) the simulated table."""
        model = self._workpiece_model(msg)
        if model is None:
            return
        self._plant.set_model(model)
        self.input_log.append((self._plant.k, "workpiece", model))
        self.get_logger().info(f"workpiece on the table: {model.payload_mass_kg:.0f} kg")


def main(args=None) -> int:
    return run_node(PlantSimNode, args, on_loop=attach)


if __name__ == "__main__":
    raise SystemExit(main())
