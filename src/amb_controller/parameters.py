"""Controller settings: one frozen snapshot, validated against the table model.

`ControllerSettings` is what the control loop reads (one consistent snapshot per tick);
`CONTROLLER_PARAMETERS` declares the same settings as ROS parameters (`amb_model.schema.ParamSpec`);
`ControllerSettings.validated(model)` refuses anything the controller cannot run, with a reason,
and never clamps.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from amb_model.schema import ParamSpec

__all__ = [
    "CONTROLLER_PARAMETERS",
    "DELAYED_T_SIGMA_S",
    "ESTIMATORS",
    "MARGIN_T_SIGMA_S",
    "MODES",
    "N_DOF",
    "PAPER_T_SIGMA_S",
    "SLIDING_LAWS",
    "STIFFNESS_COMPENSATIONS",
    "T_SIGMA",
    "T_SIGMA_MAX_S",
    "ControllerParameterError",
    "ControllerSettings",
    "default_t_sigma_s",
    "t_sigma_min_q_s",
    "t_sigma_min_s",
    "t_sigma_text",
]

N_DOF = 5
MODES = ("cascade", "sliding_mode", "decoupled")
ESTIMATORS = ("observer", "direct")
SLIDING_LAWS = ("boundary_layer", "sign")
STIFFNESS_COMPENSATIONS = ("nonlinear", "linear", "predicted")

#: Largest T_sigma accepted (s). Above it the bearing is soft (dynamic stiffness ~ m / (8 T^3)
#: falls with T^3) and the margin to the measured stability limit of the full chain shrinks;
#: see docs/control.md for the measured ranges.
T_SIGMA_MAX_S = 20e-3

_DOF_NAMES = ("dx", "dy", "dz", "phi_x", "phi_y")

#: The paper's T_sigma (s), one value for all five DOF (Fig. 7-18).
PAPER_T_SIGMA_S = 5e-3

#: T_sigma per DOF (s) for stability margin: dx, dy, dz, phi_x, phi_y. The
#: symmetrical optimum (20) puts the crossover near 1/(2 T_sigma); on the supporting axes the
#: open-loop unstable pole sqrt(k_s/m) (about 243 rad/s in z, 267 rad/s in the tilts on both
#: tables) lies above it at the paper's 5 ms, which leaves the sensitivity peak in ISO 14839-3
#: zone C/D (13.8-16.5 dB). 3 ms on dz and 2.7 ms on the tilts move the crossover towards the
#: pole; with the observer's disturbance state following T_sigma (`ObserverTuning.for_loop`) the
#: peaks are 7.5-8.3 dB (zone A) on both tables in the cascade and decoupled modes. The radial
#: axes (pole 116 rad/s) keep the paper's 5 ms. The default of `ControllerSettings` and of
#: the `t_sigma` parameter (README "Stability margins per axis and decoupling"); lift-off and
#: landings run at 5 ms (`ControllerSide.landing_settings`).
MARGIN_T_SIGMA_S = (5e-3, 5e-3, 3e-3, 2.7e-3, 2.7e-3)

#: The default T_sigma (s) for a command delay of two samples or more (`default_t_sigma_s`).
DELAYED_T_SIGMA_S = (PAPER_T_SIGMA_S,) * 5


def default_t_sigma_s(model) -> tuple[float, ...]:
    """The default T_sigma per DOF (s) for the table's command delay d
    (`table.command_delay_samples`): `MARGIN_T_SIGMA_S` at d = 1, `DELAYED_T_SIGMA_S` (the
    paper's 5 ms on every axis) from d = 2 on.

    A host given two periods to answer (d = 2: the board emulator across UDP, a slow machine) is
    one that can be late, and a late answer acts one or more samples after the instant the
    observer predicted for: a delay the controller does not know. The margin tuning has no
    sample of that to spare at d = 2 (the full plant with noise, the plant's delay d + 1
    sustained: d_z 82-86 um and the tilts 137-171 urad within 0.3 s, seeds 0 and 1, beyond the
    displacement trip), while at d = 1 it holds d + 1 (7.6 urad at most, seeds 0-2). At d = 2 the
    paper's 5 ms holds d + 2 in the cascade and decoupled modes (4.4 urad at most) and d + 1 in
    sliding mode, and its errors at rest are half the margin tuning's (the noise less
    amplified), at the price of the sensitivity peak (README "Timing requirements": the tilts'
    15.9 / 17.1 dB at d = 2, ISO 14839-3 zone D). Across UDP in realtime on the 2-core machines
    here the margin tuning faulted 1-11 s after the clock ran in 6 of 6 runs, each at a burst
    of references 1-4 samples late; at 5 ms most runs held (README "Timing requirements")."""
    return MARGIN_T_SIGMA_S if int(model.command_delay_samples) <= 1 else DELAYED_T_SIGMA_S


#: ROS parameter of T_sigma: a plain double for all five DOF (the usual case, so that
#: `ros2 param set /amb/controller t_sigma 0.006` works) or five values, one per DOF.
T_SIGMA = "t_sigma"


class ControllerParameterError(ValueError):
    """A controller setting the controller refuses; the message says what and why."""


def t_sigma_min_q_s(model) -> np.ndarray:
    """Smallest admissible T_sigma per DOF (5,), s: T_i + T_F + T_S (section 3.1) with that DOF's
    current-loop time constant T_i (supporting pairs 0.44 ms: 1.94 ms; centering 0.6 ms: 2.1 ms
    on the shipped tables)."""
    t_i = np.asarray(model.current_time_constant_q_s, dtype=float)
    return t_i + float(model.sensor_filter_s) + float(model.sample_time_s)


def t_sigma_min_s(model) -> float:
    """Smallest T_sigma (s) admissible on every DOF, the bound of one value for all five: the
    largest of `t_sigma_min_q_s` (the slowest DOF's T_i)."""
    return float(np.max(t_sigma_min_q_s(model)))


def t_sigma_text(t_sigma_s) -> str:
    """T_sigma (s, one value or five) for a log or status line, in ms: "5.00 ms" where the five
    DOF agree, else "5.0/5.0/3.0/2.7/2.7 ms" (dx/dy/dz/phi_x/phi_y)."""
    t = np.broadcast_to(np.asarray(t_sigma_s, dtype=float) * 1e3, (N_DOF,))
    if np.all(t == t[0]):
        return f"{t[0]:5.2f} ms"
    return "/".join(f"{v:.1f}" for v in t) + " ms"


def _per_dof(value, name: str) -> tuple[float, ...]:
    """A scalar or a length-5 sequence as a tuple of 5 floats (no range checks here)."""
    try:
        arr = np.atleast_1d(np.asarray(value, dtype=float))
    except (TypeError, ValueError):
        arr = np.zeros((0, 0))  # reported below
    if isinstance(value, (str, bool)) or arr.ndim != 1 or arr.size not in (1, N_DOF):
        raise ControllerParameterError(
            f"{name}: expected one number or {N_DOF} numbers (dx, dy, dz, phi_x, phi_y), "
            f"got {value!r}")
    if arr.size == 1:
        arr = np.repeat(arr, N_DOF)
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class ControllerSettings:
    """One snapshot of the controller's settings.

    Parameters
    ----------
    mode : {"cascade", "sliding_mode", "decoupled"}
        Control law: cascade with symmetrical optimum (19)-(20), sliding mode (23)-(30) or the
        cascade with the full mass matrix (32) in the velocity loop (section 3.3).
    t_sigma_s : float or sequence of 5 floats
        T_sigma per DOF (s); a scalar is used for all five, with the paper's meaning (symmetrical
        optimum (20), closed loop (21)) on each. Default `MARGIN_T_SIGMA_S` (5 ms on dx, dy,
        3 ms on dz, 2.7 ms on the tilts), which puts every axis in ISO 14839-3 zone A in the
        cascade and decoupled modes (README); the paper's 5 ms (`PAPER_T_SIGMA_S`) leaves dz
        and the tilts in zone C/D. The controller's own default follows the table's command
        delay (`default_t_sigma_s`: 5 ms from d = 2 on).
    estimator : {"observer", "direct"}
        "observer": steady-state Kalman filter of the whole signal chain with prediction to the
        instant the command acts; "direct": measured q and a backward-difference velocity (only
        for plants without small time constants).
    reference_prefilter : bool
        Filter the position reference with 1/(1 + 4 T_sigma s), which turns the symmetrical
        optimum's closed loop into (21) (about 8 % overshoot instead of 43 %).
    stiffness_compensation : {"nonlinear", "linear", "predicted"}
        Feed-forward of the displacement estimate against the permanent magnets' negative
        stiffness: the force law (8) at zero current at the estimated gaps, or K_s q_hat;
        "predicted": the nonlinear one, and the stiffness that the operating-point currents add
        compensated at the observer's predicted pose instead of the lagged measured one
        (`laws.bias_stiffness_q`; README "Stability margins per axis and decoupling"): the
        default, so that the whole stiffness is compensated once, at the predicted pose.
    sliding_law : {"boundary_layer", "sign"}
        Switching term of (28): sat(s/phi) (chattering-reduced) or the paper's sgn(s).
    sliding_u_max_fraction : float
        u_max of (24)/(28) in force units (k_i u_max, N or N m) as a fraction of the model's
        force limit per DOF. The default suits the boundary layer; the sign law chatters with
        an amplitude proportional to u_max and wants about 0.01-0.02 (docs/control.md).
    sliding_layer_gain : float
        n: inside the boundary layer the switching term is the linear gain n m / T_sigma on s,
        i.e. the layer thickness is phi = u_max T_sigma / (n m).
    sliding_d_per_s : float
        d of (27)/(28) (1/s), the proportional reaching term; the paper uses 0.
    sliding_disturbance_feedforward : bool
        Add the observer's disturbance-force estimate to the equivalent control of (28), so that
        u_max needs to cover only the model error, not the static load (weight of a workpiece,
        cog offset); without it the sign law cannot hold a load above u_max.
    force_limit_fraction : float
        Output limit as a fraction of the model's `force_limit_q`.
    velocity_limit : float or sequence of 5 floats
        Limit of the cascade's velocity setpoint (m/s for d_x, d_y, d_z; rad/s for phi_x, phi_y).
    position_limit_fraction : float
        Position setpoint limit as a fraction of the clearance to the safety bearings.
    """

    mode: str = "cascade"
    t_sigma_s: tuple[float, ...] = MARGIN_T_SIGMA_S
    estimator: str = "observer"
    reference_prefilter: bool = True
    stiffness_compensation: str = "predicted"
    sliding_law: str = "boundary_layer"
    sliding_u_max_fraction: float = 0.2
    sliding_layer_gain: float = 2.0
    sliding_d_per_s: float = 0.0
    sliding_disturbance_feedforward: bool = True
    force_limit_fraction: float = 1.0
    velocity_limit: tuple[float, ...] = (0.05, 0.05, 0.05, 0.1, 0.1)
    position_limit_fraction: float = 0.5

    def __post_init__(self):
        object.__setattr__(self, "t_sigma_s", _per_dof(self.t_sigma_s, T_SIGMA))
        object.__setattr__(self, "velocity_limit", _per_dof(self.velocity_limit, "velocity_limit"))
        for name in ("sliding_u_max_fraction", "sliding_layer_gain", "sliding_d_per_s",
                     "force_limit_fraction", "position_limit_fraction"):
            object.__setattr__(self, name, float(getattr(self, name)))
        for name in ("reference_prefilter", "sliding_disturbance_feedforward"):
            object.__setattr__(self, name, bool(getattr(self, name)))

    @property
    def t_sigma(self) -> np.ndarray:
        """T_sigma per DOF as an array (5,), s."""
        return np.asarray(self.t_sigma_s, dtype=float)

    def replace(self, **changes) -> ControllerSettings:
        """A copy with some fields changed (not validated)."""
        return dataclasses.replace(self, **changes)

    def validated(self, model) -> ControllerSettings:
        """Return these settings if the controller can run them on `model`.

        Raises
        ------
        ControllerParameterError
            Naming the setting, what was expected and what came. Nothing is clamped.
        """
        _check_choice("mode", self.mode, MODES)
        _check_choice("estimator", self.estimator, ESTIMATORS)
        _check_choice("sliding_law", self.sliding_law, SLIDING_LAWS)
        _check_choice("stiffness_compensation", self.stiffness_compensation,
                      STIFFNESS_COMPENSATIONS)
        for dof, t, t_min in zip(_DOF_NAMES, self.t_sigma_s, t_sigma_min_q_s(model).tolist()):
            if not math.isfinite(t) or t < t_min:
                raise ControllerParameterError(
                    f"t_sigma[{dof}] = {t * 1e3:.3g} ms is below T_i + T_F + T_S = "
                    f"{t_min * 1e3:.3g} ms (section 3.1): the small time constants of the current "
                    "loop, the sensor filter and the sampling must fit into T_sigma")
            if t > T_SIGMA_MAX_S:
                raise ControllerParameterError(
                    f"t_sigma[{dof}] = {t * 1e3:.3g} ms is above the documented maximum "
                    f"{T_SIGMA_MAX_S * 1e3:.3g} ms (soft bearing, little stability margin)")
        _check_range("sliding_u_max_fraction", self.sliding_u_max_fraction, 0.0, 1.0, low_open=True)
        _check_range("sliding_layer_gain", self.sliding_layer_gain, 0.0, 10.0, low_open=True)
        _check_range("sliding_d_per_s", self.sliding_d_per_s, 0.0, 1e4)
        _check_range("force_limit_fraction", self.force_limit_fraction, 0.0, 1.0, low_open=True)
        _check_range("position_limit_fraction", self.position_limit_fraction, 0.0, 0.9,
                     low_open=True)
        for dof, v in zip(_DOF_NAMES, self.velocity_limit):
            if not math.isfinite(v) or v <= 0.0:
                raise ControllerParameterError(
                    f"velocity_limit[{dof}] must be a positive finite number, got {v!r}")
        return self

    # -- ROS parameter mapping ------------------------------------------------------------------
    @classmethod
    def from_parameters(cls, params: Mapping[str, object], base: ControllerSettings | None = None
                        ) -> ControllerSettings:
        """Settings from parameter values named as in `CONTROLLER_PARAMETERS` (others ignored).

        Missing names keep the value of `base` (default: the defaults). `t_sigma` is one value
        for all five DOF or five values (dx, dy, dz, phi_x, phi_y). Not validated.
        """
        base = cls() if base is None else base
        changes = {}
        for spec in CONTROLLER_PARAMETERS:
            if spec.name in params:
                changes[_FIELD.get(spec.name, spec.name)] = params[spec.name]
        try:
            return dataclasses.replace(base, **changes)
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ControllerParameterError):
                raise
            raise ControllerParameterError(str(exc)) from exc

    def to_parameters(self) -> dict[str, object]:
        """Parameter values named as in `CONTROLLER_PARAMETERS` (lists for arrays; `t_sigma`
        a single value when all five DOF share it)."""
        out: dict[str, object] = {}
        for spec in CONTROLLER_PARAMETERS:
            value = getattr(self, _FIELD.get(spec.name, spec.name))
            if spec.name == T_SIGMA and len(set(value)) == 1:
                value = value[0]
            out[spec.name] = list(value) if isinstance(value, tuple) else value
        return out


def _check_choice(name: str, value, choices: Sequence[str]) -> None:
    if value not in choices:
        raise ControllerParameterError(f"{name}: expected one of {', '.join(choices)}, got {value!r}")


def _check_range(name: str, value: float, low: float, high: float, low_open: bool = False) -> None:
    ok = math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
    if not ok:
        bracket = "(" if low_open else "["
        raise ControllerParameterError(f"{name}: expected a value in {bracket}{low:g}, {high:g}], "
                                       f"got {value!r}")


_DEFAULT = ControllerSettings()
#: ROS parameter name -> ControllerSettings field, where they differ.
_FIELD = {T_SIGMA: "t_sigma_s"}

#: ROS parameter declarations of `ControllerSettings` (same names); all settable at run time.
CONTROLLER_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("mode", "string", "", "control law: cascade (19)-(20), sliding_mode (23)-(30) or "
              "decoupled (cascade with the full mass matrix (32))", default=_DEFAULT.mode,
              read_only=False, source="paper section 3", choices=MODES),
    ParamSpec(T_SIGMA, "double_or_double_array", "s", "T_sigma: one value for all five DOF, or "
              "five (dx, dy, dz, phi_x, phi_y); sets the dynamic stiffness; at least "
              "T_i + T_F + T_S of each DOF", default=list(_DEFAULT.t_sigma_s), min=0.0,
              max=T_SIGMA_MAX_S,
              read_only=False, source="paper (19)-(20), section 3.1"),
    ParamSpec("estimator", "string", "", "state estimate for the laws: observer (Kalman filter of "
              "the signal chain, predicted to the instant the command acts) or direct (measured "
              "q, difference velocity; ideal plants only)", default=_DEFAULT.estimator,
              read_only=False, choices=ESTIMATORS),
    ParamSpec("reference_prefilter", "bool", "", "filter the position reference with "
              "1/(1 + 4 T_sigma s): closed loop (21) instead of 43 % overshoot",
              default=_DEFAULT.reference_prefilter, read_only=False, source="paper (21)"),
    ParamSpec("stiffness_compensation", "string", "", "feed-forward against the permanent "
              "magnets' negative stiffness: nonlinear (force law (8) at zero current at the "
              "estimated gaps), linear (K_s q) or predicted (nonlinear, and the operating-point currents' "
              "stiffness at the observer's predicted pose)", default=_DEFAULT.stiffness_compensation,
              read_only=False, source="paper section 3.1, Fig. 6, (14)",
              choices=STIFFNESS_COMPENSATIONS),
    ParamSpec("sliding_law", "string", "", "switching term of the sliding mode (28): "
              "boundary_layer (sat(s/phi), chattering-reduced) or sign (sgn(s), the paper's)",
              default=_DEFAULT.sliding_law, read_only=False, source="paper (24), (28)",
              choices=SLIDING_LAWS),
    ParamSpec("sliding_u_max_fraction", "double", "1", "sliding mode u_max (force units, k_i u_max) "
              "as a fraction of the force limit per DOF", default=_DEFAULT.sliding_u_max_fraction,
              min=0.0, max=1.0, read_only=False, source="paper (24), (28)"),
    ParamSpec("sliding_layer_gain", "double", "1", "n: the boundary layer acts as the linear gain "
              "n m / T_sigma on the switching function s", default=_DEFAULT.sliding_layer_gain,
              min=0.0, max=10.0, read_only=False),
    ParamSpec("sliding_d_per_s", "double", "1/s", "d of the reaching law (27)-(28)",
              default=_DEFAULT.sliding_d_per_s, min=0.0, max=1e4, read_only=False,
              source="paper (27)"),
    ParamSpec("sliding_disturbance_feedforward", "bool", "", "sliding mode: add the observer's "
              "disturbance-force estimate to the equivalent control (28), so u_max need not "
              "cover static loads", default=_DEFAULT.sliding_disturbance_feedforward,
              read_only=False),
    ParamSpec("force_limit_fraction", "double", "1", "output limit as a fraction of the model's "
              "force limit per DOF", default=_DEFAULT.force_limit_fraction, min=0.0, max=1.0,
              read_only=False),
    ParamSpec("velocity_limit", "double_array", "m/s, rad/s", "limit of the cascade's velocity "
              "setpoint per DOF (dx, dy, dz in m/s; phi_x, phi_y in rad/s)",
              default=list(_DEFAULT.velocity_limit), min=0.0, read_only=False),
    ParamSpec("position_limit_fraction", "double", "1", "position setpoint limit as a fraction of "
              "the clearance to the safety bearings", default=_DEFAULT.position_limit_fraction,
              min=0.0, max=0.9, read_only=False),
)
