"""The same measurements against a running node graph: excitation in, plant truth out (rclpy).

:class:`ExcitationProbe` is an rclpy node that plays an excitation (n, 5) into the graph one plant
sample at a time, through ``controller/reference`` (q_ref) or ``plant_sim/disturbance`` (F_q),
and records ``plant_sim/truth`` (q, dq, coil currents at t_k) and ``controller/state``:

- reference: on ``controller/command`` of sample k it publishes the reference for sample k + 1,
  so it is in place when sample k + 1's position reaches the controller (four hops later);
- disturbance: on ``plant_sim/gaps`` of sample k it publishes the force for the step from t_k,
  which the plant applies when sample k's current references arrive (three hops later).

In lockstep timing this lines the excitation up with the samples as the offline loop does; in
realtime timing (or across processes under load) an excitation value can land one sample late,
which shifts the phase by up to w T_S (magnitudes are unaffected).

:func:`run_probe` spins the probe (with any in-process graph nodes, e.g. a composed graph in a
test) on a :class:`amb_ros.executor.ControlLoop` until the excitation has been played;
:func:`graph_frf` measures a frequency-response matrix, :func:`graph_step` runs a step and
returns the JSON summary of `amb sim` (same keys, from amb_loop.sim.summarise).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

from amb_loop import sim
from amb_msgs_py import (
    COMMAND,
    DISTURBANCE,
    GAPS,
    MODES,
    REFERENCE,
    STATE,
    TRUTH,
    LayoutError,
)
from amb_ros.common import CONTROL_QOS, MONITOR_QOS
from amb_ros.executor import ControlLoop, FastPathGroup

from .frf import FrequencyResponse, Multisine, measure_matrix

__all__ = ["CHANNELS", "ExcitationProbe", "GraphRun", "graph_frf", "graph_step", "run_probe",
           "sensitivity_from_compliance"]

CHANNELS = ("reference", "disturbance")
_TRUTH_QOS = QoSProfile(depth=2000, history=HistoryPolicy.KEEP_LAST,
                        reliability=ReliabilityPolicy.BEST_EFFORT)
_Q = slice(TRUTH.index("dx"), TRUTH.index("dx") + 5)
_DQ = slice(TRUTH.index("v_dx"), TRUTH.index("v_dx") + 5)
_I = slice(TRUTH.index("i_M1"), TRUTH.index("i_M1") + 10)


class ProbeError(RuntimeError):
    """The graph did not deliver what the probe needs (no samples, timeout)."""


@dataclass
class GraphRun:
    """What the probe saw, one row per plant sample k0 .. k0 + n - 1 (t_k = k T_S).

    q, dq (n, 5), coil_current (n, 10) from plant_sim/truth; excitation (n, 5) as published;
    missing: truth samples not received (filled by linear interpolation);
    mode, t_sigma_s: from controller/state (None if none came); wall_s: duration.
    """

    seq: np.ndarray
    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    coil_current: np.ndarray
    excitation: np.ndarray
    channel: str
    missing: int
    mode: str | None
    t_sigma_s: np.ndarray | None
    wall_s: float


class ExcitationProbe(Node):
    """Plays an excitation into a graph sample by sample and records the plant truth.

    Parameters
    ----------
    excitation : array_like (n, 5)
        q_ref offsets (m, rad) for "reference", F_q (N, N m) for "disturbance", per sample.
    channel : {"reference", "disturbance"}
    base : array_like (5,)
        Added to every value and published at the end (default zeros).
    start_delay : int
        Samples between the first sample seen and the first excited one.

    Its subscriptions are on the fast path (FastPathGroup): spin it with a ControlLoop.
    """

    def __init__(self, excitation, channel: str = "reference", base=None, start_delay: int = 4,
                 **kwargs):
        if channel not in CHANNELS:
            raise ValueError(f"channel: expected one of {', '.join(CHANNELS)}, got {channel!r}")
        kwargs.setdefault("namespace", "amb")
        super().__init__("excitation_probe", **kwargs)
        self.excitation = np.asarray(excitation, dtype=float)
        if self.excitation.ndim != 2 or self.excitation.shape[1] != 5:
            raise ValueError(f"excitation: expected shape (n, 5), got {self.excitation.shape}")
        self.channel = channel
        self.base = np.zeros(5) if base is None else np.asarray(base, dtype=float)
        self._start_delay = int(start_delay)
        self.k0: int | None = None
        self.truth: dict[int, np.ndarray] = {}
        self.last_state = None
        self._finished_publishing = False
        group = FastPathGroup()
        if channel == "reference":
            self._pub = self.create_publisher(Float64MultiArray, "controller/reference",
                                              CONTROL_QOS)
            self._layout = REFERENCE
            self.create_subscription(Float64MultiArray, "controller/command", self._on_command,
                                     CONTROL_QOS, callback_group=group)
        else:
            self._pub = self.create_publisher(Float64MultiArray, "plant_sim/disturbance",
                                              CONTROL_QOS)
            self._layout = DISTURBANCE
            self.create_subscription(Float64MultiArray, "plant_sim/gaps", self._on_gaps,
                                     CONTROL_QOS, callback_group=group)
        # best effort like its publisher, but a deep queue: bursts from another process are
        # taken, not dropped
        self.create_subscription(Float64MultiArray, "plant_sim/truth", self._on_truth,
                                 _TRUTH_QOS, callback_group=group)
        self.create_subscription(Float64MultiArray, "controller/state", self._on_state,
                                 MONITOR_QOS, callback_group=group)

    @property
    def n(self) -> int:
        return self.excitation.shape[0]

    @property
    def done(self) -> bool:
        """The whole excitation was played and the last truth sample arrived (or passed)."""
        if self.k0 is None or not self._finished_publishing:
            return False
        last = self.k0 + self.n - 1
        return bool(self.truth) and max(self.truth) >= last

    def _publish_for(self, k: int) -> None:
        if self.k0 is None:
            self.k0 = k + self._start_delay
        i = k - self.k0
        if i < 0 or self._finished_publishing:
            return
        if i >= self.n:
            value = self.base
            self._finished_publishing = True
        else:
            value = self.base + self.excitation[i]
        self._pub.publish(self._layout.pack(value, k, 0.0, time.time()))

    def _on_command(self, msg) -> None:
        try:
            sample = COMMAND.unpack(msg)
        except LayoutError:
            return
        self._publish_for(sample.seq + 1)  # the reference for the next sample

    def _on_gaps(self, msg) -> None:
        try:
            sample = GAPS.unpack(msg, check_finite=False)
        except LayoutError:
            return
        self._publish_for(sample.seq)

    def _on_truth(self, msg) -> None:
        try:
            sample = TRUTH.unpack(msg)
        except LayoutError:
            return
        self.truth[sample.seq] = sample.values.copy()

    def _on_state(self, msg) -> None:
        try:
            self.last_state = STATE.unpack(msg)
        except LayoutError:
            pass

    def result(self, sample_time_s: float, wall_s: float = 0.0) -> GraphRun:
        """The recorded truth on samples k0 .. k0 + n - 1 (gaps interpolated)."""
        if self.k0 is None or not self.truth:
            raise ProbeError("excitation probe: no plant samples received")
        seq = np.arange(self.k0, self.k0 + self.n)
        have = np.array(sorted(self.truth))
        values = np.array([self.truth[k] for k in have])
        rows = np.column_stack([np.interp(seq, have, values[:, c])
                                for c in range(values.shape[1])])
        missing = int(np.sum(~np.isin(seq, have)))
        mode = t_sigma = None
        if self.last_state is not None:
            v = self.last_state.values
            mode = MODES[int(v[STATE.index("mode")])]
            t_sigma = v[STATE.index("t_sigma_dx"):STATE.index("t_sigma_dx") + 5].copy()
        return GraphRun(seq, seq * sample_time_s, rows[:, _Q], rows[:, _DQ], rows[:, _I],
                        self.excitation.copy(), self.channel, missing, mode, t_sigma, wall_s)


def run_probe(context, namespace: str, excitation, channel: str = "reference", *,
              nodes: Iterable[Node] = (), sample_time_s: float = 5e-4, timeout_s: float = 120.0,
              base=None, progress: Callable[[str], None] | None = None) -> GraphRun:
    """Play `excitation` (n, 5) into the graph of `namespace` and return what the plant did.

    Parameters
    ----------
    context : rclpy Context (initialised) in which the probe node is created
    nodes : nodes of an in-process graph to spin along (a composed graph in a test); a graph in
        other processes needs none
    progress : called about once a second with a status line
    """
    probe = ExcitationProbe(excitation, channel, base=base, context=context, namespace=namespace)
    loop = ControlLoop(list(nodes) + [probe], context)
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    if channel == "reference":  # the excitation itself, not the CNC trajectory shaping of it
        _set_reference_shaping(loop, probe, False, deadline)
    next_report = [t0 + 1.0]

    def until() -> bool:
        now = time.monotonic()
        if progress is not None and now >= next_report[0]:
            next_report[0] = now + 1.0
            done = 0 if probe.k0 is None or not probe.truth else max(0, max(probe.truth) - probe.k0)
            progress(f"probe {channel}: sample {min(done, probe.n)}/{probe.n}")
        return probe.done or now > deadline

    try:
        loop.spin(until=until)
        if not probe.done:
            raise ProbeError(f"excitation probe: {probe.n} samples not played within {timeout_s} s "
                             f"(is the graph in namespace /{namespace} running?)")
        return probe.result(sample_time_s, time.monotonic() - t0)
    finally:
        if channel == "reference":
            _set_reference_shaping(loop, probe, True, time.monotonic() + 10.0)
        loop.destroy()
        probe.destroy_node()


def _set_reference_shaping(loop: ControlLoop, probe: Node, on: bool, deadline: float) -> None:
    """Switch the controller's CNC trajectory shaping of controller/reference (a parameter)."""
    client = probe.create_client(SetParameters, "controller/set_parameters")
    loop.spin(until=lambda: client.service_is_ready() or time.monotonic() > deadline)
    if not client.service_is_ready():
        raise ProbeError("controller/set_parameters not available")
    request = SetParameters.Request(parameters=[
        Parameter("reference_shaping", value=on).to_parameter_msg()])
    future = client.call_async(request)
    loop.spin(until=lambda: future.done() or time.monotonic() > deadline)
    if not future.done() or not future.result().results[0].successful:
        raise ProbeError("could not set reference_shaping on the controller")
    probe.destroy_client(client)


def graph_frf(context, namespace: str, excitation: Multisine, channel: str = "reference", *,
              nodes: Iterable[Node] = (), n_periods: int = 2, inputs=None, timeout_s=300.0,
              progress=None) -> FrequencyResponse:
    """Frequency-response matrix q_i / u_j of the running graph (u: reference or disturbance).

    `inputs` restricts the excited DOF (indices; default all five, one run each unless the
    multisine is simultaneous); the returned matrix has the excited columns only.
    """
    inputs = list(range(5)) if inputs is None else list(inputs)
    sub = Multisine(excitation.sample_time_s, excitation.period_samples,
                    tuple(excitation.lines[j] for j in inputs),
                    tuple(excitation.amplitude[j] for j in inputs), excitation.simultaneous)

    def run(u):
        full = np.zeros((u.shape[0], 5))
        full[:, inputs] = u
        return run_probe(context, namespace, full, channel, nodes=nodes,
                         sample_time_s=excitation.sample_time_s, timeout_s=timeout_s,
                         progress=progress).q

    return measure_matrix(run, sub, n_periods=n_periods,
                          input_names=tuple(sim.AXES[j] for j in inputs),
                          output_names=tuple(sim.AXES))


def sensitivity_from_compliance(frf: FrequencyResponse, mass_matrix, stiffness_q
                                ) -> FrequencyResponse:
    """Output sensitivity from the measured compliance: S = G_qd(jw) (-w^2 M - K_s).

    q = S P F_dist with the rigid-body plant P = (M s^2 - K_s)^-1, so S = G_qd P^-1. Needs the
    full 5x5 compliance on one frequency grid (inputs excited one at a time) and the model's
    mass matrix and (negative) stiffness; a model-based conversion of a disturbance
    measurement, for graphs that offer no injection point at the controller input.
    """
    f = frf.frequency_hz
    if frf.response.shape[:2] != (5, 5) or not np.allclose(f, f[0]):
        raise ValueError("sensitivity_from_compliance: needs a 5x5 compliance on one grid")
    w = 2 * np.pi * f[0]
    m = np.asarray(mass_matrix, dtype=float)
    k = np.asarray(stiffness_q, dtype=float)
    s = np.stack([frf.response[:, :, l] @ (-(wl**2) * m - k) for l, wl in enumerate(w)], axis=2)
    return FrequencyResponse(f.copy(), s, frf.input_names, frf.output_names)


def _tail(run: GraphRun, start: int, sample_time_s: float) -> GraphRun:
    """The run from row `start` on, times from there."""
    n = run.seq.size - start
    return GraphRun(run.seq[start:], np.arange(n) * sample_time_s, run.q[start:],
                    run.dq[start:], run.coil_current[start:], run.excitation[start:],
                    run.channel, run.missing, run.mode, run.t_sigma_s, run.wall_s)


def graph_step(context, namespace: str, *, config=sim.DEFAULT_CONFIG, model=None, axis="dz",
               ref_step: float = 0.0, force_step: float = 0.0, ref_step_at_s: float = 0.02,
               force_step_at_s: float | None = None, duration_s: float = 0.3,
               settle_s: float = 0.2, nodes: Iterable[Node] = (), timeout_s: float = 120.0,
               progress=None) -> dict:
    """A reference or a force step through the graph; returns `amb sim`'s JSON summary.

    The graph first gets `settle_s` of the unchanged input (as `amb sim` settles before t = 0);
    times are from the end of that. At the end the probe publishes zero again (the table goes
    back). "plant" is "graph"; contact and saturation are judged from the truth (a pair gap at
    a safety-bearing limit, a coil current at its limit).
    """
    model = model if model is not None else sim.load_model(config)
    if axis not in sim.AXES:
        raise ValueError(f"axis: expected one of {', '.join(sim.AXES)}, got {axis!r}")
    j = sim.AXES.index(axis)
    t_s = model.sample_time_s
    n = round(duration_s / t_s)
    k_ref = round(ref_step_at_s / t_s) if ref_step else n + 1
    if force_step_at_s is None:
        force_step_at_s = ref_step_at_s if not ref_step else duration_s / 2
    k_force = round(force_step_at_s / t_s) if force_step else n + 1
    q_ref = np.zeros((n, 5))
    f_dist = np.zeros((n, 5))
    q_ref[k_ref:, j] = ref_step
    f_dist[k_force:, j] = force_step
    t0 = time.perf_counter()
    runs = []
    if ref_step:
        runs.append(("reference", q_ref))
    if force_step:
        runs.append(("disturbance", f_dist))
    if not runs:
        raise ValueError("graph_step: give ref_step and/or force_step")
    if len(runs) == 2:
        raise ValueError("graph_step: one step per run (reference or force); run it twice")
    channel, signal = runs[0]
    n_settle = round(settle_s / t_s)
    played = run_probe(context, namespace, np.vstack([np.zeros((n_settle, 5)), signal]), channel,
                       nodes=nodes, sample_time_s=t_s, timeout_s=timeout_s, progress=progress)
    run = _tail(played, n_settle, t_s)
    gaps = np.array([model.actuator_gap(q) for q in run.q])
    contact = np.any((gaps <= model.d_lower_m) | (gaps >= model.d_upper_m), axis=1)
    saturated = np.any(np.abs(run.coil_current) >= 0.999 * model.current_limit_a, axis=1)
    t_sigma = float(run.t_sigma_s[j]) if run.t_sigma_s is not None else None
    scenario = sim.Scenario(config=config, mode=run.mode or "unknown",
                            t_sigma_s=t_sigma if t_sigma is not None else 0.0, axis=axis,
                            ref_step=ref_step, ref_step_at_s=ref_step_at_s, force_step=force_step,
                            force_step_at_s=force_step_at_s, duration_s=duration_s, plant="graph")
    # the truth row k is t_k; sim's rows are t_{k+1}: drop the first row to line them up
    result = sim.SimResult(
        scenario, run.t[1:], run.q[1:], run.q[1:], q_ref[:-1], np.zeros((n - 1, 5)),
        f_dist[:-1], np.zeros((n - 1, 10)), run.coil_current[1:], saturated[1:], contact[1:],
        clearance_q_m=np.asarray(model.clearance_q_m, dtype=float), wall_s=run.wall_s)
    summary = sim.summarise(result, k_ref=k_ref, k_force=k_force, k_switch=n + 1,
                            simulated_s=(n_settle + n) * t_s)
    summary["namespace"] = namespace
    summary["truth_samples_missing"] = run.missing
    summary["wall_s"] = time.perf_counter() - t0
    return summary
