"""Machining-ready operation in the node graph (lockstep, one process, real nodes): lift-off and
landing through the services, refusals, and every watchdog and fault ending in a landing with a
bounded touchdown speed."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from graph_harness import Graph
from std_msgs.msg import Float64MultiArray

from amb_loop.montecarlo import (
    CONTROLLED_TOUCHDOWN_BOUND_M_S as CONTROLLED_TOUCHDOWN_M_S,
)
from amb_loop.operation import crash_force_n
from amb_msgs_py import COMMAND, MACHINE_STATE, MACHINE_STATES, POSITION, WORKPIECE
from amb_ros.common import CONTROL_QOS, LATCHED_QOS
from amb_ros.executor import ControlLoop

# Contact-normal speed of any pair at its first touch: a controlled landing stays below the
# bound of amb_loop.montecarlo for every sensor-noise seed offline (tests/
# test_operation_closed_loop.py, docs/operation.md); the graph runs the same compositions, only
# the sample at which a request arrives (and so the noise the landing meets) varies with wall
# timing. The actuators' open-loop landing currents let the rotor fall the 0.1 mm clearance
# against the magnets' pull (about 25 mm/s by energy), below `touchdown_bound_m_s` anywhere.


def landing_currents_bound(g):
    return g.actuators.landing_currents.touchdown_bound_m_s()


class Operated(Graph):
    def __init__(self, config, tmp_path, initial_state="landed", timing="lockstep"):
        super().__init__(config, timing=timing, initial_state=initial_state,
                         record_dir=tmp_path)
        self.machine = []
        self.probe.create_subscription(Float64MultiArray, "controller/machine_state",
                                       self._on_machine, LATCHED_QOS, raw=True)
        self.workpiece_pubs = [self.probe.create_publisher(Float64MultiArray, t, LATCHED_QOS)
                               for t in ("plant_sim/workpiece", "controller/workpiece")]
        self.loop = ControlLoop(self.nodes + [self.probe], self.context)

    def _on_machine(self, msg):
        values = MACHINE_STATE.unpack_serialized(msg).values
        self.machine.append((MACHINE_STATES[int(values[0])], bool(values[1])))

    @property
    def machine_state(self) -> str:
        return self.machine[-1][0] if self.machine else "unknown"

    def wait_state(self, state: str, timeout_s: float = 60.0, ready: bool = False) -> None:
        self.run_until(lambda: self.machine and self.machine[-1][0] == state
                       and (not ready or self.machine[-1][1]), timeout_s)

    def load(self, mass_kg, cog=(0.0, 0.0, 0.2), inertia=(50.0, 50.0, 0.0)):
        values = np.array((mass_kg, *cog, *inertia), dtype=float)
        for pub in self.workpiece_pubs:
            pub.publish(WORKPIECE.serialize(values, self.k, 0.0, 0.0))
        self.run_samples(40)

    def touchdown_speeds(self, since_seq: int) -> np.ndarray:
        """Contact-normal speed of each pair at its first touch of a safety bearing (lower or
        upper) after since_seq (from plant_sim/truth), NaN where it did not touch."""
        model = self.plant_node.model
        seq = np.array(self.truth.seq)
        rows = self.truth.array()[seq >= since_seq]
        d = model.d_op_m + rows[:, :5] @ model.A_actuators.T
        speed = np.abs(rows[:, 5:10] @ model.A_actuators.T)
        touched = (d <= model.d_lower_m + 1e-7) | (d >= model.d_upper_m - 1e-7)
        out = np.full(10, np.nan)
        for j in range(10):
            hits = np.flatnonzero(touched[:, j])
            if hits.size:
                first = hits[0]
                out[j] = speed[max(first - 1, 0):first + 1, j].max()
        return out

    def at_rest_on_bearings(self) -> bool:
        """The rotor is still and every pair is within its bearings (no tunnelling)."""
        model = self.plant_node.model
        last = self.truth.array()[-50:]
        d = model.d_op_m + last[:, :5] @ model.A_actuators.T
        inside = np.all(d >= model.d_lower_m - 5e-6) and np.all(d <= model.d_upper_m + 5e-6)
        still = np.abs(last[:, 5:10] @ model.A_actuators.T).max() < 1e-4
        touching = np.any((d <= model.d_lower_m + 1e-7) | (d >= model.d_upper_m - 1e-7))
        return bool(inside and still and touching)


@pytest.fixture
def landed(rtp1_config, tmp_path):
    g = Operated(rtp1_config, tmp_path)
    try:
        g.run_samples(100)
        yield g
    finally:
        g.close()


@pytest.fixture
def levitating(rtp1_config, tmp_path):
    g = Operated(rtp1_config, tmp_path, initial_state="levitating")
    try:
        g.wait_state("ready", ready=True)
        yield g
    finally:
        g.close()


def _events(graph) -> list[str]:
    path = graph.record_dir / "events.jsonl"
    return [json.loads(line)["event"] for line in path.read_text().splitlines()]


def test_lift_off_ready_and_landing_with_the_heaviest_workpiece(landed):
    g = landed
    g.load(g.plant_node.model.max_payload_kg)
    assert g.machine_state == "landed"
    response = g.trigger("levitate")
    assert response.success, response.message
    g.wait_state("ready", ready=True)
    q = g.truth.array()[-200:, :5]
    assert np.abs(q[:, :3]).max() < 5e-6
    start = g.k
    response = g.trigger("land")
    assert response.success and "landing" in response.message
    g.wait_state("landed")
    g.run_samples(200)
    speeds = g.touchdown_speeds(start)
    assert np.isfinite(speeds[:8]).all(), "every supporting pair rests on its bearing"
    assert np.nanmax(speeds) < CONTROLLED_TOUCHDOWN_M_S, speeds
    assert "state: landing -> landed" in " ".join(_events(g))


def test_only_the_graphs_own_publishers_drive_the_table(levitating):
    """A second participant on the control path (here the probe: a stale sample on
    sensors/position, a command asking for the landing currents on controller/command) is
    refused and counted by the pin on the publisher each subscription followed first: no
    fault, no landing currents, the table stays ready."""
    g = levitating
    position = g.probe.create_publisher(Float64MultiArray, "sensors/position", CONTROL_QOS)
    command = g.probe.create_publisher(Float64MultiArray, "controller/command", CONTROL_QOS)
    g.run_until(lambda: position.get_subscription_count() >= 2
                and command.get_subscription_count() >= 1, 30)
    flag = np.zeros(COMMAND.size)
    flag[COMMAND.index("landing_currents")] = 1.0
    t_s = g.plant_node.model.sample_time_s
    for _ in range(10):
        position.publish(POSITION.pack(np.zeros(POSITION.size), 3, 3 * t_s, 0.0))
        command.publish(COMMAND.pack(flag, g.k, g.k * t_s, 0.0))
        g.run_samples(20)
    g.run_samples(200)
    controller = g.controller.statistics.counters
    actuators = g.actuators.statistics.counters
    assert controller.get("position_foreign", 0) == 10, controller
    assert actuators.get("position_foreign", 0) == 10, actuators
    assert actuators.get("command_foreign", 0) == 10, actuators
    assert "landing_currents" not in actuators and "position_out_of_order" not in controller
    assert g.machine_state == "ready" and g.machine[-1][1]


def test_requests_in_the_wrong_state_are_refused_with_a_reason(landed):
    g = landed
    for service, why in (("land", "already landed"), ("reset_fault", "no fault")):
        response = g.trigger(service)
        assert not response.success and why in response.message
    assert g.machine_state == "landed"


def test_displacement_trip_lands_and_records(levitating):
    """A crash force sized as `run_fault`'s (its (22) peak 1.2 times the trip for the running
    d_z T_sigma): beyond what the coils hold at the default tuning (`amb_loop.montecarlo`
    DROP_FAULTS), so the table drops onto its bearings within the fall bound; the fault is
    recorded and refuses a lift until reset."""
    g = levitating
    side = g.controller.side
    force = crash_force_n(side.model, side.settings.t_sigma[2],
                          side.supervisor.settings.trip_clearance_fraction)
    start = g.k
    g.publish_disturbance([0, 0, -force, 0, 0])  # pushes beyond 2/3 of the clearance
    g.wait_state("fault")
    g.run_until(lambda: side.supervisor.fault_landed, 60)
    g.publish_disturbance([0, 0, 0, 0, 0])
    speeds = g.touchdown_speeds(start)
    assert np.nanmax(speeds) < landing_currents_bound(g), speeds
    response = g.trigger("levitate")
    assert not response.success and "fault" in response.message  # refused, says why
    events = _events(g)
    assert any(e.startswith("fault") for e in events)
    dumps = list(g.record_dir.glob("fault_*.csv"))
    assert len(dumps) == 1
    rows = np.loadtxt(dumps[0], delimiter=",")
    # every sample up to the fault (up to pre_fault_s = 2 s of them), oldest first
    assert rows.shape[1] == 18 and rows.shape[0] >= 400
    assert np.all(np.diff(rows[:, 0]) == 1) and rows[0, 0] < start < rows[-1, 0]
    assert g.trigger("reset_fault").success
    g.wait_state("landed")


@pytest.mark.parametrize("offset", [+50, -50], ids=["skipped_samples", "stale_sample"])
def test_untrusted_samples_hand_the_landing_to_the_actuators(levitating, offset):
    g = levitating
    start = g.k
    # +50: from the future, 49 samples seem missed; -50: older than what was already used.
    # Sent on the sensors node's own writer: another publisher's samples are refused
    # (test_only_the_graphs_own_publishers_drive_the_table)
    g.sensors._pub.publish(POSITION.serialize(np.zeros(10), g.k + offset, 0.0, 0.0))
    g.wait_state("fault")
    g.run_until(lambda: g.actuators.landing, 30)
    g.run_samples(1500)
    # Open loop the rotor may come to rest on the lower bearings or wedged between lower and
    # upper ones (tilted), as a dropped rotor does; either way on its bearings, not slammed.
    assert g.at_rest_on_bearings()
    assert np.nanmax(g.touchdown_speeds(start)) < landing_currents_bound(g)


def _without(g, node):
    """The loop goes on without `node` (it gets no more turns: stalled, or silent)."""
    g.loop.destroy()
    g.loop = ControlLoop([n for n in g.nodes if n is not node] + [g.probe], g.context)
    if not g.plant_node.lockstep:
        g.loop.set_periodic(g.plant_node.sample_time_s, g.plant_node.tick)


def _without_controller(g):
    _without(g, g.controller)


def _with_everyone(g):
    g.loop.destroy()
    g.loop = ControlLoop(g.nodes + [g.probe], g.context)


def test_a_stalled_controller_in_lockstep_freezes_time_and_faults_nothing(levitating):
    """Lockstep: while the controller gets no turns (a debugger, a busy machine), the plant
    waits and re-sends its sample; simulated time stands still, so no watchdog may fire. When
    the controller is back the run carries on, still ready."""
    g = levitating
    _without_controller(g)
    resent = g.plant_node.resends
    g.run_until(lambda: g.plant_node.resends > resent, 30)  # the cycle in flight has ended
    k = g.k
    g.run_until(lambda: g.plant_node.resends >= resent + 5, 30)  # about 1 s of wall time
    assert g.k == k and not g.actuators.landing
    _with_everyone(g)
    g.run_samples(400)
    assert not g.actuators.landing
    assert g.machine_state == "ready" and g.controller.side.supervisor.fault_reasons == ()


def test_silent_controller_in_realtime_actuators_land_on_their_own(rtp1_config, tmp_path):
    """Realtime: samples go on without commands; after command_timeout_samples the actuators
    drive the landing currents."""
    g = Operated(rtp1_config, tmp_path, initial_state="levitating", timing="realtime")
    try:
        g.loop.set_periodic(g.plant_node.sample_time_s, g.plant_node.tick)
        g.run_samples(400)
        start = g.k
        _without_controller(g)
        g.run_until(lambda: g.actuators.landing, 30)
        g.run_samples(1500)
        assert g.at_rest_on_bearings()
        assert np.nanmax(g.touchdown_speeds(start)) < landing_currents_bound(g)
    finally:
        g.close()


def test_silent_sensors_in_realtime_fault_and_land(rtp1_config, tmp_path):
    """Realtime: the sensors stop (their node gets no turns) while the plant goes on: the
    controller's and the actuators' wall-clock watchdogs (position_silence_s) take the table
    out of ready with the reason, and the actuators' landing currents land it."""
    g = Operated(rtp1_config, tmp_path, initial_state="levitating", timing="realtime")
    try:
        g.loop.set_periodic(g.plant_node.sample_time_s, g.plant_node.tick)
        g.run_samples(400)
        start = g.k
        _without(g, g.sensors)
        g.run_until(lambda: g.actuators.landing and g.machine_state == "fault", 30)
        assert any("no position sample" in r for r in g.controller.side.supervisor.fault_reasons)
        g.run_samples(1500)
        assert g.at_rest_on_bearings()
        assert np.nanmax(g.touchdown_speeds(start)) < landing_currents_bound(g)
    finally:
        g.close()


def test_a_lost_position_stream_takes_the_table_out_of_ready(levitating):
    """Lockstep: the sensors node is gone (its process died): no publisher on
    sensors/position; simulated time has stopped, but the CNC must not go on machining: the
    controller faults with the reason."""
    g = levitating
    _without(g, g.sensors)
    g.sensors.destroy_node()
    g.nodes = [n for n in g.nodes if n is not g.sensors]
    g.run_until(lambda: g.machine_state == "fault", 30)
    assert any("position stream lost" in r for r in g.controller.side.supervisor.fault_reasons)


def test_cnc_demo_runs_end_to_end(tmp_path):
    out = subprocess.run([sys.executable, "-m", "amb_bringup.cli", "cnc-demo", "--namespace",
                          f"amb_demo_{os.getpid()}"], capture_output=True, text=True,
                         timeout=240, cwd=tmp_path, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
    for expected in ("workpiece loaded: 900 kg", "ready: machining starts",
                     "set t_sigma = 0.008: ok", "mode cascade -> decoupled", "machining done",
                     "land: accepted", "landed: demo finished"):
        assert expected in out.stdout, out.stdout

