"""The graph on public rclpy API alone, and the fence around rclpy's private API.

``amb_ros.rclpy_private`` is the only module that may touch rclpy's private API, and it checks the
rclpy version it was written for; ``ControlLoop(backend="public")`` runs everything (the control
path included) on a plain ``SingleThreadedExecutor``.  Real rclpy, no mocks.
"""

from __future__ import annotations

import ast
import itertools
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from std_msgs.msg import Float64MultiArray

from amb_bringup.run import RunOptions, make_nodes
from amb_model import load_table
from amb_msgs_py import MACHINE_STATE, MACHINE_STATES, TRUTH
from amb_ros import executor, rclpy_private
from amb_ros.common import LATCHED_QOS, MONITOR_QOS
from amb_ros.executor import ControlLoop, FastPathGroup, resolve_backend

SRC = Path(__file__).resolve().parents[1] / "src"
_namespaces = itertools.count()


# --- the version check ------------------------------------------------------------------------

def test_fast_path_available_on_the_installed_rclpy():
    version, source = rclpy_private.rclpy_version()
    assert version, source
    ok, reason = rclpy_private.available()
    assert ok, reason
    assert version in reason


@pytest.mark.parametrize("version", ["7.1.0", "7.1.5", "7.1.6", "7.1.99"])
def test_checked_versions_are_accepted(version):
    ok, reason = rclpy_private.check_version(version)
    assert ok, reason


@pytest.mark.parametrize("version", ["7.0.9", "7.2.0", "8.0.0", "9.1.2", "6.9.0"])
def test_versions_outside_the_checked_range_are_refused_with_a_reason(version):
    ok, reason = rclpy_private.check_version(version)
    assert not ok
    assert version in reason and "range" in reason


@pytest.mark.parametrize("version", [None, "", "rolling", "7.1"])
def test_unknown_versions_are_refused(version):
    ok, reason = rclpy_private.check_version(version)
    assert not ok and reason


# --- the switch ---------------------------------------------------------------------------------

def test_backend_switch_and_environment(monkeypatch):
    monkeypatch.delenv(executor.BACKEND_ENV, raising=False)
    assert resolve_backend()[0] == "fast"  # auto, on an rclpy the fast path was checked for
    assert resolve_backend("fast")[0] == "fast"
    assert resolve_backend("public")[0] == "public"
    monkeypatch.setenv(executor.BACKEND_ENV, "public")
    assert resolve_backend()[0] == "public"
    assert resolve_backend("fast")[0] == "fast", "an explicit backend wins over the environment"
    monkeypatch.setenv(executor.BACKEND_ENV, "bogus")
    with pytest.raises(ValueError, match="AMB_EXECUTOR"):
        resolve_backend()


def test_auto_falls_back_to_public_when_the_fast_path_is_unavailable(monkeypatch):
    monkeypatch.setattr(rclpy_private, "available",
                        lambda: rclpy_private.check_version("99.0.0"))
    backend, reason = resolve_backend("auto")
    assert backend == "public" and "99.0.0" in reason
    with pytest.raises(ValueError, match="unavailable"):
        resolve_backend("fast")


# --- no private rclpy outside rclpy_private.py ----------------------------------------------------

def _private_uses(tree: ast.AST) -> list[str]:
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            names = [module] + [f"{module}.{alias.name}" for alias in node.names]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if (name.startswith("rclpy.impl") or any(p.startswith("_rclpy") for p in parts)
                    or name == "rclpy.signals.SignalHandlerGuardCondition"):
                found.append(f"line {node.lineno}: {name}")
    return found


def test_only_rclpy_private_imports_private_rclpy():
    allowed = SRC / "amb_ros" / "rclpy_private.py"
    files = sorted(SRC.rglob("*.py"))
    assert allowed in files and len(files) > 10
    offenders = {}
    for path in files:
        if path == allowed:
            continue
        uses = _private_uses(ast.parse(path.read_text(), filename=str(path)))
        if uses:
            offenders[str(path.relative_to(SRC))] = uses
    assert not offenders, offenders
    assert _private_uses(ast.parse(allowed.read_text())), "the check would see such an import"


# --- the graph on the public backend --------------------------------------------------------------

def test_composed_graph_levitates_on_public_rclpy_in_lockstep(rtp1_config):
    clearance = load_table(rtp1_config).clearance_q_m
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
               args=["--ros-args", "--params-file", str(rtp1_config)])
    namespace = f"amb_public{os.getpid()}_{next(_namespaces)}"
    options = RunOptions(config=rtp1_config, namespace=namespace, timing="lockstep",
                         record_dir=Path(tempfile.mkdtemp(prefix="amb_records_")))
    nodes, loop = [], None
    try:
        nodes = make_nodes(options, ctx)
        # What a CNC or a recorder sees: the plant's truth (on the fast path, as the tests'
        # probes do: its messages must arrive too) and the latched machine state.
        probe = rclpy.create_node("probe", namespace=namespace, context=ctx)
        truth_seq, worst, machine = [], np.zeros(5), []

        def on_truth(msg) -> None:
            sample = TRUTH.unpack_serialized(msg)
            truth_seq.append(sample.seq)
            np.maximum(worst, np.abs(sample.values[:5]), out=worst)

        def on_machine(msg) -> None:
            machine.append(MACHINE_STATES[int(MACHINE_STATE.unpack_serialized(msg).values[0])])

        group = FastPathGroup()
        probe.create_subscription(Float64MultiArray, "plant_sim/truth", on_truth, MONITOR_QOS,
                                  callback_group=group, raw=True)
        probe.create_subscription(Float64MultiArray, "controller/machine_state", on_machine,
                                  LATCHED_QOS, raw=True)
        nodes.append(probe)
        loop = ControlLoop(nodes, ctx, backend="public")
        assert loop.backend == "public"
        deadline = time.monotonic() + 240.0  # generous: a loaded machine, a few hundred Hz
        loop.spin(until=lambda: (len(truth_seq) >= 600 and machine)
                  or time.monotonic() > deadline)
        assert len(truth_seq) >= 600, f"the plant advanced only {len(truth_seq)} samples"
        assert np.all(np.diff(truth_seq) == 1), "every sample went round the ring once"
        assert loop.callback_errors == 0
        assert not group.executable, "the groups are handed back after spin"
        assert np.all(worst < 0.3 * clearance), (worst, clearance)
        assert machine and machine[-1] in ("levitating", "ready"), machine
        assert "fault" not in machine, machine
        # stop() from another thread ends a spin without ``until``.
        backstop_hit = []

        def backstop() -> bool:
            if time.monotonic() > backstop_at:
                backstop_hit.append(True)
            return bool(backstop_hit)

        backstop_at = time.monotonic() + 120.0
        threading.Timer(0.3, loop.stop).start()
        loop.spin(until=backstop)
        assert not backstop_hit, "stop() ended the spin"
    finally:
        if loop is not None:
            loop.destroy()
        for node in nodes:
            node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_public_backend_pacing_calls_each_deadline_once(context):
    node = rclpy.create_node("pacing", namespace=f"amb_pace{os.getpid()}", context=context)
    loop = ControlLoop([node], context, backend="public")
    deadlines = []
    try:
        period = 0.005
        loop.set_periodic(period, deadlines.append)
        backstop = time.monotonic() + 60.0
        loop.spin(until=lambda: len(deadlines) >= 40 or time.monotonic() > backstop)
        assert len(deadlines) >= 40
        steps = np.diff(deadlines) / period
        # One call per deadline: each a whole number of periods after the previous (missed ones
        # skipped), never two for the same deadline.
        assert np.all(steps > 0.5), steps
        assert np.allclose(steps, np.round(steps), atol=1e-6), steps
    finally:
        loop.destroy()
        node.destroy_node()
