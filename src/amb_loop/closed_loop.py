"""The one closed loop of the cores (no rclpy): plant -> sensors -> controller side -> actuator side.

Every offline tool runs on `ClosedLoop`: `amb sim` (`amb_loop.sim`), the operation scenarios
(`amb_loop.operation`), the frequency responses and figures (`amb_analysis`) and the tests. The
node graph runs the same two compositions, `amb_controller.composition.ControllerSide` in the
controller node and `amb_actuators.composition.ActuatorSide` in the actuators node, so offline
and graph agree sample for sample (tests/test_loop_equivalence.py).

Time convention (the only one): sample k is taken at t_k = k T_S. Row k of a `LoopRecord` holds
the plant's true state at t_k (before its step from t_k to t_k+1), the sensor sample taken then,
the command computed from it and the current reference the actuators answered it with; that
reference acts from t_k+1 on (the plant holds the one sample of computation delay,
`command_delay_samples`), exactly as in the graph, where the plant's ``gaps`` and ``truth``
messages of seq k carry the same instant. Per sample::

    actuators.on_currents(k, plant.coil_current)      (a failed coil pair found and left
                                                       out; cannot hold: controller lands)
    x_s = plant.sample()                              (+ sensor fault hook)
    q, dq = sensors.update(x_s)                       (a faulty sensor found and left out;
                                                       pose unobservable: controller distrusts)
    actuators.on_position(k, q)                       (controller watchdog)
    out = controller_side.step(k, q + q_inject, dq)
    i_ref = actuators.on_command(k, out.command + f_inject, out.landing_currents)
    plant.step(i_ref, f_dist)                         (+ coil fault hook)

The first current reference answered for a sample is the one that acts (the graph's plant takes
the first message of each sample).

Hooks: a disturbance force per step; q_inject / f_inject at the controller's input and output
(the loop broken for sensitivity measurements); fault injection (`sensor_silent`,
`controller_silent`, `stale_sample`, `sensor_fault(k, x_s) -> x_s`, `coil_fault(k, i_ref) ->
i_ref`, which the actuators' current residual sees as a coil fault; the plant's own sensor and
coil faults are `PlantOptions.sensor_faults`, `PlantOptions.coil_faults`); inputs of the controller side scheduled at a sample (`schedule`, e.g. a graph's
`input_log` replayed).

Realtime's late references: with `late_reference(k)` True the answer to sample k came after the
table's next period began, and the table holds the reference it had a period longer (a board's
`late_commands`). With `report_applied` the table says which reference drove the coils over
each period (`ref_seq` of ``plant_sim/currents``, as the plant simulator and the hardware node
over a board that reports it publish it in realtime), and the actuators' coil-fault residual
follows it; without, the residual assumes the nominal delay.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from amb_actuators.coil_fault import CoilFaultSettings
from amb_actuators.composition import ActuatorSide
from amb_controller.composition import ControllerSide
from amb_controller.harmonic import HarmonicSettings
from amb_controller.parameters import ControllerSettings
from amb_controller.reference_plant import LinearPlant
from amb_controller.supervisor import MachineState, SupervisorSettings
from amb_model import TableModel
from amb_plant_sim.plant import Plant, PlantOptions
from amb_plant_sim.touchdown import TouchdownMeter
from amb_sensors.core import SensorTransform

__all__ = ["PLANTS", "STATES", "ClosedLoop", "LoopRecord", "ideal_plant_options"]

PLANTS = ("full", "ideal", "linear")
STATES = tuple(MachineState)
_STATE_INDEX = {state: index for index, state in enumerate(STATES)}
# shared read-only rows of the record (a sample without a measurement or a command)
_ZEROS = np.zeros(5)
_ZEROS.flags.writeable = False
_NANS = np.full(5, np.nan)
_NANS.flags.writeable = False


def ideal_plant_options(seed: int = 0) -> PlantOptions:
    """The paper's ideal plant (16): linear force law, no current loop lag, no sensor filter, no
    delay, no noise, no quantisation."""
    return PlantOptions(current_loop="ideal", force_law="linear", sensor_filter=False,
                        command_delay_samples=0, noise_std_m=0.0, quantisation_m=0.0, seed=seed)


@dataclass
class LoopRecord:
    """One row per sample k (module docstring: the time convention).

    k, t (n,): sample index and t_k = k T_S (s); state (n,) index into STATES; q, dq (n, 5) true
    pose and rate at t_k; q_meas (n, 5) the sensors' q (NaN where no sample was taken);
    q_controller (n, 5) what the controller got (q_meas + q_inject); q_ref (n, 5) the
    controller's reference (the supervisor's, or the CNC target as given without
    reference shaping); f_q (n, 5) the command (with f_inject); f_dist (n, 5) the
    disturbance over [t_k, t_k+1]; i_ref (n, n_act) the current reference answered for sample
    k (held when none came); coil_current (n, n_act) at t_k; contact (n,) any safety bearing
    closed at t_k; saturated (n,) any coil at its current limit.
    """

    k: np.ndarray
    t: np.ndarray
    state: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    q_meas: np.ndarray
    q_controller: np.ndarray
    q_ref: np.ndarray
    f_q: np.ndarray
    f_dist: np.ndarray
    i_ref: np.ndarray
    coil_current: np.ndarray
    contact: np.ndarray
    saturated: np.ndarray

    def states_named(self) -> list[str]:
        return [STATES[s].value for s in self.state]

    def first_time(self, state: MachineState, after_s: float = -np.inf) -> float | None:
        """First sample time in `state` after `after_s`, or None."""
        idx = np.flatnonzero((self.state == STATES.index(state)) & (self.t > after_s))
        return float(self.t[idx[0]]) if idx.size else None

    def since(self, k0: int) -> LoopRecord:
        """The rows from sample k0 on."""
        sel = self.k >= k0
        return dataclasses.replace(self, **{f.name: getattr(self, f.name)[sel]
                                            for f in dataclasses.fields(self)})


class _LinearTable:
    """`LinearPlant` (16)/(17) in q coordinates behind the Plant interface of the loop: its
    'sensor sample' is the measured q, its 'currents' the force command itself."""

    def __init__(self, model: TableModel, plant_model: TableModel, sample_time_s: float | None):
        self.model = plant_model
        self.linear = LinearPlant.from_model(model, mass_matrix=plant_model.mass_matrix,
                                             sample_time_s=sample_time_s or model.sample_time_s)
        self.coil_current = np.zeros(0)
        self.contact_force_q = np.zeros(5)

    def reset(self, landed: bool = False) -> None:
        if landed:
            raise ValueError("the linear plant has no safety bearings: start levitating")
        self.linear.reset()
        self._measured_k = None

    k = property(lambda self: self.linear.k)
    t = property(lambda self: self.linear.t)
    q = property(lambda self: self.linear.q)
    dq = property(lambda self: self.linear.dq)

    def sample(self) -> np.ndarray:
        if self._measured_k != self.k:
            self._measured, self._measured_k = self.linear.measure(), self.k
        return self._measured

    def step(self, f_q, f_dist, ref_seq: int = -2) -> None:   # no coils: no ref_seq
        self.linear.step(f_q, f_dist)

    def set_model(self, model) -> None:
        raise ValueError("the linear plant takes its mass matrix at construction")


class _Identity:
    """Sensors and actuators of the linear plant: q measured directly, F_q acts as given."""

    saturated = np.zeros(0, bool)
    landing_active = False

    def update(self, x, samples_since_last: int = 1):
        return np.asarray(x, dtype=float), np.zeros(5)

    def on_position(self, seq, q):
        return None, None

    def on_command(self, seq, f_q, landing=False):
        return np.asarray(f_q, dtype=float), ""

    def check_silence(self, expected_seq):
        return None, None

    def set_model(self, model) -> None:
        pass


class ClosedLoop:
    """plant -> sensors -> controller side -> actuator side, one `step` per sample.

    Parameters
    ----------
    model : TableModel
        The model the controller side and the actuators assume (with the workpiece they know).
    plant : {"full", "ideal", "linear"}
        "full": `Plant` with `plant_options` (default: the config's noise, current loop, sensor
        filter, delay); "ideal": `Plant` with `ideal_plant_options` and the linear current law in
        the actuators (16); "linear": `LinearPlant` (16)/(17) measured directly in q (allows a
        `sample_time_s` other than the model's).
    plant_model : TableModel, optional
        What the plant really carries (default: `model`).
    initial_state : {"landed", "levitating"}
        Plant and controller side start resting on the lower bearings, or in equilibrium at the
        operating point (`f_hold_q`: the controller's preload, default its model's holding force).
    controller_settings, supervisor_settings, reference_shaping, vibration_window_s,
    max_missed_samples, sample_time_s, trips, harmonic_settings, workpiece_estimation : see
        `ControllerSide`.
    command_timeout_samples : int
        The actuators' controller watchdog (`ActuatorSide`).
    measure_touchdown : bool
        Measure every new bearing contact's speed (`TouchdownMeter`, costs while touching).
    """

    def __init__(self, model: TableModel, *, plant: str = "full",
                 plant_model: TableModel | None = None, plant_options: PlantOptions | None = None,
                 controller_settings: ControllerSettings | None = None,
                 supervisor_settings: SupervisorSettings | None = None,
                 initial_state: str = "landed", reference_shaping: bool = True,
                 vibration_window_s: float = 0.2, max_missed_samples: int = 4,
                 command_timeout_samples: int = 4, sample_time_s: float | None = None,
                 f_hold_q=None, trips: bool = True, measure_touchdown: bool = False,
                 harmonic_settings: HarmonicSettings | None = None,
                 workpiece_estimation: bool = False):
        if plant not in PLANTS:
            raise ValueError(f"plant: expected one of {', '.join(PLANTS)}, got {plant!r}")
        if sample_time_s is not None and plant != "linear":
            raise ValueError("sample_time_s: only the linear plant runs at another T_S")
        self.model = model
        self.plant_kind = plant
        self.plant_model = plant_model or model
        if plant == "linear":
            self.plant = _LinearTable(model, self.plant_model, sample_time_s)
            self.sensors = self.actuators = _Identity()
        else:
            options = plant_options
            if plant == "ideal":   # the ideal plant, with the faults asked for
                given = plant_options or PlantOptions()
                options = dataclasses.replace(ideal_plant_options(given.seed),
                                              sensor_faults=given.sensor_faults,
                                              coil_faults=given.coil_faults)
            self.plant = Plant(self.plant_model, options)
            self.sensors = SensorTransform(model)
            # the coil-fault residual models the plant's own current loop and delay
            opts = self.plant.options
            coil = CoilFaultSettings(current_loop=opts.current_loop,
                                     delay_samples=opts.command_delay_samples)
            self.actuators = ActuatorSide(model, command_timeout_samples,
                                          linear=plant == "ideal", coil_fault_settings=coil)
        self.plant.reset(landed=initial_state == "landed")
        self.side = ControllerSide(model, controller_settings, supervisor_settings,
                                   initial_state=initial_state,
                                   reference_shaping=reference_shaping,
                                   vibration_window_s=vibration_window_s,
                                   max_missed_samples=max_missed_samples,
                                   sample_time_s=sample_time_s, f_hold_q=f_hold_q, trips=trips,
                                   harmonic_settings=harmonic_settings,
                                   workpiece_estimation=workpiece_estimation)
        self.sample_time_s = float(sample_time_s or model.sample_time_s)
        self.meter = TouchdownMeter(self.plant) if measure_touchdown else None
        self.n_act = len(self.plant.coil_current)
        # fault injection
        self.sensor_silent = False
        self.controller_silent = False
        self.stale_sample = False
        self.sensor_fault: Callable[[int, np.ndarray], np.ndarray] | None = None
        self.coil_fault: Callable[[int, np.ndarray], np.ndarray] | None = None
        self.late_reference: Callable[[int], bool] | None = None
        self.report_applied = False
        self.events: list[tuple[float, str]] = []
        self._scheduled: dict[int, list[tuple[str, object]]] = {}
        self._i_ref = np.zeros(self.n_act)
        self._answered = False
        self._q_meas = np.full(5, np.nan)
        self._sensor_k: int | None = None
        self._rows: list[tuple] = []
        # the sensors' fault detection (`SensorTransform.health`), None for the linear plant
        self._sensor_health = getattr(self.sensors, "health", None)
        # the reference the table holds and its seq (-2: not an answer), queued with it in the
        # plant (`Plant.applied_seq`)
        self._held: tuple[np.ndarray | None, int] = (None, -2)

    # -- inputs ------------------------------------------------------------------------------------
    @property
    def k(self) -> int:
        return self.plant.k

    @property
    def t(self) -> float:
        return self.plant.t

    @property
    def state(self) -> MachineState:
        return self.side.state

    def request(self, command: str) -> tuple[bool, str]:
        """Operator / CNC command, effective at the next sample."""
        ok, message = self.side.request(command)
        self.events.append((self.t, f"request {command}: {message}"))
        return ok, message

    def schedule(self, seq: int, kind: str, value) -> None:
        """Give the controller side an input (`ControllerSide.replay` kinds) just before sample
        `seq`."""
        self._scheduled.setdefault(int(seq), []).append((kind, value))

    def set_payload(self, plant_model: TableModel | None, known_model: TableModel | None = None):
        """Put another workpiece on the table: the plant carries `plant_model`, the controller
        side (at the next sample, bumplessly) and the actuators assume `known_model` (default:
        the same)."""
        self.plant_model = plant_model or self.model
        self.plant.set_model(self.plant_model)
        known = known_model or self.plant_model
        self.side.set_model(known)
        self.actuators.set_model(known)
        self.sensors.set_model(known)

    # -- one sample ----------------------------------------------------------------------------------
    def step(self, f_dist=None, *, q_inject=None, f_inject=None) -> None:
        """One sample (module docstring). f_dist (5,) (N, N m) acts over [t_k, t_k+1]; q_inject,
        f_inject (5,) are added at the controller's input and output."""
        plant, side, k = self.plant, self.side, self.plant.k
        for kind, value in self._scheduled.pop(k, ()):
            side.replay(kind, value)
        f_dist = _ZEROS if f_dist is None else np.asarray(f_dist, dtype=float)
        q_true, dq_true = plant.q, plant.dq
        # any contact force (floats: a numpy reduction on 5 values costs ten times as much)
        coil, contact = plant.coil_current, any(plant.contact_force_q.tolist())
        q_c = _NANS
        f_q = _ZEROS
        self._answered = False
        if self.n_act:   # the amplifiers' measured currents: the coil-fault residual
            self._check_coil_health(self.actuators.on_currents(
                k, coil, plant.applied_seq if self.report_applied else None))
        if self.sensor_silent:
            # nothing arrives; the nodes' own sample clocks notice (realtime watchdogs)
            if not self.controller_silent and side.check_silence(k):
                self._note(f"controller: {side.supervisor.fault_reasons[-1]}")
            currents, fired = self.actuators.check_silence(k)
            self._take(currents, fired)
        else:
            x_s = plant.sample()
            if self.sensor_fault is not None:
                x_s = self.sensor_fault(k, x_s)
            since = 1 if self._sensor_k is None else k - self._sensor_k
            self._sensor_k = k
            q, dq = self.sensors.update(x_s, samples_since_last=since)
            self._q_meas = q
            if self._sensor_health is not None:
                self._check_sensor_health()
            self._take(*self.actuators.on_position(k, q))
            if not self.controller_silent:
                seq = k - 2 if self.stale_sample else k
                self.stale_sample = False
                q_c = q if q_inject is None else q + q_inject
                out = side.step(seq, q_c, dq)
                if out.command is not None:
                    f_q = out.command if f_inject is None else out.command + f_inject
                    self._take(*self.actuators.on_command(seq, f_q, out.landing_currents))
                if out.output is not None:
                    for text in out.output.events:
                        self._note(text)
        i_ref = self._i_ref if self.coil_fault is None else self.coil_fault(k, self._i_ref)
        if self.n_act:      # what the table holds from t_k+d on, and its seq
            held = (i_ref, k if self._answered else self._held[1])
            if (self.late_reference is not None and self._held[0] is not None
                    and self.late_reference(k)):
                held = self._held
            self._held = held
            i_ref = held[0]
        saturated = self.actuators.saturated
        self._rows.append((k, _STATE_INDEX[side.state], q_true, dq_true, self._q_meas, q_c,
                           side.q_ref, f_q, f_dist, self._i_ref.copy() if self.n_act else coil,
                           coil, contact, saturated.tobytes() != bytes(saturated.size)))
        if self.meter is not None:
            self.meter.before()
        plant.step(i_ref, f_dist, self._held[1])
        if self.meter is not None:
            for touch in self.meter.after(f_dist):
                if touch.speed_m_s >= 1e-6:     # a resting contact re-closing is not an event
                    name = self.model.actuator_names[touch.pair]
                    text = f"touch {name} {touch.side} at {touch.speed_m_s * 1e3:.3f} mm/s"
                    self.events.append((touch.t_s, text))

    def _check_sensor_health(self) -> None:
        """A changed health: an event, and the controller side told what the graph's
        ``sensors/health`` tells it (a sensor left out degrades the table; the pose unobservable:
        fault, the actuators' landing currents)."""
        health = self.sensors.health
        if health is self._sensor_health:
            return
        self._sensor_health = health
        self._note(f"sensors: {health.reason}")
        self.side.sensor_health([f"S{i + 1}" for i in sorted(health.excluded)],
                                health.observable, health.inconsistent)

    def _check_coil_health(self, health) -> None:
        """A coil pair found failed: an event; the controller side allocates as the actuators
        do, and lands the table (controlled) if the others cannot hold it, as the controller
        node does on `actuators/health`."""
        if health is None:
            return
        self._note(f"actuators: {health.reason}")
        self.side.set_coil_failures(
            health.failed_pairs,
            None if health.levitation_possible else f"actuators: {health.reason}")

    def _take(self, currents, note) -> None:
        if currents is not None and not self._answered:  # the first answer to a sample acts
            self._i_ref = np.array(currents, dtype=float)
            self._answered = True
        if note:
            self._note(f"actuators: {note}")

    def _note(self, text: str) -> None:
        self.events.append((self.t, text))

    def run(self, duration_s: float, force=None, until=None) -> None:
        """Step for `duration_s` (s) or until ``until(loop)`` is true; ``force(t) -> (5,)`` the
        disturbance at t_k."""
        for _ in range(round(duration_s / self.sample_time_s)):
            self.step(None if force is None else force(self.t))
            if until is not None and until(self):
                break

    def record(self) -> LoopRecord:
        """The rows so far (module docstring: the time convention)."""
        n = len(self._rows)
        cols = list(zip(*self._rows)) if n else [()] * 13
        n_act = self.n_act

        def arr(i, width=None, dtype=float):
            if n:
                return np.array(cols[i], dtype=dtype)
            return np.zeros((0,) if width is None else (0, width), dtype=dtype)

        k = arr(0, dtype=int)
        return LoopRecord(k=k, t=k * self.sample_time_s, state=arr(1, dtype=int), q=arr(2, 5),
                          dq=arr(3, 5), q_meas=arr(4, 5), q_controller=arr(5, 5),
                          q_ref=arr(6, 5), f_q=arr(7, 5), f_dist=arr(8, 5),
                          i_ref=arr(9, n_act).reshape(n, n_act),
                          coil_current=arr(10, n_act).reshape(n, n_act),
                          contact=arr(11, dtype=bool), saturated=arr(12, dtype=bool))
