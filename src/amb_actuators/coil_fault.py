"""A coil pair that no longer follows its current reference: detection from the current
residual, and whether the other pairs can still carry the table (README "A failed coil pair").
No rclpy.

Residual: the amplifiers' measured currents against a parallel model of the current loop driven
by the references the actuators sent, ``r_j = i_meas,j - i_model,j``. The model is the loop of
the config, (9) (second order, T_f per pair) by default, discretised exactly once, with the
plant's command delay d; the residual is taken against the model's output for whichever of
d - s .. d + s samples of delay fits best (s = ``delay_spread``: 1 in lockstep, where the
timing is exact; wider in realtime, where an answer that comes late adds periods), so
timing jitter within the spread is no fault.
A pair whose |r| exceeds ``residual_fraction`` of its current limit for ``samples`` samples in a
row has failed (latched): an open winding if its measured current stayed within
``open_fraction`` of the limit, else a stuck current. Each pair has its own measurement, so the
residual isolates as it detects; a pair whose reference stays within the threshold of what it
carries (an open pair asked for almost no current) is not seen, and needs no other force.

Envelope (`force_envelope`): the remaining pairs must control all five DOF (A_r of rank 5) and
make the holding force with at most ``hold_share`` of each pair's reachable force at the
operating gap (the rest is the controller's reserve), the failed pairs carrying what they
measure. Otherwise the table cannot levitate on them: the controller lands it (controlled).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import amb_kernel
from amb_model import TableModel
from amb_model.allocation import bounded_minimum_norm, controllable_dof
from amb_model.current_loops import discrete_current_loops
from amb_model.force_law import force_increment_range, hybrid_force

__all__ = ["COIL_FAULT_KINDS", "CURRENT_LOOP_MODELS", "CoilFaultSettings", "CoilHealth",
           "CoilMonitor", "force_envelope"]

COIL_FAULT_KINDS = ("open", "stuck")
CURRENT_LOOP_MODELS = ("second_order", "first_order", "ideal")
DOF_NAMES = ("d_x", "d_y", "d_z", "phi_x", "phi_y")


@dataclass(frozen=True)
class CoilFaultSettings:
    """Thresholds of the coil-fault detection (module docstring).

    residual_fraction : |residual| threshold, share of the pair's current limit (0.03: 2.1 A of
        70 A, 0.9 A of 30 A).
    samples : consecutive samples above it before the pair counts as failed.
    open_fraction : |measured current| below this share of the limit throughout: open winding.
    hold_share : largest share of a pair's reachable force the holding force may take after a
        failure (the rest is the controller's reserve).
    current_loop : the amplifiers' current loop the model follows ((9), (10) or ideal).
    delay_samples : command delay of the model (None: the table model's).
    delay_spread : samples of delay either side of it that the residual allows (module docstring).
    """

    residual_fraction: float = 0.03
    samples: int = 4
    open_fraction: float = 0.01
    hold_share: float = 0.8
    current_loop: str = "second_order"
    delay_samples: int | None = None
    delay_spread: int = 1

    def __post_init__(self) -> None:
        for name in ("residual_fraction", "open_fraction", "hold_share"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 < value <= 1.0):
                raise ValueError(f"CoilFaultSettings.{name}: expected a share in (0, 1], "
                                 f"got {value!r}")
        if not (isinstance(self.samples, int) and self.samples >= 1):
            raise ValueError(f"CoilFaultSettings.samples: expected an int >= 1, "
                             f"got {self.samples!r}")
        if self.current_loop not in CURRENT_LOOP_MODELS:
            raise ValueError(f"CoilFaultSettings.current_loop: expected one of "
                             f"{CURRENT_LOOP_MODELS}, got {self.current_loop!r}")
        if not (isinstance(self.delay_spread, int) and 0 <= self.delay_spread <= 200):
            raise ValueError(f"CoilFaultSettings.delay_spread: expected an int in [0, 200], "
                             f"got {self.delay_spread!r}")
        if self.delay_samples is not None and not (
                isinstance(self.delay_samples, int) and self.delay_samples >= 0):
            raise ValueError(f"CoilFaultSettings.delay_samples: expected None or an int >= 0, "
                             f"got {self.delay_samples!r}")


@dataclass(frozen=True)
class CoilHealth:
    """What the actuators know about their coil pairs (published on `actuators/health`).

    failed : ((pair, kind), ...) with pair 0..9 (M1..M10) and kind in COIL_FAULT_KINDS.
    levitation_possible : the other pairs control every DOF and hold the table (module docstring).
    uncontrollable : names of the DOF no pair can push any more.
    reason : one line for logs and /diagnostics.
    seq : the sample at which it changed (None: from the start).
    """

    failed: tuple = ()
    levitation_possible: bool = True
    uncontrollable: tuple = ()
    reason: str = "all coil pairs follow their references"
    seq: int | None = None

    @property
    def failed_pairs(self) -> tuple[int, ...]:
        return tuple(j for j, _ in self.failed)

    @property
    def degraded(self) -> bool:
        return bool(self.failed)


class CoilMonitor:
    """Current residual per pair against the parallel current-loop model (module docstring).

    Call ``sent(seq, i_ref)`` with the reference answered for each sample (the first one) and
    ``measured(seq, i_meas)`` with the currents measured at sample seq; ``measured`` returns
    the pairs found failed at this sample.

    The model runs once, without delay: y_k is the current at t_k after the reference of
    sample k - 1 acted over [t_(k-1), t_k]; with a delay of d samples the model current is
    y_(k-d), so the delays allowed are entries of y's history.
    """

    def __init__(self, model: TableModel, settings: CoilFaultSettings | None = None):
        self.settings = s = settings or CoilFaultSettings()
        self._limit = np.array(model.current_limit_a, dtype=float)
        self._neg_limit = -self._limit
        self._threshold = s.residual_fraction * self._limit
        self._open = s.open_fraction * self._limit
        delay = model.command_delay_samples if s.delay_samples is None else s.delay_samples
        self.delay = int(delay)
        self.delays = tuple(range(max(delay - s.delay_spread, 0), delay + s.delay_spread + 1))
        loops = discrete_current_loops(model, s.current_loop)
        # the loop model's step as one product: [x; u] -> Phi x + Gamma u, in place
        self._step = None if loops is None else np.hstack(loops)
        self._xu = None if loops is None else np.zeros(self._step.shape[1])
        self._m = 0 if loops is None else loops[0].shape[0]
        # y's history: a ring of the last max(delays) + 1 model currents, row `_head` the newest;
        # the rows of the delays allowed, for each position of the head
        n_rows = max(self.delays) + 1
        self._history = np.zeros((n_rows, 10))
        self._head = 0
        self._rows = [np.array([(head - d) % n_rows for d in self.delays]) for head in
                      range(n_rows)]
        self._exact_rows = [np.array([head]) for head in range(n_rows)]
        self._sent: dict[int, np.ndarray] = {}
        self._last_input = self._zero = np.zeros(10)
        self._seq: int | None = None
        self._count = np.zeros(10, int)
        self._counting = False                     # a pair's count is above zero
        self._all_open = np.ones(10, bool)
        self.failed: dict[int, str] = {}          # pair -> kind, latched
        self.detected_seq: dict[int, int] = {}
        self._residuals = self._abs_residuals = np.zeros((1, 10))
        self._pairs = np.arange(10)
        self.current_a = np.zeros(10)             # measured, last sample
        library = amb_kernel.library()            # C or numpy for a sample's step (amb_kernel)
        self._kernel = None if library is None else _KernelResidual(self, library)

    @property
    def kernel(self) -> str:
        """"c" where a sample's loop-model step and residual run in the C kernel
        (amb_kernel), else "numpy"."""
        return "numpy" if self._kernel is None else "c"

    @property
    def residual_a(self) -> np.ndarray:
        """(10,) A: the residual of the last measured sample, against the delay that fits best
        (built when asked: the usual sample needs only its magnitude)."""
        return self._residuals[self._abs_residuals.argmin(axis=0), self._pairs]

    def sent(self, seq: int, i_ref) -> None:
        """The reference answered for sample `seq` (only the first counts, as in the plant)."""
        seq = int(seq)
        if seq not in self._sent:
            clipped = np.maximum(i_ref, self._neg_limit)
            self._sent[seq] = np.minimum(clipped, self._limit, out=clipped)

    def _advance(self, seq: int, ref_seq: int | None, kernel=None) -> None:
        """y from t_(seq-1) to t_seq. Delay mode (`ref_seq` None): the reference of sample
        seq - 1 acted; exact (the plant says which): that of `ref_seq`, none (zero) for -1.
        A reference never sent: the last one before it (the coils hold it). With `kernel`
        (`_KernelResidual`): the input and the head set for its call, which steps."""
        if ref_seq is None:
            u = self._sent.get(seq - 1)
        elif ref_seq < 0:
            u = self._zero
        else:
            u = self._sent.get(ref_seq)
        if u is not None:
            self._last_input = u
        head = self._head + 1
        if head == len(self._history):
            head = 0
        self._head = head
        if kernel is not None:
            kernel.u[:] = self._last_input
            kernel.struct.head = head
            return
        if self._step is None:
            self._history[head] = self._last_input
            return
        xu, m = self._xu, self._m
        xu[m:] = self._last_input
        xu[:m] = self._step.dot(xu)               # x_(k+1) = Phi x_k + Gamma u_k
        self._history[head] = xu[:10]

    def measured(self, seq: int, i_meas, ref_seq: int | None = None) -> list[int]:
        """Currents measured at sample `seq` (A, (10,)). Returns the pairs failed just now.

        ref_seq : the seq of the reference the coils followed over the period before (what a
            plant or board reports: exact, whatever the graph's latency; -1 none yet, zero
            current); None or < -1: not known, the delay model (module docstring).
        """
        seq = int(seq)
        i_meas = np.asarray(i_meas, dtype=float)
        if i_meas.shape != (10,) or not math.isfinite(sum(i_meas.tolist())):
            raise ValueError(f"CoilMonitor.measured: expected 10 finite currents (A), "
                             f"got {i_meas!r}")
        if self._seq is not None and seq <= self._seq:
            return []                                # repeated or stale: nothing new
        if ref_seq is not None and int(ref_seq) < -1:
            ref_seq = None
        start = 1 if self._seq is None else self._seq + 1
        kernel = self._kernel if start == seq else None   # one period: the C kernel's step
        for k in range(max(start, seq - 64), seq + 1):   # a long gap: the last 64 samples
            # exact: over the samples of a gap, which the board did not report, the reference
            # of the nominal delay d (or the one held before it), as the board applies them
            self._advance(k, None if ref_seq is None else
                          int(ref_seq) if k == seq else k - 1 - self.delay, kernel)
        self._seq = seq
        if len(self._sent) > 128:                    # references no longer needed
            for old in [k for k in self._sent if k < seq - 64]:
                del self._sent[old]
        self.current_a = i_meas
        if kernel is not None:   # `_advance`'s step and the residual lines below in C
            kernel.i_meas[:] = i_meas
            kernel.struct.exact = ref_seq is not None
            any_over = kernel.call()
            self._residuals, self._abs_residuals = kernel.views[ref_seq is not None]
            if not self._counting and not any_over:   # the usual case
                return []
            over = kernel.best > self._threshold
        else:
            # against the model's current of the delay allowed that fits best (exact: the one)
            rows = (self._rows if ref_seq is None else self._exact_rows)[self._head]
            self._residuals = residuals = i_meas - self._history[rows]
            self._abs_residuals = magnitude = np.abs(residuals)
            over = magnitude.min(axis=0) > self._threshold
            if not self._counting and not np.count_nonzero(over):   # the usual case
                return []
        self._count = np.where(over, self._count + 1, 0)
        self._counting = bool(np.count_nonzero(self._count))
        self._all_open = np.where(self._count == 1, True, self._all_open)
        self._all_open &= (np.abs(i_meas) < self._open) | ~over
        new = [int(j) for j in np.flatnonzero(self._count >= self.settings.samples)
               if int(j) not in self.failed]
        for j in new:
            self.failed[j] = "open" if self._all_open[j] else "stuck"
            self.detected_seq[j] = seq
        return new


class _KernelResidual:
    """A `CoilMonitor` sample's loop-model step and residual as one call of the C kernel
    (`amb_coil_residual`, kernel.c) on the monitor's own state (its [x; u] and y's history,
    so the Python lines and the kernel take turns on the same arrays)."""

    def __init__(self, monitor: CoilMonitor, library):
        m = monitor._m
        if monitor._xu is None:          # the ideal loop: y = u
            monitor._xu = np.zeros(10)
        xu = monitor._xu
        self.u = xu[m:]
        self.step = (amb_kernel.column_major(monitor._step) if monitor._step is not None
                     else np.zeros(1))
        self.x_next = np.zeros(max(m, 1))
        n_d = len(monitor.delays)
        self.rows = np.array(monitor._rows, dtype=float)          # (rows, n_delays)
        self.i_meas = np.zeros(10)
        self.threshold = np.ascontiguousarray(monitor._threshold, dtype=float)
        self.residuals, self.magnitude = np.zeros((n_d, 10)), np.zeros((n_d, 10))
        self.best = np.zeros(10)
        #: (residuals, magnitudes) as the Python lines hold them: delay mode, exact
        self.views = ((self.residuals, self.magnitude),
                      (self.residuals[:1], self.magnitude[:1]))
        self.call = library.bind(
            "amb_coil_residual", step=self.step, xu=xu, x_next=self.x_next,
            history=monitor._history, rows=self.rows, i_meas=self.i_meas,
            threshold=self.threshold, residuals=self.residuals, magnitude=self.magnitude,
            best=self.best, m=m, n_delays=n_d, head=0, exact=0)
        self.struct = self.call.keep[0]


def failed_pair_forces(model: TableModel, failed, i_failed, q=None) -> np.ndarray:
    """(10,) current-produced force F_hyb(i, d) - F_hyb(0, d) (8) of the `failed` pairs at
    their measured currents `i_failed` (10,), zero for the others (N)."""
    d = np.asarray(model.d_op_m, dtype=float)
    if q is not None:
        d = np.clip(d + np.asarray(model.A_actuators) @ np.asarray(q, dtype=float),
                    model.d_lower_m, model.d_upper_m)
    f = np.zeros(10)
    idx = list(failed)
    if idx:
        i = np.asarray(i_failed, dtype=float)[idx]
        law = (np.asarray(model.a)[idx], np.asarray(model.h0)[idx],
               np.asarray(model.k1)[idx], np.asarray(model.k2)[idx])
        f[idx] = hybrid_force(i, d[idx], *law) - hybrid_force(0.0 * i, d[idx], *law)
    return f


def force_envelope(model: TableModel, failed, i_failed, f_hold_q, hold_share: float):
    """Can the pairs not in `failed` hold the table? (module docstring)

    Returns (possible, uncontrollable DOF names, largest share of a pair's reachable force
    the holding force `f_hold_q` (5,) takes).
    """
    a = np.asarray(model.A_actuators, dtype=float)
    free = np.ones(10, bool)
    free[list(failed)] = False
    ok = controllable_dof(a, failed)
    uncontrollable = tuple(DOF_NAMES[i] for i in np.flatnonzero(~ok))
    if uncontrollable:
        return False, uncontrollable, math.inf
    lo, hi = force_increment_range(model.d_op_m, model.current_limit_a, model.a, model.h0,
                                   model.k1, model.k2)
    f_fixed = failed_pair_forces(model, failed, i_failed)
    rest = np.asarray(f_hold_q, dtype=float) - a.T @ f_fixed
    _, _, unmet = bounded_minimum_norm(a, rest, hold_share * lo, hold_share * hi, free)
    f_unbounded, _, _ = bounded_minimum_norm(a, rest, np.full(10, -np.inf), np.full(10, np.inf),
                                             free)
    share = float(np.max(np.where(free, np.maximum(f_unbounded / hi, f_unbounded / lo), 0.0)))
    scale = max(float(np.max(np.abs(hi))), 1.0)
    possible = bool(np.max(np.abs(unmet)) < 1e-6 * scale)
    return possible, (), share
