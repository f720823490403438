"""The hardware boundary of the table (no rclpy): what a driver implements, and the one layer
above every driver that turns its raw values into SI units and keeps the coils safe.

Two parts, as ros2_control splits a hardware interface from the controllers:

- :class:`Driver` is what a machine builder writes for an I/O board: open it, read the next
  sample of the six gap sensors (and the ten measured coil currents where the board has them)
  with the board's sample index and time, write the ten current references, enable or disable
  the amplifiers, count what went wrong on the transport.  Everything a driver sees is in the
  board's own units (ADC volts, DAC volts, counts).  Implementations: the plant simulator
  (`amb_hardware.sim.SimulatedBoard`) and the example UDP transport to a board
  (`amb_hardware.udp.UdpBoard`, with its emulator `amb_hardware.emulator`).
- :class:`Hardware` wraps one driver and is what the hardware node talks to, in SI units:

  - calibration (`Calibration`, from the ``hardware.*`` parameters of the table config):
    gap ``x_m = sensor_gain * raw + sensor_offset_m`` per sensor, coil current
    ``i_a = current_gain * raw + current_offset_a`` per coil (the same gain both ways: the
    reference a driver writes is ``(i_ref - current_offset_a) / current_gain``), so the topics
    always carry metres and amperes;
  - current limits: every reference is clamped to +-``table.actuators.current_limit_a`` before
    it reaches the driver (counted);
  - a write watchdog counted in the board's samples (never on a wall clock): no ``write`` for
    ``hardware.watchdog_s`` of samples and the landing currents are written; ``hardware.landing_s``
    of samples later the amplifiers are disabled.  Latched: ``write`` is ignored until ``enable``
    is called again.  It runs on every ``read``, below every ROS node; a board has its own on its
    side (the emulator's does the same), because a host that stops calling ``read`` stops this one.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from amb_model import TableModel
from amb_model.schema import N_ACTUATORS, N_SENSORS, ParamSpec

__all__ = ["HARDWARE_PARAMETERS", "TRANSPORT_FAULTS", "WATCHDOG_STATES", "Calibration",
           "CalibrationError", "Driver", "FaultReport", "Hardware", "HardwareConfig", "RawSample",
           "Reading"]

#: The ``hardware.*`` parameters a table config may carry (defaults: identity calibration).
HARDWARE_PARAMETERS = (
    ParamSpec("hardware.sensor_gain", "double_array", "m per board unit",
              "gain of each gap sensor channel S1..S6: x_m = gain * raw + offset",
              default=(1.0,) * N_SENSORS, min=-1e3, max=1e3, length=N_SENSORS,
              source="commissioning: calibrate against feeler gauges"),
    ParamSpec("hardware.sensor_offset_m", "double_array", "m",
              "offset of each gap sensor channel S1..S6 (the signal at the operating point is 0)",
              default=(0.0,) * N_SENSORS, min=-0.01, max=0.01, length=N_SENSORS,
              source="commissioning: rotor on the lower bearings, then the upper ones"),
    ParamSpec("hardware.current_gain", "double_array", "A per board unit",
              "gain of each coil current channel M1..M10, reference and measurement: "
              "i_a = gain * raw + offset", default=(1.0,) * N_ACTUATORS, min=-1e4, max=1e4,
              length=N_ACTUATORS, source="amplifier data sheet, checked at commissioning"),
    ParamSpec("hardware.current_offset_a", "double_array", "A",
              "offset of each coil current channel M1..M10",
              default=(0.0,) * N_ACTUATORS, min=-100.0, max=100.0, length=N_ACTUATORS,
              source="commissioning: amplifiers enabled at zero reference"),
    ParamSpec("hardware.watchdog_s", "double", "s",
              "no write for this long (counted in board samples): landing currents, then "
              "disable; longer than the nodes' own silence watchdogs (30 ms), so theirs act "
              "first and this one is the last line", default=0.05, min=0.0005, max=1.0),
    ParamSpec("hardware.landing_s", "double", "s",
              "how long the watchdog's landing currents are held before the amplifiers are "
              "disabled (counted in board samples)", default=0.5, min=0.0, max=60.0),
)
_SPECS = {spec.name: spec for spec in HARDWARE_PARAMETERS}
#: `Hardware.watchdog`: armed and fed; landing currents written; amplifiers disabled (latched).
WATCHDOG_STATES = ("ok", "landing", "off")


class CalibrationError(ValueError):
    """A ``hardware.*`` parameter is of the wrong shape, not finite, out of range or a gain is 0."""


def _vector(params, name: str) -> np.ndarray:
    spec = _SPECS[name]
    raw = params.get(name, spec.default)
    try:
        value = np.array(raw, dtype=float).reshape(-1)
    except (TypeError, ValueError) as err:
        raise CalibrationError(f"{name}: expected {spec.length} numbers, got {raw!r}") from err
    if value.shape != (spec.length,) or not np.all(np.isfinite(value)):
        raise CalibrationError(f"{name}: expected {spec.length} finite numbers, got {raw!r}")
    bad = np.flatnonzero((value < spec.min) | (value > spec.max))
    if bad.size:
        k = int(bad[0])
        raise CalibrationError(f"{name}[{k}]: expected a value in [{spec.min:g}, {spec.max:g}] "
                               f"{spec.unit}, got {value[k]!r}")
    value.flags.writeable = False
    return value


def _scalar(params, name: str) -> float:
    spec = _SPECS[name]
    raw = params.get(name, spec.default)
    if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw) \
            or not spec.min <= raw <= spec.max:
        raise CalibrationError(f"{name}: expected a number in [{spec.min:g}, {spec.max:g}] "
                               f"{spec.unit}, got {raw!r}")
    return float(raw)


@dataclass(frozen=True)
class Calibration:
    """Per-channel gain and offset from board units to SI units (module docstring).

    Attributes
    ----------
    sensor_gain, sensor_offset_m : ndarray (6,)
    current_gain, current_offset_a : ndarray (10,)
    """

    sensor_gain: np.ndarray = field(default_factory=lambda: np.ones(N_SENSORS))
    sensor_offset_m: np.ndarray = field(default_factory=lambda: np.zeros(N_SENSORS))
    current_gain: np.ndarray = field(default_factory=lambda: np.ones(N_ACTUATORS))
    current_offset_a: np.ndarray = field(default_factory=lambda: np.zeros(N_ACTUATORS))

    def __post_init__(self) -> None:
        for name in ("sensor_gain", "current_gain"):
            gain = getattr(self, name)
            if np.any(gain == 0.0):
                raise CalibrationError(f"hardware.{name}: a gain of 0 maps every reading to its "
                                       f"offset, got {gain.tolist()}")
        identity = (np.all(self.sensor_gain == 1.0) and not np.any(self.sensor_offset_m)
                    and np.all(self.current_gain == 1.0) and not np.any(self.current_offset_a))
        object.__setattr__(self, "identity", bool(identity))

    def gaps_m(self, raw: np.ndarray) -> np.ndarray:
        """Board units (6,) -> gap signals S1..S6 (m)."""
        return raw if self.identity else self.sensor_gain * raw + self.sensor_offset_m

    def gaps_raw(self, gaps_m: np.ndarray) -> np.ndarray:
        """Gap signals (m) -> board units: what a board with this calibration reads."""
        return gaps_m if self.identity else (gaps_m - self.sensor_offset_m) / self.sensor_gain

    def currents_a(self, raw: np.ndarray) -> np.ndarray:
        """Board units (10,) -> coil currents M1..M10 (A)."""
        return raw if self.identity else self.current_gain * raw + self.current_offset_a

    def currents_raw(self, currents_a: np.ndarray) -> np.ndarray:
        """Coil currents (A) -> board units (the reference a driver writes)."""
        if self.identity:
            return currents_a
        return (currents_a - self.current_offset_a) / self.current_gain


@dataclass(frozen=True)
class HardwareConfig:
    """Calibration and the safety layer's times (``hardware.*`` parameters).

    Build with :meth:`from_parameters` from the flat parameters of a table config
    (``amb_model.config.load_parameters``) or of a node; missing names take their defaults.
    """

    calibration: Calibration = field(default_factory=Calibration)
    watchdog_s: float = 0.05
    landing_s: float = 0.5

    @classmethod
    def from_parameters(cls, params) -> HardwareConfig:
        """Raises :class:`CalibrationError` naming the parameter."""
        unknown = sorted(n for n in params if n.startswith("hardware.") and n not in _SPECS)
        if unknown:
            raise CalibrationError(f"{unknown[0]}: expected one of {', '.join(_SPECS)}, "
                                   "got an unknown name")
        calibration = Calibration(*(_vector(params, f"hardware.{name}") for name in (
            "sensor_gain", "sensor_offset_m", "current_gain", "current_offset_a")))
        return cls(calibration, _scalar(params, "hardware.watchdog_s"),
                   _scalar(params, "hardware.landing_s"))

    def samples(self, seconds: float, sample_time_s: float) -> int:
        """A time of this config in board samples (at least 1)."""
        return max(1, math.ceil(seconds / sample_time_s - 1e-9))


class RawSample(NamedTuple):
    """One sample as a driver reads it (board units).

    seq : int
        The board's sample index k (consecutive at T_S on the board's clock).
    t_sample_s : float
        k T_S on the board's clock.
    gaps : ndarray (6,)
    currents : ndarray (10,) or None
        Measured coil currents, if the board has them.
    status : int
        The board's status bits (``amb_hardware.frames`` for the example transport; 0 if none).
    ref_seq : int
        The seq of the written references that drove the coils over the period that ended at
        this sample (the board says which it applied); -1 none (amplifiers off, nothing written
        yet), -2 not known (a board that does not say, or currents that were not the host's).
    """

    seq: int
    t_sample_s: float
    gaps: np.ndarray
    currents: np.ndarray | None
    status: int = 0
    ref_seq: int = -2


class Reading(NamedTuple):
    """One sample in SI units: gap signals S1..S6 (m), measured coil currents (A) or None, and
    `RawSample.ref_seq`."""

    seq: int
    t_sample_s: float
    gaps_m: np.ndarray
    currents_a: np.ndarray | None
    status: int
    ref_seq: int = -2


@dataclass
class FaultReport:
    """What went wrong below ROS since ``configure``.

    Transport counters (a driver's ``transport_faults``): ``lost`` samples (sequence gaps),
    ``late`` reads (no sample within the read's time-out), ``duplicated`` and ``out_of_order``
    sample frames (dropped), ``corrupted`` frames (size, magic, version or checksum wrong;
    dropped).  Safety layer: ``clamped`` writes (a reference beyond its current limit),
    ``ignored_writes`` (while the watchdog has the coils), ``watchdog_trips``, ``watchdog``
    (one of :data:`WATCHDOG_STATES`), ``enabled``, and the board's last ``board_status`` bits.
    """

    lost: int = 0
    late: int = 0
    duplicated: int = 0
    out_of_order: int = 0
    corrupted: int = 0
    clamped: int = 0
    ignored_writes: int = 0
    watchdog_trips: int = 0
    watchdog: str = "ok"
    enabled: bool = False
    board_status: int = 0

    @property
    def sensor_faults(self) -> int:
        """Samples the host did not get as they were sent: lost, duplicated, out of order or
        corrupted (each one is a missing sample to the nodes above)."""
        return self.lost + self.duplicated + self.out_of_order + self.corrupted

    def counters(self) -> dict[str, int]:
        """The integer fields by name (for /diagnostics)."""
        return {name: int(getattr(self, name)) for name in (
            "lost", "late", "duplicated", "out_of_order", "corrupted", "clamped",
            "ignored_writes", "watchdog_trips", "board_status")}


TRANSPORT_FAULTS = ("lost", "late", "duplicated", "out_of_order", "corrupted")


class Driver(abc.ABC):
    """What a driver for a table's I/O board implements (board units; no ROS, no SI).

    The board samples on its own clock at T_S; ``read_raw`` hands over its samples in order.
    """

    @abc.abstractmethod
    def open(self, model: TableModel, config: HardwareConfig) -> None:
        """Open the I/O (sockets, device files); the amplifiers stay disabled."""

    @abc.abstractmethod
    def read_raw(self, timeout_s: float = 0.0) -> RawSample | None:
        """The next sample, newer than every one returned before, waiting at most
        ``timeout_s`` (0: do not wait); None if there is none by then."""

    @abc.abstractmethod
    def write_raw(self, seq: int, currents: np.ndarray) -> None:
        """Send the ten current references (board units) that answer sample ``seq``."""

    @abc.abstractmethod
    def set_enabled(self, enabled: bool) -> None:
        """Enable or disable the coil amplifiers."""

    def tick(self) -> bool:
        """Simulated boards whose clock the host drives: advance one period (True).  A real
        board's clock runs by itself: False, nothing happens."""
        return False

    def sample_due_s(self, seq: int) -> float | None:
        """When sample `seq` of a board on its own clock is due at the host (``time.monotonic``
        s), as far as the driver can tell from the samples so far; None: not known."""
        return None

    def transport_faults(self) -> dict[str, int]:
        """Counters of :data:`TRANSPORT_FAULTS` (those the transport can see)."""
        return {}

    def close(self) -> None:
        """Release the I/O (the amplifiers are disabled first by `Hardware.close`)."""


class Hardware:
    """The one layer between the hardware node and a driver: SI units and safety (module
    docstring).  ``configure`` opens the driver; ``enable`` arms the watchdog.

    Parameters
    ----------
    driver : Driver
    """

    def __init__(self, driver: Driver) -> None:
        self.driver = driver
        self._configured = False
        self._enabled = False
        self._report = FaultReport()
        self.last: Reading | None = None

    # -- lifecycle ------------------------------------------------------------------------------
    def configure(self, model: TableModel, config: HardwareConfig,
                  landing_currents_a: np.ndarray) -> None:
        """Open the I/O for ``model`` with ``config``; ``landing_currents_a`` (10,) (A) are what
        the watchdog writes (e.g. `amb_actuators.landing.landing_currents(model)`)."""
        landing = np.asarray(landing_currents_a, dtype=float)
        if landing.shape != (N_ACTUATORS,) or not np.all(np.isfinite(landing)):
            raise ValueError(f"landing_currents_a: expected {N_ACTUATORS} finite currents (A), "
                             f"got {landing_currents_a!r}")
        self.model = model
        self.config = config
        self.calibration = config.calibration
        self._limit = np.asarray(model.current_limit_a, dtype=float)
        self._limit_list = self._limit.tolist()
        self._landing = np.clip(landing, -self._limit, self._limit)
        t_s = model.sample_time_s
        self.watchdog_samples = config.samples(config.watchdog_s, t_s)
        self.landing_samples = config.samples(config.landing_s, t_s) if config.landing_s else 0
        self._report = FaultReport()
        self._last_write_seq: int | None = None
        self._landing_since: int | None = None
        self.driver.open(model, config)
        self._configured = True

    def enable(self) -> None:
        """Enable the amplifiers and (re-)arm the watchdog: it counts from the newest sample."""
        self._require_configured("enable")
        self._report.watchdog = "ok"
        self._landing_since = None
        self._last_write_seq = self.last.seq if self.last is not None else None
        self.driver.set_enabled(True)
        self._enabled = self._report.enabled = True

    def disable(self) -> None:
        """Disable the amplifiers (the watchdog state is kept)."""
        if self._configured:
            self.driver.set_enabled(False)
        self._enabled = self._report.enabled = False

    def close(self) -> None:
        """Disable the amplifiers and release the I/O."""
        if self._configured:
            self.disable()
            self.driver.close()
            self._configured = False

    def _require_configured(self, what: str) -> None:
        if not self._configured:
            raise RuntimeError(f"Hardware.{what}: configure first")

    # -- per sample -----------------------------------------------------------------------------
    def tick(self) -> bool:
        """Advance a simulated board's clock one period (`Driver.tick`)."""
        return self.driver.tick()

    def read(self, timeout_s: float = 0.0) -> Reading | None:
        """The next sample in SI units (or None), after the watchdog has looked at it."""
        raw = self.driver.read_raw(timeout_s)
        if raw is None:
            return None
        cal = self.calibration
        currents = None if raw.currents is None else cal.currents_a(raw.currents)
        reading = Reading(raw.seq, raw.t_sample_s, cal.gaps_m(raw.gaps), currents, raw.status,
                          raw.ref_seq)
        self.last = reading
        self._report.board_status = raw.status
        if self._enabled:
            self._watch(raw.seq)
        return reading

    def _watch(self, seq: int) -> None:
        report = self._report
        if self._last_write_seq is None:   # armed by the first sample after enable
            self._last_write_seq = seq
        if report.watchdog == "ok" and seq - self._last_write_seq > self.watchdog_samples:
            report.watchdog = "landing"
            report.watchdog_trips += 1
            self._landing_since = seq
            self.driver.write_raw(seq, self.calibration.currents_raw(self._landing))
        if report.watchdog == "landing" and seq - self._landing_since >= self.landing_samples:
            report.watchdog = "off"
            self.driver.set_enabled(False)
            self._enabled = report.enabled = False

    def land(self) -> None:
        """Drive the landing currents now; ``hardware.landing_s`` of samples later the
        amplifiers are disabled (what the hardware node's deactivate does).  Writes are ignored
        from now on, as after a watchdog trip, until ``enable``."""
        if not self._enabled or self._report.watchdog != "ok":
            return
        seq = self.last.seq if self.last is not None else 0
        self._report.watchdog = "landing"
        self._landing_since = seq
        self.driver.write_raw(seq, self.calibration.currents_raw(self._landing))

    def hold(self, seq: int) -> None:
        """While landing: send the landing currents again as the answer to sample ``seq`` (a
        board whose clock steps on each answer, the simulator in lockstep, needs one per
        sample)."""
        if self._report.watchdog == "landing" and self._enabled:
            self.driver.write_raw(seq, self.calibration.currents_raw(self._landing))

    def write(self, i_ref: np.ndarray, seq: int | None = None) -> np.ndarray | None:
        """Send current references M1..M10 (A) answering sample ``seq`` (default: the newest
        read), clamped to the current limits.  Returns what was sent (A), or None while the
        watchdog holds the coils (landing currents or disabled: re-``enable`` first)."""
        self._require_configured("write")
        current = np.asarray(i_ref, dtype=float)
        values = current.tolist()     # the checks on floats: numpy's reductions cost more here
        if current.shape != (N_ACTUATORS,) or not math.isfinite(sum(values)):
            raise ValueError(f"Hardware.write: expected {N_ACTUATORS} finite currents (A), "
                             f"got {i_ref!r}")
        if self._report.watchdog != "ok":
            self._report.ignored_writes += 1
            return None
        for i, limit in zip(values, self._limit_list):
            if i > limit or i < -limit:
                current = np.clip(current, -self._limit, self._limit)
                self._report.clamped += 1
                break
        if seq is None:
            seq = self.last.seq if self.last is not None else 0
        self._last_write_seq = seq if self._last_write_seq is None else max(seq,
                                                                             self._last_write_seq)
        self.driver.write_raw(seq, self.calibration.currents_raw(current))
        return current

    # -- reports --------------------------------------------------------------------------------
    @property
    def watchdog(self) -> str:
        return self._report.watchdog

    @property
    def enabled(self) -> bool:
        return self._enabled

    def fault_report(self) -> FaultReport:
        """A copy of the counters, with the driver's transport faults."""
        report = FaultReport(**vars(self._report))
        for name, value in self.driver.transport_faults().items():
            setattr(report, name, int(value))
        return report
