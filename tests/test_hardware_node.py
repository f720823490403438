"""The hardware node (rclpy lifecycle) with the unchanged sensors, controller and actuators nodes,
real rclpy nodes in one process: the simulator behind the contract is the plant simulator node
sample for sample; lifecycle transitions through the standard ~/change_state service; the graph
levitates the board emulator (its own process, stepping on request) across UDP."""

import itertools
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from graph_harness import Graph, Recording
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from amb_actuators.landing import landing_currents
from amb_actuators.node import ActuatorsNode
from amb_bringup.run import RunOptions, node_overrides
from amb_controller.node import ControllerNode
from amb_hardware.node import HardwareNode
from amb_hardware.sim import SimulatedBoard
from amb_msgs_py import CURRENTS, GAPS, MACHINE_STATE, MACHINE_STATES, STATE, TRUTH
from amb_ros.common import CONTROL_QOS, LATCHED_QOS
from amb_ros.executor import ControlLoop, FastPathGroup
from amb_sensors.node import SensorsNode

_FB = slice(STATE.index("fb_dx"), STATE.index("fb_dx") + 5)


class LosingBoard(SimulatedBoard):
    """The simulator as a board whose sample frames after ``lose_after`` are lost ``count``
    times in a row: the periods pass, the host never sees those samples."""

    def __init__(self, lose_after: int, count: int, **options):
        super().__init__(**options)
        self.lose_after, self.count = lose_after, count

    def write_raw(self, seq, currents):
        super().write_raw(seq, currents)
        if seq == self.lose_after:
            for _ in range(self.count):
                self.plant.step(np.asarray(currents, dtype=float))


class AheadBoard(SimulatedBoard):
    """The simulator as a board on its own clock (`tick` is not the host's): one sample every
    ``period_s`` of wall time once enabled, returned in order, and ``ahead`` more at once when
    the first reference comes (the board ran on while the host's first answer came)."""

    def __init__(self, ahead: int, period_s: float, **options):
        super().__init__(clock="host", **options)
        self.ahead, self.period_s = ahead, period_s
        self._ready: list = []
        self._due_from = None

    def set_enabled(self, enabled):
        super().set_enabled(enabled)
        if enabled and self._due_from is None:
            self._due_from = time.monotonic()

    def write_raw(self, seq, currents):
        super().write_raw(seq, currents)
        for _ in range(self.ahead):
            self._produce()
        self.ahead = 0

    def _produce(self):
        super().tick()                        # one period of the simulated board's clock
        sample = super().read_raw()
        if sample is not None:
            self._ready.append(sample)

    def read_raw(self, timeout_s=0.0):
        if self._due_from is None:
            return super().read_raw()
        while time.monotonic() - self._due_from >= self.period_s:
            self._due_from += self.period_s
            self._produce()
        return self._ready.pop(0) if self._ready else None

    def tick(self):
        return False


class BurstBoard(AheadBoard):
    """An `AheadBoard` whose samples k with k % 50 in (0, 1) are held back and come with the
    next one, three at once (a host that took two periods too long, every 50)."""

    def __init__(self, period_s: float, **options):
        super().__init__(0, period_s, **options)
        self._held = []

    def _produce(self):
        super()._produce()
        if self._ready and self._ready[-1].seq % 50 in (0, 1):
            self._held.append(self._ready.pop())
        elif self._ready and self._held:
            self._ready[-1:-1] = self._held
            self._held = []


class HardwareGraph(Graph):
    """The test graph of graph_harness with the hardware node in place of plant_sim."""

    def __init__(self, config: Path, hardware: str = "sim", autostart: bool = True,
                 initial_state: str = "levitating", driver_factory=None,
                 timing: str = "lockstep", command_delay_samples: int | None = None,
                 parameters: dict | None = None):
        self.timing = timing
        self.parameters = parameters or {}     # node name -> overrides
        self.command_delay_samples = command_delay_samples
        self.namespace = f"amb_hw{os.getpid()}_{id(self) % 10000}"
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
                   args=["--ros-args", "--params-file", str(config)])
        self.nodes = []
        try:
            self._build(config, hardware, autostart, initial_state, driver_factory)
        except BaseException:
            self.close()
            raise

    def _build(self, config, hardware, autostart, initial_state, driver_factory):
        self.record_dir = Path(tempfile.mkdtemp(prefix="amb_records_"))
        options = RunOptions(config=config, namespace=self.namespace, timing=self.timing,
                             initial_state=initial_state, record_dir=self.record_dir,
                             command_delay_samples=self.command_delay_samples)

        def overrides(name, extra=None):
            values = {**node_overrides(name, options), **(extra or {})}
            return [Parameter(k, value=v) for k, v in values.items()]

        self.plant_node = HardwareNode(
            context=self.context, namespace=self.namespace, driver_factory=driver_factory,
            parameter_overrides=overrides("plant_sim", {"hardware": hardware,
                                                        "autostart": autostart,
                                                        **self.parameters.get("plant_sim", {})}))
        self.nodes.append(self.plant_node)
        for name, cls in (("sensors", SensorsNode), ("controller", ControllerNode),
                          ("actuators", ActuatorsNode)):
            self.nodes.append(cls(context=self.context, namespace=self.namespace,
                                  parameter_overrides=overrides(name,
                                                                self.parameters.get(name))))
        _, self.sensors, self.controller, self.actuators = self.nodes
        self.probe = rclpy.create_node("probe", namespace=self.namespace, context=self.context)
        self.truth, self.state, self.gaps = Recording(), Recording(), Recording()
        self.machine_state = None
        group = FastPathGroup()
        for topic, layout, rec in (("plant_sim/truth", TRUTH, self.truth),
                                   ("controller/state", STATE, self.state),
                                   ("plant_sim/gaps", GAPS, self.gaps)):
            self.probe.create_subscription(
                Float64MultiArray, topic, lambda m, rec=rec, layout=layout:
                self._record(rec, layout, m), CONTROL_QOS, callback_group=group, raw=True)
        self.probe.create_subscription(Float64MultiArray, "controller/machine_state",
                                       self._on_machine_state, LATCHED_QOS)
        hw = f"/{self.namespace}/hardware"
        self.change_state = self.probe.create_client(ChangeState, f"{hw}/change_state")
        self.get_state = self.probe.create_client(GetState, f"{hw}/get_state")
        self.loop = ControlLoop(self.nodes + [self.probe], self.context)
        if self.timing == "realtime":
            self.loop.set_periodic(self.plant_node.sample_time_s, self.plant_node.tick)

    def _on_machine_state(self, msg):
        self.machine_state = MACHINE_STATES[int(MACHINE_STATE.unpack(msg).values[0])]

    @property
    def k(self) -> int:
        hardware = self.plant_node.hardware
        return -1 if hardware is None or hardware.last is None else hardware.last.seq

    def transition(self, transition_id: int) -> bool:
        request = ChangeState.Request(transition=Transition(id=transition_id))
        return self.call(self.change_state, request).success

    def lifecycle_state(self) -> str:
        return self.call(self.get_state, GetState.Request()).current_state.label

    def close(self) -> None:
        loop = getattr(self, "loop", None)
        if loop is not None:
            loop.destroy()
        for node in self.nodes + ([self.probe] if hasattr(self, "probe") else []):
            node.destroy_node()
        rclpy.shutdown(context=self.context)


def _run(graph, samples):
    graph.run_samples(400)
    start = graph.k
    graph.run_samples(samples)
    return start


def test_sim_hardware_node_is_the_plant_sim_node_sample_for_sample(rtp1_config):
    """Lockstep: the same sensors, controller and actuators nodes, the same numbers."""
    results = {}
    for name, make in (("plant_sim", lambda: Graph(rtp1_config)),
                       ("hardware", lambda: HardwareGraph(rtp1_config))):
        graph = make()
        try:
            graph.run_samples(1000)
            seq = np.array(graph.truth.seq)
            results[name] = (seq, graph.truth.array())
        finally:
            graph.close()
    (seq_a, truth_a), (seq_b, truth_b) = results["plant_sim"], results["hardware"]
    n = min(len(seq_a), len(seq_b))
    assert n > 900
    np.testing.assert_array_equal(seq_a[:n], seq_b[:n])
    np.testing.assert_array_equal(truth_a[:n], truth_b[:n])
    assert np.abs(truth_b[-200:, :3]).max() < 5e-6, "levitating at the operating point"


def test_lifecycle_configure_activate_deactivate_cleanup(rtp1_config):
    graph = HardwareGraph(rtp1_config, autostart=False)
    try:
        node = graph.plant_node
        assert graph.lifecycle_state() == "unconfigured" and node.hardware is None
        assert graph.transition(Transition.TRANSITION_CONFIGURE)
        assert graph.lifecycle_state() == "inactive"
        assert node.hardware is not None and not node.hardware.enabled   # I/O open, disabled
        for _ in range(50):
            graph.loop.spin(until=lambda: True)
        assert graph.gaps.seq == [], "nothing published while inactive"
        assert graph.transition(Transition.TRANSITION_ACTIVATE)
        assert node.hardware.enabled
        graph.run_samples(1500)
        truth = graph.truth.array()
        assert np.abs(truth[-500:, :3]).max() < 5e-6, "levitates once active"
        assert graph.transition(Transition.TRANSITION_DEACTIVATE)
        report = node.hardware.fault_report()
        assert (report.watchdog, report.enabled, report.watchdog_trips) == ("off", False, 0)
        plant = node.plant
        np.testing.assert_allclose(plant.i_applied, landing_currents(node.model))
        assert not node.simulated.enabled, "amplifiers disabled after the landing currents"
        landed_z = node.model.landed_q_m[2]
        assert plant.q[2] == pytest.approx(landed_z, abs=10e-6), "on the lower bearings"
        published = len(graph.gaps.seq)
        for _ in range(50):
            graph.loop.spin(until=lambda: True)
        assert len(graph.gaps.seq) == published, "nothing published after deactivate"
        assert graph.transition(Transition.TRANSITION_CLEANUP)
        assert graph.lifecycle_state() == "unconfigured" and node.hardware is None
    finally:
        graph.close()


@pytest.mark.parametrize("delay", [None, 2])
def test_graph_levitates_the_board_emulator_over_udp_in_lockstep(rtp1_config, delay):
    """Across the transport to the emulator in its test mode, with the config's one sample of
    delay and with `amb run --command-delay-samples 2` (every node's model and the board)."""
    graph = HardwareGraph(rtp1_config, hardware="udp", command_delay_samples=delay)
    try:
        node = graph.plant_node
        assert node.plant is None, "no ground truth across the transport"
        for member in graph.nodes:
            assert member.get_parameter("table.command_delay_samples").value == (delay or 1)
        graph.run_samples(2000, timeout_s=120.0)
        fb = graph.state.array()[-100:, _FB]     # the last 0.5 s (state every 10 samples)
        report = node.hardware.fault_report()
        why = f"{report}, resends {node.resends}, node counters {node.statistics.counters}"
        # The estimate fed back is the observer's prediction to the instant the command acts,
        # and its noise is the tuning's (the true pose stays within 0.3-0.4 um RMS at either
        # tuning, plant_sim graph). Measured here, the same with plant_sim in place of the
        # board (lockstep, the same numbers every run): the default MARGIN_T_SIGMA_S 3.82 um
        # RMS over the translations (d_z 5.82 um, the tilts 10.4 urad), max |fb| 13.4 um /
        # 26.4 urad; at t_sigma 0.005 2.04 um RMS (d_z 1.71 um), max 7.7 um / 8.0 urad. The
        # bounds were 3 um and 20 um / urad, sized for the 5 ms loop's noise; now the margin
        # loop's with the same margin (x 1.45), and a fifth of each clearance. Two samples of
        # delay: the default is then the paper's 5 ms on every axis (`default_t_sigma_s`), the
        # prediction over two samples: 2.68 um RMS (d_z 2.34 um, the tilts 3.9 urad), max 10.6
        # um / 9.9 urad; at the margin tuning it was 5.53 um RMS, max 19.8 um / 40.4 urad.
        clearance = node.model.clearance_q_m
        rms_bound, max_bound = (4e-6, 0.2 * clearance) if delay == 2 else (5.5e-6, 0.2 * clearance)
        assert np.sqrt(np.mean(fb[:, :3] ** 2)) < rms_bound, f"the estimate stays at the target: {why}"
        assert np.all(np.abs(fb).max(axis=0) < max_bound), f"far from the clearance: {why}"
        assert graph.machine_state == "ready", why
        assert (report.lost, report.out_of_order, report.corrupted) == (0, 0, 0), why
        # a resend (start-up: sample 0 before the other nodes listened) asks the board for its
        # newest sample again: the host sees it twice and drops the second
        assert report.duplicated <= node.resends + 1 and report.watchdog == "ok", why
        assert np.all(np.diff(graph.gaps.seq) == 1)
    finally:
        graph.close()


def test_realtime_node_ticks_the_simulator_and_its_watchdog_lands_a_silent_graph(rtp1_config):
    """Realtime with the simulator: each tick of the host's clock is one period and one
    published sample; with nobody answering, the hardware layer's watchdog (below ROS, counted
    in samples) drives the landing currents, then disables the amplifiers.  The measured
    currents go out with the seq of the reference that drove the coils, as the board says
    (`ref_seq`): none (-1) before a write, the watchdog's landing currents (written as the answer
    to the sample it tripped at) from the period after the next on, as the model's one sample of
    computation delay has it, none once disabled.  The test calls the
    ticks itself: no wall-clock pacing."""
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
               args=["--ros-args", "--params-file", str(rtp1_config)])
    namespace = f"amb_hwrt{os.getpid()}"
    node = HardwareNode(context=context, namespace=namespace, parameter_overrides=[
        Parameter("timing_mode", value="realtime"), Parameter("autostart", value=False),
        Parameter("hardware.watchdog_s", value=0.005), Parameter("hardware.landing_s", value=0.01)])
    probe = rclpy.create_node("probe", namespace=namespace, context=context)
    gaps = Recording()
    probe.create_subscription(Float64MultiArray, "plant_sim/gaps",
                              lambda m: gaps.seq.append(GAPS.unpack(m).seq), CONTROL_QOS)
    applied = {}
    probe.create_subscription(Float64MultiArray, "plant_sim/currents", lambda m: applied.update(
        {CURRENTS.unpack(m).seq: int(CURRENTS.unpack(m).values[-1])}), CONTROL_QOS)
    loop = ControlLoop([node, probe], context)
    try:
        node.trigger_configure()
        node.trigger_activate()
        hardware = node.hardware
        assert (hardware.watchdog_samples, hardware.landing_samples) == (10, 20)
        topic = f"/{namespace}/plant_sim/gaps"
        for _ in range(2000):   # bounded: until discovery has matched the two
            if probe.count_publishers(topic) and node.count_subscribers(topic):
                break
            loop.spin(until=lambda: True)
            time.sleep(0.005)
        states = []
        for k in range(1, 41):
            node.tick(time.monotonic())
            states.append(hardware.watchdog)
            for _ in range(2000):   # bounded: until the sample has been delivered
                if gaps.seq and gaps.seq[-1] == k:
                    break
                loop.spin(until=lambda: True)
        assert states.index("landing") == hardware.watchdog_samples
        assert states[-1] == "off" and not node.simulated.enabled
        assert node.plant.k == 40, "one period per tick"
        assert gaps.seq == list(range(1, 41))
        assert node.hardware.fault_report().watchdog_trips == 1
        tripped, off = states.index("landing") + 1, states.index("off") + 1
        assert applied == {k: tripped if tripped + 1 < k <= off + 1 else -1
                           for k in range(1, 41)}
    finally:
        loop.destroy()
        node.destroy_node()
        probe.destroy_node()
        rclpy.shutdown(context=context)


@pytest.mark.parametrize("hardware", ["sim", "udp"])
def test_lift_off_ready_and_landing_through_the_hardware_node(rtp1_config, hardware):
    """From the bearings to ready and back, the CNC's services, lockstep (udp: the emulator
    process in its test mode)."""
    graph = HardwareGraph(rtp1_config, hardware=hardware, initial_state="landed")
    try:
        graph.run_until(lambda: graph.machine_state == "landed", 60.0)
        response = graph.trigger("levitate")
        assert response.success, response.message
        graph.run_until(lambda: graph.machine_state == "ready", 120.0)
        response = graph.trigger("land")
        assert response.success, response.message
        graph.run_until(lambda: graph.machine_state == "landed", 120.0)
        report = graph.plant_node.hardware.fault_report()
        assert (report.lost, report.corrupted, report.watchdog_trips) == (0, 0, 0), report
        if hardware == "sim":
            plant = graph.plant_node.plant
            assert plant.q[2] == pytest.approx(graph.plant_node.model.landed_q_m[2], abs=5e-6)
    finally:
        graph.close()


def test_lost_sample_frames_are_a_sensor_fault_with_the_documented_landing(rtp1_config):
    """Five sample frames in a row lost between board and host: the controller's
    max_missed_samples (4) fault, the actuators' landing currents; the hardware layer's own
    watchdog stays quiet (the actuators keep writing)."""
    lose_after = 1200
    graph = HardwareGraph(rtp1_config, driver_factory=lambda node: LosingBoard(
        lose_after, 5, clock="lockstep", seed=0))
    try:
        graph.run_until(lambda: graph.machine_state == "ready", 60.0)
        graph.run_until(lambda: graph.k > lose_after + 400, 60.0)
        assert graph.machine_state == "fault"
        seq = np.array(graph.gaps.seq)
        assert lose_after + 1 not in seq and lose_after + 6 in seq, "the lost ones never came"
        assert graph.controller.statistics.counters.get("sensor_watchdog", 0) == 1
        report = graph.plant_node.hardware.fault_report()
        assert report.watchdog == "ok" and report.ignored_writes == 0
        # the actuators' landing currents (from the holding force they measured) reach the coils
        np.testing.assert_allclose(graph.plant_node.plant.i_applied,
                                   graph.actuators.landing_currents.currents_a, rtol=1e-9)
    finally:
        graph.close()


def test_realtime_start_up_takes_a_board_s_backlog_in_order_without_a_gap(rtp1_config):
    """A board on its own clock has run 30 samples ahead when the graph's first answer comes
    (the first answers are its slowest): the start-up handshake publishes the samples in
    order, each once the one before was answered, until none waits, so the controller sees no
    gap in them (the sensor watchdog would fault on 4).  The board's clock (1 kHz of wall time
    here) runs slower than the graph, so the backlog is caught up on any machine; what comes
    after the start-up is not looked at (it depends on the machine)."""
    graph = HardwareGraph(rtp1_config, initial_state="landed", timing="realtime",
                          driver_factory=lambda node: AheadBoard(30, 0.001, landed=True))
    try:
        node = graph.plant_node
        counters = node.statistics.counters
        graph.run_until(lambda: counters.get("started", 0) >= 1, 60.0)
        answered = node._start_answered
        assert answered >= max(30, node._start_answers), answered
        # the start-up's publications: the held sample, then each answered one's successor
        seq = np.array(graph.gaps.seq[:answered + 1])
        assert len(seq) == answered + 1 and np.all(np.diff(seq) == 1), seq
    finally:
        graph.close()


def test_skipped_samples_still_give_the_coil_residual_their_currents(rtp1_config):
    """Realtime, `catch_up_samples` 1: where three samples wait at once (every 50 here), the
    host publishes the gaps of the newest only (a gap the controller coasts over), and the
    currents of all three, with the seq of the reference the board applied, so the actuators'
    coil-fault residual follows every period (without them it stepped over the gap on a
    guess, which flagged healthy pairs under load). The board's clock (500 Hz of wall time)
    runs slower than the graph; a stall of the test process may skip more, which the checks
    allow (the watchdogs are widened so that the stream runs on through one)."""
    graph = HardwareGraph(rtp1_config, initial_state="landed", timing="realtime",
                          driver_factory=lambda node: BurstBoard(0.002, landed=True),
                          parameters={"plant_sim": {"catch_up_samples": 1},
                                      "controller": {"max_missed_samples": 10000},
                                      "actuators": {"command_timeout_samples": 10000}})
    currents = Recording()
    graph.probe.create_subscription(
        Float64MultiArray, "plant_sim/currents",
        lambda m: graph._record(currents, CURRENTS, m), CONTROL_QOS,
        callback_group=FastPathGroup(), raw=True)
    try:
        counters = graph.plant_node.statistics.counters
        graph.run_until(lambda: counters.get("started", 0) >= 1, 60.0)
        start = graph.k
        graph.run_until(lambda: graph.k > start + 600, 60.0)
        assert counters.get("samples_skipped", 0) >= 2 * 10, counters
        gaps = np.array(graph.gaps.seq)
        gaps = gaps[gaps > start + 50]
        measured = set(currents.seq)
        # runs of samples whose gaps were not published; a longer one than the subscribers'
        # queue (CONTROL_QOS: 5) may lose currents at the subscriber, as any burst would
        runs = [range(a + 1, b) for a, b in itertools.pairwise(gaps) if 1 < b - a <= 5]
        assert len(runs) >= 8, runs
        missing = [k for run in runs for k in run if k not in measured]
        assert not missing, missing
        assert np.all(np.array(currents.values)[:, -1] >= -1)      # the board said which
    finally:
        graph.close()
