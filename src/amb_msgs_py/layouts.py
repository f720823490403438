"""One definition per topic layout: every topic is a ``std_msgs/Float64MultiArray``.

A message's ``data`` is ``[seq, t_sample, t_origin_wall, v_0, ..., v_{n-1}]``:

- ``seq``: index k of the plant sample the message derives from (exact as a float up to 2**53);
- ``t_sample``: the sample time k * T_S in seconds (simulation / table time);
- ``t_origin_wall``: wall-clock time (``time.time()``, s) at which the plant took sample k, passed on
  unchanged downstream, so any receiver can measure the latency since the sensor sample.

``layout.dim`` holds one dimension whose ``label`` lists every element with its unit, e.g.
``seq,t_sample[s],t_origin_wall[s],dx[m],...``; receivers check it, so a message of another
layout is refused instead of being misread.  Packing and unpacking use the buffer protocol: no
per-element Python loops.

The control path uses the serialized form directly (``serialize`` / ``unpack_serialized``): for a
fixed layout the CDR bytes of a message are a constant prefix (encapsulation, ``layout``, data
length) followed by the float64 data, so packing is one concatenation and validating is one
prefix comparison.  The bytes are exactly what ``rclpy.serialization.serialize_message`` gives,
so ordinary subscribers see ordinary messages.  The header goes through ``struct`` (three floats
are cheaper there than through a numpy array) and the finite check of a received message is one
Python sum over its floats (docs/performance.md).
"""

from __future__ import annotations

import array
import math
import struct
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

HEADER = (("seq", "1"), ("t_sample", "s"), ("t_origin_wall", "s"))
HEADER_SIZE = len(HEADER)
_HEADER_STRUCT = struct.Struct("<3d")      # CDR data is little endian (the prefix says so)

DOF = ("dx", "dy", "dz", "phi_x", "phi_y")
DOF_UNITS = ("m", "m", "m", "rad", "rad")
VELOCITY_UNITS = ("m/s", "m/s", "m/s", "rad/s", "rad/s")
FORCE = ("Fx", "Fy", "Fz", "Mx", "My")
FORCE_UNITS = ("N", "N", "N", "N m", "N m")
SENSORS = tuple(f"S{k}" for k in range(1, 7))
ACTUATORS = tuple(f"M{j}" for j in range(1, 11))


class LayoutError(ValueError):
    """A received message does not have the layout its topic promises."""


class LengthError(LayoutError):
    """Wrong number of elements."""


class LabelError(LayoutError):
    """``layout.dim`` labels differ from the topic's layout."""


class NonFiniteError(LayoutError):
    """NaN or Inf among the values."""


class Sample(NamedTuple):
    """An unpacked message: header fields and the payload as a float64 array (a view)."""

    seq: int
    t_sample: float
    t_origin_wall: float
    values: np.ndarray


@dataclass(frozen=True)
class TopicLayout:
    """The layout of one topic: labelled payload elements with units.

    ``pack`` builds a message from a payload array of shape ``(size,)``; ``unpack`` validates a
    received message and returns a :class:`Sample`.
    """

    name: str
    elements: tuple[tuple[str, str], ...]
    label: str = field(init=False)
    size: int = field(init=False)
    _prefix: bytes = field(init=False, repr=False)
    _checked_spans: tuple = field(init=False, repr=False)
    _raw_size: int = field(init=False, repr=False)
    _spans: tuple = field(init=False, repr=False)
    _all: struct.Struct = field(init=False, repr=False)
    _last: list = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        all_elements = HEADER + self.elements
        object.__setattr__(self, "label", ",".join(f"{n}[{u}]" for n, u in all_elements))
        object.__setattr__(self, "size", len(self.elements))
        # XCDR1 little endian after a 4-byte encapsulation header: dim count, label (length,
        # chars, NUL), pad to 4, size, stride, data_offset, data count, pad to 8, float64 data.
        # Padding bytes are not defined (serializers leave garbage), so they are not compared.
        n = HEADER_SIZE + self.size
        label = self.label.encode() + b"\0"
        after_label = 4 + 4 + 4 + len(label)
        pad4 = -(after_label - 4) % 4
        after_counts = after_label + pad4 + 16
        pad8 = -(after_counts - 4) % 8
        prefix = b"".join((b"\x00\x01\x00\x00", np.uint32(1).tobytes(),
                           np.uint32(len(label)).tobytes(), label, bytes(pad4),
                           np.array([n, n, 0, n], dtype="<u4").tobytes(), bytes(pad8)))
        template = serialize_message(Float64MultiArray(layout=self._layout(), data=[0.0] * n))
        if len(template) != len(prefix) + 8 * n:  # pragma: no cover - a different CDR flavour
            raise RuntimeError(f"{self.name}: unexpected CDR size {len(template)}")
        object.__setattr__(self, "_prefix", prefix)
        object.__setattr__(self, "_checked_spans",
                           ((0, after_label), (after_label + pad4, after_counts)))
        # the same for `unpack_serialized`: the expected bytes of each span and where it starts
        object.__setattr__(self, "_raw_size", len(prefix) + 8 * n)
        object.__setattr__(self, "_spans", tuple((prefix[a:b], a)
                                                 for a, b in self._checked_spans))
        object.__setattr__(self, "_all", struct.Struct(f"<{n}d"))
        # the last (bytes, Sample) `unpack_serialized` checked: in one process a message goes
        # to each subscription of its topic as the same bytes object (the position sample to
        # the controller and the actuators), checked once; one tuple, replaced whole
        object.__setattr__(self, "_last", [(None, None)])

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.elements)

    def index(self, name: str) -> int:
        """Index of a payload element in ``Sample.values``."""
        return self.names.index(name)

    def _layout(self) -> MultiArrayLayout:  # a fresh object: messages own their layout
        n = HEADER_SIZE + self.size
        return MultiArrayLayout(
            dim=[MultiArrayDimension(label=self.label, size=n, stride=n)], data_offset=0)

    def _payload(self, values) -> np.ndarray:
        payload = np.asarray(values, dtype=np.float64)
        if payload.shape != (self.size,):
            raise LengthError(
                f"{self.name}: expected {self.size} payload values ({', '.join(self.names)}), "
                f"got shape {payload.shape}")
        return payload

    def pack(self, values: np.ndarray, seq: int, t_sample: float,
             t_origin_wall: float) -> Float64MultiArray:
        """Message with header and ``values`` (shape ``(size,)``, float64)."""
        payload = self._payload(values)
        data = array.array("d", (float(seq), float(t_sample), float(t_origin_wall)))
        data.frombytes(payload.tobytes())
        return Float64MultiArray(layout=self._layout(), data=data)

    def serialize(self, values: np.ndarray, seq: int, t_sample: float,
                  t_origin_wall: float) -> bytes:
        """CDR bytes of ``pack(values, ...)`` (what ``Publisher.publish`` accepts), fast."""
        if not (type(values) is np.ndarray and values.dtype == np.float64
                and values.shape == (self.size,)):
            values = self._payload(values)
        return b"".join((self._prefix, _HEADER_STRUCT.pack(seq, t_sample, t_origin_wall),
                         values.tobytes()))

    def unpack_serialized(self, raw: bytes, check_finite: bool = True) -> Sample:
        """Validate CDR bytes of a message of this layout and return its :class:`Sample`
        (its values a read-only view of `raw`)."""
        if type(raw) is not bytes:
            raw = bytes(raw)
        last_raw, last = self._last[0]
        if raw is last_raw and check_finite:
            return last
        (label, at_label), (counts, at_counts) = self._spans
        if (len(raw) != self._raw_size or not raw.startswith(label, at_label)
                or not raw.startswith(counts, at_counts)):
            try:  # not ours: deserialize to say exactly what is wrong
                msg = deserialize_message(raw, Float64MultiArray)
            except Exception as err:
                raise LayoutError(f"{self.name}: not a Float64MultiArray ({err})") from err
            return self.unpack(msg, check_finite)
        offset = len(self._prefix)
        every = self._all.unpack_from(raw, offset)
        # A sum is finite only if every element is (inf - inf is nan): the elementwise check
        # (with the names of the bad elements) only when it is not.
        if check_finite and not math.isfinite(sum(every)):
            return self._checked(np.frombuffer(raw, dtype=np.float64, offset=offset), True)
        seq, t_sample, t_origin = every[0], every[1], every[2]
        if seq < 0 or seq != int(seq):
            raise LayoutError(f"{self.name}: seq must be a non-negative integer, got {seq!r}")
        sample = Sample(int(seq), t_sample, t_origin,
                        np.frombuffer(raw, dtype=np.float64, offset=offset + 8 * HEADER_SIZE))
        if check_finite:
            self._last[0] = (raw, sample)
        return sample

    def unpack(self, msg: Float64MultiArray, check_finite: bool = True) -> Sample:
        """Validate ``msg`` (length, labels, finite values) and return its :class:`Sample`."""
        data = np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.zeros(0)
        expected = HEADER_SIZE + self.size
        if data.shape[0] != expected:
            raise LengthError(
                f"{self.name}: expected {expected} elements ({self.label}), got {data.shape[0]}")
        dims = msg.layout.dim
        if len(dims) != 1 or dims[0].label != self.label:
            got = ";".join(d.label for d in dims) if dims else "no dim"
            raise LabelError(f"{self.name}: expected layout label '{self.label}', got '{got}'")
        return self._checked(data, check_finite)

    def _checked(self, data: np.ndarray, check_finite: bool) -> Sample:
        # A sum is finite only if every element is (inf - inf is nan): one pass, no temporaries.
        if check_finite and not math.isfinite(data.sum()) and not np.isfinite(data).all():
            bad = [self._element_name(k) for k in np.flatnonzero(~np.isfinite(data))[:5]]
            raise NonFiniteError(f"{self.name}: non-finite values in {', '.join(bad)}")
        seq, t_sample, t_origin = data[:HEADER_SIZE].tolist()
        if seq < 0 or seq != int(seq):
            raise LayoutError(f"{self.name}: seq must be a non-negative integer, got {seq!r}")
        return Sample(int(seq), t_sample, t_origin, data[HEADER_SIZE:])

    def _element_name(self, k: int) -> str:
        return (HEADER + self.elements)[k][0]


def _per(names: tuple[str, ...], units: tuple[str, ...] | str, prefix: str = ""):
    if isinstance(units, str):
        units = (units,) * len(names)
    return tuple((prefix + n, u) for n, u in zip(names, units))


# Plant simulator -> sensors: raw gap signals of S1..S6.
GAPS = TopicLayout("gaps", _per(SENSORS, "m"))
# Plant simulator -> analysis: ground truth pose, velocity and actual coil currents.
TRUTH = TopicLayout("truth", _per(DOF, DOF_UNITS) + _per(DOF, VELOCITY_UNITS, "v_")
                    + _per(ACTUATORS, "A", "i_"))
# User / CNC -> plant simulator: external generalised disturbance force (machining).
DISTURBANCE = TopicLayout("disturbance", _per(FORCE, FORCE_UNITS))
# Commissioning -> controller: generalised force offsets added to the controller's output (the
# current steps and multisines of `amb commission`), only while commissioning is enabled.
EXCITATION = TopicLayout("excitation", _per(FORCE, FORCE_UNITS, "exc_"))
# Sensors -> controller, actuators: q = J_SB x_s (2) and its backward-difference velocity.
POSITION = TopicLayout("position", _per(DOF, DOF_UNITS) + _per(DOF, VELOCITY_UNITS, "v_"))
# User / CNC -> controller: position and tilt setpoints.
REFERENCE = TopicLayout("reference", _per(DOF, DOF_UNITS))
# Controller -> actuators: generalised force command F_q (the paper's k_i u), and whether the
# actuators must drive their landing currents instead (the estimate is not trusted): one sample,
# one message, so the hand-over happens at the same sample in every process layout.
COMMAND = TopicLayout("command", _per(FORCE, FORCE_UNITS)
                      + (("landing_currents", "1=drive the landing currents"),))
# Actuators -> plant simulator: coil current references of M1..M10.
CURRENT_REF = TopicLayout("current_ref", _per(ACTUATORS, "A", "i_"))
# Sensors -> controller, CNC: which sensors the pose comes from (a faulty one isolated and left
# out), whether the others still determine the pose, and a residual fault that could not be
# isolated; the controller lands when the pose is unobservable.
SENSOR_HEALTH = TopicLayout("sensor_health", _per(SENSORS, "1=excluded", "excluded_") + (
    ("observable", "1=pose observable from the sensors in use"),
    ("inconsistent", "1=residual fault not isolated"), ("degraded", "1=excluded or inconsistent")))
# Plant simulator (amplifiers) -> actuators: the coil currents M1..M10 measured at the sample,
# and the seq of the reference the coils followed over the period before it.
CURRENTS = TopicLayout("currents", _per(ACTUATORS, "A", "i_") + (
    ("ref_seq", "seq of the current_ref applied over the last period,-1=none yet,-2=unknown"),))
# Actuators -> controller, CNC: which coil pairs no longer follow their current reference (left
# out of the allocation), and whether the others still hold the table; the controller lands
# (controlled) when they cannot.
COIL_FAULT_CODES = ("follows", "open", "stuck")
COIL_HEALTH = TopicLayout("coil_health", _per(ACTUATORS, "0=follows,1=open,2=stuck", "failed_") + (
    ("levitation_possible", "1=the other pairs control every DOF and hold the table"),
    ("degraded", "1=a pair left out")))
# Controller -> user: per DOF reference, feedback (estimate), error, output; mode; T_sigma per DOF.
MODES = ("cascade", "sliding_mode", "decoupled")
STATE = TopicLayout(
    "state",
    _per(DOF, DOF_UNITS, "ref_") + _per(DOF, DOF_UNITS, "fb_") + _per(DOF, DOF_UNITS, "err_")
    + _per(DOF, FORCE_UNITS, "out_") + (("mode", "0=cascade,1=sliding_mode,2=decoupled"),)
    + _per(DOF, "s", "t_sigma_"))

# Controller -> CNC, actuators: the operating state machine (published on change, latched).
MACHINE_STATES = ("landed", "lifting", "levitating", "ready", "landing", "fault")
MACHINE_STATE = TopicLayout("machine_state", (
    ("state", "0=landed,1=lifting,2=levitating,3=ready,4=landing,5=fault"),
    ("ready", "1=ready for machining"), ("landing_currents", "1=actuators drive landing currents"),
    ("fault", "1=fault latched"),
    ("degraded", "1=a sensor or coil pair left out (sensors/health, actuators/health)")))
# Controller -> CNC: vibration per DOF over a sliding window, zone 0..3 = A..D (ISO 14839-2 manner).
VIBRATION = TopicLayout("vibration", _per(DOF, DOF_UNITS, "rms_") + _per(DOF, DOF_UNITS, "peak_")
                        + _per(DOF, "0=A,1=B,2=C,3=D", "zone_"))
# CNC -> controller (what the controller is told) and -> plant_sim (what the simulated table
# carries): a workpiece rigidly on the table, cog relative to B, inertia about its own cog.
WORKPIECE = TopicLayout("workpiece", (
    ("mass", "kg"), ("cog_x", "m"), ("cog_y", "m"), ("cog_z", "m"),
    ("inertia_x", "kg m^2"), ("inertia_y", "kg m^2"), ("inertia_xy", "kg m^2")))

# CNC -> controller: the spindle speed and the cutting edges per revolution (drill lips, mill
# teeth), published while the spindle turns (the harmonic feed-forward fades out without it).
SPINDLE = TopicLayout("spindle", (("speed", "rpm"), ("teeth", "1=cutting edges per revolution")))

ALL_LAYOUTS = (GAPS, TRUTH, DISTURBANCE, EXCITATION, POSITION, REFERENCE, COMMAND, CURRENT_REF,
               STATE, MACHINE_STATE, VIBRATION, WORKPIECE, SENSOR_HEALTH, SPINDLE, CURRENTS,
               COIL_HEALTH)
