"""`amb commission --graph`: the commissioning procedure against a running node graph (rclpy).

The same steps as on the offline loop (`amb_analysis.commission`), on what the controller side
of the graph sees: ``sensors/position`` (q) and ``controller/command`` (F_q, with the
excitation), the excitation through the controller's own input ``controller/excitation``
(accepted while its parameter ``commissioning`` is on and the table levitates).

:class:`CommissionSession` is the procedure's node: it asks the controller to lift off and land
(its Trigger services), sets its parameters (``commissioning``, ``t_sigma``, ``workpiece.*``),
plays an excitation sample by sample (on ``controller/command`` of sample k the value for
sample k + `EXCITATION_LEAD_SAMPLES`, its header's seq naming that sample: the controller keeps
it until then, so a message from another process that comes a few samples late still acts at
its sample, as the offline loop has it) and records q and F_q per sample.

The sensitivity per axis in the graph: a multisine force at the controller output, S_jj =
F_q,j / F_exc,j (the input sensitivity (I + C P)^-1; ISO 14839-3 injects at the controller
input or output; for the nearly diagonal loop here the two peaks agree within the spread of a
measurement, README "amb commission").
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import numpy as np
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from amb_model import TableModel
from amb_msgs_py import (
    COMMAND,
    EXCITATION,
    MACHINE_STATE,
    MACHINE_STATES,
    POSITION,
    WORKPIECE,
)
from amb_ros.common import CONTROL_QOS, LATCHED_QOS
from amb_ros.executor import ControlLoop, FastPathGroup

from .commission import (
    IDENTIFICATION_T_SIGMA_S,
    T_SIGMA_SCAN_S,
    CommissionReport,
    identify_on,
    tune,
)
from .frf import Multisine, SensitivityPeak, measure_matrix, sensitivity_peak
from .offline import AXES

__all__ = ["CommissionSession", "GraphError", "GraphTable", "commission_graph", "graph_sensitivity",
           "sensitivity_excitation", "t_sigma_parameter"]

#: the recorded topics: reliable like their publishers, a deep queue (a graph in other processes
#: runs on while this process takes a burst)
_RECORD_QOS = QoSProfile(depth=2000, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE)
#: on the command of sample k the excitation for sample k + this goes out (the controller keeps
#: it until its sample): a message late by up to this less one sample still acts on time
EXCITATION_LEAD_SAMPLES = 4
#: peak of the sensitivity multisine per DOF as a share of the force limit (x, y: one radial
#: sensor each, the noise in their command is the largest)
SENSITIVITY_AMPLITUDE = (0.1, 0.1, 0.04, 0.04, 0.04)
#: periods of the sensitivity multisine averaged (after one discarded)
SENSITIVITY_PERIODS = 4
#: lines whose |S| is not this far above its noise estimate do not count for the peak
SENSITIVITY_SNR_DB = 6.0
#: after a change of T_sigma, before the sensitivity multisine starts (s)
SENSITIVITY_SETTLE_S = 0.1


class GraphError(RuntimeError):
    """The graph did not do what the procedure asked (a refused request, a timeout)."""


def t_sigma_parameter(t_sigma) -> float | list[float]:
    """The controller's `t_sigma` parameter value of T_sigma (s): one double for one value, a
    double array for five."""
    return float(t_sigma) if np.ndim(t_sigma) == 0 else [float(t) for t in t_sigma]


def sensitivity_excitation(model: TableModel, period_s: float = 1.0) -> Multisine:
    """The multisine force of the graph's sensitivity measurement: 4-150 Hz, 24 lines per axis,
    all five at once, 2 % of the force limit per DOF (peak)."""
    return Multisine.log_spaced(model.sample_time_s, period_s, 4.0, 150.0, 24,
                                amplitude=np.asarray(SENSITIVITY_AMPLITUDE) * np.asarray(model.force_limit_q, dtype=float),
                                n_inputs=5, simultaneous=True)


class CommissionSession(Node):
    """The commissioning procedure's node in the graph of `namespace` (see the module docstring).

    Parameters
    ----------
    context : rclpy Context (initialised)
    namespace : str
        The graph's namespace (``amb``).
    nodes : nodes of an in-process graph to spin along (a composed graph in a test); a graph in
        other processes needs none
    timeout_s : float
        Wall time any one step may take.
    sample_time_s : float
        The graph's T_S.
    """

    def __init__(self, context, namespace: str = "amb", *, nodes: Iterable[Node] = (),
                 timeout_s: float = 120.0, sample_time_s: float = 5e-4):
        super().__init__("commission", namespace=namespace, context=context)
        self.timeout_s = float(timeout_s)
        self.sample_time_s = float(sample_time_s)
        self.machine_state: str | None = None
        self._positions: dict[int, np.ndarray] = {}
        self._commands: dict[int, np.ndarray] = {}
        self._recording = False
        self._play: np.ndarray | None = None
        self._k0: int | None = None
        self._played_to = -1
        group = FastPathGroup()
        self._excitation = self.create_publisher(Float64MultiArray, "controller/excitation",
                                                 CONTROL_QOS)
        self._workpiece = self.create_publisher(Float64MultiArray, "plant_sim/workpiece",
                                                LATCHED_QOS)
        self.create_subscription(Float64MultiArray, "sensors/position", self._on_position,
                                 _RECORD_QOS, callback_group=group, raw=True)
        self.create_subscription(Float64MultiArray, "controller/command", self._on_command,
                                 _RECORD_QOS, callback_group=group, raw=True)
        self.create_subscription(Float64MultiArray, "controller/machine_state",
                                 self._on_machine_state, LATCHED_QOS, raw=True)
        self._set_parameters = self.create_client(SetParameters, "controller/set_parameters")
        self._loop = ControlLoop(list(nodes) + [self], context)

    def close(self) -> None:
        self._loop.destroy()
        self.destroy_node()

    # -- callbacks ---------------------------------------------------------------------------------
    def _on_position(self, msg: bytes) -> None:
        if self._recording:
            sample = POSITION.unpack_serialized(msg)
            self._positions.setdefault(sample.seq, sample.values[:5].copy())

    def _on_command(self, msg: bytes) -> None:
        sample = COMMAND.unpack_serialized(msg)
        if self._recording:
            self._commands.setdefault(sample.seq, sample.values[:5].copy())
        play = self._play
        if play is None:
            return
        k = sample.seq + EXCITATION_LEAD_SAMPLES   # the value for a sample ahead
        if self._k0 is None:
            if self._excitation.get_subscription_count() == 0:
                return                          # the controller has not matched us yet
            self._k0 = k + 1
        i = k - self._k0
        if 0 <= i < play.shape[0] and k > self._played_to:
            self._played_to = k
            self._excitation.publish(EXCITATION.pack(play[i], k, 0.0, time.time()))

    def _on_machine_state(self, msg: bytes) -> None:
        values = MACHINE_STATE.unpack_serialized(msg).values
        self.machine_state = MACHINE_STATES[int(values[0])]

    # -- steps -------------------------------------------------------------------------------------
    def spin_until(self, condition: Callable[[], bool], what: str,
                   timeout_s: float | None = None) -> None:
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        self._loop.spin(until=lambda: condition() or time.monotonic() > deadline)
        if not condition():
            raise GraphError(f"commission: {what} within {timeout_s or self.timeout_s:g} s "
                             f"(table {self.machine_state}; is the graph in /{self.get_namespace()}"
                             " running?)")

    def _call(self, client, request, what: str):
        self.spin_until(client.service_is_ready, f"{what}: service available")
        future = client.call_async(request)
        self.spin_until(future.done, f"{what}: answer")
        return future.result()

    def set_parameters(self, **values) -> None:
        """Set controller parameters at once (one SetParameters call); GraphError if refused."""
        request = SetParameters.Request(parameters=[
            Parameter(name, value=value).to_parameter_msg() for name, value in values.items()])
        results = self._call(self._set_parameters, request, "controller/set_parameters").results
        refused = [f"{name}: {r.reason}" for name, r in zip(values, results) if not r.successful]
        if refused:
            raise GraphError("commission: controller refused " + "; ".join(refused))

    def request(self, command: str) -> str:
        """Call the controller's Trigger service `command` (levitate, land); GraphError if
        refused."""
        client = self.create_client(Trigger, f"controller/{command}")
        try:
            response = self._call(client, Trigger.Request(), f"controller/{command}")
        finally:
            self.destroy_client(client)
        if not response.success:
            raise GraphError(f"commission: {command} refused: {response.message}")
        return response.message

    def wait_state(self, *states: str, timeout_s: float | None = None) -> None:
        self.spin_until(lambda: self.machine_state in states, f"table {' or '.join(states)}",
                        timeout_s)

    def lift(self, settle_s: float) -> None:
        """Lift off (if landed), wait for ready, shaping off, `settle_s` at rest."""
        self.spin_until(lambda: self.machine_state is not None, "controller/machine_state")
        if self.machine_state == "landed":
            self.request("levitate")
        self.wait_state("ready")
        self.set_parameters(reference_shaping=False)
        self.record(round(settle_s / self.sample_time_s))

    def land(self) -> None:
        if self.machine_state != "landed":
            self.request("land")
        self.wait_state("landed")

    def put_workpiece(self, mass_kg: float, cog_m, inertia_kgm2=(0.0, 0.0, 0.0)) -> None:
        """The simulated table only (``plant_sim/workpiece``): put a workpiece on it."""
        values = np.concatenate(([mass_kg], np.asarray(cog_m, float), np.asarray(inertia_kgm2,
                                                                                  float)))
        self._workpiece.publish(WORKPIECE.pack(values, 0, 0.0, time.time()))
        self.record(20)

    def record(self, n: int, excitation: np.ndarray | None = None):
        """Record `n` samples (q_meas, f_q) (n, 5) each, playing `excitation` (n, 5) through
        controller/excitation if given (commissioning on for the time of it)."""
        if excitation is not None:
            excitation = np.asarray(excitation, dtype=float)
            n = excitation.shape[0]
            self.set_parameters(commissioning=True)
        self._positions.clear()
        self._commands.clear()
        self._k0, self._played_to = None, -1
        self._play = excitation
        self._recording = True
        first = [None]

        def have_all() -> bool:
            if excitation is not None:
                start = self._k0
            else:
                if first[0] is None and self._commands:
                    first[0] = min(self._commands) + 1
                start = first[0]
            if start is None:
                return False
            last = start + n - 1
            return last in self._commands and last in self._positions

        try:
            self.spin_until(have_all, f"{n} samples recorded",
                            timeout_s=self.timeout_s + n * 0.01)
        finally:
            self._play = None
            self._recording = False
        start = self._k0 if excitation is not None else first[0]
        if excitation is not None:
            self.set_parameters(commissioning=False)
        seqs = range(start, start + n)
        missing = [k for k in seqs if k not in self._positions or k not in self._commands]
        if missing:
            raise GraphError(f"commission: {len(missing)} of {n} samples not received "
                             f"(first {missing[0]})")
        q = np.array([self._positions[k] for k in seqs])
        f = np.array([self._commands[k] for k in seqs])
        return q, f


class GraphTable:
    """The offline procedure's table interface (`amb_analysis.commission`) on a graph session:
    `lift`, `rest`, `play`; `prepare` runs before the lift (land, put the workpiece on)."""

    def __init__(self, session: CommissionSession, prepare: Callable[[], None] | None = None):
        self.session, self.prepare = session, prepare

    def lift(self, settle_s: float) -> None:
        if self.prepare is not None:
            self.prepare()
        self.session.lift(settle_s)

    def rest(self, duration_s: float):
        q, f = self.session.record(round(duration_s / self.session.sample_time_s))
        return f.mean(axis=0), q.mean(axis=0)

    def play(self, f_inject: np.ndarray):
        return self.session.record(0, f_inject)


def graph_sensitivity(session: CommissionSession, excitation: Multisine,
                      n_periods: int = SENSITIVITY_PERIODS):
    """Sensitivity per axis S_jj = F_q,j / F_exc,j through controller/excitation; returns
    ({axis: SensitivityPeak}, (freq (5, n), |S_jj| (5, n))). The peak is taken over the lines
    where |S_jj| is at least `SENSITIVITY_SNR_DB` above the measurement's noise estimate (the
    sensor noise in the command, the largest in x and y at the top of the band)."""
    frf = measure_matrix(lambda u: session.record(0, u)[1], excitation, n_periods=n_periods,
                         input_names=AXES, output_names=AXES)
    freq, diag = frf.diagonal()
    clear = frf.above_noise(SENSITIVITY_SNR_DB)
    peaks: dict[str, SensitivityPeak] = {}
    for j, axis in enumerate(AXES):
        lines = clear[j, j] if np.any(clear[j, j]) else np.ones(freq[j].size, bool)
        peaks[axis] = sensitivity_peak(freq[j][lines], diag[j][lines])
    return peaks, (freq, np.abs(diag))


def commission_graph(session: CommissionSession, model: TableModel, *,
                     load_workpiece: Callable[[], None] | None = None, mode: str = "cascade",
                     target_zone: str = "A", seed: int = 0,
                     t_sigma_scan_s=T_SIGMA_SCAN_S, sensitivity_period_s: float = 1.0,
                     progress=None) -> CommissionReport:
    """The procedure of `amb_analysis.commission` against the graph of `session`.

    Parameters
    ----------
    model : TableModel
        The table config the graph's controller runs (its workpiece is ignored).
    load_workpiece : callable, optional
        Puts the workpiece on the landed table (`CommissionSession.put_workpiece` for the
        simulated one); the procedure lands before and lifts off after it. None: only the table
        as it is (step 1), no workpiece step.
    seed : int
        Seed of the random binary force levels.

    Steps 1 and 2 run with the controller's ``t_sigma`` set to `IDENTIFICATION_T_SIGMA_S` (the
    procedure's stated tuning, whatever the graph ran before); step 3 scans from there. The
    graph is left levitating with the chosen tuning, the identified workpiece and `mode`
    set on the controller (live parameters); the identified force law (read-only ``table.*``
    parameters) takes effect when the nodes start with the written file.
    """
    base = TableModel(model.config)

    def loaded() -> GraphTable:
        session.land()
        load_workpiece()
        return GraphTable(session)

    session.set_parameters(t_sigma=t_sigma_parameter(IDENTIFICATION_T_SIGMA_S))
    found = identify_on(base, GraphTable(session), loaded if load_workpiece else None,
                        seed=seed, progress=progress)
    session.set_parameters(**{"mode": mode, "workpiece.mass_kg": float(found.mass_kg),
                              "workpiece.cog_m": [float(v) for v in found.cog_m],
                              "workpiece.inertia_kgm2": [float(v) for v in found.inertia_kgm2]})
    excitation = sensitivity_excitation(base, sensitivity_period_s)
    settle = round(SENSITIVITY_SETTLE_S / session.sample_time_s)

    def measure(t_sigma, i):
        value = t_sigma_parameter(t_sigma)
        session.set_parameters(t_sigma=value)
        session.record(settle)
        return graph_sensitivity(session, excitation)

    notes = ["graph: sensitivity S_jj = F_q,j / F_exc,j through controller/excitation (input "
             "sensitivity), measured with the config's force law (the running nodes' table.* "
             "parameters are read-only) and the identified workpiece; the noise runs of the "
             "chosen tuning are consecutive measurements"]
    return tune(found, measure, mode=mode, target_zone=target_zone,
                t_sigma_scan_s=t_sigma_scan_s, progress=progress, notes=notes)
