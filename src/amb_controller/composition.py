"""The controller side of the loop, composed once (no rclpy): sequence checks, supervisor,
controller, vibration monitor, reference shaping.

`ControllerSide` is what the ``controller`` node runs per position sample and what every offline
loop (`amb_loop`) runs per sample, so the two cannot drift apart. Per sample k (`step`)::

    arrival = sequence check of k        (repeated: answer again; out of order or too many
                                          missed: the sensors are not trusted -> fault)
    take the inputs accepted since k-1   (settings, workpiece model)
    out = supervisor.update(q, dq, saturated[k-1], cnc_target if new)
    controller settings: the given ones levitating / ready, T_sigma >= 5 ms off the operating
                         point (`landing_settings`: lift-off and landings), switched bumplessly
    F   = out.force_scale * controller.update(q, q_ref, v_ref, f_ref)   (if enabled)
          + out.f_feedforward                                           (while landing)
          + harmonic.update(q - q_ref)          (levitating / ready, the spindle turning)
          + f_excitation                        (commissioning, levitating / ready)
    vibration.push(q)

A degraded table (`set_degraded`: a sensor or a coil pair left out) stays or becomes ready only while the
vibration monitor's worst zone is within `degraded_ready_zone`; otherwise the supervisor holds
it at levitating (`Supervisor.ready_blocked`) with the reason.

While commissioning is enabled (`set_commissioning`) and the table levitates, an excitation
(`set_excitation`: a generalised force offset F_q, at most `max_excitation_fraction` of the force
limit per DOF) is added to the output from the sample it names (or the next one, if that one
has passed) for `EXCITATION_HOLD_SAMPLES` samples unless a newer one replaces it: a silent
excitation topic is no excitation. A tool that sends each value a few samples ahead has it act
at exactly its sample although its messages come with a jitter (another process, realtime). It
is what the coils then carry, so the published command includes it (`amb commission` fits on
the command); the input log has it at the sample it acted at.

Inputs that arrive between samples (operator requests, CNC targets, parameter changes) take
effect at the next sample; each is written to `input_log` as ``(seq, kind, value)`` with the
sample at which it took effect (the last `INPUT_LOG_LENGTH`), so a run of the graph can be
replayed offline sample for sample (`replay`).

The saturation input of the supervisor's trip, the same in the graph and offline, is per DOF:
the controller's own force limit (`Controller.last.saturated`), or a coil that carries a
substantial share of the DOF's force (J_BAF) would need more than its current limit at the
estimated gap (`amb_model.force_law.force_increment_range`: the actuators' allocation, checked
here only when a pair force comes within half of its capacity at the operating gap).
"""

from __future__ import annotations

import collections
from typing import NamedTuple

import numpy as np

import amb_kernel
from amb_model import TableModel, holding_force_q
from amb_model.allocation import reduced_allocation
from amb_model.force_law import MIN_GAP_M, force_increment_range
from amb_msgs_py.sequence import Arrival, SequenceMonitor

from .core import Controller
from .harmonic import HarmonicFeedforward, HarmonicSettings, HarmonicTuning
from .parameters import PAPER_T_SIGMA_S, ControllerSettings, default_t_sigma_s
from .supervisor import MachineState, Supervisor, SupervisorOutput, SupervisorSettings
from .trajectory import SetpointError
from .vibration import ZONES, VibrationMonitor
from .workpiece import WorkpieceEstimator, payload_cog_m, payload_inertia_kgm2

__all__ = ["EXCITATION_AHEAD_SAMPLES", "EXCITATION_HOLD_SAMPLES", "INITIAL_STATES", "ControllerSide", "ExcitationError",
           "SampleOutcome"]

INITIAL_STATES = ("levitating", "landed")
_DOF = ("dx", "dy", "dz", "phi_x", "phi_y")
INPUT_LOG_LENGTH = 20_000
_AIRBORNE = (MachineState.LEVITATING, MachineState.READY)
#: DOF (5,) bool of each bit mask 0-31 (`amb_coil_saturated`'s result), read-only
_DOF_MASKS = tuple(np.array([(m >> j) & 1 for j in range(5)], dtype=bool) for m in range(32))
for _mask in _DOF_MASKS:
    _mask.setflags(write=False)
#: an excitation for a sample further ahead than this is refused
EXCITATION_AHEAD_SAMPLES = 100
#: samples an excitation acts for, from the one it names, unless another replaces it
#: (2 ms: in realtime a message a sample late does not drop the excitation for a sample; a
#: commissioning tool that stops publishing stops the excitation within 2 ms)
EXCITATION_HOLD_SAMPLES = 4


class ExcitationError(ValueError):
    """An excitation the controller does not take; the message says why."""


class SampleOutcome(NamedTuple):
    """What one position sample produced.

    command : ndarray (5,) or None
        Generalised force command F_q (N, N m); None for a sample that gets no answer (out of
        order).
    landing_currents : bool
        The actuators must drive their open-loop landing currents (estimate not trusted).
    arrival : Arrival
        How the sample's sequence number arrived.
    output : SupervisorOutput or None
        The supervisor's output of this sample (None if the sample was not processed).
    entered_fault : bool
        This sample took the machine into fault.
    changed : bool
        The machine state changed or the supervisor reported events.
    """

    command: np.ndarray | None
    landing_currents: bool
    arrival: Arrival
    output: SupervisorOutput | None
    entered_fault: bool
    changed: bool


class ControllerSide:
    """Supervisor + controller + vibration monitor, one `step` per position sample.

    Parameters
    ----------
    model : TableModel
        The model with the workpiece the controller knows.
    settings : ControllerSettings, optional
        Validated against `model` here. None: the defaults, with the T_sigma of the model's
        command delay (`default_t_sigma_s`), as the controller node's parameters have them.
    supervisor_settings : SupervisorSettings, optional
    initial_state : {"landed", "levitating"}
        "levitating": in equilibrium at the operating point (the plant starts there): the
        controller is preloaded with the holding force `f_hold_q` (default: the one of `model`).
    reference_shaping : bool
        True: CNC targets go through the supervisor's trajectory generator (pre-steering v_ref,
        f_ref); False: while levitating / ready the target acts as given (a step is a step).
    vibration_window_s : float
        Window of the vibration monitor (s).
    max_missed_samples : int
        Position samples missing in a row before the sensors are no longer trusted.
    sample_time_s : float, optional
        The controller's sample time if not the model's (offline studies only).
    f_hold_q : array_like (5,), optional
        Preload of a levitating start (default: the holding force of `model`).
    trips : bool
        The supervisor's displacement and saturation trips (`Supervisor`; offline studies only
        switch them off).
    degraded_ready_zone : {"A", "B", "C", "D"}
        While degraded, the worst vibration zone (ISO 14839-2 manner, `VibrationMonitor`) in
        which the table may be ready for machining.
    harmonic_deferred : bool
        The feed-forward's retunes are asked for and installed by the owner
        (`install_harmonic`) instead of computed at once (`HarmonicFeedforward`, deferred):
        a realtime node, whose samples must not wait for them.
    harmonic_settings : HarmonicSettings, optional
        The adaptive feed-forward of periodic machining forces (`amb_controller.harmonic`),
        driven by `set_spindle`.
    workpiece_estimation : bool
        Estimate the workpiece from the holding force while ready and take it as the model
        (`set_workpiece_estimation`, `amb_controller.workpiece`).
    commissioning : bool
        Excitations at the output are accepted (`set_excitation`, `set_commissioning`).
    max_excitation_fraction : float
        Largest excitation per DOF as a share of the table's force limit (0, 0.5].
    design_solver : DesignSolver, optional
        Realtime: the observer designs of new settings and of a new workpiece (announced or
        estimated) are solved in its process, and the settings or model taken at the first
        sample after they came (`amb_controller.design_solver`); None (lockstep, offline):
        solved where they are given, taken at the next sample.
    defer : callable, optional
        Where the build-ahead of a model given goes (its f_s and the supervisor's limits,
        0.3-0.6 ms), a callable taking a callable: a realtime node's `DeferredWork.call`, so
        that neither the parameter callback nor the sample that takes the model does it; None:
        done where the model is given.
    """

    def __init__(self, model: TableModel, settings: ControllerSettings | None = None,
                 supervisor_settings: SupervisorSettings | None = None, *,
                 initial_state: str = "landed", reference_shaping: bool = True,
                 vibration_window_s: float = 0.2, max_missed_samples: int = 4,
                 sample_time_s: float | None = None, f_hold_q=None, trips: bool = True,
                 degraded_ready_zone: str = "A",
                 harmonic_settings: HarmonicSettings | None = None,
                 harmonic_deferred: bool = False, workpiece_estimation: bool = False,
                 commissioning: bool = False, max_excitation_fraction: float = 0.2,
                 design_solver=None, defer=None):
        if initial_state not in INITIAL_STATES:
            raise ValueError(f"initial_state: expected one of {', '.join(INITIAL_STATES)}, "
                             f"got {initial_state!r}")
        if degraded_ready_zone not in ZONES:
            raise ValueError(f"degraded_ready_zone: expected one of {', '.join(ZONES)}, got "
                             f"{degraded_ready_zone!r}")
        if not 0.0 < float(max_excitation_fraction) <= 0.5:
            raise ValueError(f"max_excitation_fraction: expected within (0, 0.5], got "
                             f"{max_excitation_fraction!r}")
        if int(max_missed_samples) < 1:
            raise ValueError(f"max_missed_samples: expected >= 1, got {max_missed_samples!r}")
        self.model = model
        self.settings = (settings or ControllerSettings(t_sigma_s=default_t_sigma_s(model))
                         ).validated(model)
        self.controller = Controller(model, self.settings, sample_time_s=sample_time_s)
        self._prepare(self.settings, model, None)   # here, whatever the solver
        #: a `DesignSolver` (realtime: new settings' and models' designs solved in its
        #: process), or None
        self.design_solver = design_solver
        self._defer = defer or (lambda work: work())
        self.supervisor = Supervisor(model, supervisor_settings, trips=trips)
        self.harmonic = HarmonicFeedforward(model, self.settings, harmonic_settings,
                                            deferred=harmonic_deferred)
        self.vibration = VibrationMonitor(model.sample_time_s, vibration_window_s,
                                          model.clearance_q_m)
        self.reference_shaping = bool(reference_shaping)
        self.max_missed_samples = int(max_missed_samples)
        self.sequence = SequenceMonitor()
        self.cnc_target = np.zeros(5)
        self._target_fresh = True   # the supervisor has not seen cnc_target yet
        self.q_ref = np.zeros(5)  # the reference the controller got in the last sample
        self.trusted = True
        self.degraded_ready_zone = degraded_ready_zone
        self.degraded: dict[str, str] = {}   # source ("sensors", ...) -> what it lost
        self.unobservable: str | None = None  # why the sensors cannot give the pose, if so
        # the last INPUT_LOG_LENGTH inputs (bounded: a CNC may stream targets for hours)
        self.input_log: collections.deque = collections.deque(maxlen=INPUT_LOG_LENGTH)
        self.last: SampleOutcome | None = None
        self._saturated = np.zeros(5, bool)
        self._pending_settings: ControllerSettings | None = None
        self._pending_model: TableModel | None = None
        self._announced: TableModel | None = None   # the last model given by `set_model`
        self._landing_cache: tuple | None = None
        self.failed_pairs: tuple[int, ...] = ()   # coil pairs the actuators left out
        self._coil_limits(model)
        # a levitating start is checked against the first sample (`_check_levitating_start`)
        self._levitating_start = initial_state == "levitating"
        self.estimator: WorkpieceEstimator | None = None
        #: the workpiece estimates taken as the model: (seq, PayloadEstimate)
        self.workpiece_updates: list = []
        self.set_workpiece_estimation(workpiece_estimation)
        self.commissioning = bool(commissioning)
        self.max_excitation_fraction = float(max_excitation_fraction)
        self._excitation: tuple[int, np.ndarray] | None = None   # (first seq past it, F_q)
        self._excitation_ahead: dict[int, np.ndarray] = {}         # seq -> F_q, not yet due
        if initial_state == "levitating":
            # In equilibrium at the operating point: the coils hold what the permanent magnets
            # do not (the rotor's cog moment), so the first samples do not let it tilt.
            self.supervisor.assume_levitating()
            self.controller.reset(f_hold_q=holding_force_q(model) if f_hold_q is None
                                  else np.asarray(f_hold_q, dtype=float))

    # -- state -----------------------------------------------------------------------------------
    @property
    def landing_settings(self) -> ControllerSettings:
        """The settings off the operating point (lifting, landing, fault landing, landed): these
        with T_sigma at least the paper's 5 ms on every DOF, taken bumplessly when the table
        leaves levitating / ready and given back when it is there again; the same object as
        `settings` when T_sigma is 5 ms or more everywhere (nothing switches). A short
        T_sigma (the default, `MARGIN_T_SIGMA_S`) is for the operating point; in
        the contacts and bounces of a landing its stiffer loop and faster disturbance estimate
        feed more energy into the bounces (`amb landings` with it throughout: touchdowns up to
        5.6 mm/s, bound 2 mm/s; with this switch 0.7-1.0 mm/s; README "Stability margins per
        axis and decoupling")."""
        cached = self._landing_cache
        if cached is None or cached[0] is not self.settings:
            cached = self._landing_cache = (self.settings,
                                            self._landing_for(self.settings, self.model))
        return cached[1]

    @staticmethod
    def _landing_for(settings: ControllerSettings, model: TableModel) -> ControllerSettings:
        t = np.maximum(settings.t_sigma, PAPER_T_SIGMA_S)
        return (settings if np.array_equal(t, settings.t_sigma) else
                settings.replace(t_sigma_s=tuple(t.tolist())).validated(model))

    def _prepare(self, settings: ControllerSettings, model: TableModel, solver) -> None:
        """The observer designs of `settings` and of their landing settings on `model` solved
        now, where the caller is (construction, a parameter or service callback), not in the
        sample that switches to them (7-11 ms each on the 2-core machines: 14-22 periods);
        with a `solver` (a `DesignSolver`), asked of it (what waits for them is taken once
        they are there, `_designs_ready`)."""
        for wanted in (settings, self._landing_for(settings, model)):
            self.controller.prepare(wanted, model, solver)

    def _prepare_pending(self) -> None:
        """The designs of what the next samples will use (`pending_settings` on
        `pending_model`, and the running settings on a pending model, which the controller
        meets first), and a pending model's f_s and limits (`_build_ahead`): asked for at each
        settings or model given, so that whatever of the two is pending finds them there."""
        model, solver = self.pending_model, self.design_solver
        self._prepare(self.pending_settings, model, solver)
        if model is not self.model:
            self._defer(lambda: self._build_ahead(model))
            if self._pending_settings is not None:
                self._prepare(self.settings, model, solver)

    def _build_ahead(self, model: TableModel) -> None:
        """What the sample that takes `model` would build besides its designs, if it is still
        the one pending: its f_s and the supervisor's limits."""
        if model is self._pending_model:
            self.controller.prepare_model(model, self.pending_settings)
            self.supervisor.prepare_model(model)

    def _designs_ready(self) -> bool:
        """Without a design solver, with one that ended or failed: True (the switch solves what
        is missing). Else whether it has answered every request."""
        solver = self.design_solver
        if solver is None or not solver.alive or solver.errors:
            return True
        solver.poll()
        return not solver.waiting

    @property
    def state(self) -> MachineState:
        return self.supervisor.state

    @property
    def next_seq(self) -> int:
        """The sample at which an input given now takes effect."""
        last = self.sequence.last
        return 0 if last is None else last + 1

    @property
    def pending_model(self) -> TableModel:
        """The model the next sample will use (with the workpiece it assumes)."""
        return self._pending_model or self.model

    @property
    def pending_settings(self) -> ControllerSettings:
        """The settings the next sample will use."""
        return self._pending_settings or self.settings

    def _log(self, kind: str, value) -> None:
        self.input_log.append((self.next_seq, kind, value))

    # -- inputs between samples --------------------------------------------------------------------
    def request(self, command: str) -> tuple[bool, str]:
        """Operator / CNC command (levitate, land, emergency_land, reset_fault)."""
        if command == "levitate" and self.unobservable is not None:
            return False, (f"refused: the pose is unobservable ({self.unobservable}); repair "
                           "the sensor and reset the sensor faults first")
        accepted, message = self.supervisor.request(command)
        if accepted:
            self._log("request", command)
            if command == "reset_fault":
                self.trusted = True
        return accepted, message

    def set_target(self, target) -> None:
        """The CNC's pose target (5,) (m, rad); raises SetpointError outside the accepted range
        (the previous target stays)."""
        target = np.array(target, dtype=float).reshape(-1)
        lo, hi = self.supervisor.cnc_range_q_m
        if target.shape != (5,) or not np.all(np.isfinite(target)):
            raise SetpointError(f"reference: expected 5 finite values, got {target!r}")
        if np.any(target < lo) or np.any(target > hi):
            raise SetpointError(f"reference outside the accepted range [{_fmt(lo)}] .. "
                                f"[{_fmt(hi)}] (m, rad): [{_fmt(target)}]")
        if not np.array_equal(target, self.cnc_target):
            self.cnc_target = target
            self._target_fresh = True
            self._log("target", target.copy())

    def apply(self, settings: ControllerSettings) -> None:
        """New controller settings (validated here), taken bumplessly at the next sample
        (with a `design_solver`: at the first sample after their designs came from it, and
        logged as given then)."""
        self._pending_settings = settings.validated(self.pending_model)
        self._prepare_pending()
        if self.design_solver is None:
            self._log("settings", self._pending_settings)

    def set_model(self, model: TableModel) -> None:
        """The workpiece the controller knows changed, taken bumplessly at the next sample
        (with a `design_solver`: at the first sample after its designs came, logged then)."""
        self.pending_settings.validated(model)
        self._pending_model = self._announced = model
        self._prepare_pending()
        if self.design_solver is None:
            self._log("model", model)

    def set_spindle(self, speed_rpm: float, teeth: int) -> None:
        """The CNC's spindle speed (rpm) and cutting edges per revolution; raises
        `SpindleError` for a value out of range (the previous one stays)."""
        self.harmonic.set_spindle(speed_rpm, teeth)
        self._log("spindle", (float(speed_rpm), int(teeth)))

    def install_harmonic(self, tuning: HarmonicTuning) -> None:
        """A retune computed away from the sample path (`amb_controller.harmonic.plan_tuning`
        of `harmonic.pending`), from the next sample."""
        self.harmonic.install(tuning)
        self._log("harmonic_tuning", tuning)

    def apply_harmonic(self, settings: HarmonicSettings) -> None:
        """New harmonic feed-forward settings (validated here), from the next sample."""
        self.harmonic.apply(settings)
        self._log("harmonic", self.harmonic.settings)
    def set_workpiece_estimation(self, enabled: bool) -> None:
        """Workpiece estimation on or off (from the next block of samples at rest)."""
        if bool(enabled) == (self.estimator is not None):
            return
        self.estimator = WorkpieceEstimator(self.model) if enabled else None
        self._log("workpiece_estimation", bool(enabled))

    def set_commissioning(self, enabled: bool) -> None:
        """Excitations accepted (True) or not; either way a running one ends."""
        self._excitation = None
        self._excitation_ahead.clear()
        if bool(enabled) != self.commissioning:
            self.commissioning = bool(enabled)
            self._log("commissioning", self.commissioning)

    def set_excitation(self, force_q, seq: int | None = None) -> None:
        """A generalised force offset F_q (5,) (N, N m) added to the output from sample `seq`
        (None, or a sample already passed: the next one) for `EXCITATION_HOLD_SAMPLES` samples
        (or until a later one takes over); raises `ExcitationError` with the reason if
        commissioning is off, the table does not levitate, a component exceeds
        `max_excitation_fraction` of the force limit, or `seq` is more than
        `EXCITATION_AHEAD_SAMPLES` ahead (nothing changes then)."""
        force = np.array(force_q, dtype=float).reshape(-1)
        if force.shape != (5,) or not np.all(np.isfinite(force)):
            raise ExcitationError(f"excitation: expected 5 finite values, got {force_q!r}")
        if not self.commissioning:
            raise ExcitationError("excitation refused: commissioning is off (set the "
                                  "controller parameter commissioning to true first)")
        state = self.supervisor.state
        if state not in _AIRBORNE:
            raise ExcitationError(f"excitation refused: the table is {state.value}, not "
                                  "levitating or ready")
        limit = self.max_excitation_fraction * np.asarray(self.model.force_limit_q, dtype=float)
        over = np.abs(force) > limit
        if np.any(over):
            j = int(np.argmax(np.abs(force) / limit))
            raise ExcitationError(
                f"excitation refused: {_DOF[j]} {force[j]:.4g} beyond max_excitation_fraction "
                f"{self.max_excitation_fraction:g} of the force limit ({limit[j]:.4g} "
                f"{'N' if j < 3 else 'N m'})")
        start = self.next_seq if seq is None else max(int(seq), self.next_seq)
        if start > self.next_seq + EXCITATION_AHEAD_SAMPLES:
            raise ExcitationError(f"excitation refused: for sample {start}, more than "
                                  f"{EXCITATION_AHEAD_SAMPLES} samples after the next "
                                  f"({self.next_seq})")
        self._excitation_ahead[start] = force

    def _take_excitation(self, seq: int) -> None:
        """The excitation due at sample `seq` becomes the one that acts (logged at `seq`, the
        sample it acts at: the replay gives it then)."""
        ahead = self._excitation_ahead
        due = [k for k in ahead if k <= seq]
        if not due:
            return
        force = ahead[max(due)]
        for k in due:
            del ahead[k]
        self._excitation = (seq + EXCITATION_HOLD_SAMPLES, force)
        self.input_log.append((seq, "excitation", force.copy()))

    def set_reference_shaping(self, enabled: bool) -> None:
        if bool(enabled) != self.reference_shaping:
            self.reference_shaping = bool(enabled)
            self._log("reference_shaping", self.reference_shaping)

    def set_degraded(self, source: str, reason: str | None) -> None:
        """`source` (``"sensors"``, ...) runs on less than the table has (`reason`), or again on
        all of it (None); taken at the next sample."""
        if reason is None and source not in self.degraded:
            return
        if reason is not None and self.degraded.get(source) == reason:
            return
        if reason is None:
            del self.degraded[source]
        else:
            self.degraded[source] = str(reason)
        self._log("degraded", (source, reason))

    def sensor_health(self, excluded, observable: bool, inconsistent: bool) -> None:
        """What the sensors' fault detection says (`amb_sensors.fault.SensorHealth`, or the
        ``sensors/health`` topic): `excluded` the names of the sensors left out. A pose that is
        no longer observable is a fault with the landing currents; a sensor left out, or a
        residual fault that could not be isolated, degrades the table."""
        names = ", ".join(excluded)
        self.unobservable = None if observable else f"{names} excluded"
        if not observable:
            self.distrust(f"sensors: pose unobservable ({names} excluded)")
        lost = [f"{names} excluded"] if names else []
        if inconsistent:
            lost.append("sensor residual inconsistent, not isolated")
        self.set_degraded("sensors", "; ".join(lost) or None)

    def report_fault(self, reason: str, estimate_valid: bool = False) -> None:
        """A fault detected outside the composition."""
        self._log("fault", (reason, bool(estimate_valid)))
        self.supervisor.report_fault(reason, estimate_valid=estimate_valid)

    def replay(self, kind: str, value) -> None:
        """Apply one `input_log` entry of another run (offline replay of a graph run)."""
        if kind == "request":
            self.request(value)
        elif kind == "target":
            self.set_target(value)
        elif kind == "settings":
            self.apply(value)
        elif kind == "model":
            self.set_model(value)
        elif kind == "reference_shaping":
            self.set_reference_shaping(value)
        elif kind == "workpiece_estimation":
            self.set_workpiece_estimation(value)
        elif kind == "fault":
            self.report_fault(*value)
        elif kind == "degraded":
            self.set_degraded(*value)
        elif kind == "spindle":
            self.set_spindle(*value)
        elif kind == "harmonic":
            self.apply_harmonic(value)
        elif kind == "harmonic_tuning":
            self.install_harmonic(value)
        elif kind == "coil_failures":
            self.set_coil_failures(value)
        elif kind == "commissioning":
            self.set_commissioning(value)
        elif kind == "excitation":
            self.set_excitation(value)
        else:
            raise ValueError(f"replay: unknown input kind {kind!r}")

    def check_silence(self, expected_seq: int) -> bool:
        """The sample clock says sample `expected_seq` is due: if `max_missed_samples` or more
        before it never came, the sensors are no longer trusted. Returns True if this call
        raised the fault."""
        last = self.sequence.last
        missed = expected_seq - (-1 if last is None else last) - 1
        if missed >= self.max_missed_samples and self.trusted:
            self.distrust(f"sensor watchdog: {missed} position samples missing before "
                          f"seq {expected_seq}")
            return True
        return False

    def distrust(self, reason: str) -> None:
        """The position samples can no longer be trusted (silence, a lost stream): fault, and
        the actuators' landing currents from the next sample on."""
        if self.trusted:
            self.trusted = False
            self.report_fault(reason, estimate_valid=False)

    # -- per sample --------------------------------------------------------------------------------
    def step(self, seq: int, q, dq) -> SampleOutcome:
        """Process position sample `seq`: q, dq (5,) (m, rad; m/s, rad/s)."""
        previous = self.sequence.last
        arrival = self.sequence.check(int(seq))
        if arrival is Arrival.REPEATED:  # lockstep re-send: answer again, integrate nothing
            last = self.last
            command = None if last is None else last.command
            return SampleOutcome(command, bool(last and last.landing_currents), arrival, None,
                                 False, False)
        if arrival is Arrival.OUT_OF_ORDER:  # older than one already used: stale
            self.distrust(f"sensor watchdog: stale sample {seq} after {previous}")
            return SampleOutcome(None, False, arrival, None, False, False)
        if arrival is Arrival.GAP:
            missed = seq - previous - 1
            if missed >= self.max_missed_samples:
                self.distrust(f"sensor watchdog: {missed} position samples missed "
                              f"before seq {seq}")
            else:   # the observer steps over them, the held command acting (amplifiers hold)
                self.controller.coast(missed)
        self._take_pending()
        if self._excitation_ahead:
            self._take_excitation(int(seq))
        sup = self.supervisor
        if self._levitating_start:
            self._check_levitating_start(q)
        before = sup.state
        # the target only when it is new: the supervisor keeps the last one it judged (an
        # unchanged target would only be compared again, every sample)
        target = None
        if self._target_fresh:
            target, self._target_fresh = self.cnc_target, False
        if self.degraded:
            sup.ready_blocked = self._ready_blocked()
        elif sup.ready_blocked is not None:
            sup.ready_blocked = None
        out = sup.update(q, dq, self._saturated, target)
        if out.controller_reset is not None:
            f_hold, q0 = out.controller_reset
            self.controller.reset(f_hold_q=f_hold, q=q0)
        # lift-off and landings at no shorter a T_sigma than the paper's (`landing_settings`)
        wanted = self.settings if out.state in _AIRBORNE else self.landing_settings
        if self.controller.settings is not wanted:
            self.controller.apply(wanted)
        if out.controller_enabled and not out.use_landing_currents:
            q_ref, v_ref, f_ref = out.q_ref, out.v_ref, out.f_ref
            if not self.reference_shaping and out.state in _AIRBORNE:
                q_ref, v_ref, f_ref = self.cnc_target, None, None  # as given: a step is a step
            self.q_ref = q_ref
            command = self.controller.update(q, q_ref, v_ref, f_ref,
                                             reference_limit_q=out.reference_limit_q)
            scale = out.force_scale
            if scale != 1.0:  # (x 1.0 is exact: the usual case skips the product)
                command = scale * command
            if out.f_feedforward is not None:  # landing: the static force outside the controller
                command = command + out.f_feedforward
            command = self._add_harmonic(out.state, q, command)
            if self._excitation is not None:
                command = self._add_excitation(int(seq), out, command)
            saturated = self.controller.saturated
            coil = self._coil_saturated(command, q)
            self._saturated = saturated if coil is None else saturated | coil
        else:
            command = np.zeros(5)
            self._excitation = None
            self._excitation_ahead.clear()
            self._saturated = np.zeros(5, bool)
            self.q_ref = out.q_ref
            self.harmonic.stop()
        if self.estimator is not None:
            note = self._estimate_workpiece(int(seq), command, q, out)
            if note:
                out = out._replace(events=out.events + (note,))
        self.vibration.push(q)
        entered_fault = out.state is MachineState.FAULT and before is not MachineState.FAULT
        outcome = SampleOutcome(command, out.use_landing_currents, arrival, out, entered_fault,
                                bool(out.events) or out.state is not before)
        self.last = outcome
        return outcome

    def _check_levitating_start(self, q) -> None:
        """The first sample of a levitating start: a rotor beyond the displacement trip limit is
        not at the operating point (a controller started again after the landing currents put
        the rotor down, while the rest of the graph ran on): landed, not a displacement fault."""
        self._levitating_start = False
        sup = self.supervisor
        limit = sup.settings.trip_clearance_fraction * np.asarray(self.model.clearance_q_m)
        q = np.asarray(q, dtype=float)
        if sup.state is MachineState.LEVITATING and np.any(np.abs(q) > limit):
            j = int(np.argmax(np.abs(q) / limit))
            sup.assume_landed(f"started landed: the first sample finds the rotor off its "
                              f"operating point ({_DOF[j]} = {q[j] * 1e6:.1f} "
                              f"{'um' if j < 3 else 'urad'}), not levitating")

    def _ready_blocked(self) -> str | None:
        """Degraded: why the table may not be ready (its vibration beyond the allowed zone),
        or None."""
        zone = self.vibration.worst_zone()
        if zone <= self.degraded_ready_zone:      # "A" < "B" < "C" < "D"
            return None
        lost = "; ".join(self.degraded.values())
        return (f"degraded ({lost}) with vibration in zone {zone}, beyond "
                f"{self.degraded_ready_zone}")
    def _add_harmonic(self, state: MachineState, q, command) -> np.ndarray:
        """The harmonic feed-forward, while levitating or ready (off at once otherwise)."""
        if state not in _AIRBORNE:
            self.harmonic.stop()
            return command
        f_ff = self.harmonic.update(np.subtract(q, self.q_ref))
        return command if f_ff is None else command + f_ff
    def _add_excitation(self, seq: int, out: SupervisorOutput, command) -> np.ndarray:
        """The commissioning excitation while it lasts and the table levitates (not while the
        supervisor lands it: the landing feed-forward)."""
        until, force = self._excitation
        if seq >= until or out.state not in _AIRBORNE or out.f_feedforward is not None:
            self._excitation = None
            return command
        return command + force

    # -- workpiece estimation -----------------------------------------------------------------------
    def _estimate_workpiece(self, seq: int, command, q, out: SupervisorOutput) -> str:
        """Samples at rest (ready, no landing feed-forward) into the holding-force mean; an estimate
        far from the assumed workpiece becomes the model at the next sample (bumpless, as an
        announced one; not logged as an input: a replay with estimation on finds it itself)."""
        estimator = self.estimator
        if out.state is not MachineState.READY or out.f_feedforward is not None:
            estimator.restart()
            return ""
        model = self._pending_model or self.model
        estimate = estimator.push(command, q, cog_z_m=float(payload_cog_m(estimator.base,
                                                                           model)[2]))
        if estimate is None or not estimator.differs(estimate, model):
            return ""
        try:
            new = estimator.model_for(estimate, payload_inertia_kgm2(estimator.base, model))
            self.pending_settings.validated(new)
        except ValueError as err:
            return f"workpiece estimate not taken: {err}"
        self._pending_model = new
        self._prepare_pending()
        self.workpiece_updates.append((seq, estimate))
        return (f"workpiece estimated: {estimate.mass_kg:.1f} kg at cog "
                f"({estimate.cog_m[0]:.4f}, {estimate.cog_m[1]:.4f}) m; taken as the "
                f"model (was {model.payload_mass_kg:.1f} kg)")

    # -- coil saturation -----------------------------------------------------------------------------
    def set_coil_failures(self, failed, reason: str | None = None) -> None:
        """The actuators left the coil pairs `failed` (0-based) out of the allocation
        (`actuators/health`): the saturation check allocates as they do from the next sample;
        with `reason` (the other pairs cannot hold the table) a fault with a controlled landing
        (the estimate is still good)."""
        failed = tuple(sorted(int(j) for j in failed))
        if failed != self.failed_pairs:
            self.failed_pairs = failed
            self._log("coil_failures", failed)
            self._coil_limits(self.model)
            self.set_degraded("coils", ", ".join(f"M{j + 1}" for j in failed) + " left out"
                              if failed else None)
        if reason is not None and self.supervisor.state is not MachineState.FAULT:
            self.report_fault(reason, estimate_valid=True)

    def _coil_limits(self, model: TableModel) -> None:
        self._j_baf = (np.array(model.J_BAF, dtype=float) if not self.failed_pairs
                       else reduced_allocation(model.A_actuators, self.failed_pairs))
        share = np.abs(self._j_baf)
        # coil p counts for DOF j if it carries a substantial share of j's force (J_BAF also
        # couples, e.g., the supporting coils into d_x through the centering pairs' tilt arm)
        self._sat_pattern = share > 0.2 * share.max(axis=0)              # (10, 5) pair -> DOF
        self._law = (model.a, model.h0, model.k1, model.k2)
        self._limit = np.array(model.current_limit_a, dtype=float)
        lo, hi = force_increment_range(model.d_op_m, self._limit, *self._law)
        self._near = 0.5 * np.minimum(-lo, hi)
        self._near_list = self._near.tolist()
        self._gap = (np.array(model.d_op_m), np.array(model.A_actuators), np.array(model.d_lower_m),
                     np.array(model.d_upper_m))
        # the same check in one call of the C kernel (amb_kernel), where it is used: the numpy
        # lines of a sample near a coil's capacity cost about 45 us (10 % of the samples of
        # bench/per_sample.py's scenario), the kernel's about 2
        lib = amb_kernel.library()
        self._coil_check = None
        if lib is not None:
            n = self._j_baf.shape[0]
            self._coil_io = (np.zeros(5), np.zeros(5))
            d_op, a_act, d_lo, d_hi = self._gap
            self._coil_check = lib.bind(
                "amb_coil_saturated", jt=amb_kernel.column_major(self._j_baf), near=self._near,
                d_op=d_op, at=amb_kernel.column_major(a_act), d_lo=d_lo, d_hi=d_hi,
                limit=self._limit, **{k: np.array(v, dtype=float) for k, v in
                                      zip(("a", "h0", "k1", "k2"), self._law)},
                pattern=self._sat_pattern.astype(float), u=self._coil_io[0],
                q=self._coil_io[1], f_pair=np.zeros(n), d=np.zeros(n), min_gap=MIN_GAP_M, n=n)

    def _coil_saturated(self, command, q) -> np.ndarray | None:
        """DOF (5,) bool whose coils cannot make `command` at the estimated pose q; None when
        no pair force comes within half of its capacity (the usual case, decided on floats:
        a numpy reduction on 10 values costs more than the comparisons)."""
        check = self._coil_check
        if check is not None:              # the lines below in C (amb_coil_saturated)
            u, q_buf = self._coil_io
            u[:] = command
            q_buf[:] = q
            over = check()
            return None if over < 0 else _DOF_MASKS[over]
        f_pair = self._j_baf.dot(command)                                       # (3)
        for f, near in zip(f_pair.tolist(), self._near_list):
            if f > near or f < -near:
                break
        else:
            return None
        d_op, a_act, d_lo, d_hi = self._gap
        d = np.clip(d_op + a_act @ np.asarray(q, dtype=float), d_lo, d_hi)
        lo, hi = force_increment_range(d, self._limit, *self._law)
        over = (f_pair < lo) | (f_pair > hi)
        return (over @ self._sat_pattern) > 0

    def _take_pending(self) -> None:
        """Swap in what was accepted since the last sample (with a design solver: once the
        designs of both came, `_designs_ready`, each logged at the sample that takes it)."""
        model, settings = self._pending_model, self._pending_settings
        if (model is None and settings is None) or not self._designs_ready():
            return
        self._pending_model = self._pending_settings = None
        logged = self.design_solver is not None       # the sample that takes them, for a replay
        if model is not None:
            if self.estimator is not None:
                self.estimator.restart()
            self.model = model
            self.controller.set_model(model)
            self.supervisor.set_model(model)
            self._coil_limits(model)
            if logged and model is self._announced:   # an estimate: the replay finds it
                self.input_log.append((self.sequence.last, "model", model))
        if settings is not None:
            # the controller takes them in `step`, as these or as their `landing_settings`,
            # after the supervisor's update
            self.settings = settings
            if logged:
                self.input_log.append((self.sequence.last, "settings", settings))
        self.harmonic.set_loop(self.model, self.settings)


def _fmt(values) -> str:
    return ", ".join(f"{v:.3g}" for v in values)
