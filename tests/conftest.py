"""Shared fixtures: every test run gets its own ROS domain and stays on loopback."""

import os
from pathlib import Path

import pytest

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads: small matrices
# One domain per test session (0-101), so parallel runs on one machine do not cross-talk.
os.environ["ROS_DOMAIN_ID"] = str(int(os.environ.get("AMB_TEST_DOMAIN_ID", 1 + os.getpid() % 100)))

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"rtp1": ROOT / "config" / "rtp1.yaml", "rtp2": ROOT / "config" / "rtp2.yaml"}


@pytest.fixture(scope="session")
def rtp1_config() -> Path:
    return CONFIGS["rtp1"]


@pytest.fixture
def context():
    """A ROS context of its own on the session's domain, shut down after the test."""
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    try:
        yield ctx
    finally:
        rclpy.shutdown(context=ctx)


@pytest.fixture
def ready_graph(rtp1_config, tmp_path):
    """The four nodes in this process (tests/graph_harness.py, lockstep), RTP1 started
    levitating, `ready` and 100 samples on."""
    from graph_harness import Graph

    from amb_controller.supervisor import MachineState

    g = Graph(rtp1_config, initial_state="levitating", record_dir=tmp_path)
    try:
        g.run_until(lambda: g.controller.side.state is MachineState.READY, 60)
        g.run_samples(100)
        yield g
    finally:
        g.close()
