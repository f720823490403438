"""The harmonic feed-forward in the node graph (lockstep, real rclpy nodes in one process): a CNC
probe publishes the milling force on plant_sim/disturbance every sample and the spindle speed
on controller/spindle at 20 Hz; the controller cancels the tooth-passing harmonic, and fades
out when the spindle topic goes silent; in realtime the retune is computed in the controller's
worker process and installed between samples."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time

import numpy as np
from graph_harness import Graph
from std_msgs.msg import Float64MultiArray

from amb_controller.harmonic import HarmonicFeedforward
from amb_controller.node import retune_niceness
from amb_controller.supervisor import MachineState
from amb_loop.machining import MACHINING_CASES
from amb_msgs_py import DISTURBANCE, POSITION, SPINDLE
from amb_ros.common import CONTROL_QOS
from amb_ros.executor import FastPathGroup


class Cnc:
    """Cuts with the mill from its first position sample on; spindle messages every 100
    samples while `announcing`."""

    def __init__(self, graph: Graph):
        self.case = MACHINING_CASES["milling"]
        self.t_s = graph.plant_node.model.sample_time_s
        self.k0 = None
        self.announcing = True
        self.seq: list[int] = []
        self.q: list[np.ndarray] = []
        self._force = graph.probe.create_publisher(Float64MultiArray, "plant_sim/disturbance",
                                                   CONTROL_QOS)
        self._spindle = graph.probe.create_publisher(Float64MultiArray, "controller/spindle",
                                                     CONTROL_QOS)
        graph.probe.create_subscription(Float64MultiArray, "sensors/position", self.on_position,
                                        CONTROL_QOS, callback_group=FastPathGroup(), raw=True)

    def on_position(self, msg: bytes) -> None:
        sample = POSITION.unpack_serialized(msg)
        if self.k0 is None:
            self.k0 = sample.seq
        k = sample.seq - self.k0
        header = (sample.seq, sample.t_sample, time.time())
        self._force.publish(DISTURBANCE.serialize(self.case.process.force_q(k * self.t_s),
                                                  *header))
        if self.announcing and k % 100 == 0:
            self._spindle.publish(SPINDLE.serialize(
                np.array([self.case.speed_rpm, self.case.teeth], dtype=float), *header))
        self.seq.append(sample.seq)
        self.q.append(sample.values[:5].copy())

    def line(self, k_from: int, k_to: int, hz: float) -> tuple[np.ndarray, np.ndarray]:
        """Amplitude (5,) of the measured q at hz over samples [k_from, k_to) of the cut, and
        the mean of the lines 1..3 bins either side (the noise next to it)."""
        seq = np.array(self.seq) - self.k0
        sel = (seq >= k_from) & (seq < k_to)
        t, q = seq[sel] * self.t_s, np.array(self.q)[sel]
        bin_hz = 1.0 / ((k_to - k_from) * self.t_s)

        def amplitude(f):
            return np.abs(2.0 * np.mean(q * np.exp(-2j * np.pi * f * t)[:, None], axis=0))

        floor = np.mean([amplitude(hz + j * bin_hz) for j in (-3, -2, -1, 1, 2, 3)], axis=0)
        return amplitude(hz), floor


def test_the_graph_cancels_the_tooth_passing_harmonic_and_fades_out_in_silence(rtp1_config,
                                                                               tmp_path):
    g = Graph(rtp1_config, initial_state="levitating", record_dir=tmp_path)
    try:
        g.run_until(lambda: g.controller.side.state is MachineState.READY, 60)
        assert all(r.successful for r in g.set_controller_parameters(
            **{"harmonic.enabled": False}))
        cnc = Cnc(g)
        tooth_hz = cnc.case.speed_rpm / 60.0 * cnc.case.teeth
        per_s = round(1.0 / cnc.t_s)
        g.run_samples(round(1.5 * per_s), timeout_s=120)
        cascade, floor = cnc.line(round(0.5 * per_s), round(1.5 * per_s), tooth_hz)
        assert g.controller.side.harmonic.gain == 0.0        # off: the cascade alone
        measurable = cascade >= 20 * floor                    # 26 dB above the noise
        assert measurable.sum() >= 2, (cascade, floor)

        assert all(r.successful for r in g.set_controller_parameters(
            **{"harmonic.enabled": True}))
        g.run_samples(round(4.5 * per_s), timeout_s=240)
        # The line with the feed-forward over 2 s (0.5 Hz bins), 2.5-4.5 s after it started.
        # The 1 s window used before (4-5 s, 1 Hz bins) also takes in the sensor-noise motion
        # within +-0.5 Hz of 60 Hz; at the margin tuning, the default now, that noise is what
        # it measured on phi_y. Measured on this graph (the cascade alone over 0.5-1.5 s;
        # measurable d_x, d_y, phi_y, and phi_x at 5 ms):
        #   margin (5, 5, 3, 2.7, 2.7) ms: cascade 0.98 um, 0.48 um, 1.09 urad (phi_y 2.9 dB
        #     below 5 ms: the stiffer tilt loop); feed-forward 4-5 s -29.7, -24.9, -19.2 ..
        #     -20.7 dB (phi_y 0.10-0.11 urad, the noise beside it 0.069 urad), 5-6 s phi_y
        #     -18.7 .. -19.3 dB, but 4-6 s -47.9, -30.3, -41.6 dB (phi_y 0.009 urad);
        #   5 ms: 4-5 s -35.5, -21.6, -38.4 (phi_x), -26.7 dB; 4-6 s -58.4, -29.0, -32.2,
        #     -40.0 dB.
        # Offline (full plant, seeds 0-2, 3-6 s) the 60 Hz residual is in the noise at both
        # tunings: phi_y 0.001-0.034 urad at 5 ms, 0.007-0.021 urad at the margin tuning.
        ff, _ = cnc.line(round(4.0 * per_s), round(6.0 * per_s), tooth_hz)
        attenuation_db = 20 * np.log10(ff[measurable] / cascade[measurable])
        assert np.all(attenuation_db <= -20.0), attenuation_db
        assert g.controller.side.state is MachineState.READY
        assert any(kind == "spindle" for _, kind, _ in g.controller.side.input_log)

        cnc.announcing = False                                # the spindle topic goes silent
        g.run_samples(round(1.6 * per_s), timeout_s=120)
        harmonic = g.controller.side.harmonic
        assert harmonic.gain == 0.0 and not harmonic.theta.any()
        silent, _ = cnc.line(round(6.6 * per_s), round(7.6 * per_s), tooth_hz)
        back_db = 20 * np.log10(silent[measurable] / cascade[measurable])
        assert np.all(np.abs(back_db) <= 3.0), back_db       # the cascade's motion again
        assert g.controller.side.state is MachineState.READY
    finally:
        g.close()


def test_in_realtime_a_retune_is_computed_in_a_worker_and_installed_between_samples(
        rtp1_config, tmp_path):
    """Realtime (in one process, paced at T_S): a spindle message only asks for the retune;
    the controller node computes it in its worker process and installs it a later sample
    (input log: `spindle` at one seq, `harmonic_tuning` at a later one), with the tuning the
    immediate computation gives."""
    niceness = os.getpriority(os.PRIO_PROCESS, 0)
    with contextlib.suppress(OSError):     # as `amb run --nice -20` runs a realtime graph
        os.setpriority(os.PRIO_PROCESS, 0, -20)
    g = Graph(rtp1_config, timing="realtime", record_dir=tmp_path)
    try:
        g.loop.set_periodic(g.plant_node.sample_time_s, g.plant_node.tick)
        side = g.controller.side
        g.run_until(lambda: side.state is MachineState.READY, 60)
        spindle = g.probe.create_publisher(Float64MultiArray, "controller/spindle", CONTROL_QOS)
        g.run_until(lambda: spindle.get_subscription_count() > 0, 10)
        before = _children()
        before.pop(side.design_solver.pid)     # the observer designs' process (realtime)
        assert not any("spawn_main" in command for command in before.values()), \
            "a retune worker before the first retune with orders"
        spindle.publish(SPINDLE.serialize(np.array([600.0, 6.0]), g.k, 0.0, 0.0))
        g.run_until(lambda: _children().keys() - before.keys() - {side.design_solver.pid}, 10)
        # 20 niceness steps below the node from its start (its imports take a second before
        # the initializer runs): 0 at the node's -20, 19 where -20 is not allowed
        started = {pid: nice for pid, nice in _niceness(
            _children().keys() - before.keys() - {side.design_solver.pid})}
        assert (retune_niceness(-20), retune_niceness(-5), retune_niceness(0)) == (0, 15, 19)
        expected = retune_niceness(os.getpriority(os.PRIO_PROCESS, 0))
        assert set(started.values()) == {expected}, started
        g.run_until(lambda: side.harmonic.orders.size > 0, 60)
        kinds = {kind: seq for seq, kind, _ in side.input_log}
        assert kinds["harmonic_tuning"] > kinds["spindle"], kinds
        immediate = HarmonicFeedforward(side.model, side.settings, side.harmonic.settings)
        immediate.set_spindle(600.0, 6)
        np.testing.assert_array_equal(side.harmonic.orders, immediate.orders)
        np.testing.assert_allclose(side.harmonic.rates, immediate.rates, rtol=1e-12)
        assert side.state is MachineState.READY
    finally:
        g.close()
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, 0, niceness)


def _children() -> dict[int, str]:
    """The command lines of this process's living children, by pid."""
    found = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError):
                state, ppid = _stat(int(entry))[:2]
                if int(ppid) == os.getpid() and state != "Z":
                    with open(f"/proc/{entry}/cmdline") as cmdline:
                        found[int(entry)] = cmdline.read().replace("\0", " ")
    return found


def _niceness(pids) -> list[tuple[int, int]]:
    return [(pid, os.getpriority(os.PRIO_PROCESS, pid)) for pid in pids]


_ORPHAN_SCRIPT = """
import multiprocessing, os, signal, sys
from concurrent.futures import ProcessPoolExecutor
from amb_controller.design_solver import worker_low_priority
pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                           initializer=worker_low_priority, initargs=(os.getpid(), 19))
pool.submit(os.getpid)
print(*pool._processes, flush=True)
os.kill(os.getpid(), signal.SIGKILL)   # before the worker has started: no death signal set yet
"""


def test_the_retune_worker_ends_when_its_node_process_dies_while_it_starts(tmp_path):
    """The worker's death signal only covers a parent that dies after the worker set it; a
    node process killed while its worker still imports is caught by the worker itself."""
    out = tmp_path / "out"          # a file, not a pipe: an orphaned worker would hold a pipe
    with out.open("w") as stdout:
        code = subprocess.run([sys.executable, "-c", _ORPHAN_SCRIPT], stdout=stdout,
                              stderr=subprocess.STDOUT, timeout=60, check=False).returncode
    assert code == -signal.SIGKILL, out.read_text()
    (worker,) = (int(pid) for pid in out.read_text().split())
    try:
        for _ in range(600):                # the worker's start-up: imports, then the check
            with contextlib.suppress(ChildProcessError):
                os.waitpid(worker, os.WNOHANG)
            if not _alive(worker):
                break
            time.sleep(0.05)
        assert not _alive(worker), f"orphaned retune worker {worker} still runs"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(worker, signal.SIGKILL)


def _stat(pid: int) -> list[str]:
    """The fields of /proc/PID/stat after the command name: state, ppid, ..."""
    with open(f"/proc/{pid}/stat") as stat:
        return stat.read().rsplit(")", 1)[1].split()


def _alive(pid: int) -> bool:
    try:
        return _stat(pid)[0] != "Z"
    except FileNotFoundError:
        return False
