"""``controller`` node: q in, generalised force command out; mode and T_sigma live.

A thin adapter over :class:`amb_controller.composition.ControllerSide` (the controller, the
operating supervisor with lift-off, ready, landing and faults, the vibration monitor), the same
composition every offline loop runs.  Parameters are validated in the
on-set callback (a refused value changes nothing and the caller gets the reason); an accepted
set becomes a new frozen :class:`ControllerSettings` snapshot that the control loop picks up at
the start of the next sample, so every sample works from one consistent set of parameters.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

import amb_kernel
from amb_controller.composition import INITIAL_STATES, ControllerSide, ExcitationError
from amb_controller.design_solver import (
    DesignSolver,
    retune_niceness,
    worker_low_priority,
)
from amb_controller.harmonic import (
    HARMONIC_PARAMETERS,
    HarmonicSettings,
    SpindleError,
    plan_tuning,
)
from amb_controller.parameters import (
    CONTROLLER_PARAMETERS,
    MODES,
    T_SIGMA,
    ControllerSettings,
    default_t_sigma_s,
    t_sigma_min_q_s,
    t_sigma_text,
)
from amb_controller.records import FaultRecorder
from amb_controller.supervisor import (
    SUPERVISOR_PARAMETERS,
    MachineState,
    SupervisorSettings,
)
from amb_controller.trajectory import SetpointError
from amb_controller.vibration import ZONES
from amb_controller.workpiece import payload_cog_m, payload_inertia_kgm2
from amb_model import TableModel
from amb_model.schema import ParamSpec
from amb_msgs_py import (
    ACTUATORS,
    COIL_FAULT_CODES,
    COIL_HEALTH,
    COMMAND,
    DOF,
    EXCITATION,
    FORCE,
    MACHINE_STATE,
    MACHINE_STATES,
    POSITION,
    REFERENCE,
    SENSOR_HEALTH,
    SENSORS,
    SPINDLE,
    STATE,
    VIBRATION,
    WORKPIECE,
    Arrival,
    LayoutError,
)
from amb_ros import params
from amb_ros.common import (
    CONTROL_PUBLISHER_QOS,
    CONTROL_QOS,
    DEFAULT_NAMESPACE,
    LATCHED_QOS,
    MONITOR_QOS,
    STEADY,
    DeferredWork,
    Diagnostics,
    LoopStatistics,
    PublisherPin,
    StreamWatch,
    flush_subnormals,
    run_node,
)
from amb_ros.executor import FastPathGroup

NODE_PARAMETERS = (
    ParamSpec("state_decimation", "integer", "samples", "publish ~/state every N samples",
              default=10, min=1, max=10000, read_only=False),
    ParamSpec("vibration_decimation", "integer", "samples", "publish controller/vibration every "
              "N samples", default=20, min=1, max=10000, read_only=False),
    ParamSpec("reference_shaping", "bool", "", "shape controller/reference with the CNC "
              "trajectory generator (rate and acceleration limits, v_ref and i_ref pre-steering); "
              "false: the reference acts as given, a step is a step (the paper's experiments, "
              "frequency-response measurements)", default=True, read_only=False),
    ParamSpec("workpiece_estimation", "bool", "", "estimate the workpiece's mass and centre of "
              "gravity (x, y) from the holding force while ready and take it as the model "
              "(mass scaling, decoupling mass matrix (32)) when it differs from the announced one "
              "by more than 1 % of the rated payload or 2 mm; published on "
              "controller/workpiece_estimate", default=False, read_only=False),
    ParamSpec("commissioning", "bool", "", "accept controller/excitation: generalised force "
              "offsets added to the output while the table levitates (`amb commission`); "
              "false: every excitation is refused", default=False, read_only=False),
    ParamSpec("max_excitation_fraction", "double", "1", "controller/excitation is refused "
              "where a component exceeds this share of the table's force limit in that DOF",
              default=0.2, min=0.001, max=0.5),
    ParamSpec("vibration_window_s", "double", "s", "sliding window of the vibration RMS and peak",
              default=0.2, min=0.001, max=60.0),
    ParamSpec("initial_state", "string", "", "levitating: start levitating at the operating "
              "point (the plant simulator started levitating); landed: wait for ~/levitate",
              default="levitating", choices=("levitating", "landed")),
    ParamSpec("max_missed_samples", "integer", "samples", "position samples missing in a row "
              "before the sensors are no longer trusted (fault, actuators' landing currents)",
              default=4, min=1, max=10000),
    ParamSpec("degraded_ready_zone", "string", "", "running on less than the table has (a "
              "sensor left out), the worst vibration zone in which the table may be ready for "
              "machining; beyond it the table is held at levitating",
              default="A", choices=("A", "B", "C", "D")),
    ParamSpec("position_silence_s", "double", "s", "realtime only: no position sample for this "
              "long (wall clock) and the sensors count as silent: fault, actuators' landing currents (lockstep counts samples "
              "only: a stalled node stops simulated time)", default=0.03, min=0.001, max=1.0),
    ParamSpec("record_dir", "string", "", "directory of the pre-fault buffers and the event log "
              "(events.jsonl)", default="amb_records"),
    ParamSpec("pre_fault_s", "double", "s", "length of the pre-fault buffer", default=2.0,
              min=0.01, max=60.0),
    ParamSpec("workpiece.mass_kg", "double", "kg", "mass of the workpiece on the table (0: none); "
              "updates the mass scaling and the decoupling mass matrix (32) live",
              default=0.0, min=0.0, max=1e5, read_only=False),
    ParamSpec("workpiece.cog_m", "double_array", "m", "workpiece centre of gravity relative to B "
              "(x, y, z)", default=[0.0, 0.0, 0.0], min=-5.0, max=5.0, read_only=False),
    ParamSpec("workpiece.inertia_kgm2", "double_array", "kg m^2", "workpiece J_x, J_y, J_xy about "
              "its own centre of gravity", default=[0.0, 0.0, 0.0], read_only=False),
)
_RECORD_COLUMNS = (("seq", "t_s") + tuple(f"q_{n}" for n in DOF) + tuple(f"ref_{n}" for n in DOF)
                   + tuple(f"F_{n}" for n in FORCE) + ("state",))
_COMMANDS = ("levitate", "land", "emergency_land", "reset_fault")
_STATE_INDEX = {MachineState(name): index for index, name in enumerate(MACHINE_STATES)}


class ControllerNode(params.RefusalsLogged, Node):
    """The 5-DOF controller of the paper's section 3, with the operating supervisor."""

    def __init__(self, fast_path: bool = True, **kwargs):
        kwargs.setdefault("namespace", DEFAULT_NAMESPACE)
        super().__init__("controller", **kwargs)
        self._table = params.declare_table(self)
        self._candidate_cache: tuple | None = None   # (workpiece values, model): `_candidate_model`
        # the descriptor shows the real lower bounds of T_sigma on this table (per DOF; the
        # range is the smallest, ControllerSettings.validated checks each DOF's own), and the
        # default for its command delay (`default_t_sigma_s`)
        t_min = t_sigma_min_q_s(self._table)
        bounds = ", ".join(f"{t * 1e3:.2f}" for t in t_min)
        delay = self._table.command_delay_samples
        default = default_t_sigma_s(self._table)
        t_sigma_spec = next(spec for spec in CONTROLLER_PARAMETERS if spec.name == T_SIGMA)
        t_sigma_spec = dataclasses.replace(
            t_sigma_spec, min=float(t_min.min()), default=list(default),
            description=f"{t_sigma_spec.description} (this table: {bounds} ms; the default at "
                        f"a command delay of {delay}: {t_sigma_text(default).strip()})")
        specs = tuple(t_sigma_spec if spec.name == T_SIGMA else spec
                      for spec in CONTROLLER_PARAMETERS + NODE_PARAMETERS)
        values = params.declare(self, specs)
        supervision = params.declare(self, SUPERVISOR_PARAMETERS)
        harmonic = params.declare(self, HARMONIC_PARAMETERS)
        if values["initial_state"] not in INITIAL_STATES:
            raise ValueError(f"initial_state: expected one of {', '.join(INITIAL_STATES)}, "
                             f"got {values['initial_state']!r}")
        model = self._with_workpiece(values)
        realtime = not self.get_parameter("use_sim_time").value
        # realtime: the observer designs of new settings solved in a process of their own
        self._designs = DesignSolver() if realtime else None
        # realtime: a state change's log lines and event records after the sample, not in it,
        # and the build-ahead of a workpiece given after the parameter callback
        self._deferred = DeferredWork(self, realtime=realtime)
        self._side = ControllerSide(
            model, ControllerSettings.from_parameters(values),
            SupervisorSettings(**{k.split(".", 1)[1]: v for k, v in supervision.items()}),
            initial_state=values["initial_state"],
            reference_shaping=bool(values["reference_shaping"]),
            vibration_window_s=values["vibration_window_s"],
            max_missed_samples=int(values["max_missed_samples"]),
            degraded_ready_zone=values["degraded_ready_zone"],
            harmonic_settings=HarmonicSettings.from_parameters(harmonic),
            # realtime: no sample may wait for a retune (tens to hundreds of ms)
            harmonic_deferred=realtime,
            workpiece_estimation=bool(values["workpiece_estimation"]),
            commissioning=bool(values["commissioning"]),
            max_excitation_fraction=float(values["max_excitation_fraction"]),
            design_solver=self._designs, defer=self._deferred.call)
        self._state_decimation = int(values["state_decimation"])
        self._vibration_decimation = int(values["vibration_decimation"])
        self._recorder = FaultRecorder(values["record_dir"], model.sample_time_s,
                                       values["pre_fault_s"], _RECORD_COLUMNS)
        self._stats = LoopStatistics()
        self._design_errors_logged = 0
        self._last_command = None
        self._command_payload = np.zeros(COMMAND.size)
        self._record_row = np.zeros(len(_RECORD_COLUMNS))

        group = FastPathGroup() if fast_path else None
        self._command_pub = self.create_publisher(Float64MultiArray, "controller/command",
                                                  CONTROL_PUBLISHER_QOS)
        self._state_pub = self.create_publisher(Float64MultiArray, "~/state", MONITOR_QOS)
        self._machine_pub = self.create_publisher(Float64MultiArray, "controller/machine_state",
                                                  LATCHED_QOS)
        self._vibration_pub = self.create_publisher(Float64MultiArray, "controller/vibration",
                                                    MONITOR_QOS)
        self._estimate_pub = self.create_publisher(Float64MultiArray,
                                                   "controller/workpiece_estimate", LATCHED_QOS)
        self._estimates_published = 0
        self.create_subscription(Float64MultiArray, "sensors/position", self._on_position,
                                 CONTROL_QOS, callback_group=group, raw=True)
        self.create_subscription(Float64MultiArray, "controller/reference", self._on_reference,
                                 CONTROL_QOS, callback_group=group, raw=True)
        # the sensors' fault isolation: an unobservable pose is not trusted (fault, landing);
        # on the fast path, so that it is taken with the position sample it came with
        self.create_subscription(Float64MultiArray, "sensors/health", self._on_sensor_health,
                                 LATCHED_QOS, callback_group=group, raw=True)
        self.create_subscription(Float64MultiArray, "controller/spindle", self._on_spindle,
                                 CONTROL_QOS, callback_group=group, raw=True)
        # commissioning: on the fast path, taken at the sample after it arrived
        self.create_subscription(Float64MultiArray, "controller/excitation", self._on_excitation,
                                 CONTROL_QOS, callback_group=group, raw=True)
        # the actuators' coil-fault detection: allocate as they do; land (controlled) when the
        # other pairs cannot hold the table
        self.create_subscription(Float64MultiArray, "actuators/health", self._on_coil_health,
                                 LATCHED_QOS, callback_group=group, raw=True)
        self.create_subscription(Float64MultiArray, "controller/workpiece", self._on_workpiece,
                                 LATCHED_QOS, raw=True)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._accept_parameters)
        for mode in MODES:
            self.create_service(Trigger, f"~/set_mode_{mode}",
                                lambda req, resp, m=mode: self._set_mode_service(m, resp))
        for command in _COMMANDS:
            self.create_service(Trigger, f"~/{command}",
                                lambda req, resp, c=command: self._command_service(c, resp))
        self._position_pin = PublisherPin(self, "sensors/position", self._stats,
                                          "position_foreign")
        self._diagnostics = Diagnostics(self, self._stats, self._diagnostic_status)
        # realtime: the sensors' silence on the wall clock; both timings: their process gone
        silence = values["position_silence_s"]
        self._positions = StreamWatch(self, "sensors/position", model.sample_time_s, silence,
                                      self._on_position_silence, self._on_stream_lost)
        self._gaps = StreamWatch(self, "plant_sim/gaps", model.sample_time_s, silence,
                                 lambda due: None, self._on_stream_lost)  # the table's I/O
        # realtime: the harmonic feed-forward's retunes in a worker process (deferred above)
        self._retunes = _Retunes(self._side, self.get_logger())
        if self._side.harmonic.deferred:
            self.create_timer(_RETUNE_POLL_S, self._retunes.poll, clock=STEADY)
        self._publish_machine_state()
        settings = self._side.settings
        self._recorder.event("controller started", state=self._side.state.value,
                             mode=settings.mode, table=model.name)
        self.get_logger().info(
            f"{model.name}: {self._side.state.value}, mode {settings.mode}, "
            f"T_sigma {t_sigma_text(settings.t_sigma_s).strip()}; {amb_kernel.status()}")

    def destroy_node(self) -> None:
        if hasattr(self, "_deferred"):
            self._deferred.run_all()   # nothing logged or recorded is left behind
        self._recorder.flush()  # pre-fault buffers still being written
        if hasattr(self, "_retunes"):
            self._retunes.close()
        if getattr(self, "_designs", None) is not None:
            self._designs.close()
        super().destroy_node()

    @property
    def statistics(self) -> LoopStatistics:
        """Rate, compute time and the counters /diagnostics reports."""
        return self._stats

    @property
    def side(self) -> ControllerSide:
        """The composition this node runs (its `input_log` replays the run offline)."""
        return self._side

    # -- control path ---------------------------------------------------------------------------
    def _on_position(self, msg: bytes, info: dict) -> None:
        if self._position_pin.refused(info):
            return
        try:
            sample = POSITION.unpack_serialized(msg)
        except LayoutError as err:
            self._refuse("position", err)
            return
        t0 = time.perf_counter()
        self._positions.arrived(sample.seq)
        trusted = self._side.trusted
        result = self._side.step(sample.seq, sample.values[:5], sample.values[5:])
        if trusted and not self._side.trusted:
            self._stats.count("sensor_watchdog")
        if result.arrival is Arrival.OUT_OF_ORDER:
            self._stats.count("position_out_of_order")
        if result.arrival is Arrival.REPEATED:  # lockstep re-send: answer again
            if self._last_command is not None:
                self._command_pub.publish(self._last_command)
            return
        if result.command is None:
            if result.output is None:
                self._publish_machine_state()
            return
        payload = self._command_payload   # serialize copies it: one buffer serves every sample
        payload[:5] = result.command
        payload[5] = 1.0 if result.landing_currents else 0.0
        self._last_command = COMMAND.serialize(payload, sample.seq, sample.t_sample,
                                               sample.t_origin_wall)
        self._command_pub.publish(self._last_command)
        self._stats.record_compute(time.perf_counter() - t0)
        out = result.output
        row = self._record_row            # the recorder copies it into its ring
        row[0] = sample.seq
        row[1] = sample.t_sample
        row[2:7] = sample.values[:5]
        row[7:12] = out.q_ref
        row[12:17] = result.command
        row[17] = _STATE_INDEX[out.state]
        self._recorder.append(row)
        if result.changed:
            self._on_events(out, sample, entered_fault=result.entered_fault)
        if len(self._side.workpiece_updates) != self._estimates_published:
            self._publish_workpiece_estimate(sample)
        if sample.seq % self._state_decimation == 0:
            self._publish_state(sample)
        # half a state period later: the two publications (about 100 us each here) not on
        # one sample (at the defaults 10 and 20 they coincided every 20th); the vibration only
        # while someone subscribes (its statistics and publish were 0.12-0.18 ms of a
        # realtime period, a count of the subscriptions costs 1-2 us)
        if ((sample.seq + self._state_decimation // 2) % self._vibration_decimation == 0
                and self._vibration_pub.get_subscription_count()):
            vibration = self._side.vibration.state
            zones = [ZONES.index(z) for z in vibration.zones]
            self._vibration_pub.publish(VIBRATION.serialize(
                np.concatenate((vibration.rms, vibration.peak, zones)), sample.seq,
                sample.t_sample, sample.t_origin_wall))

    def _on_events(self, out, sample, entered_fault: bool) -> None:
        """A state change at this sample: the CNC told at once (machine_state), the pre-fault
        buffer taken at once; the log lines and event records deferred (`DeferredWork`)."""
        seq, t_s = sample.seq, sample.t_sample
        for text in out.events:
            self._deferred.call(lambda text=text: self._log_event(text, seq, t_s))
        if entered_fault:
            self._stats.count("faults")
            reasons = "; ".join(self._side.supervisor.fault_reasons)
            path = self._recorder.dump(reasons, seq)
            self._deferred.call(lambda: self.get_logger().error(
                f"fault ({reasons}): pre-fault buffer written to {path}"))
        self._publish_machine_state()

    def _log_event(self, text: str, seq: int, t_s: float) -> None:
        self.get_logger().info(text)
        self._recorder.event(text, seq=seq, t_s=t_s)

    def _publish_workpiece_estimate(self, sample) -> None:
        """The workpiece estimate the controller took as its model (latched, on change)."""
        self._estimates_published = len(self._side.workpiece_updates)
        model = self._side.pending_model
        base = self._side.estimator.base if self._side.estimator else self._table
        values = np.concatenate(([model.payload_mass_kg], payload_cog_m(base, model),
                                 payload_inertia_kgm2(base, model)))
        self._estimate_pub.publish(WORKPIECE.serialize(values, sample.seq, sample.t_sample,
                                                       sample.t_origin_wall))

    def _on_position_silence(self, due_seq: int) -> None:
        if self._side.trusted:
            last = self._positions.last_seq
            silent_ms = (due_seq - last) * self._side.model.sample_time_s * 1e3
            self._side.distrust(f"sensor watchdog: no position sample for {silent_ms:.1f} ms "
                                f"(realtime) after seq {last}")
            self._fault_between_samples()

    def _on_stream_lost(self, topic: str) -> None:
        before = self._side.state
        self._side.distrust(f"position stream lost: no publisher on {topic} any more")
        if self._side.state is not before:
            self._fault_between_samples()

    def _on_sensor_health(self, msg: bytes) -> None:
        try:
            values = SENSOR_HEALTH.unpack_serialized(msg).values
        except LayoutError as err:
            self._refuse("sensor_health", err)
            return
        side = self._side
        before, degraded, trusted = side.state, dict(side.degraded), side.trusted
        side.sensor_health([name for name, flag in zip(SENSORS, values) if flag],
                           bool(values[SENSOR_HEALTH.index("observable")]),
                           bool(values[SENSOR_HEALTH.index("inconsistent")]))
        if side.trusted != trusted and side.state is not before:
            self._fault_between_samples()
        elif side.degraded != degraded:
            self._publish_machine_state()

    def _on_coil_health(self, msg: bytes) -> None:
        try:
            values = COIL_HEALTH.unpack_serialized(msg).values
        except LayoutError as err:
            self._refuse("coil_health", err)
            return
        codes = [int(v) for v in values[:len(ACTUATORS)]]
        if not any(codes):
            return
        failed = ", ".join(f"{name} {COIL_FAULT_CODES[c] if 0 <= c < 3 else c}"
                           for name, c in zip(ACTUATORS, codes) if c)
        possible = bool(values[COIL_HEALTH.index("levitation_possible")])
        before = self._side.state
        newly = not self._side.failed_pairs
        self._side.set_coil_failures(
            [j for j, c in enumerate(codes) if c],
            None if possible else f"actuators: {failed}: the other pairs cannot hold the table")
        self.get_logger().warning(f"coil pairs left out of the allocation: {failed}")
        if self._side.state is not before:
            self._fault_between_samples("coil_fault")
        elif newly:                               # degraded, in machine_state
            self._publish_machine_state()

    def _fault_between_samples(self, counter: str = "sensor_watchdog") -> None:
        """A fault raised between samples (a watchdog, a failed coil pair): log, count, dump,
        tell the CNC."""
        self._stats.count(counter)
        self._stats.count("faults")
        seq = self._side.sequence.last or 0
        reasons = "; ".join(self._side.supervisor.fault_reasons)
        self._recorder.event(f"fault: {reasons}", seq=seq)
        path = self._recorder.dump(reasons, seq)
        self.get_logger().error(f"fault ({reasons}): pre-fault buffer written to {path}")
        self._publish_machine_state()

    def _publish_state(self, sample) -> None:
        last = self._side.controller.last
        settings = self._side.settings
        values = np.concatenate((last.reference, last.feedback, last.error, last.output,
                                 [float(MODES.index(settings.mode))], settings.t_sigma))
        flush_subnormals(values)  # a decayed reference reads 0, not 1e-322
        self._state_pub.publish(STATE.serialize(values, sample.seq, sample.t_sample,
                                                sample.t_origin_wall))

    def _publish_machine_state(self) -> None:
        side = self._side
        last = side.last
        state = side.state
        ready = bool(last and last.output and last.output.ready) and state is MachineState.READY
        values = np.array([MACHINE_STATES.index(state), ready,
                           bool(last and last.landing_currents) or not side.trusted,
                           state is MachineState.FAULT, bool(side.degraded)], dtype=float)
        seq = side.sequence.last or 0
        self._machine_pub.publish(MACHINE_STATE.serialize(values, seq,
                                                          seq * side.model.sample_time_s,
                                                          time.time()))

    def _on_reference(self, msg: bytes) -> None:
        try:
            self._side.set_target(REFERENCE.unpack_serialized(msg).values)
        except (LayoutError, SetpointError) as err:
            self._refuse("reference", err)

    def _on_spindle(self, msg: bytes) -> None:
        try:
            speed_rpm, teeth = SPINDLE.unpack_serialized(msg).values
            self._side.set_spindle(speed_rpm, teeth)
        except (LayoutError, SpindleError) as err:
            self._refuse("spindle", err)

    def _on_excitation(self, msg: bytes) -> None:
        try:
            sample = EXCITATION.unpack_serialized(msg)
            self._side.set_excitation(sample.values, seq=sample.seq)
        except (LayoutError, ExcitationError) as err:
            self._refuse("excitation", err)

    def _on_workpiece(self, msg: bytes) -> None:
        try:
            w = WORKPIECE.unpack_serialized(msg).values
        except LayoutError as err:
            self._refuse("workpiece", err)
            return
        # all three or none: a refused workpiece changes nothing
        result = self.set_parameters_atomically([
            Parameter("workpiece.mass_kg", value=float(w[0])),
            Parameter("workpiece.cog_m", value=[float(v) for v in w[1:4]]),
            Parameter("workpiece.inertia_kgm2", value=[float(v) for v in w[4:7]])])
        if not result.successful:
            self._refuse("workpiece", ValueError(result.reason))

    def _refuse(self, topic: str, err: Exception) -> None:
        self._stats.count(f"{topic}_rejected")
        self.get_logger().warning(f"{topic} message dropped: {err}",
                                  throttle_duration_sec=1.0)

    # -- parameters and services ----------------------------------------------------------------
    def _with_workpiece(self, values) -> TableModel:
        mass = float(values["workpiece.mass_kg"])
        if mass == 0.0:
            return self._table
        return self._table.with_payload(mass, values["workpiece.cog_m"],
                                        values["workpiece.inertia_kgm2"])

    def _current(self, names, parameters) -> dict:
        values = params.values_of(self.get_parameters(names))
        values.update(params.values_of(parameters))
        return values

    def _candidate(self, parameters: list[Parameter]) -> ControllerSettings:
        """Settings from every controller parameter, with ``parameters`` applied (validated)."""
        values = self._current([s.name for s in CONTROLLER_PARAMETERS], parameters)
        return ControllerSettings.from_parameters(values).validated(self._side.model)

    def _candidate_model(self, parameters: list[Parameter]) -> TableModel:
        """The model with the workpiece of the parameters (validated); the one validated last
        again for the same values (validation and acceptance both ask: built once, in the
        loop's turn)."""
        values = self._current(_WORKPIECE_NAMES, parameters)
        for name in ("workpiece.cog_m", "workpiece.inertia_kgm2"):
            if len(values[name]) != 3:
                raise ValueError(f"{name}: expected 3 values, got {values[name]!r}")
        key = tuple(float(v) for name in _WORKPIECE_NAMES for v in np.ravel(values[name]))
        if self._candidate_cache is not None and self._candidate_cache[0] == key:
            return self._candidate_cache[1]
        limit = self._table.payload_cog_limit_m
        if np.any(np.abs(values["workpiece.cog_m"]) > limit):  # checked with or without mass
            raise ValueError(f"workpiece.cog_m: expected |x|, |y|, |z| within "
                             f"table.payload.cog_limit_m = {limit.tolist()} m, got "
                             f"{list(values['workpiece.cog_m'])}")
        model = self._with_workpiece(values)
        self._candidate_cache = (key, model)
        return model

    def _candidate_harmonic(self, parameters: list[Parameter]) -> HarmonicSettings:
        """The harmonic feed-forward's settings with ``parameters`` applied (validated)."""
        return HarmonicSettings.from_parameters(self._current(sorted(_HARMONIC_NAMES),
                                                              parameters))

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        names = {p.name for p in parameters}
        try:
            if names & _CONTROLLER_NAMES:
                self._candidate(parameters)
            if names & _HARMONIC_NAMES:
                self._candidate_harmonic(parameters)
            if names & set(_WORKPIECE_NAMES):
                model = self._candidate_model(parameters)
                ControllerSettings.from_parameters(self._current(
                    [s.name for s in CONTROLLER_PARAMETERS], [])).validated(model)
        except ValueError as err:
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _accept_parameters(self, parameters: list[Parameter]) -> None:
        names = {p.name for p in parameters}
        for p in parameters:
            if p.name == "state_decimation":
                self._state_decimation = int(p.value)
            elif p.name == "vibration_decimation":
                self._vibration_decimation = int(p.value)
            elif p.name == "reference_shaping":
                self._side.set_reference_shaping(bool(p.value))
            elif p.name == "workpiece_estimation":
                self._side.set_workpiece_estimation(bool(p.value))
            elif p.name == "commissioning":
                self._side.set_commissioning(bool(p.value))
        if names & set(_WORKPIECE_NAMES):
            self._side.set_model(self._candidate_model(parameters))
        if names & _CONTROLLER_NAMES:
            self._side.apply(self._candidate(parameters))
        if names & _HARMONIC_NAMES:
            self._side.apply_harmonic(self._candidate_harmonic(parameters))
        values = params.values_of(parameters)  # plain JSON values, not array('d', ...)
        text = ", ".join(f"{name}={value}" for name, value in values.items())
        # here, not in the deferred work: deferred from this callback, the status line of
        # tests/test_realtime_run.py came 2-4 s late after a change in 4 of 6 runs: one more
        # timer for the loop's turns, whose idle time its poll then used up before any timer
        # ran (ControlLoop._service_slow has run the timers first since)
        self.get_logger().info(f"parameters accepted: {text}")
        self._recorder.event("parameters set", parameters=values)

    def _parameter_refused(self, parameter_list, reason: str) -> None:
        super()._parameter_refused(parameter_list, reason)
        if hasattr(self, "_recorder"):  # (not while the constructor declares)
            self._recorder.event("parameters refused", reason=reason,
                                 parameters=params.values_of(parameter_list))

    def _set_mode_service(self, mode: str, response: Trigger.Response) -> Trigger.Response:
        before = self._side.pending_settings.mode
        result = self.set_parameters([Parameter("mode", value=mode)])[0]
        response.success = result.successful
        response.message = (f"mode {before} -> {mode} (bumpless handover at the next sample)"
                            if result.successful else f"mode stays {before}: {result.reason}")
        return response

    def _command_service(self, command: str, response: Trigger.Response) -> Trigger.Response:
        accepted, message = self._side.request(command)
        response.success, response.message = accepted, message
        self._recorder.event(f"request {command}", accepted=accepted, answer=message,
                             seq=self._side.next_seq)
        self._publish_machine_state()
        return response

    def _report_design_errors(self) -> str:
        """Designs the solver process could not solve, logged once each (from then on a switch
        solves what it needs in its own sample, `ControllerSide._designs_ready`); their count."""
        errors = [] if self._designs is None else self._designs.errors
        for text in errors[self._design_errors_logged:]:
            self._deferred.call(lambda text=text: self._log_design_error(text))
        self._design_errors_logged = len(errors)
        return str(len(errors))

    def _log_design_error(self, text: str) -> None:
        self.get_logger().error(f"observer design failed in the solver process: {text}; "
                                "switches now solve their designs in the sample that takes them")
        self._recorder.event("observer design failed", error=text)

    def _diagnostic_status(self):
        side = self._side
        sup, settings, monitor = side.supervisor, side.settings, side.sequence
        extra = [("mode", settings.mode),
                 ("machine_state", sup.state.value),
                 ("t_sigma_ms", " ".join(
                     f"{t * 1e3:.2f}" for t in settings.t_sigma_s)),
                 ("position_missed", str(monitor.missed)),
                 ("position_repeated", str(monitor.repeated)),
                 ("degraded", "; ".join(side.degraded.values())),
                 ("design_errors", self._report_design_errors())]
        if sup.state is MachineState.FAULT:
            return (DiagnosticStatus.ERROR, "fault: " + "; ".join(sup.fault_reasons), extra)
        if side.degraded:
            blocked = f" ({sup.ready_blocked})" if sup.ready_blocked else ""
            return (DiagnosticStatus.WARN, f"{sup.state.value}, {settings.mode}, degraded: "
                    + "; ".join(side.degraded.values()) + blocked, extra)
        return DiagnosticStatus.OK, f"{sup.state.value}, {settings.mode}", extra


#: how often a realtime controller looks for a finished retune of the harmonic feed-forward (s)
_RETUNE_POLL_S = 0.01
class _Retunes:
    """A realtime controller's harmonic retunes (`plan_tuning` of `harmonic.pending`) in one
    worker process 20 niceness steps below the node (`retune_niceness`), started on the first
    one: a retune takes tens to hundreds of ms, which no sample may wait for. The result is
    installed between two samples (`ControllerSide.install_harmonic`, logged at the next sample
    for the replay); a request that a newer one replaced meanwhile is dropped, and the newer
    one is computed next."""

    def __init__(self, side: ControllerSide, logger):
        self._side, self._logger = side, logger
        self._pool: ProcessPoolExecutor | None = None
        self._starter: threading.Thread | None = None
        self._future = None
        self._asked = None

    def poll(self) -> None:
        if self._starter is not None:
            if self._starter.is_alive():
                return
            self._starter = None
        side = self._side
        pending = side.harmonic.pending
        if self._asked is not None:
            if self._future is None or not self._future.done():
                if self._future is None:       # the start failed (logged by the thread)
                    self.close()
                return
            future, asked = self._future, self._asked
            self._future = self._asked = None
            try:
                tuning = future.result()
            except Exception as err:  # noqa: BLE001 - a lost worker: log, ask again
                self._logger.error(f"harmonic retune failed: {err!r}")
                self.close()
                return
            if pending is asked:
                side.install_harmonic(tuning)
                return
        if pending is not None:
            self._asked = pending
            if self._pool is None:
                # The worker's interpreter imports for a second before its initializer runs,
                # and the fork of this process takes milliseconds: both away from the loop, in
                # a thread at the worker's niceness (a Linux niceness is per thread, and a child
                # inherits its creator's; at the node's -20 that second took a core from it).
                niceness = retune_niceness(os.getpriority(os.PRIO_PROCESS, 0))  # this thread's
                self._starter = threading.Thread(target=self._start, args=(pending, niceness),
                                                 name="amb-retunes-start", daemon=True)
                self._starter.start()
            else:
                self._future = self._pool.submit(plan_tuning, *pending)

    def _start(self, pending: tuple, niceness: int) -> None:  # in the starter thread
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
        try:
            self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=worker_low_priority,
                                             initargs=(os.getpid(), niceness))
            self._future = self._pool.submit(plan_tuning, *pending)
        except Exception as err:  # noqa: BLE001 - logged; asked again on the next poll
            self._logger.error(f"harmonic retune worker did not start: {err!r}",
                               throttle_duration_sec=10.0)

    def close(self) -> None:
        """Stop the worker process and wait for it (at most the retune it is computing)."""
        if self._starter is not None:
            self._starter.join()
            self._starter = None
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._future = self._asked = None


_CONTROLLER_NAMES = {spec.name for spec in CONTROLLER_PARAMETERS}
_HARMONIC_NAMES = {spec.name for spec in HARMONIC_PARAMETERS}
_WORKPIECE_NAMES = ["workpiece.mass_kg", "workpiece.cog_m", "workpiece.inertia_kgm2"]



def main(args=None) -> int:
    return run_node(ControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
