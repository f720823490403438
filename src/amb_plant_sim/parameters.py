"""Parameters of the node that owns the table's clock, declared once (pure, no rclpy).

The plant simulator node (`amb_plant_sim.node`) and the hardware node (`amb_hardware.node`)
publish and take the same topics and share these parameters: the timing, the lockstep resend and
the realtime start-up resend, the ground truth's decimation, the simulated table's seed and
initial state, and the bound on a disturbance.  Each node adds its own (`wait_for_recorder`,
`start_answers` in plant_sim; `hardware`, `autostart`, ``udp.*`` in the hardware node).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from amb_model.schema import ParamSpec

__all__ = [
    "CLOCK_PERIOD",
    "INITIAL_STATE",
    "INITIAL_STATES",
    "MAX_DISTURBANCE_FRACTION",
    "RESEND_TIMEOUT",
    "SEED",
    "START_RESEND",
    "TIMING_MODE",
    "TIMING_MODES",
    "TRUTH_DECIMATION",
    "check_choices",
]

TIMING_MODES = ("lockstep", "realtime")
INITIAL_STATES = ("levitating", "landed")

TIMING_MODE = ParamSpec(
    "timing_mode", "string", "", "lockstep: one sample per answered sample, /clock published; "
    "realtime: paced at T_S by the wall clock (a board: by its own clock)", default="lockstep",
    choices=TIMING_MODES)
CLOCK_PERIOD = ParamSpec(
    "clock_period_s", "double", "s", "lockstep: period of /clock in simulated time",
    default=0.05, min=0.0005, max=1.0)
RESEND_TIMEOUT = ParamSpec(
    "resend_timeout_s", "double", "s", "lockstep: publish the newest sample again when no "
    "current references answered it for this long (wall clock)", default=0.2, min=0.01,
    max=10.0)
START_ANSWERS = ParamSpec(
    "start_answers", "integer", "samples", "realtime: samples published one by one, each once "
    "the previous was answered, before the wall clock paces them (the second step of the "
    "start-up handshake; a board on its own clock: its samples in order, until what it sent "
    "meanwhile is caught up)", default=20, min=1, max=100000)
START_RESEND = ParamSpec(
    "start_resend_s", "double", "s", "realtime start-up: the held sample is sent again after "
    "this long without its answer (keep it below the controller's position_silence_s, whose "
    "watchdog a repeated sample feeds)", default=0.01, min=0.001, max=1.0)
TRUTH_DECIMATION = ParamSpec(
    "truth_decimation", "integer", "samples", "publish plant_sim/truth (the simulator's ground "
    "truth) every N samples", default=1, min=1, max=10000, read_only=False)
INITIAL_STATE = ParamSpec(
    "initial_state", "string", "", "levitating: the simulated table starts at the operating "
    "point; landed: resting on the safety bearings", default="levitating",
    choices=INITIAL_STATES)
SEED = ParamSpec("seed", "integer", "", "seed of the simulated sensor noise", default=0, min=0)
MAX_DISTURBANCE_FRACTION = ParamSpec(
    "max_disturbance_fraction", "double", "1", "plant_sim/disturbance is refused (the previous "
    "force stays) where a component exceeds this multiple of the table's force limit in that "
    "DOF: a force the bearings cannot counter is not machining", default=2.0, min=0.01,
    max=100.0)


def check_choices(values: Mapping[str, object], specs: Iterable[ParamSpec]) -> None:
    """Raise ValueError naming the first parameter of ``specs`` with choices whose value in
    ``values`` is not one of them (a ROS descriptor only describes choices, it does not
    enforce them)."""
    for spec in specs:
        if spec.choices and values[spec.name] not in spec.choices:
            raise ValueError(f"{spec.name}: expected one of {', '.join(spec.choices)}, "
                             f"got {values[spec.name]!r}")
