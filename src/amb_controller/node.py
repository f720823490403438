"""``controller`` node: q in, generalised force command out; mode and T_sigma live.

A thin adapter over :class:`amb_controller.core.Controller` and the operating
:class:`amb_controller.supervisor.Supervisor` (lift-off, ready, landing, faults).  Parameters are validated in the
on-set callback (a refused value changes nothing and the caller gets the reason); an accepted
set becomes a new frozen :class:`ControllerSettings` snapshot that the control loop picks up at
the start of the next sample, so every sample works from one consistent set of parameters.
"""

from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from amb_model import holding_force_q
from amb_controller.core import Controller
from amb_controller.parameters import CONTROLLER_PARAMETERS, MODES, ControllerSettings
from amb_controller.records import FaultRecorder
from amb_controller.supervisor import (SUPERVISOR_PARAMETERS, MachineState, Supervisor,
                                       SupervisorSettings)
from amb_controller.trajectory import SetpointError
from amb_controller.vibration import ZONES, VibrationMonitor
from amb_model import TableModel
from amb_model.schema import ParamSpec
from amb_msgs_py import (COMMAND, DOF, FORCE, MACHINE_STATE, MACHINE_STATES, POSITION, REFERENCE,
                         STATE, VIBRATION, WORKPIECE, Arrival, LayoutError, SequenceMonitor)
from amb_ros import params
from amb_ros.common import (CONTROL_QOS, DEFAULT_NAMESPACE, LATCHED_QOS, MONITOR_QOS,
                            Diagnostics, LoopStatistics, run_node)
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
    ParamSpec("vibration_window_s", "double", "s", "sliding window of the vibration RMS and peak",
              default=0.2, min=0.001, max=60.0),
    ParamSpec("initial_state", "string", "", "levitating: start levitating at the operating "
              "point (the plant simulator started levitating); landed: wait for ~/levitate",
              default="levitating"),
    ParamSpec("max_missed_samples", "integer", "samples", "position samples missing in a row "
              "before the sensors are no longer trusted (fault, actuators' landing currents)",
              default=4, min=1, max=10000),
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


class ControllerNode(Node):
    """The 5-DOF controller of the paper's section 3, with the operating supervisor."""

    def __init__(self, fast_path: bool = True, **kwargs):
        kwargs.setdefault("namespace", DEFAULT_NAMESPACE)
        super().__init__("controller", **kwargs)
        self._table = params.declare_table(self)
        values = params.declare(self, CONTROLLER_PARAMETERS + NODE_PARAMETERS)
        supervision = params.declare(self, SUPERVISOR_PARAMETERS)
        if values["initial_state"] not in ("levitating", "landed"):
            raise ValueError("initial_state: expected levitating or landed, "
                             f"got {values['initial_state']!r}")
        self._model = self._with_workpiece(values)
        self._settings = ControllerSettings.from_parameters(values).validated(self._model)
        self._pending: ControllerSettings | None = None
        self._pending_model = None
        self._state_decimation = int(values["state_decimation"])
        self._vibration_decimation = int(values["vibration_decimation"])
        self._reference_shaping = bool(values["reference_shaping"])
        self._max_missed = int(values["max_missed_samples"])
        self._controller = Controller(self._model, self._settings)
        self._supervisor = Supervisor(self._model, SupervisorSettings(**{
            k.split(".", 1)[1]: v for k, v in supervision.items()}))
        self._vibration = VibrationMonitor(self._model.sample_time_s,
                                           values["vibration_window_s"], self._model.clearance_q_m)
        self._recorder = FaultRecorder(values["record_dir"], self._model.sample_time_s,
                                       values["pre_fault_s"], _RECORD_COLUMNS)
        if values["initial_state"] == "levitating":
            # In equilibrium at the operating point: the coils hold what the permanent magnets
            # do not (the rotor's cog moment), so the first samples do not let it tilt.
            self._supervisor.assume_levitating()
            self._controller.reset(f_hold_q=holding_force_q(self._model))
        self._cnc_target = np.zeros(5)
        self._saturated = np.zeros(5, bool)
        self._output = None
        self._stats = LoopStatistics()
        self._monitor = SequenceMonitor()
        self._last_command = None
        self._trusted = True

        group = FastPathGroup() if fast_path else None
        self._command_pub = self.create_publisher(Float64MultiArray, "controller/command",
                                                  CONTROL_QOS)
        self._state_pub = self.create_publisher(Float64MultiArray, "~/state", MONITOR_QOS)
        self._machine_pub = self.create_publisher(Float64MultiArray, "controller/machine_state",
                                                  LATCHED_QOS)
        self._vibration_pub = self.create_publisher(Float64MultiArray, "controller/vibration",
                                                    MONITOR_QOS)
        self.create_subscription(Float64MultiArray, "sensors/position", self._on_position,
                                 CONTROL_QOS, callback_group=group, raw=True)
        self.create_subscription(Float64MultiArray, "controller/reference", self._on_reference,
                                 CONTROL_QOS, callback_group=group, raw=True)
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
        self._diagnostics = Diagnostics(self, self._stats, self._diagnostic_status)
        self._publish_machine_state()
        self._recorder.event("controller started", state=self._supervisor.state.value,
                             mode=self._settings.mode, table=self._model.name)
        self.get_logger().info(
            f"{self._model.name}: {self._supervisor.state.value}, mode {self._settings.mode}, "
            f"T_sigma {self._settings.t_sigma_s[2] * 1e3:.2f} ms")

    # -- control path ---------------------------------------------------------------------------
    def _on_position(self, msg: bytes) -> None:
        try:
            sample = POSITION.unpack_serialized(msg)
        except LayoutError as err:
            self._refuse("position", err)
            return
        previous = self._monitor.last
        arrival = self._monitor.check(sample.seq)
        if arrival is Arrival.REPEATED:  # lockstep re-send: answer again, do not integrate twice
            if self._last_command is not None:
                self._command_pub.publish(self._last_command)
            return
        if arrival is Arrival.OUT_OF_ORDER:  # older than one already used: stale
            self._stats.count("position_out_of_order")
            self._distrust(f"sensor watchdog: stale sample {sample.seq} after {previous}")
            return
        if arrival is Arrival.GAP and sample.seq - previous - 1 >= self._max_missed:
            self._distrust(f"sensor watchdog: {sample.seq - previous - 1} position samples "
                           f"missed before seq {sample.seq}")
        t0 = time.perf_counter()
        self._take_pending()
        q, dq = sample.values[:5], sample.values[5:]
        sup = self._supervisor
        before = sup.state
        out = sup.update(q, dq, self._saturated, self._cnc_target)
        if out.controller_reset is not None:
            f_hold, q0 = out.controller_reset
            self._controller.reset(f_hold_q=f_hold, q=q0)
        if out.controller_enabled and not out.use_landing_currents:
            q_ref, v_ref, f_ref = out.q_ref, out.v_ref, out.f_ref
            if not self._reference_shaping and out.state in _AIRBORNE:
                q_ref, v_ref, f_ref = self._cnc_target, None, None  # as given: a step is a step
            force = out.force_scale * self._controller.update(
                q, q_ref, v_ref, f_ref, reference_limit_q=out.reference_limit_q)
            self._saturated = self._controller.last.saturated
        else:
            force = np.zeros(5)
            self._saturated = np.zeros(5, bool)
        self._last_command = COMMAND.serialize(force, sample.seq, sample.t_sample,
                                               sample.t_origin_wall)
        self._command_pub.publish(self._last_command)
        self._stats.record_compute(time.perf_counter() - t0)
        self._output = out
        self._vibration.push(q)
        self._recorder.append(np.concatenate(((sample.seq, sample.t_sample), q, out.q_ref, force,
                                              (MACHINE_STATES.index(out.state),))))
        if out.events or out.state is not before:
            self._on_events(out, sample, entered_fault=out.state is MachineState.FAULT
                            and before is not MachineState.FAULT)
        if sample.seq % self._state_decimation == 0:
            self._publish_state(sample)
        if sample.seq % self._vibration_decimation == 0:
            vibration = self._vibration.state
            zones = [ZONES.index(z) for z in vibration.zones]
            self._vibration_pub.publish(VIBRATION.serialize(
                np.concatenate((vibration.rms, vibration.peak, zones)), sample.seq,
                sample.t_sample, sample.t_origin_wall))

    def _on_events(self, out, sample, entered_fault: bool) -> None:
        for text in out.events:
            self.get_logger().info(text)
            self._recorder.event(text, seq=sample.seq, t_s=sample.t_sample)
        if entered_fault:
            self._stats.count("faults")
            reasons = "; ".join(self._supervisor.fault_reasons)
            path = self._recorder.dump(reasons, sample.seq)
            self.get_logger().error(f"fault ({reasons}): pre-fault buffer written to {path}")
        self._publish_machine_state()

    def _distrust(self, reason: str) -> None:
        """The sensors are not to be trusted: fault, the actuators take over with landing
        currents."""
        if self._trusted:
            self._trusted = False
            self._stats.count("sensor_watchdog")
            self._supervisor.report_fault(reason, estimate_valid=False)

    def _publish_state(self, sample) -> None:
        last = self._controller.last
        mode_code = float(MODES.index(self._settings.mode))
        values = np.concatenate((last.reference, last.feedback, last.error, last.output,
                                 [mode_code], self._settings.t_sigma))
        self._state_pub.publish(STATE.serialize(values, sample.seq, sample.t_sample,
                                                sample.t_origin_wall))

    def _publish_machine_state(self) -> None:
        out = self._output
        sup = self._supervisor
        ready = out is not None and out.ready and sup.state is MachineState.READY
        values = np.array([MACHINE_STATES.index(sup.state), ready,
                           out is not None and out.use_landing_currents,
                           sup.state is MachineState.FAULT], dtype=float)
        seq = self._monitor.last or 0
        self._machine_pub.publish(MACHINE_STATE.serialize(values, seq,
                                                          seq * self._model.sample_time_s,
                                                          time.time()))

    def _on_reference(self, msg: bytes) -> None:
        try:
            target = REFERENCE.unpack_serialized(msg).values
            lo, hi = self._supervisor.cnc_range_q_m
            if np.any(target < lo) or np.any(target > hi):
                raise SetpointError(f"reference outside the accepted range "
                                    f"[{_fmt(lo)}] .. [{_fmt(hi)}] (m, rad): [{_fmt(target)}]")
        except (LayoutError, SetpointError) as err:
            self._refuse("reference", err)
            return
        self._cnc_target = target.copy()

    def _on_workpiece(self, msg: bytes) -> None:
        try:
            w = WORKPIECE.unpack_serialized(msg).values
        except LayoutError as err:
            self._refuse("workpiece", err)
            return
        result = self.set_parameters([
            Parameter("workpiece.mass_kg", value=float(w[0])),
            Parameter("workpiece.cog_m", value=[float(v) for v in w[1:4]]),
            Parameter("workpiece.inertia_kgm2", value=[float(v) for v in w[4:7]])])
        if not all(r.successful for r in result):
            self._refuse("workpiece", ValueError("; ".join(r.reason for r in result if r.reason)))

    def _refuse(self, topic: str, err: Exception) -> None:
        self._stats.count(f"{topic}_rejected")
        self.get_logger().warning(f"{topic} message dropped: {err}",
                                  throttle_duration_sec=1.0)

    def _take_pending(self) -> None:
        """Swap in what the parameter callbacks accepted, between two samples."""
        if self._pending_model is not None:
            model, self._pending_model = self._pending_model, None
            self._model = model
            self._controller.set_model(model)
            self._supervisor.set_model(model)
        if self._pending is not None:
            self._controller.apply(self._pending)
            self._settings, self._pending = self._pending, None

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
        return ControllerSettings.from_parameters(values).validated(self._model)

    def _candidate_model(self, parameters: list[Parameter]) -> TableModel:
        values = self._current(_WORKPIECE_NAMES, parameters)
        for name in ("workpiece.cog_m", "workpiece.inertia_kgm2"):
            if len(values[name]) != 3:
                raise ValueError(f"{name}: expected 3 values, got {values[name]!r}")
        return self._with_workpiece(values)

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        names = {p.name for p in parameters}
        try:
            if names & _CONTROLLER_NAMES:
                self._candidate(parameters)
            if names & set(_WORKPIECE_NAMES):
                model = self._candidate_model(parameters)
                ControllerSettings.from_parameters(self._current(
                    [s.name for s in CONTROLLER_PARAMETERS], [])).validated(model)
        except ValueError as err:
            self._stats.count("parameter_refused")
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
                self._reference_shaping = bool(p.value)
        if names & _CONTROLLER_NAMES:
            self._pending = self._candidate(parameters)
        if names & set(_WORKPIECE_NAMES):
            self._pending_model = self._candidate_model(parameters)
        text = ", ".join(f"{p.name}={p.value}" for p in parameters)
        self.get_logger().info(f"parameters accepted: {text}")
        self._recorder.event("parameters set", parameters=text)

    def _set_mode_service(self, mode: str, response: Trigger.Response) -> Trigger.Response:
        before = (self._pending or self._settings).mode
        result = self.set_parameters([Parameter("mode", value=mode)])[0]
        response.success = result.successful
        response.message = (f"mode {before} -> {mode} (bumpless handover at the next sample)"
                            if result.successful else f"mode stays {before}: {result.reason}")
        return response

    def _command_service(self, command: str, response: Trigger.Response) -> Trigger.Response:
        accepted, message = self._supervisor.request(command)
        response.success, response.message = accepted, message
        self._recorder.event(f"request {command}", accepted=accepted, answer=message)
        if command == "reset_fault" and accepted:
            self._trusted = True
        self._publish_machine_state()
        return response

    def _diagnostic_status(self):
        sup = self._supervisor
        extra = [KeyValue(key="mode", value=self._settings.mode),
                 KeyValue(key="machine_state", value=sup.state.value),
                 KeyValue(key="t_sigma_ms", value=" ".join(
                     f"{t * 1e3:.2f}" for t in self._settings.t_sigma_s)),
                 KeyValue(key="position_missed", value=str(self._monitor.missed)),
                 KeyValue(key="position_repeated", value=str(self._monitor.repeated))]
        if sup.state is MachineState.FAULT:
            return (DiagnosticStatus.ERROR, "fault: " + "; ".join(sup.fault_reasons), extra)
        return DiagnosticStatus.OK, f"{sup.state.value}, {self._settings.mode}", extra


_CONTROLLER_NAMES = {spec.name for spec in CONTROLLER_PARAMETERS}
_AIRBORNE = (MachineState.LEVITATING, MachineState.READY)
_WORKPIECE_NAMES = ["workpiece.mass_kg", "workpiece.cog_m", "workpiece.inertia_kgm2"]


def _fmt(values) -> str:
    return ", ".join(f"{v:.3g}" for v in values)


def main(args=None) -> int:
    return run_node(ControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
