"""Soak benchmark: lockstep for minutes with random live retuning, mode switches, workpiece
changes and reference moves; no fault, resident memory growth under 5 %.

Usage: python bench/soak.py [--minutes 10] [--seed 1] [--composed] [--recover] [--keep]
                            [--config rtp1]   (--help: every option)

Not a CI test (it takes minutes of wall time). It starts the graph as a user does,
``amb run --landed`` in lockstep (one process per node, or ``--composed``), in its own session,
and drives it from a separate process through the public interface only (README "For CNC
integrators"), as a CNC and an operator would:

- ``controller/levitate`` (std_srvs/Trigger), then waits for ``ready`` on the latched
  ``controller/machine_state``;
- for ``--minutes`` of wall time, at random intervals (``--seed``), one action at a time, each
  only while the table is ready:

  * ``t_sigma`` to a random value in 4-12 ms (one for all DOF, or five) through
    ``/<ns>/controller/set_parameters`` (rcl_interfaces/SetParameters, what ``ros2 param set``
    calls); checked on ``controller/state`` that the loop took it;
  * ``mode`` (cascade, sliding_mode, decoupled) through the same service or through the
    ``controller/set_mode_*`` Trigger services; checked on ``controller/state``;
  * a workpiece (0-80 % of the table's maximum payload, cog within +-0.2 m in x, y and
    0-0.3 m in z) on ``plant_sim/workpiece`` and ``controller/workpiece``; then waits until the
    controller has taken it (its ``workpiece.*`` parameters) and the table is ready again;
  * a reference move on ``controller/reference`` within +-40 % of the clearance per DOF;

- watches the machine state (any fault fails the run; the reason comes from the controller's
  ``events.jsonl`` and its log), ``/diagnostics`` (counters per node), a stall of simulated time,
  and the resident memory (VmRSS) of every node process, sampled every 10 s; the growth of each
  is its last sample against the one after the warm-up (60 s);
- at the end lands (``controller/land``), waits for ``landed``, stops the graph (SIGINT, then
  SIGTERM, SIGKILL; reaped) and prints one JSON summary. Exit code 0: no fault and every
  process grew less than 5 %; 1 otherwise (the summary's ``failures`` say why).

A fault ends the soak (after the fault landing) unless ``--recover`` is given: then the soak
waits for the fault landing, calls ``reset_fault`` and ``levitate`` and goes on, so that the
whole duration is measured (every fault still fails the run). The summary also says which
action each fault and each loss of ``ready`` followed. The work directory (the controller's
``records/``, ``amb_run.log``, ``actions.jsonl`` with every action, ``rss.csv`` with every
memory sample) is kept after a failure or with ``--keep``; the summary names it.

Progress goes to stderr. Environment: ``ROS_DOMAIN_ID`` (the graph and the driver),
``ROS_AUTOMATIC_DISCOVERY_RANGE`` (LOCALHOST unless set).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import argparse
import contextlib
import json
import math
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

import amb_model
from amb_model.configs import config_path
from amb_msgs_py import (
    MACHINE_STATE,
    MACHINE_STATES,
    MODES,
    REFERENCE,
    STATE,
    WORKPIECE,
    LayoutError,
)
from amb_ros.common import CONTROL_QOS, LATCHED_QOS, MONITOR_QOS

NODE_MODULES = {"amb_plant_sim.node": "plant_sim", "amb_sensors.node": "sensors",
                "amb_controller.node": "controller", "amb_actuators.node": "actuators"}
T_SIGMA_RANGE_S = (0.004, 0.012)
WORKPIECE_MASS_FRACTION = 0.8        # of table.payload.max_mass_kg
COG_XY_M, COG_Z_M = 0.2, 0.3
REFERENCE_FRACTION = 0.4             # of the clearance per DOF
GROWTH_LIMIT_PCT = 5.0
_MODE = STATE.index("mode")
_T_SIGMA = slice(STATE.index("t_sigma_dx"), STATE.index("t_sigma_dx") + 5)
_REF = slice(STATE.index("ref_dx"), STATE.index("ref_dx") + 5)


class Abort(Exception):
    """The soak cannot go on (fault, graph gone, stalled, no answer); the message says why."""


class Fault(Abort):
    """The table went into fault (the message has the controller's reason)."""


class Interrupted(Exception):
    """SIGINT / SIGTERM to the benchmark itself."""


def _log(text: str) -> None:
    print(f"[soak {time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


# -- processes and memory ---------------------------------------------------------------------
def _children(pid: int) -> list[int]:
    out: list[int] = []
    with contextlib.suppress(OSError):
        for task in Path(f"/proc/{pid}/task").iterdir():
            with contextlib.suppress(OSError):
                out += [int(p) for p in (task / "children").read_text().split()]
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


class Graph:
    """``amb run --landed`` in lockstep as a child process, in its own session."""

    def __init__(self, args, namespace: str, work_dir: Path):
        self.namespace = namespace
        self.record_dir = work_dir / "records"
        self.log_path = work_dir / "amb_run.log"
        cmd = [sys.executable, "-m", "amb_bringup.cli", "run", "--config", str(args.config),
               "--namespace", namespace, "--timing", "lockstep", "--no-status", "--landed",
               "--record-dir", str(self.record_dir)]
        if args.composed:
            cmd.append("--composed")
        self.composed = args.composed
        with open(self.log_path, "w", encoding="utf-8") as log:  # the child keeps its copy
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, start_new_session=True)
        self.nodes: dict[str, int] = {}  # process label -> pid
        _log(f"started amb run (pid {self.proc.pid}, namespace {namespace}, "
             f"{'composed' if args.composed else 'one process per node'}), log {self.log_path}")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def processes(self) -> dict[str, int]:
        """The node processes: the children of ``amb run`` by module, and ``amb run`` itself
        (its monitor node; every node with --composed)."""
        label = "amb_run (all nodes, composed)" if self.composed else "amb_run (monitor)"
        found = {label: self.proc.pid}
        if not self.composed:
            for pid in _children(self.proc.pid):
                cmd = _cmdline(pid)
                for module, name in NODE_MODULES.items():
                    if module in cmd and self.namespace in cmd:
                        found[name] = pid
        self.nodes.update(found)
        return dict(self.nodes)

    def log_lines(self, *markers: str, last: int = 20) -> list[str]:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return []
        if markers:
            lines = [ln for ln in lines if any(m in ln for m in markers)]
        return lines[-last:]

    def stop(self) -> int | None:
        """SIGINT (amb run stops its nodes), then SIGTERM, then SIGKILL; reaped. Node processes
        of this namespace still there after that are killed by pid."""
        code = None
        for sig, wait_s in ((signal.SIGINT, 30.0), (signal.SIGTERM, 10.0),
                            (signal.SIGKILL, 10.0)):
            if self.proc.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(wait_s)
            if self.proc.poll() is None:
                _log(f"amb run did not stop within {wait_s:g} s after {sig.name}")
        with contextlib.suppress(subprocess.TimeoutExpired):
            code = self.proc.wait(5.0)
        for name, pid in self.nodes.items():
            if pid == self.proc.pid:
                continue
            deadline = time.monotonic() + 5.0
            while self.namespace in _cmdline(pid) and time.monotonic() < deadline:
                time.sleep(0.1)
            if self.namespace in _cmdline(pid):
                _log(f"{name} (pid {pid}) still running after amb run ended: SIGKILL")
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        return code


class MemoryWatch:
    """VmRSS of every node process every `interval_s` of wall time."""

    def __init__(self, graph: Graph, interval_s: float):
        self.graph = graph
        self.interval_s = interval_s
        self.t0: float | None = None
        self.next_t = 0.0
        self.samples: list[tuple[float, dict[str, int]]] = []  # (s since t0, label -> kB)

    def start(self) -> None:
        self.t0 = time.monotonic()
        self.next_t = self.t0
        self.poll()

    def poll(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.t0 is None or (now < self.next_t and not force):
            return
        self.next_t = max(self.next_t + self.interval_s, now if force else 0.0)
        rss = {name: kb for name, pid in self.graph.processes().items()
               if (kb := _rss_kb(pid)) is not None}
        self.samples.append((now - self.t0, rss))

    def write_csv(self, path: Path) -> None:
        names = sorted({n for _, rss in self.samples for n in rss})
        with contextlib.suppress(OSError), open(path, "w", encoding="utf-8") as f:
            f.write("t_s," + ",".join(f"{n} [kB]" for n in names) + "\n")
            f.writelines(f"{t:.1f}," + ",".join(str(rss.get(n, "")) for n in names) + "\n"
                         for t, rss in self.samples)

    def summary(self, warmup_s: float) -> tuple[dict, float]:
        """Per process: at the start of the soak, after the warm-up, at the end, peak, growth
        (end against after the warm-up, %). Also the largest growth."""
        out: dict[str, dict] = {}
        worst = -math.inf
        names = sorted({n for _, rss in self.samples for n in rss})
        for name in names:
            series = [(t, rss[name]) for t, rss in self.samples if name in rss]
            after = [(t, kb) for t, kb in series if t >= warmup_s]
            entry = {"pid": self.graph.nodes.get(name), "samples": len(series),
                     "start_kb": series[0][1], "peak_kb": max(kb for _, kb in series),
                     "end_kb": series[-1][1]}
            # judged only over at least one sampling interval after the warm-up
            if after and after[-1][0] - after[0][0] >= self.interval_s * 0.99:
                base = after[0][1]
                growth = 100.0 * (series[-1][1] - base) / base
                t, kb = np.array(after, dtype=float).T
                slope = np.polyfit(t, kb, 1)[0] * 60.0 if len(after) >= 3 else float("nan")
                entry.update(after_warmup_kb=base, growth_pct=round(growth, 2),
                             growth_kb=series[-1][1] - base,
                             trend_kb_per_min=None if math.isnan(slope) else round(slope, 1))
                worst = max(worst, growth)
            else:
                entry.update(after_warmup_kb=None, growth_pct=None,
                             note="less than one sampling interval of samples after the "
                                  "warm-up: not judged")
            out[name] = entry
        return out, worst


# -- the event log --------------------------------------------------------------------------------
class EventLog:
    """Tails the controller's ``events.jsonl``."""

    def __init__(self, path: Path):
        self.path = path
        self._offset = 0
        self._partial = b""
        self.events: list[dict] = []

    def poll(self) -> list[dict]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except OSError:
            return []
        self._offset += len(data)
        data = self._partial + data
        lines = data.split(b"\n")
        self._partial = lines.pop()
        new = []
        for line in lines:
            with contextlib.suppress(ValueError):
                new.append(json.loads(line))
        self.events += new
        return new

    def matching(self, *prefixes: str) -> list[dict]:
        return [e for e in self.events if str(e.get("event", "")).startswith(prefixes)]


# -- the driver node ------------------------------------------------------------------------------
class Driver:
    """A CNC and an operator in one rclpy node (private context, its own executor)."""

    def __init__(self, namespace: str, graph: Graph, memory: MemoryWatch, events: EventLog,
                 stall_s: float):
        self.graph = graph
        self.memory = memory
        self.event_log = events
        self.stall_s = stall_s
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(os.environ.get("ROS_DOMAIN_ID", "0")),
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("soak_driver", namespace=namespace, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        n = self.node
        self.machine: tuple[str, bool, bool, bool] | None = None  # state, ready, lc, fault
        self.state = None  # last controller/state Sample
        self.state_wall = 0.0
        self.diagnostics: dict[str, dict] = {}
        self.diagnostic_errors: list[str] = []
        n.create_subscription(Float64MultiArray, "controller/machine_state", self._on_machine,
                              LATCHED_QOS, raw=True)
        n.create_subscription(Float64MultiArray, "controller/state", self._on_state,
                              MONITOR_QOS, raw=True)
        n.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)
        self.reference_pub = n.create_publisher(Float64MultiArray, "controller/reference",
                                                CONTROL_QOS)
        self.workpiece_pubs = [n.create_publisher(Float64MultiArray, topic, LATCHED_QOS)
                               for topic in ("plant_sim/workpiece", "controller/workpiece")]
        controller = f"/{namespace}/controller"
        self.set_params = n.create_client(SetParameters, f"{controller}/set_parameters")
        self.get_params = n.create_client(GetParameters, f"{controller}/get_parameters")
        self.triggers = {name: n.create_client(Trigger, f"{controller}/{name}")
                         for name in ("levitate", "land", "reset_fault")
                         + tuple(f"set_mode_{m}" for m in MODES)}
        self._next_progress = 0.0
        self.progress = None  # callable returning a progress line

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.executor.shutdown(timeout_sec=1.0)
        with contextlib.suppress(Exception):
            self.node.destroy_node()
        with contextlib.suppress(Exception):
            rclpy.shutdown(context=self.context)

    # -- inputs ----------------------------------------------------------------------------------
    def _on_machine(self, raw: bytes) -> None:
        try:
            v = MACHINE_STATE.unpack_serialized(raw).values
        except LayoutError as err:
            _log(f"machine_state refused: {err}")
            return
        self.machine = (MACHINE_STATES[int(v[0])], bool(v[1]), bool(v[2]), bool(v[3]))

    def _on_state(self, raw: bytes) -> None:
        try:
            self.state = STATE.unpack_serialized(raw)
        except LayoutError as err:
            _log(f"controller/state refused: {err}")
            return
        self.state = self.state._replace(values=self.state.values.copy())
        self.state_wall = time.monotonic()

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        prefix = f"/{self.graph.namespace}/"
        for status in msg.status:
            if not status.name.startswith(prefix):
                continue
            name = status.name[len(prefix):]
            self.diagnostics[name] = {"level": int.from_bytes(status.level, "little")
                                      if isinstance(status.level, bytes) else int(status.level),
                                      "message": status.message,
                                      **{kv.key: kv.value for kv in status.values}}
            text = f"{name}: {status.message}"
            if (self.diagnostics[name]["level"] >= 2 and text not in self.diagnostic_errors
                    and len(self.diagnostic_errors) < 20):
                self.diagnostic_errors.append(text)

    # -- state -----------------------------------------------------------------------------------
    @property
    def sim_t(self) -> float | None:
        return None if self.state is None else self.state.t_sample

    @property
    def ready(self) -> bool:
        return self.machine is not None and self.machine[0] == "ready" and self.machine[1]

    @property
    def faulted(self) -> bool:
        return self.machine is not None and (self.machine[0] == "fault" or self.machine[3])

    def fault_reason(self) -> str:
        self.event_log.poll()
        faults = [e.get("event") for e in self.event_log.matching("fault:")]
        if faults:
            return faults[-1]
        lines = self.graph.log_lines("fault", last=3)
        return "fault: " + (" | ".join(lines) if lines
                            else "no reason in events.jsonl or the log (yet)")

    # -- waiting ---------------------------------------------------------------------------------
    def spin_until(self, condition, timeout_s: float, allow_fault: bool = False) -> bool:
        """Spin until `condition()`; False after `timeout_s` of wall time. Raises Abort when the
        graph is gone, simulated time has stalled or (unless allowed) the table faulted."""
        deadline = time.monotonic() + timeout_s
        while True:
            if condition():
                return True
            if not self.graph.alive():
                raise Abort(f"amb run exited with code {self.graph.proc.returncode}: "
                            + " | ".join(self.graph.log_lines(last=5)))
            if self.faulted and not allow_fault:
                raise Fault(self.fault_reason())
            now = time.monotonic()
            if self.state is not None and now - self.state_wall > self.stall_s:
                raise Abort(f"simulated time stalled: no controller/state for "
                            f"{now - self.state_wall:.0f} s of wall time (last t = "
                            f"{self.sim_t:.3f} s)")
            if now > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.02)
            self.memory.poll()
            if now >= self._next_progress:
                self.event_log.poll()
                if self.progress is not None and self._next_progress:
                    _log(self.progress())
                self._next_progress = now + 30.0

    def wait(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def wait_sim(self, sim_s: float, timeout_s: float) -> bool:
        """Until `sim_s` seconds of simulated time have passed."""
        if not self.spin_until(lambda: self.state is not None, timeout_s):
            return False
        target = self.sim_t + sim_s
        return self.spin_until(lambda: self.sim_t >= target, timeout_s)

    def call(self, client, request, timeout_s: float, what: str, allow_fault: bool = False):
        if not self.spin_until(client.service_is_ready, timeout_s, allow_fault):
            raise Abort(f"{what}: service {client.srv_name} not available within {timeout_s} s")
        future = client.call_async(request)
        if not self.spin_until(future.done, timeout_s, allow_fault):
            client.remove_pending_request(future)
            raise Abort(f"{what}: no answer from {client.srv_name} within {timeout_s} s")
        if future.exception() is not None:
            raise Abort(f"{what}: {future.exception()!r}")
        return future.result()

    def trigger(self, name: str, timeout_s: float, allow_fault: bool = False
                ) -> Trigger.Response:
        return self.call(self.triggers[name], Trigger.Request(), timeout_s, name, allow_fault)

    def set_parameter(self, name: str, value, timeout_s: float):
        request = SetParameters.Request(parameters=[Parameter(name, value=value)
                                                    .to_parameter_msg()])
        return self.call(self.set_params, request, timeout_s, f"set {name}").results[0]

    def get_parameters(self, names: list[str], timeout_s: float) -> list:
        response = self.call(self.get_params, GetParameters.Request(names=names), timeout_s,
                             "get parameters")
        return [parameter_value_to_python(v) for v in response.values]


# -- the soak ---------------------------------------------------------------------------------
class Soak:
    def __init__(self, args, driver: Driver, model):
        self.args = args
        self.d = driver
        self.model = model
        self.rng = random.Random(args.seed)
        self.counts: Counter = Counter()
        self.accepted: Counter = Counter()
        self.refused: list[dict] = []
        self.anomalies: list[dict] = []
        self.ready_waits_sim_s: list[float] = []
        self.mode = "cascade"
        self.t_sigma = 0.005  # the config's value (what the loop runs), as given
        self.target = np.zeros(5)
        self.mass_kg = 0.0
        self.log: list[dict] = []  # every action: t_sim_s, wall_s, action, value, outcome
        self.faults: list[dict] = []
        self.recoveries = 0
        self.load = np.zeros(3)  # the workpiece's gravity load on the table: Fz, Mx, My
        self.t0 = time.monotonic()

    def _begin(self, action: str, value, **extra) -> dict:
        self.counts[action] += 1
        entry = {"t_sim_s": _round(self.d.sim_t, 4), "wall_s": round(time.monotonic() - self.t0, 2),
                 "action": action, "value": value, "mode": self.mode, "t_sigma": self.t_sigma,
                 "mass_kg": self.mass_kg, **extra, "outcome": "accepted"}
        self.log.append(entry)
        return entry

    def _refuse(self, action: str, value, reason: str) -> None:
        if self.log:
            self.log[-1]["outcome"] = f"refused: {reason}"
        self.refused.append({"action": action, "value": value, "reason": reason,
                             "t_sim_s": _round(self.d.sim_t, 4)})
        _log(f"refused: {action} {value}: {reason}")

    def _anomaly(self, action: str, value, what: str) -> None:
        if self.log:
            self.log[-1]["anomaly"] = what
        self.anomalies.append({"action": action, "value": value, "what": what,
                               "t_sim_s": _round(self.d.sim_t, 4)})
        _log(f"anomaly: {action} {value}: {what}")

    def _confirm_state(self, predicate, action: str, value) -> None:
        """The loop took the change: controller/state shows it (within 10 s of wall time)."""
        if not self.d.spin_until(lambda: self.d.state is not None and predicate(self.d.state),
                                 self.args.answer_timeout):
            self._anomaly(action, value, "accepted but not seen on controller/state within "
                          f"{self.args.answer_timeout:g} s")

    def wait_ready(self, what: str) -> None:
        t0 = self.d.sim_t
        if not self.d.spin_until(lambda: self.d.ready, self.args.ready_timeout):
            raise Abort(f"not ready within {self.args.ready_timeout:g} s of wall time {what} "
                        f"(state {self.d.machine})")
        if t0 is not None and self.d.sim_t is not None:
            self.ready_waits_sim_s.append(self.d.sim_t - t0)

    # -- actions ---------------------------------------------------------------------------------
    def act_t_sigma(self) -> None:
        lo, hi = T_SIGMA_RANGE_S
        if self.rng.random() < 0.25:
            value = [round(self.rng.uniform(lo, hi), 6) for _ in range(5)]
            kind = "t_sigma_array"
        else:
            value = round(self.rng.uniform(lo, hi), 6)
            kind = "t_sigma"
        self._begin(kind, value)
        result = self.d.set_parameter("t_sigma", value, self.args.answer_timeout)
        if not result.successful:
            self._refuse(kind, value, result.reason)
            return
        self.accepted[kind] += 1
        self.t_sigma = value
        want = np.broadcast_to(np.asarray(value, float), (5,))
        self._confirm_state(lambda s: np.allclose(s.values[_T_SIGMA], want, rtol=0, atol=1e-12),
                            kind, value)

    def act_mode(self) -> None:
        mode = self.rng.choice([m for m in MODES if m != self.mode])
        if self.rng.random() < 0.5:
            kind = "mode_parameter"
            self._begin(kind, mode)
            result = self.d.set_parameter("mode", mode, self.args.answer_timeout)
            ok, reason = result.successful, result.reason
        else:
            kind = "mode_service"
            self._begin(kind, mode)
            response = self.d.trigger(f"set_mode_{mode}", self.args.answer_timeout)
            ok, reason = response.success, response.message
        if not ok:
            self._refuse(kind, mode, reason)
            return
        self.accepted[kind] += 1
        self.mode = mode
        index = MODES.index(mode)
        self._confirm_state(lambda s: int(s.values[_MODE]) == index, kind, mode)

    def act_workpiece(self) -> None:
        """A workpiece change as a machine does it: land, change, lift off again. (Set down on a
        levitating table at once, a workpiece is a load step of its weight: with the cascade's
        integrator alone a step F moves the table by about 1.62 F T_sigma^2 / m (22), which for
        hundreds of kilograms trips the displacement limit.)"""
        response = self.d.trigger("land", self.args.answer_timeout)
        if not response.success:
            self._refuse("workpiece", None, f"land refused: {response.message}")
            return
        if not self.d.spin_until(lambda: self.d.machine[0] == "landed", self.args.ready_timeout):
            raise Abort(f"not landed within {self.args.ready_timeout:g} s for a workpiece change")
        self._change_workpiece()
        response = self.d.trigger("levitate", self.args.answer_timeout)
        if not response.success:
            raise Abort(f"levitate refused after a workpiece change: {response.message}")
        self.wait_ready("after a workpiece change")

    def _change_workpiece(self) -> None:
        rng = self.rng
        if rng.random() < 0.1:
            mass, cog, inertia = 0.0, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        else:
            mass = rng.uniform(0.0, WORKPIECE_MASS_FRACTION * self.model.max_payload_kg)
            cog = [rng.uniform(-COG_XY_M, COG_XY_M), rng.uniform(-COG_XY_M, COG_XY_M),
                   rng.uniform(0.0, COG_Z_M)]
            j = mass * rng.uniform(0.02, 0.12)  # about a disc of 0.3-0.7 m radius
            inertia = [j, j * rng.uniform(0.8, 1.2), j * rng.uniform(-0.1, 0.1)]
        mass = round(mass, 3)
        cog = [round(c, 4) for c in cog]
        inertia = [round(v, 3) for v in inertia]
        value = {"mass_kg": mass, "cog_m": cog, "inertia_kgm2": inertia}
        g = self.model.gravity_m_s2
        load = np.array([-mass * g, -mass * g * cog[1], mass * g * cog[0]])  # Fz, Mx, My about B
        self._begin("workpiece", value,
                    load_step_n_nm=[round(float(v), 1) for v in load - self.load])
        seq = self.d.state.seq if self.d.state is not None else 0
        t = self.d.sim_t or 0.0
        self.d.event_log.poll()  # what came before is not about this workpiece
        for pub in self.d.workpiece_pubs:
            pub.publish(WORKPIECE.pack(np.array([mass, *cog, *inertia]), seq, t, time.time()))
        names = ["workpiece.mass_kg", "workpiece.cog_m", "workpiece.inertia_kgm2"]

        def taken() -> bool:
            got = self.d.get_parameters(names, self.args.answer_timeout)
            return (math.isclose(got[0], mass, abs_tol=1e-9)
                    and np.allclose(got[1], cog, atol=1e-9)
                    and np.allclose(got[2], inertia, atol=1e-9))

        deadline = time.monotonic() + self.args.answer_timeout
        while not taken():
            new = self.d.event_log.poll()
            refusals = [e for e in new if e.get("event") == "parameters refused"
                        and "workpiece" in str(e.get("parameters", ""))]
            if refusals:
                self._refuse("workpiece", value, refusals[-1].get("reason", ""))
                self.wait_ready("after a refused workpiece")
                return
            if time.monotonic() > deadline:
                self._refuse("workpiece", value, "not taken by the controller within "
                             f"{self.args.answer_timeout:g} s (no refusal in events.jsonl)")
                self.wait_ready("after a workpiece that was not taken")
                return
            self.d.wait(0.1)
        self.accepted["workpiece"] += 1
        self.mass_kg = mass
        self.load = load

    def act_reference(self) -> None:
        clearance = self.model.clearance_q_m
        if self.rng.random() < 0.15:
            target = np.zeros(5)
        else:
            target = np.array([self.rng.uniform(-REFERENCE_FRACTION, REFERENCE_FRACTION)
                               for _ in range(5)]) * clearance
        target = np.round(target, 9)
        value = [float(v) for v in target]
        step = float(np.max(np.abs(target - self.target) / clearance))
        self._begin("reference", value, step_fraction=round(step, 4))
        self.target = target
        seq = self.d.state.seq if self.d.state is not None else 0
        self.d.reference_pub.publish(REFERENCE.pack(target, seq, self.d.sim_t or 0.0,
                                                    time.time()))
        self.accepted["reference"] += 1
        # Reached: the controller's reference (shaped, prefiltered) within 2 % of the clearance.
        tolerance = 0.02 * clearance
        if not self.d.spin_until(
                lambda: self.d.state is not None
                and bool(np.all(np.abs(self.d.state.values[_REF] - target) <= tolerance)),
                self.args.answer_timeout):
            self._anomaly("reference", value, "the controller's reference did not reach the "
                          f"target within {self.args.answer_timeout:g} s of wall time")

    # -- the run ---------------------------------------------------------------------------------
    ACTIONS = (("t_sigma", 0.3), ("mode", 0.25), ("workpiece", 0.15), ("reference", 0.3))

    def run(self, seconds: float) -> None:
        names = [a for a, _ in self.ACTIONS if a in self.args.actions]
        weights = [w for a, w in self.ACTIONS if a in self.args.actions]
        self.t0 = time.monotonic()
        end = self.t0 + seconds
        while True:
            try:
                pause = self.rng.uniform(self.args.min_interval, self.args.max_interval)
                if time.monotonic() + pause >= end:
                    self.d.wait(max(0.0, end - time.monotonic()))
                    return
                self.d.wait(pause)
                if not self.d.ready:
                    self.wait_ready("before the next action")
                getattr(self, f"act_{self.rng.choices(names, weights)[0]}")()
            except Fault as err:
                self._fault(str(err))
                if not self.args.recover:
                    raise
                self.recover()

    def _fault(self, reason: str) -> None:
        """Note the fault with what led to it (the last actions and the settings in force)."""
        self.faults.append({"t_sim_s": _round(self.d.sim_t, 4), "reason": reason,
                            "mode": self.mode, "t_sigma": self.t_sigma,
                            "mass_kg": self.mass_kg, "target": [float(v) for v in self.target],
                            "last_actions": self.log[-1:]})
        _log(reason)

    def recover(self) -> None:
        """--recover: the fault landing, reset_fault, lift-off again, ready; the soak goes on."""
        d, args = self.d, self.args
        _log("recovering: waiting for the fault landing")
        def landed_after_fault() -> bool:
            d.event_log.poll()
            return len(d.event_log.matching("fault landing done")) >= len(self.faults)

        if not d.spin_until(landed_after_fault, args.ready_timeout, allow_fault=True):
            raise Abort(f"fault landing not done within {args.ready_timeout:g} s")
        response = d.trigger("reset_fault", args.answer_timeout, allow_fault=True)
        if not response.success:
            raise Abort(f"reset_fault refused: {response.message}")
        if not d.spin_until(lambda: d.machine[0] == "landed", args.ready_timeout,
                            allow_fault=True):
            raise Abort(f"not landed after reset_fault (state {d.machine})")
        self.target = np.zeros(5)
        d.reference_pub.publish(REFERENCE.pack(self.target, 0, 0.0, time.time()))
        response = d.trigger("levitate", args.answer_timeout)
        if not response.success:
            raise Abort(f"levitate refused after reset_fault: {response.message}")
        self.recoveries += 1
        self.wait_ready("after a recovery")
        _log(f"recovered: ready again at t = {d.sim_t:.3f} s")


def ready_drop_summary(drops: list[dict], log: list[dict]) -> dict:
    """The table left ready (error above ready_drop_fraction of the clearance): how often, in
    which DOF, after which action; for reference moves the step sizes that did and did not."""
    times = [e["t_sim_s"] if e["t_sim_s"] is not None else -math.inf for e in log]
    after: Counter = Counter()
    for drop in drops:
        t = drop.get("t_s")
        before = [i for i, ti in enumerate(times) if t is not None and ti <= t]
        if before:
            entry = log[before[-1]]
            entry["ready_dropped"] = True
            after[entry["action"]] += 1
        else:
            after["(no action before)"] += 1
    dofs = Counter(str(e["event"]).split("ready lost: ")[-1].split(" error")[0] for e in drops)
    out = {"count": len(drops), "dof": dict(dofs), "after_action": dict(after),
           "first": [f"t = {e.get('t_s', 0):.3f} s: {e['event']}" for e in drops[:3]]}
    moves = [e for e in log if e["action"] == "reference"]
    if moves:
        dropped = [e["step_fraction"] for e in moves if e.get("ready_dropped")]
        kept = [e["step_fraction"] for e in moves if not e.get("ready_dropped")]
        out["reference_moves"] = {
            "count": len(moves), "followed_by_a_drop": len(dropped),
            "smallest_step_with_drop": min(dropped, default=None),
            "largest_step_without_drop": max(kept, default=None),
            "note": "step: largest |target change| / clearance over the DOF"}
    return out


def _round(v, digits):
    return None if v is None else round(float(v), digits)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0, help="wall time of the soak phase")
    p.add_argument("--seed", type=int, default=1, help="seed of the random actions")
    p.add_argument("--composed", action="store_true", help="amb run --composed (one process)")
    p.add_argument("--config", default="rtp1", help="table config (rtp1, rtp2 or a file)")
    p.add_argument("--namespace", default=None, help="default: amb_soak_<pid>")
    p.add_argument("--min-interval", type=float, default=0.5, metavar="S",
                   help="shortest wall time between two actions")
    p.add_argument("--max-interval", type=float, default=3.0, metavar="S",
                   help="longest wall time between two actions")
    p.add_argument("--warmup", type=float, default=60.0, metavar="S",
                   help="memory baseline: the first sample this long after ready (short runs: "
                        "at most half the soak)")
    p.add_argument("--rss-interval", type=float, default=10.0, metavar="S")
    p.add_argument("--growth-limit", type=float, default=GROWTH_LIMIT_PCT, metavar="PCT")
    p.add_argument("--startup-timeout", type=float, default=120.0, metavar="S")
    p.add_argument("--ready-timeout", type=float, default=60.0, metavar="S")
    p.add_argument("--answer-timeout", type=float, default=10.0, metavar="S")
    p.add_argument("--stall-timeout", type=float, default=30.0, metavar="S",
                   help="no controller/state for this long: simulated time has stalled")
    p.add_argument("--work-dir", type=Path, default=None,
                   help="record dir and amb run log (default: a temporary directory, removed "
                        "after a pass unless --keep)")
    p.add_argument("--keep", action="store_true", help="keep the work dir after a pass")
    p.add_argument("--actions", default="t_sigma,mode,workpiece,reference",
                   help="comma-separated subset of the actions (default: all four)")
    p.add_argument("--recover", action="store_true",
                   help="after a fault (still a failure): wait for the fault landing, "
                        "reset_fault, levitate and go on, so the whole soak is measured "
                        "(default: stop at the first fault)")
    args = p.parse_args(argv)
    args.config = config_path(args.config)
    args.actions = [a.strip() for a in args.actions.split(",") if a.strip()]
    known = [a for a, _ in Soak.ACTIONS]
    if not args.actions or any(a not in known for a in args.actions):
        p.error(f"--actions: expected a comma-separated subset of {', '.join(known)}")
    if args.minutes <= 0 or args.min_interval <= 0 or args.max_interval < args.min_interval:
        p.error("--minutes and the intervals must be positive, --max-interval >= --min-interval")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    model = amb_model.load_table(args.config)
    namespace = args.namespace or f"amb_soak_{os.getpid()}"
    work_dir = args.work_dir or Path(tempfile.mkdtemp(prefix="amb_soak_"))
    work_dir.mkdir(parents=True, exist_ok=True)
    soak_s = args.minutes * 60.0
    warmup_s = min(args.warmup, soak_s / 2)

    def on_term(signum, frame):
        raise Interrupted(signal.Signals(signum).name)

    previous = {s: signal.signal(s, on_term) for s in (signal.SIGINT, signal.SIGTERM)}
    failures: list[str] = []
    summary: dict = {"benchmark": "soak", "minutes": args.minutes, "seed": args.seed,
                     "actions_enabled": args.actions, "recover": args.recover,
                     "config": str(args.config), "table": model.name, "namespace": namespace,
                     "processes": "composed" if args.composed else "one per node",
                     "timing": "lockstep", "ros_domain_id": os.environ.get("ROS_DOMAIN_ID", "0")}
    graph = driver = soak = memory = None
    t_soak = t_soak_end = None
    sim = {}
    landed = None
    try:
        graph = Graph(args, namespace, work_dir)
        memory = MemoryWatch(graph, args.rss_interval)
        events = EventLog(graph.record_dir / "events.jsonl")
        driver = Driver(namespace, graph, memory, events, args.stall_timeout)
        soak = Soak(args, driver, model)
        d = driver
        try:
            # -- start-up: the latched machine state, time running, the services there
            if not d.spin_until(lambda: d.machine is not None and d.state is not None,
                                args.startup_timeout):
                raise Abort(f"no controller/machine_state and controller/state within "
                            f"{args.startup_timeout:g} s: " + " | ".join(graph.log_lines(last=5)))
            if d.machine[0] != "landed":
                raise Abort(f"expected landed at start (amb run --landed), got {d.machine}")
            _log(f"graph up: {d.machine[0]} at t = {d.sim_t:.3f} s; levitate")
            response = d.trigger("levitate", args.startup_timeout)
            if not response.success:
                raise Abort(f"levitate refused: {response.message}")
            soak.wait_ready("after levitate")
            if "workpiece" in args.actions:  # one landing before the memory baseline: the
                soak.act_workpiece()         # plant caches the contact steps of its first ones
            _log(f"ready at t = {d.sim_t:.3f} s; soak for {args.minutes:g} min "
                 f"(memory warm-up {warmup_s:g} s)")
            memory.start()
            t_soak, sim["start_t_s"], sim["start_seq"] = time.monotonic(), d.sim_t, d.state.seq

            def progress() -> str:
                rss = memory.samples[-1][1] if memory.samples else {}
                return (f"{time.monotonic() - t_soak:5.0f} s, t_sim = {d.sim_t:8.3f} s, "
                        f"actions {dict(soak.counts)}, refused {len(soak.refused)}, "
                        f"RSS MB " + ", ".join(f"{n.split()[0]}={kb / 1024:.1f}"
                                               for n, kb in rss.items()))

            d.progress = progress
            soak.run(soak_s)
        except Abort as err:
            failures.append(str(err))
            _log(f"aborted: {err}")
        except Interrupted as err:
            failures.append(f"interrupted ({err})")
            _log(f"interrupted ({err})")
        except Exception as err:  # noqa: BLE001 - a bug here: still land, stop, summarise
            failures.append(f"internal error: {err!r}")
            _log("internal error:\n" + traceback.format_exc())
        if t_soak is not None:
            t_soak_end = time.monotonic()
            memory.poll(force=True)
            sim["end_t_s"], sim["end_seq"] = d.sim_t, d.state.seq
        # -- land (unless in fault: then the fault landing runs on its own)
        try:
            if d.faulted:
                _log(f"{d.fault_reason()}; waiting for the fault landing")

                def fault_landed() -> bool:
                    events.poll()
                    return (len(events.matching("fault landing done"))
                            >= len(events.matching("fault:")))

                if not d.spin_until(fault_landed, args.ready_timeout, allow_fault=True):
                    failures.append(f"fault landing not done within {args.ready_timeout:g} s")
            elif d.machine is not None and d.machine[0] in ("lifting", "levitating", "ready"):
                response = d.trigger("land", args.answer_timeout)
                if not response.success:
                    failures.append(f"land refused: {response.message}")
                else:
                    landed = d.spin_until(lambda: d.machine[0] == "landed",
                                          args.ready_timeout)
                    if not landed:
                        failures.append(f"not landed within {args.ready_timeout:g} s "
                                        f"(state {d.machine})")
                    _log(f"landed at t = {d.sim_t:.3f} s" if landed else "landing timed out")
        except (Abort, Interrupted) as err:
            failures.append(f"landing: {err}")
    except Abort as err:
        failures.append(str(err))
    except Interrupted as err:
        failures.append(f"interrupted ({err})")
    except Exception as err:  # noqa: BLE001 - whatever failed: stop the graph, summarise
        failures.append(f"internal error: {err!r}")
        _log("internal error:\n" + traceback.format_exc())
    finally:
        if driver is not None:
            driver.event_log.poll()
        if driver is not None:
            driver.close()
        code = graph.stop() if graph is not None else None
        for s, old in previous.items():
            signal.signal(s, old)

    # -- summary
    if driver is not None:
        events = driver.event_log
        events.poll()
        faults = [{k: e.get(k) for k in ("event", "seq", "t_s") if k in e}
                  for e in events.matching("fault:", "estimate not trusted")]
        n_faults = len(events.matching("fault:"))
        if n_faults:
            failures[:] = [f for f in failures if not f.startswith("fault")]
            failures.insert(0, f"{n_faults} fault(s), the first: "
                               f"{events.matching('fault:')[0]['event']}")
        summary["faults"] = n_faults
        summary["fault_events"] = faults
        if faults:
            summary["pre_fault_buffers"] = [e.get("file") for e in
                                            events.matching("pre-fault buffer written")]
            summary["fault_log_lines"] = graph.log_lines("fault", "ERROR", "landing currents",
                                                         last=6)

        def kind(event: str) -> str:
            if event.startswith("fault:"):
                return "fault"
            return event.split(" (")[0] if event.startswith("state:") else event

        summary["event_counts"] = dict(Counter(kind(str(e["event"])) for e in events.events
                                               if "event" in e))
        drops = [e for e in events.events
                 if str(e.get("event", "")).startswith("state: ready -> levitating")]
        summary["ready_drops"] = ready_drop_summary(drops, soak.log if soak else [])
    if soak is not None:
        with contextlib.suppress(OSError), open(work_dir / "actions.jsonl", "w") as f:
            f.writelines(json.dumps(e) + "\n" for e in soak.log)
        summary["faults_after_action"] = dict(Counter(
            f["last_actions"][-1]["action"] if f["last_actions"] else "(none)"
            for f in soak.faults))
        summary["fault_details"] = soak.faults
        if args.recover:
            summary["recoveries"] = soak.recoveries
        summary["actions"] = dict(soak.counts)
        summary["accepted"] = dict(soak.accepted)
        summary["refused"] = soak.refused
        summary["anomalies"] = soak.anomalies
        if soak.ready_waits_sim_s:
            summary["ready_wait_sim_s_max"] = round(max(soak.ready_waits_sim_s), 4)
    if t_soak is not None:
        wall = t_soak_end - t_soak
        sim_s = sim["end_t_s"] - sim["start_t_s"]
        summary["wall_s"] = round(wall, 1)
        summary["simulated_s"] = round(sim_s, 3)
        summary["simulated_t_end_s"] = round(sim["end_t_s"], 3)
        summary["samples"] = sim["end_seq"] - sim["start_seq"]
        summary["cycles_per_s"] = round((sim["end_seq"] - sim["start_seq"]) / wall, 1)
    if memory is not None and memory.samples:
        memory.write_csv(work_dir / "rss.csv")
        processes, worst = memory.summary(warmup_s)
        summary["rss"] = {"warmup_s": warmup_s, "interval_s": args.rss_interval,
                          "growth_limit_pct": args.growth_limit, "processes": processes,
                          "max_growth_pct": None if worst == -math.inf else round(worst, 2)}
        judged = [p for p in processes.values() if p.get("growth_pct") is not None]
        if not judged:
            failures.append("memory: not judged (the soak ended too soon after the warm-up)")
        for name, p in processes.items():
            if p.get("growth_pct") is not None and p["growth_pct"] >= args.growth_limit:
                failures.append(f"memory: {name} grew {p['growth_pct']:.2f} % "
                                f"({p['after_warmup_kb']} -> {p['end_kb']} kB)")
    if driver is not None:
        summary["diagnostics"] = driver.diagnostics
        if driver.diagnostic_errors:
            summary["diagnostic_errors"] = driver.diagnostic_errors
    summary["landed"] = landed
    summary["amb_run_exit_code"] = code
    passed = not failures
    summary["failures"] = failures
    summary["pass"] = passed
    if passed and args.work_dir is None and not args.keep:
        shutil.rmtree(work_dir, ignore_errors=True)
        summary["work_dir"] = None
    else:
        summary["work_dir"] = str(work_dir)
    json.dump(summary, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0 if passed else 1


if __name__ == "__main__":
    raise SystemExit(main())
