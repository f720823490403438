"""``amb run``: start the node set with the plant simulator and show a live status.

Two ways, as a launch file would offer them:

- processes (default): one child process per node (``python -m <package>.node --ros-args ...``),
  started in their own sessions; the parent forwards Ctrl-C / SIGTERM to them as SIGINT, escalates
  to SIGTERM and SIGKILL if a child does not stop, and reaps every child before it exits.  On
  Linux the children also get SIGTERM if the parent dies (PR_SET_PDEATHSIG), so none is orphaned.
- ``--composed``: all four nodes in this process on one :class:`ControlLoop`.

The parent runs a small ``monitor`` node that prints one status line per second.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import dataclasses
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray

from amb_controller.parameters import t_sigma_text
from amb_model.configs import DEFAULT_CONFIG
from amb_model.schema import TABLE_PARAMETERS_BY_NAME
from amb_msgs_py import (
    DOF,
    MACHINE_STATE,
    MACHINE_STATES,
    MODES,
    STATE,
    TRUTH,
    LayoutError,
)
from amb_ros.common import (
    CONTROL_QOS,
    LATCHED_QOS,
    MONITOR_QOS,
    STEADY,
    stop_on_signals,
)
from amb_ros.executor import BACKEND_ENV, BACKENDS, ControlLoop, FastPathGroup

#: the clock owner's diagnostics counters the status line reads (realtime: all but the first)
_PLANT_COUNTS = ("samples", "late_samples", "command_missing", "overruns")
_ERR = slice(STATE.index("err_dx"), STATE.index("err_dx") + 5)
NODE_MODULES = {  # node name -> module with main()
    "plant_sim": "amb_plant_sim.node",
    "sensors": "amb_sensors.node",
    "controller": "amb_controller.node",
    "actuators": "amb_actuators.node",
}
#: the nodes of the control path, in one process with --control-path-process
CONTROL_PATH_NODES = ("sensors", "controller", "actuators")
#: the module that runs several nodes in one process (`python -m amb_bringup.group NAME...`)
GROUP_MODULE = "amb_bringup.group"
#: the table parameter `--command-delay-samples` sets in every node (its range)
DELAY_SPEC = TABLE_PARAMETERS_BY_NAME["table.command_delay_samples"]


@dataclass(frozen=True)
class RunOptions:
    config: Path = DEFAULT_CONFIG
    namespace: str = "amb"
    timing: str = "lockstep"
    composed: bool = False
    duration_s: float | None = None  # wall-clock seconds; None: until Ctrl-C / SIGTERM
    status: bool = True
    initial_state: str = "levitating"
    record: Path | None = None  # MCAP file of every amb topic and /diagnostics
    record_dir: Path = Path("amb_records")  # the controller's pre-fault buffers and event log
    # ControlLoop backend of every process (auto, fast, public); None: $AMB_EXECUTOR, else auto
    executor: str | None = None
    # None: the plant simulator node; "sim" / "udp": the hardware node (amb_hardware.node) with
    # the simulator or the example UDP board emulator behind the hardware contract
    hardware: str | None = None
    # realtime: SCHED_FIFO priority (1-99) of the node processes (--composed: of this one's loop
    # thread; a started UDP board emulator one above); 0: normal scheduling. A 2 kHz loop on a
    # busy 2-core machine loses samples to other work.
    fifo_priority: int = 0
    # realtime: niceness (-20..19) of the node processes (--composed: of this one); None: as
    # inherited. -20 lets the loop preempt ordinary work without SCHED_FIFO's throttling.
    nice: int | None = None
    # without `composed`: the sensors, controller and actuators in one process (the control
    # path), the table (plant simulator or hardware node) in its own: two process hops per
    # sample instead of four
    control_path_process: bool = False
    # the plant simulator's sensor noise (its `sensor_noise` parameter); off for measurements of
    # couplings far below the noise (`amb_analysis.graph.graph_couplings`)
    sensor_noise: bool = True
    # the plant simulator's noise seed (its `seed` parameter); None: the config's
    seed: int | None = None
    # every node's `table.command_delay_samples` (the answer to sample k acts from t_k+d; the
    # plant or board holds it, the controller's model predicts it); None: the config's
    command_delay_samples: int | None = None


def node_overrides(name: str, options: RunOptions) -> dict[str, object]:
    """Per-node parameter overrides the bringup sets on top of the config file."""
    overrides: dict[str, object] = {"use_sim_time": options.timing == "lockstep"}
    if name == "plant_sim":
        overrides = {"timing_mode": options.timing}
        if options.hardware is not None:
            overrides["hardware"] = options.hardware
        elif options.record is not None and options.timing == "lockstep":
            overrides["wait_for_recorder"] = True   # the recording starts at sample 0
        if not options.sensor_noise:
            overrides["sensor_noise"] = False
        if options.seed is not None:
            overrides["seed"] = int(options.seed)
        if options.hardware == "udp" and options.fifo_priority:
            # the board's clock above the host's loop: a board does not wait for its host
            overrides["udp.emulator_fifo_priority"] = min(options.fifo_priority + 1, 99)
    if name in ("plant_sim", "controller"):
        overrides["initial_state"] = options.initial_state
    if name == "controller":
        overrides["record_dir"] = str(options.record_dir)
    if options.command_delay_samples is not None:
        overrides["table.command_delay_samples"] = int(options.command_delay_samples)
    return overrides


class Monitor(Node):
    """Subscribes to the controller state (decimated), the machine state and the plant's
    diagnostics, and formats the status line."""

    def __init__(self, namespace: str, **kwargs):
        super().__init__("monitor", namespace=namespace, **kwargs)
        self.state = None
        self.machine_state = "unknown"
        self._seq0 = None
        # 200 Hz, from its bytes, shallow (a status line shows the newest state; a deep queue
        # fell seconds behind a busy loop), on the control path: composed, the controller's
        # publisher hands it over within the process (over DDS it cost the controller about
        # 100 us every 10th sample)
        self.create_subscription(Float64MultiArray, "controller/state", self._on_state,
                                 CONTROL_QOS, callback_group=FastPathGroup(), raw=True)
        self.create_subscription(Float64MultiArray, "controller/machine_state",
                                 self._on_machine_state, LATCHED_QOS)
        # the node that owns the table's clock: the plant simulator or the hardware node
        self._plant_names = (f"/{namespace}/plant_sim", f"/{namespace}/hardware")
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self._plant_counts: dict[str, int] = {}
        self._plant_counts_before: dict[str, int] = {}
        self._shares = ""                 # the last shares shown (realtime)
        self._rate = (time.monotonic(), None)
        self.loop_rate_hz = 0.0
        self._err_sq = np.zeros(5)
        self._err_n = 0
        self.rejected = 0
        self.last_rejection = ""
        self.truth: collections.deque = collections.deque(maxlen=200)
        self.truth_advanced_at = None     # monotonic time of the newest truth sample index

    def watch_truth(self) -> None:
        """Follow the ground truth from now on (the plant publishes it only while someone
        listens, so only after a node died)."""
        self.create_subscription(Float64MultiArray, "plant_sim/truth", self._on_truth,
                                 MONITOR_QOS)

    def _on_truth(self, msg) -> None:
        sample = TRUTH.unpack(msg)
        if not self.truth or sample.seq != self.truth[-1].seq:
            self.truth_advanced_at = time.monotonic()
        self.truth.append(sample)

    def clock_stands(self, for_s: float = 1.0) -> bool:
        """The table's clock has not moved for `for_s` (a realtime plant still in its start-up
        handshake, holding the rotor as it lies, sends its held sample again and again)."""
        return (self.truth_advanced_at is not None
                and time.monotonic() - self.truth_advanced_at >= for_s)

    def rotor_at_rest(self) -> bool:
        """The last 0.1 s of samples: rotor still (every |v| < 0.1 mm/s, 0.1 mrad/s)."""
        if len(self.truth) < self.truth.maxlen:
            return False
        v = np.array([s.values[5:10] for s in self.truth])
        return bool(np.abs(v).max() < 1e-4)

    def _on_state(self, msg: bytes):
        try:
            self.state = STATE.unpack_serialized(msg)
        except LayoutError as err:
            self.rejected += 1
            self.last_rejection = str(err)
            return
        err = self.state.values[_ERR]
        self._err_sq += err * err
        self._err_n += 1

    def _on_machine_state(self, msg) -> None:
        with contextlib.suppress(LayoutError, IndexError, ValueError):
            self.machine_state = MACHINE_STATES[int(MACHINE_STATE.unpack(msg).values[0])]

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name in self._plant_names:
                with contextlib.suppress(ValueError):
                    self._plant_counts = {kv.key: int(kv.value) for kv in status.values
                                          if kv.key in _PLANT_COUNTS}

    def _plant_shares(self) -> str:
        """Realtime: over the periods since the last status line (the plant's diagnostics, once
        a second), the share that came late (a sample more than T_S / 2 after its instant, or a
        period the pacing skipped: an overrun), the share of samples without a fresh command, and
        the overruns."""
        now, before = self._plant_counts, self._plant_counts_before
        if not any(key in now for key in _PLANT_COUNTS[1:]):
            return ""                     # lockstep: nothing is late there
        if now == before:                 # no new diagnostics since the last line (the two
            return self._shares           # once-a-second timers drift): the last figures
        self._plant_counts_before = dict(now)
        delta = {key: now.get(key, 0) - before.get(key, 0) for key in _PLANT_COUNTS}
        periods = delta["samples"] + delta["overruns"]
        if periods <= 0:
            self._shares = ""
            return ""
        late = 100.0 * (delta["late_samples"] + delta["overruns"]) / periods
        missing = 100.0 * delta["command_missing"] / max(delta["samples"], 1)
        self._shares = (f"  late={late:4.1f} %  no fresh command={missing:4.1f} %  "
                        f"overruns={delta['overruns']}")
        return self._shares

    def status_line(self) -> str:
        now = time.monotonic()
        t_prev, seq_prev = self._rate
        seq = self.state.seq if self.state is not None else None
        if seq is not None and seq_prev is not None and now > t_prev:
            self.loop_rate_hz = (seq - seq_prev) / (now - t_prev)
        self._rate = (now, seq)
        if self.state is None:
            if self.rejected:
                return (f"waiting for controller/state ... ({self.rejected} messages refused: "
                        f"{self.last_rejection})")
            return "waiting for controller/state ..."
        v = self.state.values
        rms = np.sqrt(self._err_sq / max(self._err_n, 1))
        self._err_sq[:], self._err_n = 0.0, 0
        mode = MODES[int(v[STATE.index("mode")])]
        start = STATE.index("t_sigma_dx")
        t_sigma = t_sigma_text(v[start:start + 5])
        errors = " ".join(f"{n}={e * 1e6:5.2f}" for n, e in zip(DOF, rms))
        return (f"t={self.state.t_sample:8.3f} s  {self.machine_state:<10s} mode={mode:<12s} "
                f"T_sigma={t_sigma}  error RMS [um|urad] {errors}  "
                f"loop={self.loop_rate_hz:6.0f} Hz{self._plant_shares()}")


def _pdeathsig() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    os.setsid()


def child_setup(fifo_priority: int = 0, nice: int | None = None):
    """What runs in each child between fork and exec: the parent-death signal, its own session
    and, if asked, SCHED_FIFO at `fifo_priority` and niceness `nice` (both checked by
    `fifo_allowed` / `nice_allowed` beforehand)."""
    def setup() -> None:
        _pdeathsig()
        if nice is not None:
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, 0, nice)
        if fifo_priority:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
    return setup


def nice_allowed(nice: int) -> str | None:
    """None if this process may take niceness `nice` (tried and undone), else why not."""
    if not -20 <= nice <= 19:
        return f"niceness {nice} is not in -20..19"
    before = os.getpriority(os.PRIO_PROCESS, 0)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError as err:
        return str(err)
    with contextlib.suppress(OSError):  # back up again (a raise may need the same right)
        os.setpriority(os.PRIO_PROCESS, 0, before)
    return None


def fifo_allowed(priority: int) -> str | None:
    """None if this process may run under SCHED_FIFO at `priority` (tried and undone), else
    why not."""
    if not 1 <= priority <= 99:
        return f"priority {priority} is not in 1-99"
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as err:
        return str(err)
    os.sched_setscheduler(0, before[0], before[1])
    return None


def child_command(name: str, options: RunOptions) -> list[str]:
    """The command of a child process: one node (a key of NODE_MODULES) or, for
    ``"control_path"``, the CONTROL_PATH_NODES in one process (GROUP_MODULE)."""
    members = CONTROL_PATH_NODES if name == "control_path" else (name,)
    if name == "control_path":
        head = ["-m", GROUP_MODULE, *members]
    elif name == "plant_sim" and options.hardware is not None:
        head = ["-m", "amb_hardware.node"]
    else:
        head = ["-m", NODE_MODULES[name]]
    cmd = [sys.executable, *head, "--ros-args",
           "-r", f"__ns:=/{options.namespace}", "--params-file", str(options.config)]
    overrides: dict[str, object] = {}
    for member in members:  # the members' overrides do not disagree (node_overrides)
        overrides.update(node_overrides(member, options))
    for key, value in overrides.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        cmd += ["-p", f"{key}:={text}"]
    return cmd


def child_names(options: RunOptions) -> list[str]:
    """The child processes `amb run` starts without --composed (arguments of child_command)."""
    if options.control_path_process:
        return ["plant_sim", "control_path"]
    return list(NODE_MODULES)


def child_env(options: RunOptions) -> dict[str, str]:
    """The children's environment: this one, with ``AMB_EXECUTOR`` if ``--executor`` was given."""
    env = dict(os.environ)
    if options.executor is not None:
        env[BACKEND_ENV] = options.executor
    return env


def stop_children(children: list[subprocess.Popen], grace_s: float = 5.0) -> None:
    """SIGINT, then SIGTERM, then SIGKILL; always reap."""
    for sig, wait_s in ((signal.SIGINT, grace_s), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
        alive = [c for c in children if c.poll() is None]
        if not alive:
            return
        for child in alive:
            with contextlib.suppress(ProcessLookupError):
                child.send_signal(sig)
        deadline = time.monotonic() + wait_s
        for child in alive:
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.wait(max(0.0, deadline - time.monotonic()))


def node_class(name: str, hardware: str | None = None) -> type[Node]:
    """The class of node `name` (a key of NODE_MODULES; the table's node is the hardware node
    when `hardware` is given)."""
    if name == "plant_sim" and hardware is not None:
        from amb_hardware.node import HardwareNode as cls
    elif name == "plant_sim":
        from amb_plant_sim.node import PlantSimNode as cls
    elif name == "sensors":
        from amb_sensors.node import SensorsNode as cls
    elif name == "controller":
        from amb_controller.node import ControllerNode as cls
    elif name == "actuators":
        from amb_actuators.node import ActuatorsNode as cls
    else:
        raise ValueError(f"no node {name!r}: one of {', '.join(NODE_MODULES)}")
    return cls


def make_node(name: str, options: RunOptions, context, fast_path: bool = True) -> Node:
    """One node of the graph (a key of NODE_MODULES) with the bringup's overrides, in this
    process."""
    cls = node_class(name, options.hardware)
    overrides = [Parameter(k, value=v) for k, v in node_overrides(name, options).items()]
    return cls(fast_path=fast_path, context=context, namespace=options.namespace,
               parameter_overrides=overrides)


def make_nodes(options: RunOptions, context, fast_path: bool = True) -> list[Node]:
    """The four nodes in one process (``--composed``)."""
    return [make_node(name, options, context, fast_path) for name in NODE_MODULES]


class _Stop(Exception):
    pass


#: printed by `amb run --timing realtime` without --composed (README, "Realtime start-up")
REALTIME_PROCESSES_WARNING = (
    "amb run: realtime with one process per node: a round of the four hops between processes "
    "took 595-640 us on a 2-core machine of this kind with no work per hop, more than T_S = "
    "500 us, so commands come a sample late and, with anything else running, samples are lost "
    "and the controller faults on the gap; --composed runs the graph in one process")

#: exit code of `amb run` when a node died (the final line says which and how the rotor ended)
NODE_DIED = 3


class Aftermath:
    """A node process died: the others keep running until the rotor has come to rest (realtime:
    the actuators' watchdogs land it), then `amb run` stops with a final line that says which
    node died and how the rotor came down."""

    def __init__(self, monitor: Monitor, options: RunOptions, died: list[tuple[str, int]],
                 timeout_s: float = 10.0):
        self.monitor = monitor
        self.died = died
        self.started = time.monotonic()
        self.timeout_s = timeout_s
        names = {name for name, _ in died}
        if options.timing == "lockstep":
            self.outcome = ("lockstep: simulated time stopped with it; the rotor stays where it "
                            "was")
        elif "plant_sim" in names:
            self.outcome = "the plant simulator is gone: no table left to land"
        else:
            self.outcome = None
            monitor.watch_truth()

    def finished(self) -> bool:
        if self.outcome is not None:
            return True
        waited = time.monotonic() - self.started
        if self.monitor.rotor_at_rest():
            q = self.monitor.truth[-1].values[:5] * 1e6
            self.outcome = (f"the rotor came to rest {waited:.1f} s later at dx, dy, dz = "
                            f"{q[0]:.1f}, {q[1]:.1f}, {q[2]:.1f} um, phi_x, phi_y = {q[3]:.1f}, "
                            f"{q[4]:.1f} urad")
        elif self.monitor.clock_stands():
            q = self.monitor.truth[-1].values[:5] * 1e6
            self.outcome = (f"the table's clock had not started (the plant holds the rotor until "
                            f"the control path answers): the rotor lies as it was, at dx, dy, dz "
                            f"= {q[0]:.1f}, {q[1]:.1f}, {q[2]:.1f} um")
        elif waited > self.timeout_s:
            self.outcome = f"the rotor was still moving {self.timeout_s:g} s later"
        return self.outcome is not None

    def final_line(self) -> str:
        who = ", ".join(f"{name} (exit code {code})" for name, code in self.died)
        return f"amb run: {who} died; {self.outcome}"


def _raise_stop(signum, frame):
    raise _Stop()


def run(options: RunOptions, extra_nodes=None, until=None) -> int:
    """Run the graph until the duration ends, ``until()`` is true or a signal comes.

    ``extra_nodes(context) -> [Node]`` adds nodes of the caller (e.g. the CNC demo) to this
    process's loop. Returns an exit code.
    """
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if not options.config.is_file():
        print(f"amb run: config file not found: {options.config}", file=sys.stderr)
        return 2
    delay = options.command_delay_samples
    low = 1 if options.hardware == "udp" else DELAY_SPEC.min   # a board answers a sample later
    if delay is not None and not low <= delay <= DELAY_SPEC.max:
        print(f"amb run: --command-delay-samples: expected {low:g}..{DELAY_SPEC.max:g}"
              f"{' with --hardware udp' if low else ''}, got {delay}", file=sys.stderr)
        return 2
    children: list[subprocess.Popen] = []
    rclpy.init(args=["--ros-args", "--params-file", str(options.config)],
               signal_handler_options=SignalHandlerOptions.NO)
    context = rclpy.get_default_context()
    nodes: list[Node] = []
    loop = None
    recorder = None
    # Until the loop runs, a signal interrupts start-up; then it stops the loop between samples.
    previous = {sig: signal.signal(sig, _raise_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    fifo = options.fifo_priority if options.timing == "realtime" else 0
    if fifo:
        why = fifo_allowed(fifo)
        if why is not None:
            print(f"amb run: SCHED_FIFO {fifo} refused ({why}): normal scheduling",
                  file=sys.stderr, flush=True)
            fifo = 0
    nice = options.nice if options.timing == "realtime" else None
    if nice is not None:
        why = nice_allowed(nice)
        if why is not None:
            print(f"amb run: niceness {nice} refused ({why}): left as it is",
                  file=sys.stderr, flush=True)
            nice = None
    options = dataclasses.replace(options, fifo_priority=fifo, nice=nice)
    try:
        if options.composed:
            if nice is not None:
                os.setpriority(os.PRIO_PROCESS, 0, nice)
            nodes = make_nodes(options, context)
            if fifo:
                # this thread only, once the nodes exist: the middleware's threads made with
                # them stay under normal scheduling (threads at one FIFO priority do not share
                # a core by time slices), and a started board emulator has its own priority,
                # one above this one (`node_overrides`)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
        else:
            if options.timing == "realtime" and not options.control_path_process:
                print(REALTIME_PROCESSES_WARNING, file=sys.stderr, flush=True)
            for name in child_names(options):
                children.append(subprocess.Popen(
                    child_command(name, options), preexec_fn=child_setup(fifo, nice),  # noqa: PLW1509
                    env=child_env(options)))
        monitor = Monitor(options.namespace, context=context)
        nodes.append(monitor)
        if extra_nodes is not None:
            nodes.extend(extra_nodes(context))
        if options.record is not None:
            from amb_analysis.recording import Recorder
            # In the fast path: a plain group would drop most of a 2 kHz graph's messages.
            recorder = Recorder(options.record, namespace=options.namespace, context=context,
                                fast_path=True)
            nodes.append(recorder)
        loop = ControlLoop(nodes, context, backend=options.executor)
        if options.composed:
            plant = nodes[0]
            if not plant.lockstep:
                loop.set_periodic(plant.sample_time_s, plant.tick)
        start = time.monotonic()
        if options.status:
            monitor.create_timer(1.0, lambda: print(monitor.status_line(), flush=True),
                                 clock=STEADY)

        next_check = [0.0]
        names = {id(c): name for c, name in zip(children, child_names(options))}
        aftermath: list[Aftermath] = []

        def done() -> bool:
            now = time.monotonic()
            if now < next_check[0]:
                return False
            next_check[0] = now + 0.05
            if aftermath:
                return aftermath[0].finished()
            if until is not None and until():
                return True
            if options.duration_s is not None and now - start >= options.duration_s:
                return True
            died = [(names[id(c)], c.returncode) for c in children if c.poll() is not None]
            if died:
                for name, code in died:
                    print(f"amb run: {name} exited with code {code}; keeping the others "
                          "until the rotor has come down", file=sys.stderr, flush=True)
                aftermath.append(Aftermath(monitor, options, died))
            return False

        with stop_on_signals(loop):
            loop.spin(until=done)
        if aftermath:
            print(aftermath[0].final_line(), file=sys.stderr, flush=True)
            return NODE_DIED
        sim = f", t = {monitor.state.t_sample:.3f} s simulated" if monitor.state else ""
        print(f"amb run: stopped after {time.monotonic() - start:.1f} s of wall time{sim}; "
              f"machine state {monitor.machine_state}", file=sys.stderr, flush=True)
        return 0
    except (KeyboardInterrupt, _Stop, ExternalShutdownException):
        return 0
    except (RuntimeError, ValueError) as err:
        print(f"amb run: {err}", file=sys.stderr)
        return 1
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
        stop_children(children)
        if loop is not None:
            loop.destroy()
        if recorder is not None:  # what the nodes published until they stopped, then the summary
            recorder.drain()
            recorder.close()
            print(recorder.status_line(), file=sys.stderr, flush=True)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()


def add_run_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="start the node graph with the plant simulator, live status",
        description="Starts plant_sim, sensors, controller and actuators (one process each, or "
                    "all in this one with --composed) and prints a status line per second. "
                    "Stop with Ctrl-C or SIGTERM.")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG,
                   help="table config, a ROS 2 params file (default: config/rtp1.yaml)")
    p.add_argument("--namespace", default="amb", help="ROS namespace of the nodes")
    p.add_argument("--timing", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: the plant waits for each command (sim time, /clock); "
                        "realtime: the plant is paced by the wall clock at T_S")
    p.add_argument("--composed", action="store_true", help="all nodes in this process")
    p.add_argument("--control-path-process", action="store_true",
                   help="the sensors, controller and actuators in one process, the table (plant "
                        "simulator or hardware node) in its own: two process hops per sample "
                        "instead of four (without --composed)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds of wall time (default: run until stopped)")
    p.add_argument("--landed", action="store_true",
                   help="start with the rotor resting on the safety bearings")
    p.add_argument("--no-status", action="store_true", help="no live status line")
    p.add_argument("--record", type=Path, default=None, metavar="FILE",
                   help="record every topic of the namespace and /diagnostics to an MCAP file "
                        "(ros2 bag and Foxglove open it; amb plot FILE OUTDIR draws it)")
    p.add_argument("--record-dir", type=Path, default=Path("amb_records"), metavar="DIR",
                   help="where the controller writes pre-fault buffers and its event log")
    p.add_argument("--executor", choices=BACKENDS, default=None,
                   help="control loop backend of every node process: fast (static wait set, "
                        "private rclpy API checked for this rclpy version), public (public rclpy "
                        "API only, a fraction of the rate), auto (fast if available, else public "
                        f"with a warning); default: ${BACKEND_ENV}, else auto")
    p.add_argument("--hardware", choices=("sim", "udp"), default=None,
                   help="run the hardware node (lifecycle) instead of the plant simulator node: "
                        "sim (the simulator behind the hardware contract) or udp (the example "
                        "UDP board emulator, started by the node)")
    p.add_argument("--fifo-priority", type=int, default=0, metavar="P",
                   help="realtime: run the node processes (with --composed: this process's "
                        "loop thread, not the middleware's threads) under SCHED_FIFO at "
                        "priority P (1-99; needs root or CAP_SYS_NICE, else a warning and "
                        "normal scheduling), and a started UDP board emulator at P + 1; 0 "
                        "(default): normal scheduling")
    p.add_argument("--nice", type=int, default=None, metavar="N",
                   help="realtime: run the node processes (with --composed: this one) at "
                        "niceness N (-20..19; below 0 needs root or CAP_SYS_NICE, else a warning "
                        "and no change); -20 keeps a busy machine's other work from stalling the "
                        "loop; default: unchanged")
    p.add_argument("--command-delay-samples", type=int, default=None, metavar="D",
                   help="every node's table.command_delay_samples: the answer to sample k acts "
                        "from t_k+D (the simulator or the board holds it, the controller's "
                        "model predicts it); 2 gives the host a whole period more to answer a "
                        "board over UDP (README \"Running on a real table\"); default: the "
                        "config's")
    p.set_defaults(func=lambda a: run(RunOptions(
        config=a.config, namespace=a.namespace, timing=a.timing, composed=a.composed,
        duration_s=a.duration, status=not a.no_status,
        initial_state="landed" if a.landed else "levitating", record=a.record,
        record_dir=a.record_dir, executor=a.executor, hardware=a.hardware,
        fifo_priority=a.fifo_priority, nice=a.nice,
        control_path_process=a.control_path_process,
        command_delay_samples=a.command_delay_samples)))
