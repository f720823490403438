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

Landing (docs/operation.md, "Landing"): the touchdown speed is made small by construction, not by
tuning one noise realisation:

1. Feedback share. From the start of the landing the controller's output is scaled by
   g = `landing_feedback_fraction` (raised-cosine ramp 1 -> g over `landing_feedback_ramp_s`),
   while the static force it would lose is fed forward outside the controller
   (`SupervisorOutput.f_feedforward`, added after the scale): g F_ctrl + (1 - g) f_hold(q_hat),
   f_hold the coils' holding force (8) of the supervisor's model at the estimated pose. Weight,
   cog moment and the magnets' pull, including their negative stiffness (the gradient of
   f_hold), stay compensated; only the feedback acting on the sensor noise and on the contact
   impulses is weaker, and with it the energy the loop feeds into contact bounces (12 seeds of
   the fault landings, with the hold of step 3: largest touchdown 1.4 mm/s at g = 0.8 against
   2.1 mm/s at g = 1; without the hold, g = 0.7 gave 3.3 mm/s after a displacement trip, the
   swing of step 3 being less damped).
2. Descent: straight path from the present reference to `touchdown_clearance_fraction` of the
   clearance above the bearings at `landing_gap_velocity_m_s` (`fault_gap_velocity_m_s` after
   a fault), standing still there ...
3. ... until the estimate has settled there: every pair within `approach_settle_fraction` of
   the clearance for `approach_settle_s` (at the latest `approach_settle_timeout_s`). A rotor
   still swinging (after a displacement trip: a lightly damped swing of tens of um under the
   force that caused it) would otherwise meet the bearings at the swing's speed.
4. Final approach (`_Approach`): towards `landing_overtravel_fraction` beyond the bearings with
   the fastest pair gap closing at v = min(`touchdown_gap_velocity_m_s`, D / tau), D its
   remaining distance to the end, tau = `touchdown_time_constant_s`: the reference slows
   exponentially and crosses the bearings at overtravel / tau (1 um / 20 ms = 0.05 mm/s),
   whatever the start, and never pushes further than the overtravel (a bounded integrator
   push on a rotor already down).
5. Release, only once contact is confirmed: the pairs' mean estimated distance to their
   bearings within `touch_tolerance_fraction` of the clearance and every pair within
   `seat_tolerance_fraction` (no pair hovers higher than that when the force goes), for
   `touch_confirm_s`; at the latest `touch_timeout_s` after the reference reached the
   bearings. Then the feedback fades to zero over `release_feedback_s` and the holding force
   over the longer `release_s`: s_fb F_ctrl + (s_ff - s_fb) f_hold(q_hat). The loop, which
   fed contact bounces into a rattle while pressing on the bearings, is gone within a few
   milliseconds, and the rotor, held weightless by f_hold (which also cancels the magnets'
   negative stiffness), settles under a weight that grows linearly from zero: a pair still
   hovering h up lands at v = g t^2 / (2 release_s) with h = g t^3 / (6 release_s), 0.7 mm/s
   from 1 um and 1.1 mm/s from 2 um at 0.15 s. Then the controller is off.

With `radial_landing` the centering DOF land on their -x / -y safety bearings as well: at zero
current the radial magnets are unstable too, so a rotor left radially centred would drift into a
radial bearing at about sqrt(k_s/m) times the clearance. The measured distribution over noise
seeds is in docs/operation.md (`amb landings`).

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
_NO_SATURATION = bytes(N_DOF)        # the bytes of 5 False
_ZERO_BYTES = bytes(8 * N_DOF)       # the bytes of 5 x 0.0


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
    "landing_feedback_fraction": (0.7, 1.0, False, False, "share of the controller's feedback"),
    "landing_feedback_ramp_s": (0.0, 1.0, False, False, "s"),
    "touchdown_gap_velocity_m_s": (0.0, 0.01, True, False, "m/s"),
    "touchdown_time_constant_s": (0.0, 1.0, True, False, "s"),
    "touchdown_clearance_fraction": (0.0, 1.0, False, True, "share of the clearance"),
    "approach_settle_fraction": (0.0, 0.5, True, False, "share of the clearance"),
    "approach_settle_s": (0.0, 1.0, False, False, "s"),
    "approach_settle_timeout_s": (0.0, 5.0, True, False, "s"),
    "landing_overtravel_fraction": (0.0, 0.5, False, False, "share of the clearance"),
    "touch_tolerance_fraction": (0.0, 0.5, True, False, "share of the clearance"),
    "seat_tolerance_fraction": (0.0, 0.5, True, False, "share of the clearance"),
    "touch_confirm_s": (0.0, 1.0, False, False, "s"),
    "touch_timeout_s": (0.0, 5.0, False, False, "s"),
    "release_s": (0.0, 5.0, False, False, "s"),
    "release_feedback_s": (0.0, 5.0, False, False, "s"),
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
    landing_feedback_fraction : float, [0.7, 1]
        Share g of the controller's output while landing, the static holding force (8) of the
        model at the estimated pose fed forward in full (module docstring, step 1): the
        feedback on noise and contact impulses is weaker by g. Below 0.7 the loop (with the
        magnets compensated) loses too much margin, and with the heaviest payload the
        controller's output would have to exceed its force limit to carry f_hold / g.
    landing_feedback_ramp_s : float, [0, 1] s
        Raised-cosine ramp of the share from 1 to `landing_feedback_fraction` at the start of
        every controlled landing (during the descent, far from the bearings).
    touchdown_gap_velocity_m_s : float, (0, 0.01] m/s
        Largest gap speed of the final approach (from `touchdown_clearance_fraction` above the
        bearings on) ...
    touchdown_time_constant_s : float, (0, 1] s
        ... which is at most the remaining distance to its end over this time constant: the
        reference slows exponentially and crosses the bearings at
        `landing_overtravel_fraction` x clearance / this.
    touchdown_clearance_fraction : float, [0, 1)
        Where the final approach starts: this share of the clearance above the bearings.
    approach_settle_fraction : float, (0, 0.5]
        The final approach starts once every pair's estimated gap is within this share of the
        smallest translational clearance of the approach's start ...
    approach_settle_s : float, [0, 1] s
        ... for this long ...
    approach_settle_timeout_s : float, (0, 5] s
        ... or at the latest this long after the descent has ended (an event says so).
    landing_overtravel_fraction : float, [0, 0.5]
        The final approach tends to this share of the clearance beyond the landed pose: the
        reference reaches the bearings in finite time, at a small speed, and pushes a rotor
        that is already down by at most this much.
    touch_tolerance_fraction : float, (0, 0.5]
        Contact: a pair's estimated distance to its bearing within this share of the smallest
        translational clearance ...
    seat_tolerance_fraction : float, (0, 0.5]
        ... while every pair is within this share (none hovers higher) ...
    touch_confirm_s : float, [0, 1] s
        ... for this long: then the release starts.
    touch_timeout_s : float, [0, 5] s
        The release starts at the latest this long after the reference has reached the
        bearings.
    release_s : float, [0, 5] s
        Once contact is confirmed, the static holding force fed forward fades linearly to zero
        over this time ...
    release_feedback_s : float, [0, release_s] s
        ... and the controller's (scaled) feedback over this shorter one.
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
    landing_feedback_fraction: float = 0.8
    landing_feedback_ramp_s: float = 0.08
    touchdown_gap_velocity_m_s: float = 0.15e-3
    touchdown_time_constant_s: float = 0.02
    touchdown_clearance_fraction: float = 0.1
    approach_settle_fraction: float = 0.03
    approach_settle_s: float = 0.02
    approach_settle_timeout_s: float = 0.5
    landing_overtravel_fraction: float = 0.01
    touch_tolerance_fraction: float = 0.01
    seat_tolerance_fraction: float = 0.03
    touch_confirm_s: float = 0.005
    touch_timeout_s: float = 0.05
    release_s: float = 0.15
    release_feedback_s: float = 0.02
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

        if self.release_feedback_s > self.release_s:
            raise SupervisorSettingsError(
                f"release_feedback_s = {self.release_feedback_s:g} s must not exceed release_s "
                f"= {self.release_s:g} s")

        if self.seat_tolerance_fraction < self.touch_tolerance_fraction:
            raise SupervisorSettingsError(
                f"seat_tolerance_fraction = {self.seat_tolerance_fraction:g} must not be below "
                f"touch_tolerance_fraction = {self.touch_tolerance_fraction:g}")

    def replace(self, **changes) -> SupervisorSettings:
        """A copy with some fields changed (validated)."""
        return replace(self, **changes)


class SupervisorOutput(NamedTuple):
    """What the supervisor decided for one sample.

    state : MachineState
    ready : bool (machining allowed)
    controller_enabled : bool (False: no levitation force from the controller)
    force_scale : float in [0, 1], multiplies the controller's output (1 except while landing:
        `landing_feedback_fraction`, then the release fade)
    use_landing_currents : bool (the actuators drive `LandingCurrents`; the controller is off)
    controller_reset : None or (f_hold_q (5,), q (5,)): call ``Controller.reset(f_hold_q=..., q=...)``
        before this sample's update (lift-off start)
    q_ref, v_ref, a_ref : (5,) references (m, rad; per s; per s^2)
    f_ref : (5,) M a_ref (N, N m), the force pre-steering
    reference_limit_q : None or (5,): limit of |q_ref| the controller should apply this sample
        instead of its own (the lift-off and landing paths run to the safety bearings)
    events : tuple of str (state changes, faults with reason, refused CNC targets)
    f_feedforward : None or (5,) (N, N m): added to the command after `force_scale`, outside the
        controller and its force limit: while landing the share of the static holding force
        (8) at the estimated pose that the scaled feedback does not carry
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
    f_feedforward: np.ndarray | None = None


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


class _Approach:
    """The final approach of a landing: the straight line q(s) = start + s (end - start) from
    `start` (standing still there) towards `end`, with the fastest pair's gap distance to the
    end D = (1 - s) L (L = max_j |A_j (end - start)|, m) closed at the gap speed

        v_(k+1) = clip(min(v_max, D_k / tau), v_k - a_max T, v_k + a_max T),
        s_(k+1) = s_k + T v_(k+1) / L,

    i.e. at most `v_max` far from the end and a first-order approach (D_(k+1) = (1 - T/tau) D_k,
    time constant tau) near it. The speed goes to zero with the distance, so the reference
    crosses a bearing that lies `d` before the end at v = d / tau whatever the start and the
    rate limits (as long as a_max tau >= v_max, so that the braking follows D / tau); the end
    itself is only approached, the path does not stop on its own. `step` returns
    (q_ref, v_ref, a_ref) (5,) as `_Path.step`."""

    def __init__(self, model, start, end, v_max: float, tau: float, a_max: float):
        self.start = np.array(start, dtype=float)
        self._delta = np.array(end, dtype=float) - self.start
        a_act = np.asarray(model.A_actuators, dtype=float)
        self._length = max(float(np.max(np.abs(a_act @ self._delta))), 1e-12)   # m of gap
        self._unit = self._delta / self._length                                # q per m of gap
        self._t_s = float(model.sample_time_s)
        self._v_max, self._tau, self._a_max = float(v_max), max(float(tau), self._t_s), float(
            a_max)
        self._s = 0.0                   # share of the way done
        self._v = 0.0                   # gap speed (m/s)

    def step(self):
        t_s = self._t_s
        target = min(self._v_max, self.gap_to_end() / self._tau)
        dv = self._a_max * t_s
        v = min(max(target, self._v - dv), self._v + dv)
        a = (v - self._v) / t_s
        self._v = v
        self._s = min(self._s + t_s * v / self._length, 1.0)
        return self.start + self._s * self._delta, v * self._unit, a * self._unit

    def gap_to_end(self) -> float:
        """Remaining gap distance (m) of the fastest pair to the end."""
        return (1.0 - self._s) * self._length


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
        self._prepared = None          # (model, its limits) built ahead (`prepare_model`)
        self.set_model(model)
        self._state = MachineState.LANDED
        self._events: list[str] = []
        self._pending: str | None = None
        self._path: _Path | None = None
        self._approach: _Approach | None = None
        self._landing_limit = None
        self._feedback = 1.0
        self._touch_s = 0.0
        self._hold_s = 0.0
        self._phase = ""
        self._phase_time = 0.0
        self._settled_s = 0.0
        # why the table may not be (or stay) ready although it is on target (a degraded table
        # outside its vibration zone; set by the composition before each sample), else None
        self.ready_blocked: str | None = None
        self._saturated_s = np.zeros(N_DOF)
        self._saturation_counting = False   # some counter of _saturated_s above zero
        self._fault_reasons: list[str] = []
        self._estimate_valid = True
        self._fault_rate = False
        self._fault_landed = False
        self._q_ref = np.array(model.landed_q_m, dtype=float)
        self._cnc_target = np.zeros(N_DOF)
        self._cnc_seen = None
        self._cnc.reset(np.zeros(N_DOF))

    # -- configuration ---------------------------------------------------------------------------
    def prepare_model(self, model) -> None:
        """Build `model`'s limits ahead (a workpiece given), so that `set_model` in the sample
        that takes it only swaps them in (0.1-0.2 ms less there)."""
        self._prepared = (model, self._limits_for(model))

    def set_model(self, model) -> None:
        """Use another model (workpiece change) from now on; the CNC limits are rebuilt (or
        taken from `prepare_model`)."""
        prepared, self._prepared = self._prepared, None
        limits = (prepared[1] if prepared is not None and prepared[0] is model
                  else self._limits_for(model))
        old = getattr(self, "_cnc", None)
        self.__dict__.update(limits)
        if old is not None:
            self._cnc.reset(np.clip(old.q, self._cnc.q_min, self._cnc.q_max))

    def _limits_for(self, model) -> dict:
        """The attributes that follow from `model` and the settings (a new `_cnc` generator)."""
        s = self.settings
        c = np.array(model.clearance_q_m, dtype=float)
        sample_time_s = float(model.sample_time_s)
        v = np.array([s.cnc_velocity_m_s] * 3 + [s.cnc_angular_velocity_rad_s] * 2)
        a = np.array([s.cnc_acceleration_m_s2] * 3 + [s.cnc_angular_acceleration_rad_s2] * 2)
        r = s.target_clearance_fraction
        rest = np.array(model.landed_q_m, dtype=float)
        if s.radial_landing:
            rest[:2] = -c[:2]
        landing_end = (1.0 + s.landing_overtravel_fraction) * rest
        a_act = np.array(model.A_actuators, dtype=float)
        mass_matrix = np.array(model.mass_matrix, dtype=float)
        return {
            "model": model, "sample_time_s": sample_time_s, "clearance_q_m": c,
            "mass_matrix": mass_matrix,
            "_cnc": TrajectoryGenerator(sample_time_s, v, a, -r * c, r * c),
            "rest_q_m": rest, "landing_end_q_m": landing_end, "_a_act": a_act,
            # the fastest pair's gap distance from the landed pose to the end of the approach (m)
            "_overtravel_gap": float(np.max(np.abs(a_act @ (landing_end - rest)))),
            # per pair: the estimate counts as touching within this distance of the bearing,
            # and the release waits until no pair is further than the seat tolerance
            "_touch_tolerance": s.touch_tolerance_fraction * float(np.min(c[:3])),
            "_seat_tolerance": s.seat_tolerance_fraction * float(np.min(c[:3])),
            "_settle_tolerance": s.approach_settle_fraction * float(np.min(c[:3])),
            # the per-sample checks' limits as floats (lists of the 5 DOF)
            "_trip_limit_list": (s.trip_clearance_fraction * c).tolist(),
            "_ready_tolerance_list": (s.ready_tolerance_fraction * c).tolist(),
            "_ready_drop_list": (s.ready_drop_fraction * c).tolist(),
            "_zero_f_ref": mass_matrix @ np.zeros(N_DOF),       # M a_ref at a_ref = 0
        }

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

    def assume_landed(self, reason: str) -> None:
        """A levitating start (`assume_levitating`) that finds the rotor elsewhere before its
        first sample (a controller restarted after the landing currents put the rotor down):
        landed after all, with the reason; the next lift-off starts from where it lies."""
        if self._state is not MachineState.LEVITATING:
            raise RuntimeError(f"assume_landed: only from a levitating start, not "
                               f"{self._state.value}")
        self._q_ref = np.array(self.model.landed_q_m, dtype=float)
        self._change(MachineState.LANDED, reason)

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
        # q_hat: 5 finite floats (the usual case decided on one float sum, no numpy reduction)
        q_list = (q_hat.tolist() if type(q_hat) is np.ndarray and q_hat.shape == (N_DOF,)
                  and q_hat.dtype == np.float64 else None)
        if q_list is None or not (math.isfinite(sum(q_list))
                                  or all(math.isfinite(v) for v in q_list)):
            q_hat = np.asarray(q_hat, dtype=float).reshape(-1)
            if q_hat.shape != (N_DOF,) or not np.all(np.isfinite(q_hat)):
                self._fault(f"position estimate not {N_DOF} finite values", estimate_valid=False)
                q_hat = self._q_ref.copy()
            q_list = q_hat.tolist()
        if saturated is None:
            sat = None
        elif type(saturated) is np.ndarray and saturated.dtype == np.bool_ \
                and saturated.shape == (N_DOF,):
            sat = saturated if saturated.tobytes() != _NO_SATURATION else None
        else:
            sat = np.asarray(saturated, dtype=bool).reshape(N_DOF)
        if cnc_target is not None:
            self._take_cnc_target(cnc_target)

        state = self._state
        reset = None
        enabled = True
        scale = 1.0
        landing_currents = False
        limit = None
        f_ff = None

        if self.trips and state in (MachineState.LIFTING, MachineState.LEVITATING,
                                    MachineState.READY) and (sat is not None
                                                             or self._saturation_counting):
            self._check_saturation(np.zeros(N_DOF, bool) if sat is None else sat, t_s)
            state = self._state

        if state is MachineState.READY and self.ready_blocked is not None:
            self._settled_s = 0.0
            self._change(MachineState.LEVITATING, f"ready lost: {self.ready_blocked}")
            state = self._state
        if state is MachineState.READY:
            q_ref, v_ref, a_ref = self._cnc.step()           # fresh arrays
            # ready with nothing to do (the usual case): per DOF the ready-drop and the trip
            # comparisons on floats, and the checks themselves only when one of them fires
            trip = self.trips
            for q, r, drop, lim in zip(q_list, q_ref.tolist(), self._ready_drop_list,
                                       self._trip_limit_list):
                if abs(q - r) > drop or (trip and abs(q) > lim):
                    self._check_ready(q_list, q_ref, t_s)
                    if trip:
                        self._check_trip(q_list)
                    break
        elif state is MachineState.LEVITATING:
            q_ref, v_ref, a_ref = self._cnc.step()
            self._check_ready(q_list, q_ref, t_s)
            if self.trips:
                self._check_trip(q_list)
        elif state is MachineState.LANDED:
            enabled, scale = False, 0.0
            q_ref, v_ref, a_ref = q_hat.copy(), np.zeros(N_DOF), np.zeros(N_DOF)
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
        elif state is MachineState.LANDING or (state is MachineState.FAULT
                                                 and self._estimate_valid):
            out = self._landing_step(q_hat, t_s)
            q_ref, v_ref, a_ref, f_ff, enabled, scale, limit = out
        else:                                    # fault, estimate not trusted
            enabled, scale, landing_currents = False, 0.0, True
            q_ref, v_ref, a_ref = q_hat.copy(), np.zeros(N_DOF), np.zeros(N_DOF)
            self._phase_time += t_s
            if not self._fault_landed and self._phase_time >= self.settings.landing_currents_s:
                self._fault_landed = True
                self._events.append("fault landing done (landing currents)")

        # a fault raised during this sample takes over from the next sample on; every branch
        # above made q_ref, v_ref, a_ref as fresh float arrays (5,), handed out as they are
        # (q_ref kept, a copy handed out)
        self._q_ref = q_ref
        # f_ref = M a_ref: standing on the target a_ref is zero and so is M a_ref
        f_ref = (self._zero_f_ref.copy() if a_ref.tobytes() == _ZERO_BYTES
                 else self.mass_matrix @ a_ref)
        if self._events:
            events = tuple(self._events)
            self._events.clear()
        else:
            events = ()
        state = self._state
        return SupervisorOutput(state, state is MachineState.READY, enabled, float(scale),
                                landing_currents, reset, q_ref.copy(), v_ref, a_ref, f_ref,
                                limit, events, f_ff)

    # -- pieces ------------------------------------------------------------------------------------
    def _landing_step(self, q_hat, t_s):
        """One sample of a controlled landing (requested, or after a fault with a trusted
        estimate): (q_ref, v_ref, a_ref, f_add, controller_enabled, force_scale,
        reference_limit_q). Phases descent -> hold -> approach -> release -> off (module
        docstring)."""
        s = self.settings
        zeros = np.zeros(N_DOF)
        if self._pending == "land" or self._path is None:
            fault = self._state is MachineState.FAULT
            velocity = s.fault_gap_velocity_m_s if fault else s.landing_gap_velocity_m_s
            accel = s.fault_gap_acceleration_m_s2 if fault else s.landing_gap_acceleration_m_s2
            # descent to `touchdown_clearance_fraction` above the bearings (standing still
            # there), then the final approach towards `landing_overtravel_fraction` beyond them
            near = (1.0 - s.touchdown_clearance_fraction) * self.rest_q_m
            self._path = _Path(self.model, [self._q_ref, near], velocity, accel)
            self._approach = _Approach(self.model, near, self.landing_end_q_m,
                                       s.touchdown_gap_velocity_m_s,
                                       s.touchdown_time_constant_s, accel)
            self._landing_limit = np.maximum(
                self._path.limit, np.abs(self.landing_end_q_m) + 0.05 * self.clearance_q_m)
            self._pending = None
            self._phase = "descent"
            self._phase_time = 0.0        # in the approach: time since the reference reached
            self._touch_s = 0.0           # the bearings; in the release: time since its start
            self._landing_s = 0.0
        limit = self._landing_limit
        if self._phase == "off":
            return q_hat.copy(), zeros, zeros.copy(), None, False, 0.0, None
        # feedback share g (raised-cosine ramp 1 -> g), the static force it no longer carries
        # fed forward outside the controller: g F_ctrl + (1 - g) f_hold(q_hat)
        self._landing_s += t_s
        ramp = (1.0 if s.landing_feedback_ramp_s <= 0.0 else
                min(self._landing_s / s.landing_feedback_ramp_s, 1.0))
        g = 1.0 - (1.0 - s.landing_feedback_fraction) * (0.5 - 0.5 * math.cos(math.pi * ramp))
        f_hold = holding_force_q(self.model, q_hat) if g < 1.0 or self._phase == "release" \
            else None
        f_add = None if f_hold is None else (1.0 - g) * f_hold
        if self._phase == "descent":
            q_ref, v_ref, a_ref = self._path.step()
            if self._path.done:
                self._phase, self._phase_time, self._hold_s = "hold", 0.0, 0.0
            return q_ref, v_ref, a_ref, f_add, True, g, limit
        if self._phase == "hold":
            # the final approach starts only once the estimate has settled at its start: every
            # pair within approach_settle_fraction of the clearance of the reference for
            # approach_settle_s (a rotor still swinging after a fault or a descent would meet
            # the bearings at the swing's speed, not at the approach's)
            start = self._approach.start
            error = np.max(np.abs(self._a_act @ (q_hat - start)))
            self._hold_s = self._hold_s + t_s if error <= self._settle_tolerance else 0.0
            self._phase_time += t_s
            settled = self._hold_s >= s.approach_settle_s - 1e-12
            if settled or self._phase_time >= s.approach_settle_timeout_s:
                if not settled:
                    self._events.append(
                        f"final approach without settling ({error * 1e6:.1f} um from its start "
                        f"after {s.approach_settle_timeout_s:g} s)")
                self._phase, self._phase_time = "approach", 0.0
            return start.copy(), zeros, zeros.copy(), f_add, True, g, limit
        q_ref, v_ref, a_ref = self._approach.step()
        if self._phase == "approach":
            # contact confirmed: some pair within the touch tolerance of its bearing and none
            # further than the seat tolerance, for touch_confirm_s; at the latest touch_timeout_s
            # after the reference has reached the bearings
            distance = self._a_act @ (q_hat - self.rest_q_m)
            touching = bool(np.mean(distance) <= self._touch_tolerance
                            and np.max(distance) <= self._seat_tolerance)
            self._touch_s = self._touch_s + t_s if touching else 0.0
            if self._approach.gap_to_end() <= self._overtravel_gap * (1.0 + 1e-9):
                self._phase_time += t_s
            confirmed = touching and self._touch_s >= s.touch_confirm_s - 1e-12
            if confirmed or self._phase_time > s.touch_timeout_s:
                why = ("contact confirmed" if confirmed else
                       f"{s.touch_timeout_s:g} s after the reference reached the bearings")
                self._phase, self._phase_time = "release", 0.0
                self._events.append(f"touchdown ({why}); releasing")
            return q_ref, v_ref, a_ref, f_add, True, g, limit
        # release: the feedback fades to zero over release_feedback_s, the static holding force
        # over release_s: s_fb F_ctrl + (s_ff - s_fb) f_hold(q_hat), so that the rotor, held
        # weightless and no longer kicked by the loop, settles under a slowly growing weight
        self._phase_time += t_s
        t = self._phase_time
        s_ff = 1.0 - t / s.release_s if s.release_s > 0 else 0.0
        if s_ff > 0.0:
            s_fb = g * max(0.0, 1.0 - t / s.release_feedback_s) if s.release_feedback_s > 0 \
                else 0.0
            return q_ref, v_ref, a_ref, (s_ff - s_fb) * f_hold, True, s_fb, limit
        self._phase = "off"
        if self._state is MachineState.FAULT:
            self._fault_landed = True
            self._events.append("fault landing done")
        else:
            self._change(MachineState.LANDED, "released on the safety bearings")
        return q_hat.copy(), zeros, zeros.copy(), None, False, 0.0, None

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

    def _check_ready(self, q_list, q_ref, t_s) -> None:
        # on floats (q_list = q_hat as floats): a few comparisons in the usual case
        s = self.settings
        if self._state is MachineState.LEVITATING:
            on_target = self._cnc.at_target and all(
                abs(q - r) <= tol for q, r, tol in zip(q_list, self._cnc.target.tolist(),
                                                       self._ready_tolerance_list))
            on_target = on_target and self.ready_blocked is None
            self._settled_s = self._settled_s + t_s if on_target else 0.0
            if on_target and self._settled_s >= s.ready_hold_s:
                self._change(MachineState.READY, f"settled on target for {s.ready_hold_s:g} s")
            return
        for j, (q, r, drop) in enumerate(zip(q_list, q_ref.tolist(), self._ready_drop_list)):
            error = abs(q - r)
            if error > drop:
                self._settled_s = 0.0
                self._change(MachineState.LEVITATING,
                             f"ready lost: {_DOF_NAMES[j]} error {_format_value(error, j)} above "
                             f"{s.ready_drop_fraction:g} of the clearance")
                return

    def _check_trip(self, q_list) -> None:
        for j, (q, limit) in enumerate(zip(q_list, self._trip_limit_list)):
            if abs(q) > limit:
                self._fault(f"displacement {_DOF_NAMES[j]} = {_format_value(q, j)} beyond "
                            f"{self.settings.trip_clearance_fraction:.3g} of the clearance "
                            f"({_format_value(limit, j)})", estimate_valid=True)
                return

    def _check_saturation(self, sat, t_s) -> None:
        # up/down counter per DOF: noise makes an output at its limit flicker below it, so
        # "sustained" means saturated for saturation_time_s more than not (called only while
        # a DOF saturates or a counter is above zero)
        self._saturated_s = np.where(sat, self._saturated_s + t_s,
                                     np.maximum(self._saturated_s - t_s, 0.0))
        self._saturation_counting = bool(np.count_nonzero(self._saturated_s))
        over = np.flatnonzero(self._saturated_s > self.settings.saturation_time_s)
        if over.size:
            j = int(over[0])
            self._saturated_s[:] = 0.0
            self._saturation_counting = False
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
        self._phase = "descent"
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
