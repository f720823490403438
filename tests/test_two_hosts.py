"""The graph split over two "hosts": two network namespaces joined by a veth pair.

Host A holds the plant simulator, the sensors and the actuators, host B the controller; they
find each other by DDS discovery over the veth (subnet discovery inside the namespaces, and the
other end as a static peer), with Fast DDS's UDP transport only (no shared memory between
them, so the traffic really crosses the link). The namespaces hold nothing but their loopback
and their end of the veth pair, so no packet can leave them; the test creates and removes them
itself. From host A, what ``ros2 param set`` / ``get`` do reaches the controller on host B.

Needs root and ``ip netns``; skipped with the reason where namespaces cannot be made.
"""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from amb_bringup.run import RunOptions, child_command, stop_children

PROBE = Path(__file__).with_name("two_hosts_probe.py")
NET = "10.255.81."  # /30 on the veth pair only, inside the two namespaces


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


@pytest.fixture
def two_hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2 (ip netns)")
    tag = f"{os.getpid() % 100000}"
    hosts = (f"ambA{tag}", f"ambB{tag}")
    links = (f"va{tag}", f"vb{tag}")
    made = []
    try:
        for host in hosts:
            _ip("netns", "add", host)
            made.append(host)
        _ip("link", "add", links[0], "netns", hosts[0], "type", "veth",
            "peer", "name", links[1], "netns", hosts[1])
        for k, (host, link) in enumerate(zip(hosts, links)):
            _ip("-n", host, "addr", "add", f"{NET}{k + 1}/30", "dev", link)
            _ip("-n", host, "link", "set", "lo", "up")
            _ip("-n", host, "link", "set", link, "up")
            _ip("-n", host, "route", "add", "224.0.0.0/4", "dev", link)  # discovery multicast
    except (subprocess.CalledProcessError, OSError) as err:
        for host in made:
            with contextlib.suppress(subprocess.CalledProcessError, OSError):
                _ip("netns", "del", host)
        pytest.skip(f"cannot make network namespaces here: {getattr(err, 'stderr', err)}")
    try:
        yield hosts
    finally:
        for host in hosts:  # removes the veth pair with them
            with contextlib.suppress(subprocess.CalledProcessError, OSError):
                _ip("netns", "del", host)


def _link_bytes(host: str) -> int:
    """Bytes sent on the veth end of a namespace (its only interface besides loopback)."""
    out = subprocess.run(["ip", "-n", host, "-j", "-s", "link", "show", "type", "veth"],
                         check=True, capture_output=True, text=True, timeout=30).stdout
    return sum(link["stats64"]["tx"]["bytes"] for link in json.loads(out))


def _env(peer: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", ROS_STATIC_PEERS=peer,
               FASTDDS_BUILTIN_TRANSPORTS="UDPv4", OPENBLAS_NUM_THREADS="1")
    return env


def test_graph_split_over_two_hosts_levitates_and_takes_parameters(two_hosts, rtp1_config,
                                                                   tmp_path):
    host_a, host_b = two_hosts
    namespace = f"amb_hosts_{os.getpid()}"
    options = RunOptions(config=rtp1_config, namespace=namespace, record_dir=tmp_path / "rec")
    placement = {"plant_sim": host_a, "sensors": host_a, "actuators": host_a,
                 "controller": host_b}
    peers = {host_a: f"{NET}2", host_b: f"{NET}1"}
    children = []
    try:
        for name, host in placement.items():
            children.append(subprocess.Popen(
                ["ip", "netns", "exec", host, *child_command(name, options)],
                env=_env(peers[host]), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True))
        probe = subprocess.run(
            ["ip", "netns", "exec", host_a, sys.executable, str(PROBE), namespace, "150"],
            env=_env(peers[host_a]), capture_output=True, text=True, timeout=240, check=False)
        assert all(c.poll() is None for c in children), "a node process died"
        crossed = {host: _link_bytes(host) for host in two_hosts}
    finally:
        stop_children(children)
        for child in children:  # whatever happened: none is left
            if child.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(child.pid, signal.SIGKILL)
                child.wait()
    result = json.loads(probe.stdout.strip().splitlines()[-1])
    assert result["ready"], result
    assert result["truth_samples"] >= 200 and result["max_abs_translation_m"] < 5e-6, result
    accepted, refused = result["set"]
    assert accepted["successful"], accepted
    assert not refused["successful"] and refused["reason"], refused
    assert result["t_sigma"] == pytest.approx(0.006), result
    # The samples went over the link: each sample crosses it twice (position to the controller,
    # the command back), far more than discovery alone sends.
    assert all(sent > 100_000 for sent in crossed.values()), crossed
