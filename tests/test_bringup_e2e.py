"""End to end: ``amb run`` as a user starts it, levitation seen from its topics, clean stop.

Every wait is on a condition with a generous time-out (a loaded machine is slow, not wrong)."""

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from std_msgs.msg import Float64MultiArray

from amb_analysis.recording import read_recording
from amb_msgs_py import TRUTH
from amb_ros.common import MONITOR_QOS
from amb_ros.executor import ControlLoop


def _processes_with(marker: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if marker in cmdline:
            pids.append(int(entry.name))
    return pids


def _reap(proc, namespace: str) -> None:
    """Whatever happened: the process and every node process of its namespace are gone."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    for pid in _processes_with(namespace):
        os.kill(pid, signal.SIGKILL)


def _wait_for(condition, timeout_s: float = 60.0, poll_s: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True


def _lines_of(proc) -> list[str]:
    """Collects the process's output lines in a thread (the pipe never fills)."""
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")),
                     daemon=True).start()
    return lines


@pytest.mark.parametrize("layout", ["processes", "control_path_process", "composed"])
def test_amb_run_levitates_and_stops_cleanly(rtp1_config, layout, tmp_path):
    namespace = f"amb_e2e_{os.getpid()}_{layout}"
    record = tmp_path / "run.mcap"
    cmd = [sys.executable, "-m", "amb_bringup.cli", "run", "--config", str(rtp1_config),
           "--namespace", namespace, "--record-dir", str(tmp_path / "records")]
    composed = layout == "composed"
    if composed:
        cmd += ["--composed", "--record", str(record)]
    elif layout == "control_path_process":
        cmd += ["--control-path-process"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = _lines_of(proc)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    probe = rclpy.create_node("e2e_probe", namespace=namespace, context=context)
    truth = []
    probe.create_subscription(Float64MultiArray, "plant_sim/truth",
                              lambda m: truth.append(TRUTH.unpack(m)), MONITOR_QOS)
    loop = ControlLoop([probe], context)
    try:
        deadline = time.monotonic() + 120.0
        # enough samples, and a status line (the monitor must discover the controller)
        loop.spin(until=lambda: (len(truth) >= 1500 and any("mode=cascade" in x for x in lines))
                  or time.monotonic() > deadline or proc.poll() is not None)
        assert proc.poll() is None, "amb run exited early:\n" + "".join(lines)
        assert len(truth) >= 1500, "no levitation data on plant_sim/truth within 120 s"
        q = np.array([s.values[:5] for s in truth[-1000:]])
        assert np.abs(q[:, :3]).max() < 5e-6
        assert truth[-1].seq > 1000
        children = _processes_with(f"__ns:=/{namespace} ")
        assert len(children) == {"processes": 4, "control_path_process": 2, "composed": 0}[layout]
        # Stop it as a user does (Ctrl-C) and check nothing is left behind.
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        out = "".join(lines)
        assert proc.returncode == 0, out
        assert "mode=cascade" in out, out  # the live status was printed
        assert _wait_for(lambda: _processes_with(namespace) == [], 30)
        if composed:  # --record: every sample of the run is in the file, in order
            truth = read_recording(record).samples("plant_sim/truth")
            assert truth.seq.size > 1000 and np.all(np.diff(truth.seq) == 1)
            assert np.abs(truth.values[-500:, :3]).max() < 5e-6
    finally:
        _reap(proc, namespace)
        loop.destroy()
        probe.destroy_node()
        rclpy.shutdown(context=context)


def _graph_runs(namespace: str, past_seq: int = -1) -> bool:
    """A plant_sim/truth sample of the graph, later than sample `past_seq`, arrives within a
    few seconds."""
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    probe = rclpy.create_node("e2e_term_probe", namespace=namespace, context=context)
    got = []
    probe.create_subscription(
        Float64MultiArray, "plant_sim/truth",
        lambda m: got.append(m) if TRUTH.unpack(m).seq > past_seq else None, MONITOR_QOS)
    loop = ControlLoop([probe], context)
    try:
        deadline = time.monotonic() + 5.0
        loop.spin(until=lambda: bool(got) or time.monotonic() > deadline)
        return bool(got)
    finally:
        loop.destroy()
        probe.destroy_node()
        rclpy.shutdown(context=context)


def test_sigterm_also_stops_everything(rtp1_config, tmp_path):
    namespace = f"amb_e2e_term_{os.getpid()}"
    proc = subprocess.Popen([sys.executable, "-m", "amb_bringup.cli", "run", "--config",
                             str(rtp1_config), "--namespace", namespace, "--no-status",
                             "--record-dir", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert _wait_for(lambda: len(_processes_with(namespace)) == 5), \
            "amb run and its four node processes expected"
        assert _wait_for(lambda: _graph_runs(namespace)), "no sample from the graph"
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
        # the final line of amb run (wall time, machine state); the children may print after it
        final = [line for line in out.splitlines() if line.startswith("amb run: stopped after")]
        assert len(final) == 1 and "machine state" in final[0], out
        assert _wait_for(lambda: _processes_with(namespace) == [], 30)
    finally:
        _reap(proc, namespace)


def test_minimal_cnc_example_against_amb_run(rtp1_config, tmp_path):
    """examples/minimal_cnc.py, as the README shows it, next to `amb run --landed`."""
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ)
    graph = subprocess.Popen([sys.executable, "-m", "amb_bringup.cli", "run", "--config",
                              str(rtp1_config), "--composed", "--landed", "--no-status",
                              "--record-dir", str(tmp_path)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        out = subprocess.run([sys.executable, str(root / "examples" / "minimal_cnc.py")],
                             capture_output=True, text=True, timeout=120, env=env, check=False)
        assert out.returncode == 0, out.stderr
        lines = out.stdout.splitlines()
        for state in ("table: landed", "table: lifting", "table: ready (ready)",
                      "table: landing"):
            assert any(line.startswith(state) for line in lines), out.stdout
        assert lines[-1].startswith("table: landed"), out.stdout
    finally:
        graph.send_signal(signal.SIGINT)
        try:
            graph.wait(30)
        except subprocess.TimeoutExpired:
            graph.kill()
            graph.wait()


def test_a_stopped_node_in_lockstep_faults_nothing(rtp1_config, tmp_path):
    """Lockstep, one process per node: the controller is stopped (SIGSTOP, as a debugger or an
    overloaded machine does) for 3 s and continued. Simulated time waits for it; no watchdog
    fires on the wall clock, the run carries on levitating, not in fault."""
    from amb_msgs_py import MACHINE_STATE, MACHINE_STATES
    from amb_ros.common import LATCHED_QOS

    namespace = f"amb_e2e_stop_{os.getpid()}"
    proc = subprocess.Popen([sys.executable, "-m", "amb_bringup.cli", "run", "--config",
                             str(rtp1_config), "--namespace", namespace, "--no-status",
                             "--record-dir", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = _lines_of(proc)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    probe = rclpy.create_node("e2e_stop_probe", namespace=namespace, context=context)
    truth, states = [], []
    probe.create_subscription(Float64MultiArray, "plant_sim/truth",
                              lambda m: truth.append(TRUTH.unpack(m)), MONITOR_QOS)
    probe.create_subscription(
        Float64MultiArray, "controller/machine_state",
        lambda m: states.append(MACHINE_STATES[int(MACHINE_STATE.unpack(m).values[0])]),
        LATCHED_QOS)
    loop = ControlLoop([probe], context)

    def spin_until(condition, timeout_s=120.0):
        deadline = time.monotonic() + timeout_s
        loop.spin(until=lambda: condition() or time.monotonic() > deadline
                  or proc.poll() is not None)
        return condition()

    try:
        assert spin_until(lambda: len(truth) >= 1000 and states[-1:] == ["ready"]), \
            "".join(lines)
        controller = [pid for pid in _processes_with(namespace)
                      if "amb_controller.node" in Path(f"/proc/{pid}/cmdline").read_text()]
        assert len(controller) == 1
        os.kill(controller[0], signal.SIGSTOP)
        try:
            # what was in flight arrives (on a busy machine the probe may be far behind): until
            # no new sample for 0.5 s of wall time
            stopped_at = None
            for _ in range(40):                          # at most 20 s
                if stopped_at == truth[-1].seq:
                    break
                stopped_at = truth[-1].seq
                spin_until(lambda: False, timeout_s=0.5)
            spin_until(lambda: False, timeout_s=2.5)     # wall time passes, nothing to wait for
            assert truth[-1].seq == stopped_at           # simulated time waited
        finally:
            os.kill(controller[0], signal.SIGCONT)
        assert spin_until(lambda: truth[-1].seq > stopped_at + 2000), "".join(lines)
        q = np.array([s.values[:5] for s in truth[-1000:]])
        assert np.abs(q[:, :3]).max() < 5e-6
        assert "fault" not in states and "landing currents" not in "".join(lines)
        assert proc.poll() is None
    finally:
        proc.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=60)
        _reap(proc, namespace)
        loop.destroy()
        probe.destroy_node()
        rclpy.shutdown(context=context)


@pytest.mark.parametrize("timing", ["lockstep", "realtime"])
def test_a_node_that_dies_is_named_and_the_rotor_comes_down(rtp1_config, tmp_path, timing):
    """The controller process is killed: amb run keeps the others running until the rotor has
    come to rest (realtime: the actuators' watchdog lands it; lockstep: simulated time stops
    with the controller), then stops them all with a final line and exit code 3."""
    namespace = f"amb_e2e_die_{os.getpid()}_{timing}"
    proc = subprocess.Popen([sys.executable, "-m", "amb_bringup.cli", "run", "--config",
                             str(rtp1_config), "--namespace", namespace, "--no-status",
                             "--timing", timing, "--record-dir", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = _lines_of(proc)
    try:
        assert _wait_for(lambda: len(_processes_with(namespace)) == 5)
        # the table's clock runs (realtime: past the start-up handshake's first answers)
        assert _wait_for(lambda: _graph_runs(namespace, past_seq=400)), "no clock"
        controller = [pid for pid in _processes_with(namespace)
                      if "amb_controller.node" in Path(f"/proc/{pid}/cmdline").read_text()]
        os.kill(controller[0], signal.SIGKILL)
        assert proc.wait(timeout=120) == 3, "".join(lines)
        final = [line for line in lines if "died;" in line]
        assert final and "controller (exit code -9) died" in final[-1], "".join(lines)
        expected = "simulated time stopped" if timing == "lockstep" else "came to rest"
        assert expected in final[-1], final[-1]
        assert _wait_for(lambda: _processes_with(namespace) == [], 30)
    finally:
        _reap(proc, namespace)


def test_a_node_dying_before_the_tables_clock_runs_says_so(context):
    """Realtime: a node dies while the plant still holds the rotor in its start-up handshake
    (the held sample sent again and again): the final line says that the clock had not
    started and where the rotor lies, not that it was still moving."""
    from amb_bringup.run import Aftermath, Monitor, RunOptions

    namespace = f"amb_e2e_aftermath_{os.getpid()}"
    monitor = Monitor(namespace, context=context)
    plant = rclpy.create_node("plant_sim", namespace=namespace, context=context)
    truth = plant.create_publisher(Float64MultiArray, "plant_sim/truth", MONITOR_QOS)
    held = np.zeros(TRUTH.size)
    held[2], held[7] = 3e-6, 2e-3          # dz = 3 um, moving at 2 mm/s when it was held
    plant.create_timer(0.01, lambda: truth.publish(TRUTH.pack(held, 12, 0.006, 0.0)))
    loop = ControlLoop([monitor, plant], context)
    try:
        after = Aftermath(monitor, RunOptions(timing="realtime"), [("controller", -9)],
                          timeout_s=30.0)
        deadline = time.monotonic() + 20.0
        loop.spin(until=lambda: after.finished() or time.monotonic() > deadline)
        line = after.final_line()
        assert monitor.truth, "no held sample came"
        assert "controller (exit code -9) died" in line
        assert "clock had not started" in line and "dz = 0.0, 0.0, 3.0 um" in line, line
    finally:
        loop.destroy()
        plant.destroy_node()
        monitor.destroy_node()


def test_command_delay_samples_reaches_every_node_and_is_range_checked(rtp1_config, capsys):
    """`amb run --command-delay-samples D` sets every node's `table.command_delay_samples`
    (the plant or board holds it, the controller predicts over it); out of the parameter's
    range it is refused before anything starts."""
    from amb_bringup.run import (
        DELAY_SPEC,
        NODE_MODULES,
        RunOptions,
        node_overrides,
        run,
    )

    options = RunOptions(config=rtp1_config, command_delay_samples=2, hardware="udp")
    for name in NODE_MODULES:
        assert node_overrides(name, options)["table.command_delay_samples"] == 2
    assert "table.command_delay_samples" not in node_overrides("controller",
                                                              RunOptions(config=rtp1_config))
    for bad in (DELAY_SPEC.min - 1, DELAY_SPEC.max + 1):
        assert run(RunOptions(config=rtp1_config, command_delay_samples=bad)) == 2
        assert "--command-delay-samples: expected 0..10, got" in capsys.readouterr().err
    assert run(RunOptions(config=rtp1_config, command_delay_samples=0, hardware="udp")) == 2
    assert "expected 1..10 with --hardware udp, got 0" in capsys.readouterr().err
