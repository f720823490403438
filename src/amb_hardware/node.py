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
activated by autostart, the start-up handshake (`HardwareNode._start_up`, the second step of
``plant_sim``'s): the newest sample, then the samples in order, each published once the one
before was answered, ``start_answers`` of them (a simulator's clock ticks once per answer; a
board on its own clock runs on, and what it sent meanwhile is published in order until none
waits), so that the first samples of the 2 kHz stream neither fall out of the queue of a node
that does not spin yet nor leave a gap while the nodes take their first, slow samples; an
unanswered sample is sent again every ``start_resend_s``.

Timing: ``lockstep`` publishes sample k and writes the references answering it when they come;
the simulator then integrates one period at once, a board in its test mode when its command
frame arrives (the node waits up to ``udp.read_timeout_s`` for the next sample).  ``realtime``:
the board's clock owns the time.  Every T_S of the host's clock (the simulator ticked first,
its clock is the host's) the node publishes the oldest sample that waits; a board's sample
that is not there yet is waited for up to T_S / 2, and the host's next tick moves by that
wait (or `PHASE_CREEP_S` earlier when it was there already), so that the ticks come just
before the samples.  Each reference is written the moment it arrives, and the next waiting
sample published at once; more than ``catch_up_samples`` waiting (the host fell behind): only
the newest (counted as skipped, a gap to the nodes above, which the controller coasts over or
judges), with the currents of the skipped ones still published, so that the actuators'
coil-fault residual follows every period the board reported.
"""

from __future__ import annotations

import collections
import tempfile
import time
from pathlib import Path

import yaml
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from amb_actuators.landing import landing_currents
from amb_model.schema import TABLE_PARAMETERS, ParamSpec
from amb_plant_sim import parameters as shared
from amb_ros import params
from amb_ros.common import DEFAULT_NAMESPACE, STEADY, Diagnostics, StartGate, run_node
from amb_ros.executor import FastPathGroup
from amb_ros.table_topics import TableTopics, attach

from . import emulator
from .interface import HARDWARE_PARAMETERS, Hardware, HardwareConfig, Reading
from .sim import SimulatedBoard
from .udp import UdpBoard

HARDWARE_KINDS = ("sim", "udp")
#: realtime, a board on its own clock: a sample already there at the tick moves the next tick
#: this much earlier (a wait for it moves it later by the wait), where the driver cannot tell
#: when the next sample is due (`Driver.sample_due_s`)
PHASE_CREEP_S = 10e-6
#: realtime, a board on its own clock that the driver can tell the sample times of: the next
#: tick comes this long before the next sample is due (the tick's own wake-up is late by a few
#: tens of us; a sample not there yet is waited for)
TICK_LEAD_S = 20e-6
#: realtime: the most samples of a start-up's backlog taken in order (1 s at 2 kHz)
START_BACKLOG = 2000
NODE_PARAMETERS = (
    ParamSpec("hardware", "string", "", "sim: the plant simulator behind the hardware contract; "
              "udp: an I/O board over the example UDP transport", default="sim",
              choices=HARDWARE_KINDS),
    shared.TIMING_MODE,
    shared.INITIAL_STATE,
    shared.SEED,
    ParamSpec("autostart", "bool", "", "configure at start, activate when the control path "
              "runs; false: wait for lifecycle transitions", default=True),
    shared.CLOCK_PERIOD,
    shared.RESEND_TIMEOUT,
    shared.START_ANSWERS,
    shared.START_RESEND,
    shared.TRUTH_DECIMATION,
    shared.MAX_DISTURBANCE_FRACTION,
    ParamSpec("catch_up_samples", "integer", "samples", "realtime, behind a board on its own "
              "clock (a host stall, a late tick): up to this many of its samples waiting are "
              "published in order, each as soon as the one before is answered (a short stall "
              "costs delay, not samples); more: the newest, a gap the controller coasts over "
              "or judges "
              "(max_missed_samples: after a longer stall the rotor has drifted too far for late "
              "samples to help); the start-up's backlog is always taken in order", default=10,
              min=0, max=1000),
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


class HardwareNode(params.RefusalsLogged, TableTopics, LifecycleNode):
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
        shared.check_choices(values, NODE_PARAMETERS)
        self._values = values
        self.kind = values["hardware"]
        self.lockstep = values["timing_mode"] == "lockstep"
        self._init_table_topics(values)
        self._driver_factory = driver_factory
        self.hardware: Hardware | None = None
        self._emulator = None
        self._active = False
        # realtime: the start-up handshake (`_start_up`) runs; the samples waiting, in order
        self._starting = False
        self._start_answered = 0
        self._waiting: collections.deque[Reading] = collections.deque()
        self._last_published: Reading | None = None
        self._start_answers = int(values["start_answers"])
        self._publishers: list = []
        # Subscriptions and timers live as long as the node (a control loop's wait sets hold
        # them); they act only while there is something to act on.  Publishers come and go with
        # the configuration, as in the lifecycle demo.
        group = FastPathGroup() if fast_path else None
        self._subscribe_table_inputs(group, simulator_inputs=self.kind == "sim")
        if self.lockstep:
            self.create_timer(self._resend_timeout, self._resend_if_stalled, clock=STEADY)
        self._diagnostics = Diagnostics(self, self._stats, status=self._status)
        self.start_gate = StartGate(self, condition=lambda: self._controller_seen,
                                    condition_text="the controller's machine_state")
        if values["autostart"]:
            self.trigger_configure()
            if self.lockstep and self.hardware is not None:
                self.trigger_activate()

    # -- what the tests and tools read ----------------------------------------------------------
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
        self._publishers = self._create_table_outputs(self.create_lifecycle_publisher,
                                                      truth=self.simulated is not None)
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
        self._starting = not self.lockstep and self._values["autostart"]
        self._start_answered = 0
        self._waiting.clear()
        self._last_published = None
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
    def _currents_of(self, reading: Reading):
        """The measured currents to publish (the actuators' coil-fault residual, with the seq of
        the reference they followed), or None: in realtime only where the board says which (the
        board's latency and its own watchdog put currents on the coils that the residual cannot
        tell from a fault without it)."""
        return reading.currents_a if self.lockstep or reading.ref_seq >= -1 else None

    def _publish(self, reading: Reading) -> None:
        self._publish_table_sample(reading.gaps_m, reading.seq, reading.t_sample_s, self.plant,
                                   self._currents_of(reading), reading.ref_seq)
        self._last_published = reading
        self._last_progress = time.monotonic()

    @property
    def _published_seq(self) -> int:
        """The newest published sample's seq (realtime), -1 before the first."""
        return -1 if self._last_published is None else self._last_published.seq

    def _on_current_ref(self, msg: bytes, info: dict) -> None:
        sample = self._current_ref_sample(msg, info)
        if sample is None:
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
            if self._waiting and sample.seq >= self._published_seq:
                self._publish_waiting()          # behind the board: the next one at once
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

    def tick(self, deadline: float) -> float | None:
        """One period of the host's clock (realtime; called by the ControlLoop's pacing).  A
        board on its own clock: the next sample is waited for up to T_S / 2 if it is not there
        yet, and the shift returned moves the host's next tick by the wait (or
        `PHASE_CREEP_S` earlier if it was there), so the ticks come just before the samples."""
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
        if self._starting:
            self._start_up()
            self._last_deadline = None
            return
        self._count_period(deadline)
        t0 = time.perf_counter()
        shift = None
        if hardware.tick():                      # a simulator: its clock is this host's
            self._take_arrived()
        elif self._take_arrived() or self._waiting:
            shift = -PHASE_CREEP_S               # it was here already: a little earlier next time
        else:                                    # a board's sample is due: wait for it (bounded)
            waited = time.monotonic()
            reading = hardware.read(0.5 * self.sample_time_s)
            if reading is not None:
                self._waiting.append(reading)
                shift = time.monotonic() - waited     # the host's ticks follow the board's clock
        if not self._waiting:
            self._stats.count("no_sample")
            return shift
        due = hardware.driver.sample_due_s(self._waiting[-1].seq + 1)
        if due is not None:                      # the next tick TICK_LEAD_S before it is due
            shift = due - TICK_LEAD_S - (deadline + self.sample_time_s)
        self._publish_waiting()
        self._stats.record_compute(time.perf_counter() - t0)
        return shift

    def _take_arrived(self) -> bool:
        """Queue the samples that arrived (in order); more than ``catch_up_samples`` waiting
        (`START_BACKLOG` until the start-up's backlog was caught up): only the newest stays (the
        others counted as skipped).  True if any arrived."""
        hardware, waiting = self.hardware, self._waiting
        arrived = False
        while (reading := hardware.read(0.0)) is not None:
            waiting.append(reading)
            arrived = True
        limit = START_BACKLOG if self._starting else max(self._values["catch_up_samples"], 1)
        if len(waiting) > limit:
            for _ in range(len(waiting) - 1):
                skipped = waiting.popleft()
                self._stats.count("samples_skipped")
                # its currents still: the coil-fault residual follows every reported period
                currents = self._currents_of(skipped)
                if currents is not None:
                    self._publish_currents(currents, skipped.seq, skipped.t_sample_s,
                                           skipped.ref_seq)
        return arrived

    def _publish_waiting(self) -> None:
        """The oldest waiting sample (realtime); during the start-up, it answers the one before
        it, and the last of `start_answers` with none left waiting ends the start-up."""
        reading = self._waiting.popleft()
        if self._starting:
            self._start_answered += 1
            if self._start_answered >= self._start_answers and not self._waiting:
                self._starting = False
                self._stats.count("started")
                self.get_logger().info(f"{self._start_answered} samples answered one by one "
                                       "(the board's since activation caught up): the clock "
                                       "runs")
        elif self._command_seq >= 0 and self._command_seq < reading.seq - 1:
            self._stats.count("command_missing")
        self._publish(reading)

    def _start_up(self) -> None:
        """Realtime, active, autostart: the start-up handshake.  The newest sample at
        activation first, then the samples in order, each once the one before was answered
        (a host-clocked simulator ticked once per answer; what a board on its own clock sent
        meanwhile waits, `_take_arrived`, and `_on_current_ref` publishes the next at once),
        until `start_answers` were answered and none waits; an unanswered one again every
        `start_resend_s`."""
        hardware = self.hardware
        if self._last_published is None:
            while hardware.read(0.0) is not None:
                pass
            self._publish(hardware.last)
            return
        self._take_arrived()
        if self._command_seq >= self._published_seq:
            if not self._waiting and hardware.tick():   # a simulator: one period per answer
                self._take_arrived()
            if self._waiting:
                self._publish_waiting()
        elif time.monotonic() - self._last_progress >= self._start_resend_s:
            self._stats.count("start_resent")
            self._publish(self._last_published)

    # -- simulator inputs -----------------------------------------------------------------------
    def _on_disturbance(self, msg: bytes) -> None:
        if self.simulated is None:
            return
        force = self._disturbance_force(msg)
        if force is None:
            return
        self.simulated.disturbance_q = force
        self.input_log.append((self.plant.k, "disturbance", force.copy()))

    def _on_workpiece(self, msg: bytes) -> None:
        if self.simulated is None:
            return
        model = self._workpiece_model(msg)
        if model is None:
            return
        self.simulated.set_model(model)
        self.input_log.append((self.plant.k, "workpiece", model))

    # -- diagnostics ----------------------------------------------------------------------------
    def _status(self) -> tuple[bytes, str, list[tuple[str, str]]]:
        if self.hardware is None:
            return DiagnosticStatus.WARN, "unconfigured: I/O closed", []
        report = self.hardware.fault_report()
        values = [(k, str(v)) for k, v in report.counters().items()]
        values += [("watchdog", report.watchdog),
                   ("enabled", str(report.enabled))]
        if report.watchdog != "ok" and self._active:
            return DiagnosticStatus.ERROR, f"watchdog: {report.watchdog}", values
        if report.sensor_faults:
            message = (f"{report.sensor_faults} sample frames lost, duplicated, out of order "
                       "or corrupted")
            return DiagnosticStatus.WARN, message, values
        return DiagnosticStatus.OK, "active" if self._active else "inactive", values


def main(args=None) -> int:
    return run_node(HardwareNode, args, on_loop=attach)


if __name__ == "__main__":
    raise SystemExit(main())
