"""Operating supervisor: lift-off, levitation, ready for machining, landing, faults (no rclpy).

State machine (`MachineState`)::

    landed --levitate--> lifting --at the operating gap--> levitating --settled on target--> ready
       ^                    |                                  |   ^---- error > drop tolerance --|
       |                    +------------land------------------+-----------land-------------------+
       +------ released ---- landing <----------------------------------------------------------+
    any state --fault / emergency_land--> fault --(landing done) reset_fault--> landed

Per sample `update(q_hat, dq_hat, saturated, cnc_target)` returns a `SupervisorOutput`: the
position, velocity and acceleration references for the controller (v_ref and f_ref = M a_ref are
the cascade's pre-steering, Fig. 6), whether the controller drives the coils, a force scale (the
controller's output fades to zero after touchdown), whether the actuators must drive their
open-loop landing currents instead (estimate not trustworthy), an equilibrium initialisation of
the controller at lift-off, a reference limit for the controller (the lift-off and landing paths
run to the safety bearings), and the events of the sample.

Lift-off: the rotor rests on the lower safety bearings, pressed down by its weight and by the
permanent magnets (their force grows towards the nearer pole: k_s h ~ 11 kN over RTP1's 0.1 mm).
The controller is reset in equilibrium at the measured pose with the coil force that holds the
rotor there without contact (`amb_actuators.landing.holding_force_q` with the supervisor's
model, i.e. the workpiece the controller knows), so it starts neither pressing nor jumping; then
the reference follows straight segments (z and tilts, then the centering DOF) from the landed
pose to the operating point q = 0 with trapezoidal speed profiles whose fastest pair gap moves
at most `lift_gap_velocity_m_s`.

Landing: the same kind of path from the present reference down to `touchdown_clearance_fraction`
of the clearance above the bearings at `landing_gap_velocity_m_s`, then onto them and
`landing_overtravel_fraction` beyond at `touchdown_gap_velocity_m_s`, so every pair touches while
the reference still moves slowly. Once the estimate puts every pair on its bearing (within
`touch_tolerance_fraction`, for `touch_confirm_s`), or `touch_timeout_s` after the path, the
controller's force fades out over `release_s` and the controller is switched off. With
`radial_landing` the centering DOF land on their -x / -y safety bearings as well: at zero current
the radial magnets are unstable too, so a rotor left radially centred would drift into a radial
bearing at about sqrt(k_s/m) times the clearance. docs/operation.md has the measured speeds.

Faults detected here: |q_j| beyond `trip_clearance_fraction` of the clearance C_j (levitating,
ready), any DOF's force saturated for longer than `saturation_time_s` (up/down counter;
lifting, levitating, ready), a non-finite position estimate, lift-off not complete in
`lift_timeout_s`. Faults from outside (`report_fault`, e.g. the node's sensor watchdog) say
whether the estimate can still be trusted: if so, a controlled landing at
`fault_gap_velocity_m_s`; if not, the actuators' landing currents (`use_landing_currents`). The
fault state holds until `reset_fault` after the landing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from enum import Enum
from typing import NamedTuple

import numpy as np

from amb_model import holding_force_q

from .trajectory import SetpointError, TrajectoryGenerator

__all__ = ["COMMANDS", "MachineState", "Supervisor", "SupervisorOutput", "SupervisorSettings",
           "SupervisorSettingsError"]

N_DOF = 5
_DOF_NAMES = ("dx", "dy", "dz", "phi_x", "phi_y")
COMMANDS = ("levitate", "land", "emergency_land", "reset_fault")


class MachineState(str, Enum):
    """Operating state; the value is the string the node publishes."""

    LANDED = "landed"
    LIFTING = "lifting"
    LEVITATING = "levitating"
    READY = "ready"
    LANDING = "landing"
    FAULT = "fault"

    def __str__(self) -> str:
        return self.value


class SupervisorSettingsError(ValueError):
    """A supervisor setting out of its range; the message names it and says why."""


# name: (low, high, low_open, high_open, unit/meaning)
_RANGES = {
    "trip_clearance_fraction": (0.0, 1.0, True, True, "share of the clearance"),
    "target_clearance_fraction": (0.0, 1.0, True, True, "share of the clearance"),
    "saturation_time_s": (0.0, 10.0, True, False, "s"),
    "ready_tolerance_fraction": (0.0, 0.5, True, False, "share of the clearance"),
    "ready_hold_s": (0.0, 10.0, False, False, "s"),
    "ready_drop_fraction": (0.0, 1.0, True, True, "share of the clearance"),
    "cnc_velocity_m_s": (0.0, 0.05, True, False, "m/s"),
    "cnc_acceleration_m_s2": (0.0, 10.0, True, False, "m/s^2"),
    "cnc_angular_velocity_rad_s": (0.0, 0.1, True, False, "rad/s"),
    "cnc_angular_acceleration_rad_s2": (0.0, 20.0, True, False, "rad/s^2"),
    "lift_gap_velocity_m_s": (0.0, 0.01, True, False, "m/s"),
    "lift_gap_acceleration_m_s2": (0.0, 10.0, True, False, "m/s^2"),
    "landing_gap_velocity_m_s": (0.0, 0.01, True, False, "m/s"),
    "landing_gap_acceleration_m_s2": (0.0, 10.0, True, False, "m/s^2"),
    "fault_gap_velocity_m_s": (0.0, 0.01, True, False, "m/s"),
    "fault_gap_acceleration_m_s2": (0.0, 10.0, True, False, "m/s^2"),
    "touchdown_gap_velocity_m_s": (0.0, 0.01, True, False, "m/s"),
    "touchdown_clearance_fraction": (0.0, 1.0, False, True, "share of the clearance"),
    "landing_overtravel_fraction": (0.0, 0.5, False, False, "share of the clearance"),
    "touch_tolerance_fraction": (0.0, 0.5, True, False, "share of the clearance"),
    "touch_confirm_s": (0.0, 1.0, False, False, "s"),
    "touch_timeout_s": (0.0, 5.0, False, False, "s"),
    "release_s": (0.0, 5.0, False, False, "s"),
    "lift_timeout_s": (0.0, 60.0, True, False, "s"),
    "landing_currents_s": (0.0, 60.0, True, False, "s"),
}


@dataclass(frozen=True)
class SupervisorSettings:
    """One snapshot of the supervisor's settings (validated on construction).

    Attributes
    ----------
    trip_clearance_fraction : float, (0, 1)
        Displacement trip: |q_j| > this x clearance_q_m[j] while levitating or ready is a fault
        (commercial controllers trip at about two thirds).
    target_clearance_fraction : float, (0, trip_clearance_fraction)
        CNC targets are accepted within +- this x clearance per DOF.
    saturation_time_s : float, (0, 10] s
        A DOF's force at its limit for longer than this is a fault (an up/down counter: time
        saturated minus time not, so a limit that noise makes flicker still counts).
    ready_tolerance_fraction : float, (0, 0.5]
        Ready: |q_hat - target| <= this x clearance in every DOF ...
    ready_hold_s : float, [0, 10] s
        ... for this long, with the setpoint standing on the target.
    ready_drop_fraction : float, [ready_tolerance_fraction, trip_clearance_fraction)
        Ready is lost when |q_hat - q_ref| exceeds this x clearance in any DOF.
    cnc_velocity_m_s, cnc_acceleration_m_s2 : float
        Limits of the CNC setpoint in d_x, d_y, d_z: (0, 0.05] m/s, (0, 10] m/s^2.
    cnc_angular_velocity_rad_s, cnc_angular_acceleration_rad_s2 : float
        The same for phi_x, phi_y: (0, 0.1] rad/s, (0, 20] rad/s^2.
    lift_gap_velocity_m_s, lift_gap_acceleration_m_s2 : float
        Lift-off path: the fastest actuator gap moves at most this fast, (0, 0.01] m/s,
        (0, 10] m/s^2.
    landing_gap_velocity_m_s, landing_gap_acceleration_m_s2 : float
        The same for a requested landing, down to `touchdown_clearance_fraction` above the
        bearings.
    fault_gap_velocity_m_s, fault_gap_acceleration_m_s2 : float
        The same for a landing after a fault or an emergency landing.
    touchdown_gap_velocity_m_s : float, (0, 0.01] m/s
        The last part of every landing path, onto the bearings and beyond.
    touchdown_clearance_fraction : float, [0, 1)
        Where that last part starts: this share of the clearance above the bearings.
    landing_overtravel_fraction : float, [0, 0.5]
        The landing path ends this share of the clearance beyond the landed pose, so that the
        reference still moves when the rotor touches.
    touch_tolerance_fraction : float, (0, 0.5]
        A pair counts as on its bearing when its estimated distance to it is within this share
        of the smallest translational clearance ...
    touch_confirm_s : float, [0, 1] s
        ... for this long, for every pair: then the release starts.
    touch_timeout_s : float, [0, 5] s
        The release starts at the latest this long after the landing path has ended.
    release_s : float, [0, 5] s
        Fade of the controller's force to zero once on the bearings.
    lift_timeout_s : float, (0, 60] s
        Lift-off (path and settling at the operating gap) must be complete within this time.
    landing_currents_s : float, (0, 60] s
        After this long on the actuators' landing currents the rotor counts as landed (use the
        `LandingCurrents.duration_s` of the actuators).
    radial_landing : bool
        Land the centering DOF d_x, d_y on their -x / -y safety bearings too.
    """

    trip_clearance_fraction: float = 2.0 / 3.0
    target_clearance_fraction: float = 0.5
    saturation_time_s: float = 0.1
    ready_tolerance_fraction: float = 0.05
    ready_hold_s: float = 0.2
    ready_drop_fraction: float = 0.3
    cnc_velocity_m_s: float = 2e-3
    cnc_acceleration_m_s2: float = 0.1
    cnc_angular_velocity_rad_s: float = 4e-3
    cnc_angular_acceleration_rad_s2: float = 0.2
    lift_gap_velocity_m_s: float = 1e-3
    lift_gap_acceleration_m_s2: float = 0.05
    landing_gap_velocity_m_s: float = 0.5e-3
    landing_gap_acceleration_m_s2: float = 0.05
    fault_gap_velocity_m_s: float = 1e-3
    fault_gap_acceleration_m_s2: float = 0.1
    touchdown_gap_velocity_m_s: float = 0.15e-3
    touchdown_clearance_fraction: float = 0.1
    landing_overtravel_fraction: float = 0.04
    touch_tolerance_fraction: float = 0.02
    touch_confirm_s: float = 0.005
    touch_timeout_s: float = 0.0
    release_s: float = 0.05
    lift_timeout_s: float = 3.0
    landing_currents_s: float = 0.5
    radial_landing: bool = True

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "radial_landing":
                if not isinstance(value, (bool, np.bool_)):
                    raise SupervisorSettingsError(f"radial_landing: expected a bool, got {value!r}")
                continue
            try:
                value = float(value)
            except (TypeError, ValueError) as exc:
                raise SupervisorSettingsError(f"{f.name}: expected a number, got {value!r}") from exc
            low, high, low_open, high_open, unit = _RANGES[f.name]
            ok = (math.isfinite(value) and (value > low if low_open else value >= low)
                  and (value < high if high_open else value <= high))
            if not ok:
                raise SupervisorSettingsError(
                    f"{f.name}: expected a value in {'(' if low_open else '['}{low:g}, {high:g}"
                    f"{')' if high_open else ']'} ({unit}), got {value!r}")
            object.__setattr__(self, f.name, value)
        if self.target_clearance_fraction >= self.trip_clearance_fraction:
            raise SupervisorSettingsError(
                f"target_clearance_fraction = {self.target_clearance_fraction:g} must be below "
                f"trip_clearance_fraction = {self.trip_clearance_fraction:g}: a target at the "
                "trip limit would trip")
        if not (self.ready_tolerance_fraction <= self.ready_drop_fraction
                < self.trip_clearance_fraction):
            raise SupervisorSettingsError(
                f"ready_drop_fraction = {self.ready_drop_fraction:g} must lie in "
                f"[ready_tolerance_fraction, trip_clearance_fraction) = "
                f"[{self.ready_tolerance_fraction:g}, {self.trip_clearance_fraction:g})")

    def replace(self, **changes) -> SupervisorSettings:
        """A copy with some fields changed (validated)."""
        return replace(self, **changes)


class SupervisorOutput(NamedTuple):
    """What the supervisor decided for one sample.

    state : MachineState
    ready : bool (machining allowed)
    controller_enabled : bool (False: no levitation force from the controller)
    force_scale : float in [0, 1], multiplies the controller's output (1 except while releasing)
    use_landing_currents : bool (the actuators drive `LandingCurrents`; the controller is off)
    controller_reset : None or (f_hold_q (5,), q (5,)): call ``Controller.reset(f_hold_q=..., q=...)``
        before this sample's update (lift-off start)
    q_ref, v_ref, a_ref : (5,) references (m, rad; per s; per s^2)
    f_ref : (5,) M a_ref (N, N m), the force pre-steering
    reference_limit_q : None or (5,): limit of |q_ref| the controller should apply this sample
        instead of its own (the lift-off and landing paths run to the safety bearings)
    events : tuple of str (state changes, faults with reason, refused CNC targets)
    """

    state: MachineState
    ready: bool
    controller_enabled: bool
    force_scale: float
    use_landing_currents: bool
    controller_reset: tuple | None
    q_ref: np.ndarray
    v_ref: np.ndarray
    a_ref: np.ndarray
    f_ref: np.ndarray
    reference_limit_q: np.ndarray | None
    events: tuple


class _Path:
    """Straight segments through ``waypoints`` (each (5,)); along each segment
    q(s) = start + s (end - start) with s on a trapezoidal profile (a scalar
    `TrajectoryGenerator`), scaled so that the fastest actuator gap ``|A (end - start)| ds/dt``
    moves at most ``gap_velocity`` with at most ``gap_acceleration``. A segment starts when the
    previous one stands still at its end."""

    def __init__(self, model, waypoints, gap_velocity, gap_acceleration):
        points = [np.array(p, dtype=float) for p in waypoints]
        n_seg = len(points) - 1
        velocity = np.broadcast_to(np.asarray(gap_velocity, dtype=float), (n_seg,))
        self.start, self.end = points[0], points[-1]
        self._segments = [(a, b - a, v) for a, b, v in zip(points[:-1], points[1:], velocity)
                          if np.any(b != a)] or [(points[-1], np.zeros(N_DOF), velocity[-1])]
        self._a_act = np.asarray(model.A_actuators, dtype=float)
        self._t_s = float(model.sample_time_s)
        self._acc = float(gap_acceleration)
        #: |q_ref| bound that covers the whole path (for the controller's reference limit)
        self.limit = np.max(np.abs(points), axis=0) + 0.05 * np.asarray(model.clearance_q_m,
                                                                         dtype=float)
        self._index = -1
        self._next_segment()

    def _next_segment(self) -> None:
        self._index += 1
        origin, delta, velocity = self._segments[self._index]
        span = max(float(np.max(np.abs(self._a_act @ delta))), 1e-12)
        self._s = TrajectoryGenerator(self._t_s, [velocity / span], [self._acc / span], [0.0],
                                      [1.0])
        self._s.reset([0.0])
        self._s.set_target([1.0])
        self._origin, self._delta = origin, delta

    def step(self):
        if self._s.at_target and self._index + 1 < len(self._segments):
            self._next_segment()
        s, ds, dds = self._s.step()
        return self._origin + s[0] * self._delta, ds[0] * self._delta, dds[0] * self._delta

    @property
    def done(self) -> bool:
        return self._s.at_target and self._index + 1 == len(self._segments)


class Supervisor:
    """The operating state machine (module docstring).

    Parameters
    ----------
    model : TableModel
        The model the controller uses (with the workpiece it knows): clearances, mass matrix,
        force law for the lift-off equilibrium, sample time.
    settings : SupervisorSettings, optional
    trips : bool
        False: no displacement and saturation trips, for offline studies of a tuning's own
        stability (`amb sim`), where a diverging loop must be seen diverging; never in a node.
    """

    def __init__(self, model, settings: SupervisorSettings | None = None, *, trips: bool = True):
        self.settings = settings or SupervisorSettings()
        self.trips = bool(trips)
        self.set_model(model)
        self._state = MachineState.LANDED
        self._events: list[str] = []
        self._pending: str | None = None
        self._path: _Path | None = None
        self._phase = ""
        self._phase_time = 0.0
        self._settled_s = 0.0
        self._saturated_s = np.zeros(N_DOF)
        self._fault_reasons: list[str] = []
        self._estimate_valid = True
        self._fault_rate = False
        self._fault_landed = False
        self._q_ref = np.array(model.landed_q_m, dtype=float)
        self._cnc_target = np.zeros(N_DOF)
        self._cnc_seen = None
        self._cnc.reset(np.zeros(N_DOF))

    # -- configuration ---------------------------------------------------------------------------
    def set_model(self, model) -> None:
        """Use another model (workpiece change) from now on; the CNC limits are rebuilt."""
        s = self.settings
        self.model = model
        self.sample_time_s = float(model.sample_time_s)
        self.clearance_q_m = np.array(model.clearance_q_m, dtype=float)
        self.mass_matrix = np.array(model.mass_matrix, dtype=float)
        c = self.clearance_q_m
        v = np.array([s.cnc_velocity_m_s] * 3 + [s.cnc_angular_velocity_rad_s] * 2)
        a = np.array([s.cnc_acceleration_m_s2] * 3 + [s.cnc_angular_acceleration_rad_s2] * 2)
        r = s.target_clearance_fraction
        old = getattr(self, "_cnc", None)
        self._cnc = TrajectoryGenerator(self.sample_time_s, v, a, -r * c, r * c)
        if old is not None:
            self._cnc.reset(np.clip(old.q, -r * c, r * c))
        rest = np.array(model.landed_q_m, dtype=float)
        if s.radial_landing:
            rest[:2] = -c[:2]
        self.rest_q_m = rest
        self.landing_end_q_m = (1.0 + s.landing_overtravel_fraction) * rest
        self._a_act = np.array(model.A_actuators, dtype=float)
        # per pair: the estimate counts as touching within this distance of the bearing
        self._touch_tolerance = s.touch_tolerance_fraction * float(np.min(c[:3]))
        self._trip_limit = s.trip_clearance_fraction * c
        self._ready_tolerance = s.ready_tolerance_fraction * c
        self._ready_drop = s.ready_drop_fraction * c

    @property
    def state(self) -> MachineState:
        return self._state

    @property
    def fault_landed(self) -> bool:
        """In fault and the fault landing has finished (reset_fault is accepted)."""
        return self._state is MachineState.FAULT and self._fault_landed

    @property
    def fault_reasons(self) -> tuple:
        """Reasons of the faults since the last `reset_fault`."""
        return tuple(self._fault_reasons)

    @property
    def cnc_range_q_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(q_min, q_max) (5,) of accepted CNC targets."""
        return self._cnc.q_min.copy(), self._cnc.q_max.copy()

    def assume_levitating(self) -> None:
        """Start as if a lift-off had just finished: levitating at the operating point.

        For a graph whose plant starts levitating (``amb run`` without ``--landed``); the
        controller must then start in equilibrium at q = 0 as well.
        """
        if self._state is not MachineState.LANDED:
            raise RuntimeError(f"assume_levitating: only from landed, not {self._state.value}")
        self._q_ref = np.zeros(N_DOF)
        self._cnc.reset(np.zeros(N_DOF))
        self._change(MachineState.LEVITATING, "started levitating at the operating point")

    # -- commands --------------------------------------------------------------------------------
    def request(self, command: str) -> tuple[bool, str]:
        """Operator / CNC command; returns (accepted, message). Refused requests change nothing."""
        state = self._state
        if command == "levitate":
            if state is MachineState.LANDED:
                self._change(MachineState.LIFTING, "levitate requested")
                self._pending = "lift"
                return True, "lift-off started"
            if state is MachineState.FAULT:
                return False, self._fault_refusal("levitate")
            if state is MachineState.LANDING:
                return False, "refused: landing in progress; levitate again once landed"
            return False, f"refused: already {state.value}"
        if command == "land":
            if state in (MachineState.LIFTING, MachineState.LEVITATING, MachineState.READY):
                self._change(MachineState.LANDING, "land requested")
                self._pending = "land"
                return True, "landing started"
            if state is MachineState.LANDED:
                return False, "refused: already landed"
            if state is MachineState.LANDING:
                return False, "refused: landing already in progress"
            return False, self._fault_refusal("land")
        if command == "emergency_land":
            if state in (MachineState.LANDED, MachineState.FAULT):
                return False, ("refused: already landed" if state is MachineState.LANDED else
                               self._fault_refusal("emergency_land"))
            self._fault("emergency landing requested", estimate_valid=True)
            return True, "emergency landing started"
        if command == "reset_fault":
            if state is not MachineState.FAULT:
                return False, f"refused: no fault to reset (state {state.value})"
            if not self._fault_landed:
                return False, "refused: the fault landing is still in progress"
            self._fault_reasons.clear()
            self._change(MachineState.LANDED, "fault reset")
            return True, "fault reset; landed"
        return False, f"refused: unknown command {command!r} (expected one of {', '.join(COMMANDS)})"

    def _fault_refusal(self, command: str) -> str:
        reasons = "; ".join(self._fault_reasons) or "unknown"
        todo = ("reset_fault first" if self._fault_landed
                else "the fault landing is in progress, then reset_fault")
        return f"refused: {command} while in fault ({reasons}); {todo}"

    def report_fault(self, reason: str, estimate_valid: bool = False) -> None:
        """A fault detected outside (e.g. the sensor watchdog of the node).

        estimate_valid : bool
            True if the position estimate can still be used for a controlled landing; False
            (the default, the safe assumption) hands the landing to the actuators' currents.
        """
        self._fault(str(reason), estimate_valid=bool(estimate_valid))

    # -- per sample ----------------------------------------------------------------------------
    def update(self, q_hat, dq_hat=None, saturated=None, cnc_target=None) -> SupervisorOutput:
        """One sample.

        Parameters
        ----------
        q_hat, dq_hat : array_like (5,)
            Position estimate (m, rad) and its rate (m/s, rad/s; not used by the present logic,
            kept for the node interface).
        saturated : array_like (5,) of bool, optional
            DOF whose force was at its limit in the last sample.
        cnc_target : array_like (5,), optional
            The CNC's pose target; used while levitating or ready. A target that is refused
            (out of range, not finite) leaves the previous one and is reported in the events.
        """
        t_s = self.sample_time_s
        q_hat = np.asarray(q_hat, dtype=float).reshape(-1)
        if q_hat.shape != (N_DOF,) or not np.all(np.isfinite(q_hat)):
            self._fault(f"position estimate not {N_DOF} finite values", estimate_valid=False)
            q_hat = self._q_ref.copy()
        sat = (np.zeros(N_DOF, bool) if saturated is None
               else np.asarray(saturated, dtype=bool).reshape(N_DOF))
        if cnc_target is not None:
            self._take_cnc_target(cnc_target)

        state = self._state
        reset = None
        enabled = True
        scale = 1.0
        landing_currents = False
        limit = None
        v_ref = np.zeros(N_DOF)
        a_ref = np.zeros(N_DOF)
        q_ref = self._q_ref

        if self.trips and state in (MachineState.LIFTING, MachineState.LEVITATING,
                                    MachineState.READY):
            self._check_saturation(sat, t_s)
            state = self._state

        if state is MachineState.LANDED:
            enabled, scale = False, 0.0
            q_ref = q_hat.copy()
        elif state is MachineState.LIFTING:
            if self._pending == "lift":
                self._pending = None
                reset = (holding_force_q(self.model, q_hat), q_hat.copy())
                # z and tilts first, then the centering DOF off their bearings
                lifted = q_hat.copy()
                lifted[2:] = 0.0
                self._path = _Path(self.model, [q_hat, lifted, np.zeros(N_DOF)],
                                   self.settings.lift_gap_velocity_m_s,
                                   self.settings.lift_gap_acceleration_m_s2)
                self._phase_time = 0.0
                q_ref = q_hat.copy()
            q_ref, v_ref, a_ref = self._path.step()
            limit = self._path.limit
            self._phase_time += t_s
            tol = self.settings.ready_tolerance_fraction * self.clearance_q_m
            if self._path.done and np.all(np.abs(q_hat) <= tol):
                self._cnc.reset(np.zeros(N_DOF))
                self._settled_s = 0.0
                self._change(MachineState.LEVITATING, "at the operating gap")
                self._apply_cnc_target()
            elif self._phase_time > self.settings.lift_timeout_s:
                self._fault(f"lift-off not complete after {self.settings.lift_timeout_s:g} s "
                            f"(q = {_format_q(q_hat)})", estimate_valid=True)
        elif state in (MachineState.LEVITATING, MachineState.READY):
            q_ref, v_ref, a_ref = self._cnc.step()
            self._check_ready(q_hat, q_ref, t_s)
            if self.trips:
                self._check_trip(q_hat)
        elif state is MachineState.LANDING or (state is MachineState.FAULT
                                                 and self._estimate_valid):
            out = self._landing_step(q_hat, t_s)
            q_ref, v_ref, a_ref, enabled, scale, limit = out
        else:                                    # fault, estimate not trusted
            enabled, scale, landing_currents = False, 0.0, True
            q_ref = q_hat.copy()
            self._phase_time += t_s
            if not self._fault_landed and self._phase_time >= self.settings.landing_currents_s:
                self._fault_landed = True
                self._events.append("fault landing done (landing currents)")

        # a fault raised during this sample takes over from the next sample on
        self._q_ref = np.array(q_ref, dtype=float)
        f_ref = self.mass_matrix @ a_ref
        events = tuple(self._events)
        self._events.clear()
        state = self._state
        return SupervisorOutput(state, state is MachineState.READY, enabled, float(scale),
                                landing_currents, reset, self._q_ref.copy(), np.array(v_ref),
                                np.array(a_ref), f_ref, limit, events)

    # -- pieces ------------------------------------------------------------------------------------
    def _landing_step(self, q_hat, t_s):
        s = self.settings
        if self._pending == "land" or self._path is None:
            fault = self._state is MachineState.FAULT
            velocity = s.fault_gap_velocity_m_s if fault else s.landing_gap_velocity_m_s
            accel = s.fault_gap_acceleration_m_s2 if fault else s.landing_gap_acceleration_m_s2
            # down to `touchdown_clearance_fraction` above the bearings, then slowly onto them
            # and `landing_overtravel_fraction` beyond
            near = (1.0 - s.touchdown_clearance_fraction) * self.rest_q_m
            self._path = _Path(self.model, [self._q_ref, near, self.landing_end_q_m],
                               [velocity, s.touchdown_gap_velocity_m_s], accel)
            self._pending = None
            self._phase = "path"
            self._phase_time = 0.0
            self._touch_s = 0.0
        limit = self._path.limit
        if self._phase == "path":
            q_ref, v_ref, a_ref = self._path.step()
            # release once every pair is on its bearing (estimate within the touch tolerance,
            # confirmed over touch_confirm_s), or touch_timeout_s after the path has ended
            distance = self._a_act @ (q_hat - self.rest_q_m)
            touching = bool(np.all(distance <= self._touch_tolerance))
            self._touch_s = self._touch_s + t_s if touching else 0.0
            if self._path.done:
                self._phase_time += t_s
            if self._touch_s >= s.touch_confirm_s or (
                    self._path.done and self._phase_time >= s.touch_timeout_s):
                why = ("estimate on the bearings" if self._touch_s >= s.touch_confirm_s else
                       "end of the landing path")
                self._phase, self._phase_time = "release", 0.0
                self._events.append(f"touchdown ({why}); releasing")
            return q_ref, v_ref, a_ref, True, 1.0, limit
        if self._phase == "release":
            self._phase_time += t_s
            share = 1.0 - self._phase_time / s.release_s if s.release_s > 0 else 0.0
            if share > 0.0:
                q_ref, v_ref, a_ref = self._path.step()
                return q_ref, v_ref, a_ref, True, share, limit
            self._phase = "off"
            if self._state is MachineState.FAULT:
                self._fault_landed = True
                self._events.append("fault landing done")
            else:
                self._change(MachineState.LANDED, "released on the safety bearings")
        return q_hat.copy(), np.zeros(N_DOF), np.zeros(N_DOF), False, 0.0, None

    def _take_cnc_target(self, target) -> None:
        arr = np.asarray(target, dtype=float).reshape(-1) if np.ndim(target) else None
        if arr is not None and self._cnc_seen is not None and arr.shape == self._cnc_seen.shape \
                and np.array_equal(arr, self._cnc_seen):
            return                               # unchanged: already judged
        self._cnc_seen = None if arr is None else arr.copy()
        try:
            self._cnc_target = self._cnc.check(target)
        except SetpointError as exc:
            self._events.append(f"cnc target refused: {exc}")
            return
        if self._state in (MachineState.LEVITATING, MachineState.READY):
            self._apply_cnc_target()

    def _apply_cnc_target(self) -> None:
        self._cnc.set_target(self._cnc_target)

    def _check_ready(self, q_hat, q_ref, t_s) -> None:
        s = self.settings
        if self._state is MachineState.LEVITATING:
            on_target = self._cnc.at_target and bool(
                (np.abs(q_hat - self._cnc.target) <= self._ready_tolerance).all())
            self._settled_s = self._settled_s + t_s if on_target else 0.0
            if on_target and self._settled_s >= s.ready_hold_s:
                self._change(MachineState.READY, f"settled on target for {s.ready_hold_s:g} s")
        else:
            error = np.abs(q_hat - q_ref)
            if not (error > self._ready_drop).any():
                return
            bad = np.flatnonzero(error > self._ready_drop)
            if bad.size:
                j = int(bad[0])
                self._settled_s = 0.0
                self._change(MachineState.LEVITATING,
                             f"ready lost: {_DOF_NAMES[j]} error {_format_value(error[j], j)} above "
                             f"{s.ready_drop_fraction:g} of the clearance")

    def _check_trip(self, q_hat) -> None:
        s = self.settings
        limit = self._trip_limit
        if not (np.abs(q_hat) > limit).any():
            return
        bad = np.flatnonzero(np.abs(q_hat) > limit)
        if bad.size:
            j = int(bad[0])
            self._fault(f"displacement {_DOF_NAMES[j]} = {_format_value(q_hat[j], j)} beyond "
                        f"{s.trip_clearance_fraction:.3g} of the clearance "
                        f"({_format_value(limit[j], j)})", estimate_valid=True)

    def _check_saturation(self, sat, t_s) -> None:
        # up/down counter per DOF: noise makes an output at its limit flicker below it, so
        # "sustained" means saturated for saturation_time_s more than not
        if not sat.any() and not self._saturated_s.any():
            return
        self._saturated_s = np.where(sat, self._saturated_s + t_s,
                                     np.maximum(self._saturated_s - t_s, 0.0))
        over = np.flatnonzero(self._saturated_s > self.settings.saturation_time_s)
        if over.size:
            j = int(over[0])
            self._saturated_s[:] = 0.0
            self._fault(f"force saturated in {_DOF_NAMES[j]} for more than "
                        f"{self.settings.saturation_time_s:g} s", estimate_valid=True)

    def _fault(self, reason: str, estimate_valid: bool) -> None:
        previous = self._state
        repeated = previous is MachineState.FAULT and self._fault_reasons[-1:] == [reason]
        if not repeated:
            self._fault_reasons.append(reason)
            self._events.append(f"fault: {reason}")
        if previous is MachineState.FAULT:
            if self._estimate_valid and not estimate_valid and not self._fault_landed:
                self._estimate_valid = False        # hand over to the landing currents
                self._phase_time = 0.0
                self._events.append("estimate not trusted: landing currents")
            return
        landed = previous is MachineState.LANDED
        self._change(MachineState.FAULT, reason)
        self._fault_landed = landed
        self._estimate_valid = estimate_valid or landed
        self._pending = None if landed else "land"
        self._path = None
        self._phase = "path"
        self._phase_time = 0.0
        if not landed and not estimate_valid:
            self._events.append("estimate not trusted: landing currents")

    def _change(self, new: MachineState, why: str) -> None:
        old = self._state
        self._state = new
        self._events.append(f"state: {old.value} -> {new.value} ({why})")


def _format_value(value: float, j: int) -> str:
    return f"{value * 1e6:.1f} um" if j < 3 else f"{value * 1e6:.1f} urad"


def _format_q(q) -> str:
    return "(" + ", ".join(_format_value(v, j) for j, v in enumerate(q)) + ")"


def _supervisor_specs():
    from amb_model.schema import ParamSpec

    defaults = SupervisorSettings()
    specs = []
    for f in fields(SupervisorSettings):
        name = "supervisor." + f.name
        if f.name == "radial_landing":
            specs.append(ParamSpec(name, "bool", "", "land the centering DOF on their -x/-y "
                                   "bearings too", default=defaults.radial_landing))
            continue
        low, high, _, _, unit = _RANGES[f.name]
        specs.append(ParamSpec(name, "double", unit, f"SupervisorSettings.{f.name} "
                               "(docs/operation.md)", default=getattr(defaults, f.name),
                               min=low, max=high))
    return tuple(specs)


#: ROS parameter declarations of the supervisor settings (``supervisor.<field>``, read-only:
#: set at start-up from the parameter file).
SUPERVISOR_PARAMETERS = _supervisor_specs()
