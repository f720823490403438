"""``hardware`` node: the table's I/O behind the plant simulator's topics, as a managed
(lifecycle) node.

It publishes and subscribes what ``plant_sim`` does (`amb_plant_sim.node`), with the same
layouts, so the sensors, controller and actuators nodes run unchanged on either:
``plant_sim/gaps`` (S1..S6 in m, every sample, with the board's sample index and time),
``plant_sim/truth`` and ``plant_sim/disturbance`` / ``plant_sim/workpiece`` only where the
driver is the simulator, ``/clock`` in lockstep; it takes ``actuators/current_ref``.  Between the
topics and the driver sits `amb_hardware.interface.Hardware`: calibration to SI units, current
limits, the write watchdog.

Lifecycle, as a machine builder expects it:

- configure: the I/O is opened (``hardware:=sim`` the plant simulator, ``hardware:=udp`` the
  example UDP board; with ``udp.board_port:=0`` the node starts the board emulator itself) and the
  first sample is read; the amplifiers stay disabled and nothing is published;
- activate: the amplifiers are enabled and samples are published;
- deactivate: the landing currents, ``hardware.landing_s`` of board samples later the amplifiers
  are disabled (lockstep: the landing is run at once, in simulated time); nothing is published;
- cleanup / shutdown: the I/O is closed (a started emulator is stopped).

With ``autostart`` (default) the node configures itself at start and activates in lockstep at
once, in realtime once its start gate opens (:class:`amb_ros.common.StartGate`, the one of
``plant_sim``: the control path matched and the controller's ``machine_state`` heard); without
it, ``ros2 lifecycle set`` (the ``~/change_state`` service) drives it.  Realtime, once
activated by autostart: until the first answer comes back, a simulator's clock is not ticked (the rotor stays as it
lies) and the newest sample is sent again every ``start_resend_s`` instead of every period, so
the first samples of the 2 kHz stream do not fall out of the queue of a node that does not
spin yet (a board on its own clock runs on meanwhile, held by its own watchdog).

Timing: ``lockstep`` publishes sample k and writes the references answering it when they come;
the simulator then integrates one period at once, a board in its test mode when its command
frame arrives (the node waits up to ``udp.read_timeout_s`` for the next sample).  ``realtime``:
the board's clock owns the time; every T_S of the host's clock the node takes every sample that
arrived and publishes the newest (an older one is of no use by then: counted as skipped, a gap
to the nodes above; the simulator is ticked first, its clock is the host's), and writes each
reference the moment it arrives.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64MultiArray

from amb_actuators.landing import landing_currents
from amb_model.schema import TABLE_PARAMETERS, ParamSpec
from amb_msgs_py import CURRENT_REF, DISTURBANCE, GAPS, TRUTH, WORKPIECE, LayoutError
from amb_ros import params
from amb_ros.common import (
    CONTROL_PUBLISHER_QOS,
    CONTROL_QOS,
    DEFAULT_NAMESPACE,
    LATCHED_QOS,
    MONITOR_QOS,
    STEADY,
    Diagnostics,
    LoopStatistics,
    PublisherPin,
    StartGate,
    run_node,
)
from amb_ros.executor import FastPathGroup

from . import emulator
from .interface import HARDWARE_PARAMETERS, Hardware, HardwareConfig, Reading
from .sim import SimulatedBoard
from .udp import UdpBoard

HARDWARE_KINDS = ("sim", "udp")
TIMING_MODES = ("lockstep", "realtime")
_SUBSCRIBER_CHECK = 200
NODE_PARAMETERS = (
    ParamSpec("hardware", "string", "", "sim: the plant simulator behind the hardware contract; "
              "udp: an I/O board over the example UDP transport", default="sim",
              choices=HARDWARE_KINDS),
    ParamSpec("timing_mode", "string", "", "lockstep: one sample per answered sample, /clock; "
              "realtime: the board's clock", default="lockstep", choices=TIMING_MODES),
    ParamSpec("initial_state", "string", "", "levitating: the table starts at the operating "
              "point; landed: on the safety bearings (the simulator and the emulator)",
              default="levitating", choices=("levitating", "landed")),
    ParamSpec("seed", "integer", "", "seed of the simulated sensor noise", default=0, min=0),
    ParamSpec("autostart", "bool", "", "configure at start, activate when the control path "
              "runs; false: wait for lifecycle transitions", default=True),
    ParamSpec("clock_period_s", "double", "s", "lockstep: period of /clock in simulated time",
              default=0.05, min=0.0005, max=1.0),
    ParamSpec("resend_timeout_s", "double", "s", "lockstep: publish the newest sample again "
              "when no answer came for this long (wall clock)", default=0.2, min=0.01, max=10.0),
    ParamSpec("start_resend_s", "double", "s", "realtime, active until the first answer: the "
              "newest sample is sent again after this long without an answer (below the "
              "controller's position_silence_s)", default=0.01, min=0.001, max=1.0),
    ParamSpec("truth_decimation", "integer", "samples", "simulator: publish plant_sim/truth "
              "every N samples", default=1, min=1, max=10000, read_only=False),
    ParamSpec("max_disturbance_fraction", "double", "1", "simulator: plant_sim/disturbance is "
              "refused beyond this multiple of the table's force limit", default=2.0, min=0.01,
              max=100.0),
    ParamSpec("udp.board_port", "integer", "", "UDP port of the board on 127.0.0.1; 0: start "
              "the board emulator (in its test mode in lockstep)", default=0, min=0, max=65535),
    ParamSpec("udp.emulator_fifo_priority", "integer", "", "the started emulator runs under "
              "SCHED_FIFO at this priority (a board's clock does not wait for the host's load); "
              "0: normal scheduling", default=0, min=0, max=99),
    ParamSpec("udp.read_timeout_s", "double", "s", "lockstep over UDP: longest wait for the "
              "board's next sample after a write", default=0.05, min=0.0, max=5.0),
    ParamSpec("udp.connect_timeout_s", "double", "s", "configure: longest wait for the board's "
              "first sample", default=10.0, min=0.1, max=60.0),
)


class HardwareNode(params.RefusalsLogged, LifecycleNode):
    """The table's I/O as a lifecycle node (module docstring).

    Parameters
    ----------
    fast_path : bool
        Control-path subscriptions in a `FastPathGroup` (the `ControlLoop`'s wait set).
    driver_factory : callable, optional
        ``driver_factory(node) -> Driver``, called at configure: another board's driver
        (ground truth is published if it is a `SimulatedBoard`; the ``hardware`` parameter
        then only decides whether the simulator's inputs, ``plant_sim/disturbance`` and
        ``plant_sim/workpiece``, are subscribed); default: from the ``hardware`` parameter.
    """

    def __init__(self, fast_path: bool = True, driver_factory=None, **kwargs):
        kwargs.setdefault("namespace", DEFAULT_NAMESPACE)
        super().__init__("hardware", **kwargs)
        self._model = params.declare_table(self)
        self._table_values = {spec.name: self.get_parameter(spec.name).value
                              for spec in TABLE_PARAMETERS}
        hardware_values = params.declare(self, HARDWARE_PARAMETERS)
        self._hardware_config = HardwareConfig.from_parameters(hardware_values)
        self._hardware_values = hardware_values
        values = params.declare(self, NODE_PARAMETERS)
        for name, choices in (("hardware", HARDWARE_KINDS), ("timing_mode", TIMING_MODES),
                              ("initial_state", ("levitating", "landed"))):
            if values[name] not in choices:
                raise ValueError(f"{name}: expected one of {', '.join(choices)}, "
                                 f"got {values[name]!r}")
        self._values = values
        self.kind = values["hardware"]
        self.lockstep = values["timing_mode"] == "lockstep"
        self._truth_decimation = int(values["truth_decimation"])
        self._clock_every = max(1, round(values["clock_period_s"] / self._model.sample_time_s))
        self._resend_timeout = float(values["resend_timeout_s"])
        self._max_disturbance = values["max_disturbance_fraction"] * self._model.force_limit_q
        self._stats = LoopStatistics()
        self._last_deadline = None        # realtime: the previous tick's deadline (overruns)
        if not self.lockstep:             # reported from the start, zero or not
            for name in ("late_samples", "command_missing", "overruns"):
                self._stats.count(name, 0)
        self._driver_factory = driver_factory
        self.hardware: Hardware | None = None
        self._emulator = None
        self._active = False
        self._controller_seen = False
        self._command_seq = -1
        self._start_resend_s = float(values["start_resend_s"])
        self._answered = False            # realtime: the first answer since activation came
        self._held_since = 0.0
        self._last_progress = time.monotonic()
        self._truth_wanted = True
        self._publishers: list = []
        self.input_log: list[tuple[int, str, object]] = []
        self.resends = 0
        # Subscriptions and timers live as long as the node (a control loop's wait sets hold
        # them); they act only while there is something to act on.  Publishers come and go with
        # the configuration, as in the lifecycle demo.
        group = FastPathGroup() if fast_path else None
        self.create_subscription(Float64MultiArray, "actuators/current_ref", self._on_current_ref,
                                 CONTROL_QOS, callback_group=group, raw=True)
        if self.kind == "sim":
            self.create_subscription(Float64MultiArray, "plant_sim/disturbance",
                                     self._on_disturbance, CONTROL_QOS, callback_group=group,
                                     raw=True)
            self.create_subscription(Float64MultiArray, "plant_sim/workpiece", self._on_workpiece,
                                     LATCHED_QOS, raw=True)
        if self.lockstep:
            self.create_timer(self._resend_timeout, self._resend_if_stalled, clock=STEADY)
        else:
            self.create_subscription(Float64MultiArray, "controller/machine_state",
                                     self._on_machine_state, LATCHED_QOS, raw=True)
        self.add_post_set_parameters_callback(self._accept_parameters)
        self._current_ref_pin = PublisherPin(self, "actuators/current_ref", self._stats,
                                             "current_ref_foreign")
        self._machine_state_pin = PublisherPin(self, "controller/machine_state", self._stats,
                                               "machine_state_foreign")
        self._diagnostics = Diagnostics(self, self._stats, status=self._status)
        self.start_gate = StartGate(self, condition=lambda: self._controller_seen,
                                    condition_text="the controller's machine_state")
        if values["autostart"]:
            self.trigger_configure()
            if self.lockstep and self.hardware is not None:
                self.trigger_activate()

    # -- what the tests and tools read ----------------------------------------------------------
    @property
    def model(self):
        return self._model

    @property
    def sample_time_s(self) -> float:
        return self._model.sample_time_s

    @property
    def statistics(self) -> LoopStatistics:
        return self._stats

    @property
    def simulated(self) -> SimulatedBoard | None:
        """The simulator behind the contract (ground truth), or None for a real board."""
        driver = self.hardware.driver if self.hardware is not None else None
        return driver if isinstance(driver, SimulatedBoard) else None

    @property
    def plant(self):
        """The simulated plant (None with a board)."""
        return self.simulated.plant if self.simulated is not None else None

    @property
    def active(self) -> bool:
        return self._active

    # -- lifecycle ------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.hardware = self._open()
        except (OSError, RuntimeError, ValueError) as err:
            self.get_logger().error(f"configure failed: {err}")
            self._close()
            return TransitionCallbackReturn.FAILURE
        self._gaps_pub = self.create_lifecycle_publisher(Float64MultiArray, "plant_sim/gaps",
                                                         CONTROL_PUBLISHER_QOS)
        self._publishers = [self._gaps_pub]
        self._truth_pub = self._clock_pub = None
        if self.simulated is not None:
            self._truth_pub = self.create_lifecycle_publisher(
                Float64MultiArray, "plant_sim/truth", MONITOR_QOS)
            self._publishers.append(self._truth_pub)
        if self.lockstep:
            self._clock_pub = self.create_lifecycle_publisher(ClockMsg, "/clock", 10)
            self._publishers.append(self._clock_pub)
        self.get_logger().info(f"configured: {self.kind} I/O open, amplifiers disabled")
        return TransitionCallbackReturn.SUCCESS

    def _open(self) -> Hardware:
        landed = self._values["initial_state"] == "landed"
        if self._driver_factory is not None:
            driver = self._driver_factory(self)
        elif self.kind == "sim":
            driver = SimulatedBoard("lockstep" if self.lockstep else "host", landed=landed,
                                    seed=int(self._values["seed"]))
        else:
            port = int(self._values["udp.board_port"])
            if port == 0:
                self._emulator_config = self._config_file()
                self._emulator, port = emulator.spawn(
                    self._emulator_config, step_mode=self.lockstep, landed=landed,
                    seed=int(self._values["seed"]),
                    fifo_priority=int(self._values["udp.emulator_fifo_priority"]))
            driver = UdpBoard(port)
        # lockstep: the simulator answers a write at once, a board over a transport in a while
        self._read_timeout = (0.0 if isinstance(driver, SimulatedBoard)
                              else float(self._values["udp.read_timeout_s"]))
        hardware = Hardware(driver)
        hardware.configure(self._model, self._hardware_config, landing_currents(self._model))
        deadline = time.monotonic() + self._values["udp.connect_timeout_s"]
        while hardware.read(timeout_s=0.0 if isinstance(driver, SimulatedBoard) else 0.1) is None:
            if time.monotonic() > deadline:
                raise RuntimeError("no sample from the board within udp.connect_timeout_s")
            if isinstance(driver, UdpBoard):
                driver.hello()
        return hardware

    def _config_file(self) -> Path:
        """The node's table and hardware parameters as a params file for the emulator."""
        values = {k: v if isinstance(v, (str, bool, int, float)) else list(v)
                  for k, v in {**self._table_values, **self._hardware_values}.items()}
        with tempfile.NamedTemporaryFile("w", suffix=".yaml", prefix="amb_board_",
                                         delete=False) as handle:
            yaml.safe_dump({"/**": {"ros__parameters": values}}, handle)
        return Path(handle.name)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.hardware.enable()
        result = super().on_activate(state)
        self._active = True
        self._command_seq = -1
        # the first answer is awaited by autostart's handshake; an operator's activation is theirs
        self._answered = self.lockstep or not self._values["autostart"]
        self._held_since = 0.0
        self.get_logger().info("active: amplifiers enabled")
        if self.lockstep:
            self._publish(self.hardware.last)
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = False
        hardware = self.hardware
        hardware.land()
        if self.lockstep:   # the board steps on answers: run the landing in simulated time
            for _ in range(hardware.landing_samples + 2):
                if not hardware.enabled:
                    break
                hardware.hold(hardware.last.seq)
                hardware.read(self._read_timeout)
            hardware.disable()
        self.get_logger().info("deactivated: landing currents, then amplifiers disabled")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._close()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = False
        self._close()
        return TransitionCallbackReturn.SUCCESS

    def _close(self) -> None:
        for publisher in self._publishers:
            self.destroy_lifecycle_publisher(publisher)
        self._publishers = []
        if self.hardware is not None:
            self.hardware.close()
            self.hardware = None
        if self._emulator is not None:
            summary = emulator.stop(self._emulator)
            self._emulator = None
            self._emulator_config.unlink(missing_ok=True)
            if summary:
                self.get_logger().info(f"board emulator stopped: {summary}")

    def destroy_node(self):
        self._active = False
        self._close()
        return super().destroy_node()

    # -- per sample -----------------------------------------------------------------------------
    def _publish(self, reading: Reading) -> None:
        k, t = reading.seq, reading.t_sample_s
        wall = time.time()
        self._gaps_pub.publish(GAPS.serialize(reading.gaps_m, k, t, wall))
        self._last_progress = time.monotonic()
        plant = self.plant
        if plant is not None:
            if k and k % _SUBSCRIBER_CHECK == 0:
                self._truth_wanted = self._truth_pub.get_subscription_count() > 0
            if self._truth_wanted and k % self._truth_decimation == 0:
                truth = np.concatenate((plant.q, plant.dq, plant.coil_current))
                self._truth_pub.publish(TRUTH.serialize(truth, k, t, wall))
        if self._clock_pub is not None and k % self._clock_every == 0:
            msg = ClockMsg()
            msg.clock.sec = int(t)
            msg.clock.nanosec = round((t - int(t)) * 1e9)
            self._clock_pub.publish(msg)

    def _on_current_ref(self, msg: bytes, info: dict) -> None:
        if self._current_ref_pin.refused(info):
            return
        try:
            sample = CURRENT_REF.unpack_serialized(msg)
        except LayoutError as err:
            self._stats.count("current_ref_rejected")
            self.get_logger().warning(f"current_ref dropped: {err}", throttle_duration_sec=1.0)
            return
        hardware = self.hardware
        if not self._active or hardware is None:
            return
        if self.lockstep:
            if sample.seq != hardware.last.seq:
                self._stats.count("current_ref_stale")
                return
            t0 = time.perf_counter()
            hardware.write(sample.values, sample.seq)
            reading = hardware.read(self._read_timeout)
            self._stats.record_compute(time.perf_counter() - t0)
            if reading is None:
                self._stats.count("sample_missing")
                return
            self._publish(reading)
        elif sample.seq > self._command_seq:
            self._command_seq = sample.seq
            hardware.write(sample.values, sample.seq)
        else:
            self._stats.count("current_ref_stale")

    def _resend_if_stalled(self) -> None:
        if not self._active or time.monotonic() - self._last_progress < self._resend_timeout:
            return
        self._stats.count("resent")
        self.resends += 1
        if isinstance(self.hardware.driver, UdpBoard):   # the answer may be what was lost
            reading = self.hardware.read(0.0)
            if reading is not None:
                self._publish(reading)
                return
            self.hardware.driver.hello()
        self._publish(self.hardware.last)

    def _on_machine_state(self, msg: bytes, info: dict) -> None:
        if self._machine_state_pin.refused(info):
            return
        self._controller_seen = True

    def tick(self, deadline: float) -> None:
        """One period of the host's clock (realtime; called by the ControlLoop's pacing)."""
        hardware = self.hardware
        if hardware is None:
            return
        if not self._active:
            if hardware.enabled:          # deactivated: the landing runs on the board's clock
                hardware.tick()
                while hardware.read(0.0) is not None:
                    pass
                return
            while hardware.read(0.0) is not None:   # keep the socket drained
                pass
            if self._values["autostart"] and self.start_gate.poll():
                self.get_logger().info("control path matched and the controller runs: "
                                       "activating")
                self.trigger_activate()
            return
        if not self._answered:
            self._hold_until_answered()
            self._last_deadline = None
            return
        previous, self._last_deadline = self._last_deadline, deadline
        if previous is not None:          # the pacing skips whole missed periods: overruns
            skipped = round((deadline - previous) / self.sample_time_s) - 1
            if skipped > 0:
                self._stats.count("overruns", skipped)
        if time.monotonic() - deadline > 0.5 * self.sample_time_s:
            self._stats.count("late_samples")
        t0 = time.perf_counter()
        hardware.tick()
        newest = None
        while (reading := hardware.read(0.0)) is not None:
            if newest is not None:    # behind the board: an older sample is of no use now
                self._stats.count("samples_skipped")
            newest = reading
        if newest is None:
            self._stats.count("no_sample")
            return
        if self._command_seq >= 0 and self._command_seq < newest.seq - 1:
            self._stats.count("command_missing")
        self._publish(newest)
        self._stats.record_compute(time.perf_counter() - t0)

    def _hold_until_answered(self) -> None:
        """Realtime, active, before the first answer: no tick of a host-clocked simulator; the
        newest sample again every `start_resend_s`."""
        hardware = self.hardware
        newest = hardware.last
        while (reading := hardware.read(0.0)) is not None:   # a board's own clock runs on
            newest = reading
        if self._command_seq >= 0:
            self._answered = True
            self._stats.count("started")
            self.get_logger().info(f"sample {self._command_seq} answered: the clock runs")
            return
        now = time.monotonic()
        if now - self._held_since >= self._start_resend_s:
            if self._held_since:
                self._stats.count("start_resent")
            self._held_since = now
            self._publish(newest)

    # -- simulator inputs -----------------------------------------------------------------------
    def _on_disturbance(self, msg: bytes) -> None:
        if self.simulated is None:
            return
        try:
            force = DISTURBANCE.unpack_serialized(msg).values
            over = np.flatnonzero(np.abs(force) > self._max_disturbance)
            if over.size:
                j = int(over[0])
                raise ValueError(f"{DISTURBANCE.names[j]} = {force[j]:.4g} beyond "
                                 f"max_disturbance_fraction x the force limit "
                                 f"({self._max_disturbance[j]:.4g})")
        except (LayoutError, ValueError) as err:
            self._stats.count("disturbance_rejected")
            self.get_logger().warning(f"disturbance dropped: {err}", throttle_duration_sec=1.0)
            return
        self.simulated.disturbance_q = force.copy()
        self.input_log.append((self.plant.k, "disturbance", force.copy()))

    def _on_workpiece(self, msg: bytes) -> None:
        if self.simulated is None:
            return
        try:
            w = WORKPIECE.unpack_serialized(msg).values
            model = self._model if w[0] == 0.0 else self._model.with_payload(w[0], w[1:4], w[4:7])
        except (LayoutError, ValueError) as err:
            self._stats.count("workpiece_rejected")
            self.get_logger().warning(f"workpiece dropped: {err}")
            return
        self.simulated.set_model(model)
        self.input_log.append((self.plant.k, "workpiece", model))

    def _accept_parameters(self, parameters) -> None:
        for p in parameters:
            if p.name == "truth_decimation":
                self._truth_decimation = int(p.value)

    # -- diagnostics ----------------------------------------------------------------------------
    def _status(self) -> tuple[int, str, list[KeyValue]]:
        if self.hardware is None:
            return DiagnosticStatus.WARN, "unconfigured: I/O closed", []
        report = self.hardware.fault_report()
        values = [KeyValue(key=k, value=str(v)) for k, v in report.counters().items()]
        values += [KeyValue(key="watchdog", value=report.watchdog),
                   KeyValue(key="enabled", value=str(report.enabled))]
        if report.watchdog != "ok" and self._active:
            return DiagnosticStatus.ERROR, f"watchdog: {report.watchdog}", values
        if report.sensor_faults:
            message = (f"{report.sensor_faults} sample frames lost, duplicated, out of order "
                       "or corrupted")
            return DiagnosticStatus.WARN, message, values
        return DiagnosticStatus.OK, "active" if self._active else "inactive", values


def attach(loop, node: HardwareNode) -> None:
    """Realtime: the node takes the board's samples every T_S of the host's clock."""
    if not node.lockstep:
        loop.set_periodic(node.sample_time_s, node.tick)


def main(args=None) -> int:
    return run_node(HardwareNode, args, on_loop=attach)


if __name__ == "__main__":
    raise SystemExit(main())
