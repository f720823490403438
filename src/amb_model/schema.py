"""Parameter schema: every table parameter declared once, with type, unit, description, range,
read_only and source.

Names are the full ROS 2 parameter names as they appear in ``config/*.yaml`` under
``/**: ros__parameters:`` (nested keys joined with dots).  Arrays are flat per-field lists
(ROS parameters allow no nested arrays): sensor fields have 6 entries (S1..S6), actuator fields 10
(M1..M10).  ``min``/``max`` apply to every element of an array.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

#: "double_or_double_array": one value or a per-element array (declared with dynamic typing).
PARAM_TYPES = ("double", "integer", "bool", "string", "double_array", "string_array",
               "double_or_double_array")

N_SENSORS = 6
N_ACTUATORS = 10


@dataclass(frozen=True)
class ParamSpec:
    """One parameter.

    Attributes
    ----------
    name : str
        Full dotted parameter name.
    type : str
        One of :data:`PARAM_TYPES`.
    unit : str
        SI unit ("" for strings, "1" for dimensionless numbers).
    description : str
        What it is, in words.
    default : object or None
        None: required (must come from the parameter file).
    min, max : float or None
        Inclusive bounds (elementwise for arrays).
    read_only : bool
        Set once at start-up.
    source : str
        "paper: ..." or "assumption: why".
    length : int or None
        Required number of elements of an array parameter (an addition to DESIGN.md's fields).
    choices : tuple of str or None
        The allowed values of a string parameter (shown in the descriptor's constraints).
    """

    name: str
    type: str
    unit: str
    description: str
    default: Any = None
    min: float | None = None
    max: float | None = None
    read_only: bool = True
    source: str = ""
    length: int | None = None
    choices: tuple | None = None

    def __post_init__(self) -> None:
        if self.type not in PARAM_TYPES:
            raise ValueError(f"ParamSpec {self.name}: type must be one of {PARAM_TYPES}, "
                             f"got {self.type!r}")


_GEOMETRY = "assumption: Fig. 2 of the paper is not legible; see docs/model.md"


def _sensor_fields() -> tuple[ParamSpec, ...]:
    p = "table.sensors."
    specs = [ParamSpec(p + "names", "string_array", "", "sensor names, S1..S6 in signal order",
                       source="paper: Fig. 2 (S1-S6)", length=N_SENSORS)]
    for axis in "xyz":
        specs.append(ParamSpec(p + f"position_{axis}_m", "double_array", "m",
                               f"{axis} coordinate of each sensor's measuring point, from B",
                               min=-5.0, max=5.0, source=_GEOMETRY, length=N_SENSORS))
    for axis in "xyz":
        specs.append(ParamSpec(p + f"direction_{axis}", "double_array", "1",
                               f"{axis} component of each sensor's unit measuring direction "
                               "(positive signal = rotor displaced along it)",
                               min=-1.0, max=1.0, source=_GEOMETRY, length=N_SENSORS))
    specs += [
        ParamSpec(p + "offset_m", "double_array", "m",
                  "constant offset added to each sensor signal", min=-1e-3, max=1e-3,
                  source="assumption: calibrated sensors, zero nominal offset",
                  length=N_SENSORS),
        ParamSpec(p + "noise_std_m", "double", "m",
                  "standard deviation of white noise on each sensor sample", min=0.0, max=1e-4,
                  source="assumption: eddy-current sensor class, about 0.5 um RMS"),
        ParamSpec(p + "quantisation_m", "double", "m",
                  "quantisation step of the sampled sensor signal (0: none)", min=0.0, max=1e-4,
                  source="assumption: 16-bit converter over a few mm of range"),
        ParamSpec(p + "velocity_filter_s", "double", "s",
                  "time constant of the first-order filter on the backward-difference velocity "
                  "(0: plain backward difference)", min=0.0, max=0.1,
                  source="assumption: one sample period, little phase lag"),
    ]
    return tuple(specs)


def _actuator_fields() -> tuple[ParamSpec, ...]:
    p = "table.actuators."
    n = N_ACTUATORS
    law = "derived by amb_model.derivation (fit_force_law) from the operating point; see yaml"
    specs = [ParamSpec(p + "names", "string_array", "",
                       "actuator pair names: M1..M8 supporting, M9, M10 centering",
                       source="paper: Fig. 2 (M1-M10)", length=n)]
    for axis in "xyz":
        specs.append(ParamSpec(p + f"position_{axis}_m", "double_array", "m",
                               f"{axis} coordinate of each pair's force application point, from B",
                               min=-5.0, max=5.0, source=_GEOMETRY, length=n))
    for axis in "xyz":
        specs.append(ParamSpec(p + f"direction_{axis}", "double_array", "1",
                               f"{axis} component of each pair's unit force direction "
                               "(towards its upper magnet)",
                               min=-1.0, max=1.0, source=_GEOMETRY, length=n))
    specs += [
        ParamSpec(p + "force_law_a", "double_array", "N m^2/A^2",
                  "gain factor a of the force law (4), (8)", min=0.0, max=1.0,
                  source=law, length=n),
        ParamSpec(p + "force_law_h0_a", "double_array", "A",
                  "magnetic tension H0 of the permanent magnet in (4), (8)", min=0.0, max=1e4,
                  source=law, length=n),
        ParamSpec(p + "force_law_k1_m", "double_array", "m",
                  "k1 of (8): the upper magnetic gap is k1 - d", min=0.0, max=0.02,
                  source=law, length=n),
        ParamSpec(p + "force_law_k2_m", "double_array", "m",
                  "k2 = d_min of (8): the lower magnetic gap is k2 + d", min=0.0, max=0.02,
                  source="assumption: free parameter of the fit (smallest magnetic gap)",
                  length=n),
        ParamSpec(p + "operating_point_m", "double_array", "m",
                  "operating point d_op of each pair (q = 0)", min=0.0, max=0.02,
                  source="paper: Table 1, x1^b = 0.595 mm (RTP1 supporting); others: assumption",
                  length=n),
        ParamSpec(p + "safety_lower_m", "double_array", "m",
                  "d at which the rotor touches the lower safety bearing of the pair",
                  min=0.0, max=0.02, source="assumption: clearance chosen for lift-off within "
                  "the current limit; see docs/model.md", length=n),
        ParamSpec(p + "safety_upper_m", "double_array", "m",
                  "d at which the rotor touches the upper safety bearing of the pair",
                  min=0.0, max=0.02, source="assumption: clearance chosen for lift-off within "
                  "the current limit; see docs/model.md", length=n),
        ParamSpec(p + "current_limit_a", "double_array", "A",
                  "largest magnitude of the coil current reference (amplifier limit)",
                  min=0.0, max=1e3, source="assumption: lift-off with the heaviest payload at "
                  "<= 70 % of it; see docs/model.md", length=n),
        ParamSpec(p + "current_loop_tf_s", "double_array", "s",
                  "fundamental time constant T_f of the current loop (9); T_i = 2 T_f (10)",
                  min=1e-6, max=0.1, source="paper: T_f = 0.22 ms (RTP1 supporting, Table 1 "
                  "T_i = 0.44 ms); centering and RTP2: assumption (Fig. 4 shows centering "
                  "differs)", length=n),
    ]
    return tuple(specs)


TABLE_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("table.name", "string", "", "table name", source="paper: RTP1 / RTP2"),
    ParamSpec("table.sample_time_s", "double", "s", "sample time T_S of the real-time loop",
              default=0.0005, min=1e-5, max=0.1, source="paper: T_S = 0.5 ms"),
    ParamSpec("table.sensor_filter_s", "double", "s",
              "time constant T_F of the first-order sensor signal filter",
              default=0.001, min=0.0, max=0.1, source="paper: T_F = 1 ms"),
    ParamSpec("table.command_delay_samples", "integer", "1",
              "samples of computation delay: the command from sample k acts over "
              "[t_(k+d), t_(k+d+1)]", default=1, min=0, max=10,
              source="assumption: one sample of computation delay (docs/DESIGN.md)"),
    ParamSpec("table.gravity_m_s2", "double", "m/s^2", "gravitational acceleration along -z",
              default=9.81, min=0.0, max=20.0, source="standard gravity, rounded"),
    ParamSpec("table.rotor.mass_kg", "double", "kg", "mass m of the levitated rotor",
              min=1.0, max=1e5, source="paper: Table 1 (RTP1 1867 kg); RTP2: assumption"),
    ParamSpec("table.rotor.cog_m", "double_array", "m",
              "r_BC: centre of gravity C of the rotor relative to the reference point B (31)",
              min=-1.0, max=1.0, source="paper: Table 2 (RTP1); RTP2: assumption", length=3),
    ParamSpec("table.rotor.inertia_x_kgm2", "double", "kg m^2",
              "J_x: moment of inertia about the x axis through B, as it enters (32)",
              min=1e-3, max=1e6, source="assumption: steel disc of the table's diameter"),
    ParamSpec("table.rotor.inertia_y_kgm2", "double", "kg m^2",
              "J_y: moment of inertia about the y axis through B, as it enters (32)",
              min=1e-3, max=1e6, source="assumption: steel disc of the table's diameter"),
    ParamSpec("table.rotor.inertia_xy_kgm2", "double", "kg m^2",
              "J_xy: off-diagonal inertia element about B, as it enters (32)",
              min=-1e5, max=1e5, source="paper: Table 2 (RTP1 36 kg m^2); RTP2: assumption"),
    ParamSpec("table.payload.max_mass_kg", "double", "kg",
              "heaviest workpiece the table is specified for (with_payload refuses more)",
              min=0.0, max=1e5, source="paper: +1000 kg (RTP1, Fig. 9/10), 1900 kg (RTP2, "
              "Fig. 13)"),
    ParamSpec("table.payload.cog_limit_m", "double_array", "m",
              "largest |x|, |y|, |z| of a workpiece's centre of gravity relative to B "
              "(with_payload refuses a workpiece beyond: it is not on this table)",
              min=0.0, max=5.0, source="assumption: the table's radius in x and y, 1 m above "
              "and below B", length=3),
    *_sensor_fields(),
    *_actuator_fields(),
    ParamSpec("table.contact.stiffness_n_per_m", "double", "N/m",
              "stiffness of one safety-bearing contact (one per pair and side)",
              min=1e3, max=1e13, source="assumption: stiff enough that a rotor hitting at "
              "0.1 m/s penetrates only a few um"),
    ParamSpec("table.contact.damping_n_s_per_m", "double", "N s/m",
              "damping of one safety-bearing contact", min=0.0, max=1e11,
              source="assumption: damping ratio about 0.7 for an eighth of the rotor mass"),
)

TABLE_PARAMETERS_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in TABLE_PARAMETERS}
if len(TABLE_PARAMETERS_BY_NAME) != len(TABLE_PARAMETERS):  # pragma: no cover - guard
    raise RuntimeError("duplicate name in TABLE_PARAMETERS")
