"""Issue 16: realtime as a user runs it. ``amb run --timing realtime`` reaches ``ready`` and holds
it for 30 s with no fault, prints a status line every second, and answers a ``t_sigma`` change
within one second; nodes started one by one in a random order end levitating with no fault.

Real rclpy nodes and processes, no mocks. No test asserts how fast anything runs; the bounds are
the issue's behaviour requirements, made robust for a 2-core machine that may be busy with two
CPU hogs: "a status line every second" is at least 25 lines in the 30 s held, each at a later
instant of the table's clock (no bound on a single gap: that would be a wall-clock time);
"answered within one second" is the round trip of one SetParameters call from this process,
1.0 s.
"""

import contextlib
import itertools
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rclpy
from graph_harness import Graph
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from amb_bringup.run import (
    NODE_MODULES,
    RunOptions,
    child_command,
    child_setup,
    make_node,
)
from amb_msgs_py import MACHINE_STATE, MACHINE_STATES
from amb_ros.common import LATCHED_QOS
from amb_ros.executor import ControlLoop

HOLD_S = 30.0            # the 30 s in ready
#: of the 30 expected in HOLD_S (one a second): a steady status, whose lines may still come
#: late in a slow moment of the machine (16 came in CI of 2026-12-25, 2-6 s gaps: the loop's
#: other timers without a turn while its poll used up each idle time, fixed since)
STATUS_MIN_LINES = 25
ANSWER_S = 1.0           # the "within one second"
#: realtime on a 2-core machine that others load: the graph's processes at niceness -20 (as
#: `amb run --nice -20`; root here). Without it, two CPU hogs stalled the composed process for
#: 36-46 ms, which the controller's 30 ms silence watchdog took for silent sensors (a fault).
NICE = -20
#: One process per node at 2 kHz needs about 1.8 cores of this machine kind for the four node
#: processes alone (CPU time over 2 s of `amb run --timing realtime`: plant 73 %, sensors 33 %,
#: controller 40 %, actuators 35 % of a core); on 2 cores, with anything else running, samples
#: are lost and the controller faults on the gap (issue 11's budget). Where there are fewer
#: cores these cases are skipped, and say so.
ENOUGH_CORES = (os.cpu_count() or 1) >= 4
needs_cores = pytest.mark.skipif(not ENOUGH_CORES, reason="one process per node at 2 kHz "
                                 "needs about 1.8 cores for the nodes alone; fewer than 4 here")
_STATUS = re.compile(r"^t=\s*[\d.]+ s\s+(\S+)\s.*loop=.*late=.*no fresh command=.*overruns=\d+")


def _reap(procs) -> None:
    """Whatever happened: SIGINT, then SIGKILL, and every process waited for."""
    for proc in procs:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 20.0
    for proc in procs:
        try:
            proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _timed_lines(proc, into: list) -> None:
    """(monotonic time, line) of every output line, read in a thread (the pipe never fills)."""
    def read():
        for line in iter(proc.stdout.readline, ""):
            into.append((time.monotonic(), line.rstrip("\n")))
    threading.Thread(target=read, daemon=True).start()


class Probe:
    """The test's own node: the latched machine state and a SetParameters client."""

    def __init__(self, namespace: str, params_file=None):
        self.context = rclpy.Context()
        args = None if params_file is None else ["--ros-args", "--params-file", str(params_file)]
        rclpy.init(context=self.context, domain_id=int(os.environ["ROS_DOMAIN_ID"]), args=args)
        self.node = rclpy.create_node("rt_probe", namespace=namespace, context=self.context)
        self.states: list[tuple[float, str]] = []
        self.node.create_subscription(Float64MultiArray, "controller/machine_state",
                                      self._on_state, LATCHED_QOS)
        self.set_params = self.node.create_client(
            SetParameters, f"/{namespace}/controller/set_parameters")
        self.loop = ControlLoop([self.node], self.context)

    def _on_state(self, msg) -> None:
        state = MACHINE_STATES[int(MACHINE_STATE.unpack(msg).values[0])]
        self.states.append((time.monotonic(), state))

    @property
    def state(self) -> str:
        return self.states[-1][1] if self.states else "unknown"

    def spin_until(self, condition, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        self.loop.spin(until=lambda: condition() or time.monotonic() > deadline)
        return bool(condition())

    def set_t_sigma(self, value: float) -> tuple[float, object]:
        """One SetParameters call, what ``ros2 param set .../controller t_sigma VALUE`` does:
        (round trip in s, the result)."""
        assert self.spin_until(self.set_params.service_is_ready, 30.0), "no parameter service"
        request = SetParameters.Request(
            parameters=[Parameter("t_sigma", value=value).to_parameter_msg()])
        t0 = time.monotonic()
        future = self.set_params.call_async(request)
        self.spin_until(future.done, 10.0)
        elapsed = time.monotonic() - t0
        assert future.done(), "no answer to the t_sigma change within 10 s"
        return elapsed, future.result().results[0]

    def close(self) -> None:
        self.loop.destroy()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.mark.parametrize("composed", [pytest.param(False, marks=needs_cores), True],
                         ids=["processes", "composed"])
def test_amb_run_realtime_holds_ready_shows_status_and_answers(rtp1_config, composed, tmp_path):
    namespace = f"amb_rt_{os.getpid()}_{int(composed)}"
    cmd = [sys.executable, "-m", "amb_bringup.cli", "run", "--config", str(rtp1_config),
           "--namespace", namespace, "--timing", "realtime", "--duration", "150",
           "--record-dir", str(tmp_path / "records")]
    cmd += ["--nice", str(NICE)] + (["--composed"] if composed else [])
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[tuple[float, str]] = []
    _timed_lines(proc, lines)
    probe = Probe(namespace)
    out = lambda: "\n".join(line for _, line in lines)
    try:
        assert probe.spin_until(lambda: probe.state in ("ready", "fault")
                                or proc.poll() is not None, 90.0), \
            f"not ready within 90 s (state {probe.state}):\n{out()}"
        assert probe.state == "ready", f"{probe.state} instead of ready:\n{out()}"
        t_ready = time.monotonic()
        probe.spin_until(lambda: time.monotonic() > t_ready + HOLD_S / 3, HOLD_S)
        answer_s, result = probe.set_t_sigma(0.006)
        t_changed = time.monotonic()
        probe.spin_until(lambda: time.monotonic() > t_ready + HOLD_S
                         or proc.poll() is not None, HOLD_S)
        t_end = time.monotonic()
        assert proc.poll() is None, "amb run ended early:\n" + out()

        # the machine state is latched: it is sent on a change only, and none may come
        changes = [state for t, state in probe.states if t > t_ready]
        assert probe.state == "ready" and set(changes) <= {"ready"}, \
            f"left ready while held: {changes}\n{out()}"
        assert t_end - t_ready >= HOLD_S
        assert result.successful, result.reason
        assert answer_s <= ANSWER_S, f"t_sigma answered after {answer_s:.3f} s"
        status = [(t, line) for t, line in lines if t_ready <= t <= t_end and _STATUS.match(line)]
        assert len(status) >= STATUS_MIN_LINES, f"{len(status)} status lines in {HOLD_S} s:\n{out()}"
        # each line a later instant of the table's clock: the loop ran between them
        clock = [float(re.match(r"t=\s*([\d.]+)", line).group(1)) for _, line in status]
        assert all(a < b for a, b in itertools.pairwise(clock)), out()
        assert all(_STATUS.match(line).group(1) == "ready" for _, line in status), out()
        # the change is in force by the end of the hold (the controller hands over to the new
        # T_sigma bumplessly, which takes a few seconds of samples)
        assert any(t > t_changed for t, _ in status) and "T_sigma= 6.00 ms" in status[-1][1], \
            out()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        assert proc.returncode == 0, out()
        final = [line for _, line in lines if line.startswith("amb run: stopped after")]
        assert len(final) == 1 and final[0].endswith("machine state ready"), out()
    finally:
        _reap([proc])
        probe.close()


def _order(seed_env: str):
    seed = int(os.environ.get(seed_env, time.time_ns() % 100_000))
    rng = random.Random(seed)
    names = list(NODE_MODULES)
    rng.shuffle(names)
    pauses = [rng.uniform(0.5, 2.0) for _ in names]
    why = f"order {names}, pauses {[round(p, 2) for p in pauses]} ({seed_env}={seed})"
    return names, pauses, why


@pytest.mark.parametrize("hardware", [None, "sim"], ids=["plant_sim", "hardware_node"])
def test_nodes_created_one_by_one_in_random_order_in_one_process_end_ready(rtp1_config,
                                                                           tmp_path, hardware):
    """Realtime, the nodes created one at a time in a random order in one process, the loop
    spinning during the pauses: until the last one is there the plant (or the hardware node's
    simulator) has not taken a sample (held), then the start-up handshake runs once and the
    table is ready, with no fault."""
    names, pauses, why = _order("AMB_RT_ORDER_SEED")
    namespace = f"amb_rt_one_{os.getpid()}_{hardware}"
    options = RunOptions(config=rtp1_config, namespace=namespace, timing="realtime",
                         record_dir=tmp_path / "records", hardware=hardware)
    probe = Probe(namespace, params_file=rtp1_config)   # the nodes live in its context
    context = probe.context
    nodes = {}
    niceness = os.getpriority(os.PRIO_PROCESS, 0)
    with contextlib.suppress(OSError):      # as `amb run --nice -20` does for its nodes
        os.setpriority(os.PRIO_PROCESS, 0, NICE)
    try:
        for i, (name, pause) in enumerate(zip(names, pauses)):
            nodes[name] = make_node(name, options, context)
            probe.loop.destroy()
            probe.loop = ControlLoop([*nodes.values(), probe.node], context)
            if "plant_sim" in nodes:      # its pacing (a realtime table's clock)
                probe.loop.set_periodic(nodes["plant_sim"].sample_time_s,
                                        nodes["plant_sim"].tick)
            probe.spin_until(lambda: False, pause)
            if "plant_sim" in nodes and i < len(names) - 1:
                table = nodes["plant_sim"]
                running = table.active if hardware else table.running
                assert table.plant.k == 0 and not running, f"{why}: not held"
        assert probe.spin_until(lambda: probe.state in ("ready", "fault"), 60.0), \
            f"{why}: state {probe.state} 60 s after the last node"
        spins = probe.loop.slow_spins
        probe.spin_until(lambda: False, 5.0)
        states = [state for _, state in probe.states]
        assert "fault" not in states and probe.state == "ready", f"{why}: {states}"
        # ready, nothing asked of any service: the loop runs the timers and subscriptions
        # itself and leaves the executor alone (each spin of it about 0.8 ms of a period)
        assert probe.loop.slow_spins - spins <= 2, f"{why}: {probe.loop.slow_spins - spins}"
        counters = nodes["plant_sim"].statistics.counters
        assert counters.get("started") == 1, f"{why}: {counters}"
        assert nodes["controller"].statistics.counters.get("faults", 0) == 0, why
    finally:
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, 0, niceness)
        for node in nodes.values():
            node.destroy_node()
        probe.close()


@needs_cores
def test_nodes_started_one_by_one_in_random_order_end_levitating(rtp1_config, tmp_path):
    """Realtime, one process per node, started in a random order with pauses between them:
    the plant holds the table until the whole control path runs, so nothing faults; the table
    ends levitating (ready)."""
    names, pauses, why = _order("AMB_RT_ORDER_SEED")
    namespace = f"amb_rt_order_{os.getpid()}"
    options = RunOptions(config=rtp1_config, namespace=namespace, timing="realtime",
                         record_dir=tmp_path / "records")
    probe = Probe(namespace)
    procs, lines = [], {}
    try:
        started = {}
        for name, pause in zip(names, pauses):
            proc = subprocess.Popen(child_command(name, options), stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True,
                                    preexec_fn=child_setup(nice=NICE))  # noqa: PLW1509
            procs.append(proc)
            lines[name] = []
            _timed_lines(proc, lines[name])
            started[name] = time.monotonic()
            probe.spin_until(lambda: False, pause)
        out = lambda: "\n".join(f"{n}: {line}" for n in names for _, line in lines[n])
        assert probe.spin_until(lambda: probe.state in ("ready", "fault"), 60.0), \
            f"{why}: state {probe.state} 60 s after the last start\n{out()}"
        t_ready = time.monotonic()
        probe.spin_until(lambda: any(p.poll() is not None for p in procs), 5.0)
        assert all(p.poll() is None for p in procs), f"{why}: a node died\n{out()}"
        states = [state for _, state in probe.states]
        assert "fault" not in states, f"{why}: {states}\n{out()}"
        assert probe.state == "ready" and time.monotonic() - t_ready >= 5.0, f"{why}\n{out()}"
        # the plant's clock started only after the last node had started
        opened = [t for t, line in lines["plant_sim"] if "sample 0 is held" in line]
        assert len(opened) == 1 and opened[0] > max(started.values()), f"{why}\n{out()}"
    finally:
        _reap(procs)
        probe.close()


def test_periods_the_pacing_skips_are_counted_as_overruns(rtp1_config, tmp_path):
    """The realtime plant counts every period between two of its ticks that it did not get
    (the loop overran) as an overrun, and a tick more than T_S / 2 after its deadline as late:
    the figures behind the status line's `late=` and `overruns=`."""
    g = Graph(rtp1_config, timing="realtime", record_dir=tmp_path)
    try:
        plant = g.plant_node
        g.loop.set_periodic(plant.sample_time_s, plant.tick)
        g.run_until(lambda: plant.running, 60.0)
        g.loop.set_periodic(3600.0, lambda deadline: None)  # the test ticks from here on
        g.run_until(lambda: True)
        counters = plant.statistics.counters
        before = dict(counters)
        t_s = plant.sample_time_s
        now = time.monotonic()
        plant.tick(now)                       # on time
        plant.tick(now + t_s)                 # the next period, on time
        plant.tick(now + 5 * t_s)             # three periods skipped
        assert counters["overruns"] - before["overruns"] == 3
        k, late = plant.plant.k, counters["late_samples"]
        plant.tick(time.monotonic() - 2 * t_s)    # a deadline 1 ms ago: late
        assert counters["late_samples"] - late == 1
        assert plant.plant.k == k + 1
    finally:
        g.close()


FIFO = 5


def _threads(pid: int) -> dict[int, tuple[str, int, int]]:
    """tid -> (name, scheduling policy, realtime priority) of a process's threads (/proc)."""
    found = {}
    for task in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError):
            with open(f"/proc/{pid}/task/{task}/stat") as f:
                text = f.read()
            name = text[text.index("(") + 1:text.rindex(")")]
            fields = text[text.rindex(")") + 2:].split()
            found[int(task)] = (name, int(fields[38]), int(fields[37]))   # policy, rt_priority
    return found


@pytest.mark.skipif(sys.platform != "linux", reason="reads /proc")
def test_fifo_puts_the_composed_loop_and_the_board_above_the_middleware(rtp1_config, tmp_path):
    """`amb run --composed --fifo-priority P` with the UDP board: SCHED_FIFO P on the loop's own
    thread only, the middleware's threads (made with the nodes) under normal scheduling, and
    the started board emulator at P + 1: a board's clock does not wait for its host. (With
    every thread at one FIFO priority, one of two quiet runs faulted on a 16 ms gap; with the
    loop at niceness -20 alone, one CPU hog or one CLI call faulted the levitating table in
    each run tried.)"""
    from amb_bringup.run import fifo_allowed
    why = fifo_allowed(FIFO + 1)
    if why is not None:
        pytest.skip(f"SCHED_FIFO not allowed here: {why}")
    namespace = f"amb_fifo_{os.getpid()}"
    cmd = [sys.executable, "-m", "amb_bringup.cli", "run", "--config", str(rtp1_config),
           "--namespace", namespace, "--timing", "realtime", "--composed", "--hardware", "udp",
           "--fifo-priority", str(FIFO), "--nice", str(NICE), "--duration", "60",
           "--no-status", "--record-dir", str(tmp_path / "records")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[tuple[float, str]] = []
    _timed_lines(proc, lines)
    out = lambda: "\n".join(line for _, line in lines)
    try:
        deadline = time.monotonic() + 60.0
        while not any("the clock runs" in line for _, line in lines):
            assert proc.poll() is None and time.monotonic() < deadline, out()
            time.sleep(0.05)
        host = _threads(proc.pid)
        fifo = {name for name, policy, _ in host.values() if policy == os.SCHED_FIFO}
        assert host[proc.pid][1:] == (os.SCHED_FIFO, FIFO), (host, out())
        dds = [(name, policy) for name, policy, _ in host.values() if name.startswith("dds.")]
        assert dds and all(policy == os.SCHED_OTHER for _, policy in dds), (host, out())
        assert fifo == {host[proc.pid][0]} and sum(
            policy == os.SCHED_FIFO for _, policy, _ in host.values()) == 1, host
        with open(f"/proc/{proc.pid}/task/{proc.pid}/children") as f:
            children = [int(p) for p in f.read().split()]
        boards = [p for p in children
                  if b"amb_hardware.emulator" in Path(f"/proc/{p}/cmdline").read_bytes()]
        assert len(boards) == 1, children
        assert _threads(boards[0])[boards[0]][1:] == (os.SCHED_FIFO, FIFO + 1)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        assert proc.returncode == 0, out()
    finally:
        _reap([proc])
