"""Plant simulator: the levitated rotor in 5 DOF with coils, sensor filter and safety bearings.

Continuous model (``Plant.derivative``), per sample period T_S:

- rigid body ``M qdd = A^T F_A + F_g + F_dist + F_contact`` with the full mass matrix (32) and
  gravity acting at the centre of gravity (``TableModel.gravity_q``);
- pair forces ``F_A = F_hyb(i, d_op + A q)`` (8) (or their linearisation (13)-(14));
- coil currents by the current loop (9) (``second_order``), (10) (``first_order``) or ``ideal``;
- sensor signals ``x_s = C q`` through the first-order filter T_F, then offset, noise and
  quantisation at the sample instants, then any injected sensor faults (`SensorFault`: stuck,
  drift, noise burst, dropout; none by default, and then the signals are bit-identical);
- coil faults (`CoilFault`: open circuit, stuck current; none by default): the pair's current
  no longer follows its reference;
- safety bearings: one stiff, damped, one-sided contact per pair and side.

Integrator (``Plant.step``): the linear part (rigid body with the magnet stiffness linearised at
the operating point, current loops, sensor filter, and the active bearing contacts) is discretised
exactly with ``scipy.linalg.expm`` once per active contact set; inputs are held over the period
(zero-order hold).  The nonlinear remainder ``F_hyb - F_lin`` is treated as an input that varies
linearly over the period: an exponential predictor-corrector with two force-law evaluations per
step.  A period in which a contact starts or ends is marched in dyadic blocks, halved around
each event down to T_S / 1024.
See docs/model.md.

Speed (docs/performance.md): the contact-free step, the usual one, works on one state buffer
``U = [z, r2, f, z*, r2*]`` (state with the held inputs, squared field ratios, disturbance, and
the same of the predicted state): the predictor and the corrector are one matrix-vector product
each on U, the force law (8) two on z and z*; 13 numpy calls per step, no allocation; with the
nonlinear force law one call of the C kernel where `amb_kernel` provides it (the numpy code is
the reference and the fallback; `Plant.kernel` says which runs).
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.linalg import expm

import amb_kernel
from amb_model import TableModel
from amb_model import force_law as fl

CURRENT_LOOPS = ("second_order", "first_order", "ideal")
FORCE_LAWS = ("nonlinear", "linear")
#: A period in which the contact set changes is marched in dyadic blocks of T_S / 2^l, halved
#: around each event (a contact starting or ending) down to one of EVENT_UNITS units
#: (T_S / 1024 = 0.49 us), where the states without and with the change are blended by the
#: located event time; every discretisation used is one of 11 block lengths per contact set
#: (cached).
EVENT_UNITS = 1024
_NOISE_BLOCK = 4096
_CACHE_LIMIT = 512                        # (contact set, block length) entries, 37 kB each
_LEVELS = EVENT_UNITS.bit_length()        # the 11 block lengths T_S / 1024 .. T_S
_EXP_CACHE_LIMIT = 128                    # contact sets (11 exponentials of 46 x 46 each)
# cubic Hermite basis (h00, h10, h01, h11) and its derivative at s = 1/8 .. 7/8 (columns
# broadcast over the 20 contact rows); the end point s = 1 is appended as the exact end state.
_S = (np.arange(1, 8) / 8.0)[:, None]
_HERMITE = (2 * _S**3 - 3 * _S**2 + 1, _S**3 - 2 * _S**2 + _S, -2 * _S**3 + 3 * _S**2,
            _S**3 - _S**2)
_HERMITE_RATE = (6 * _S**2 - 6 * _S, 3 * _S**2 - 4 * _S + 1, -6 * _S**2 + 6 * _S,
                 3 * _S**2 - 2 * _S)
_S_GRID = np.append(_S[:, 0], 1.0)
# the same as matrices on the stacked end values [pen0, tau rate0, pen1, tau rate1]: rows are the
# grid points s = 1/8 .. 7/8 and the end (pen1, rate1); the rate matrix still needs / tau.
_HERMITE_GRID = np.vstack([np.hstack(_HERMITE), [0.0, 0.0, 1.0, 0.0]])
_HERMITE_RATE_GRID = np.vstack([np.hstack(_HERMITE_RATE), [0.0, 0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class SensorFault:
    """A fault of one gap sensor, injected where the plant produces the signals (`Plant.sample`).

    Attributes
    ----------
    sensor : int
        0..5 for S1..S6.
    kind : {"stuck", "drift", "burst", "dropout"}
        "stuck": the signal holds its value of the first faulty sample; "drift": ``magnitude``
        (m/s) times the time since ``start_s`` is added; "burst": white noise of standard
        deviation ``magnitude`` (m) is added (its own generator, seeded by ``seed``, so the
        healthy sensors' noise is unchanged); "dropout": the signal reads ``magnitude`` (m), the
        rail an unpowered or disconnected sensor's output maps to.
    start_s : float
        First faulty sample instant (s, >= 0).
    duration_s : float
        How long the fault lasts (s, > 0; inf: for good).
    magnitude : float
        See ``kind`` (default: 0 for "stuck", which has none).
    seed : int
        Seed of the burst's noise.
    """

    sensor: int
    kind: str
    start_s: float
    duration_s: float = math.inf
    magnitude: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in SENSOR_FAULT_KINDS:
            raise ValueError(f"SensorFault.kind: expected one of {SENSOR_FAULT_KINDS}, "
                             f"got {self.kind!r}")
        if not (isinstance(self.sensor, int) and 0 <= self.sensor < 6):
            raise ValueError(f"SensorFault.sensor: expected 0..5 (S1..S6), got {self.sensor!r}")
        if not (math.isfinite(self.start_s) and self.start_s >= 0.0):
            raise ValueError(f"SensorFault.start_s: expected a finite time >= 0 s, "
                             f"got {self.start_s!r}")
        if not self.duration_s > 0.0:
            raise ValueError(f"SensorFault.duration_s: expected > 0 s, got {self.duration_s!r}")
        if not math.isfinite(self.magnitude) or (self.kind == "burst" and self.magnitude < 0):
            raise ValueError(f"SensorFault.magnitude: expected a finite value (>= 0 for a "
                             f"burst), got {self.magnitude!r}")


SENSOR_FAULT_KINDS = ("stuck", "drift", "burst", "dropout")
COIL_FAULT_KINDS = ("open", "stuck")


@dataclass(frozen=True)
class CoilFault:
    """A fault of one coil pair's amplifier or winding, injected where the plant applies the
    currents (`Plant.step`): from then on the pair's current no longer follows its reference.

    Attributes
    ----------
    pair : int
        0..9 for M1..M10.
    kind : {"open", "stuck"}
        "open": open circuit, the current is zero from the first faulty period on (the
        permanent magnets' force (8) at i = 0 remains); "stuck": the current holds
        ``magnitude`` (A), or, with ``magnitude`` NaN (the default), the value it had at the
        start of the fault.
    start_s : float
        Plant time (s, >= 0) of the first faulty period.
    duration_s : float
        How long (s, > 0; inf: for good).
    magnitude : float
        The stuck current (A) or NaN; unused for "open".
    """

    pair: int
    kind: str
    start_s: float
    duration_s: float = math.inf
    magnitude: float = math.nan

    def __post_init__(self) -> None:
        if self.kind not in COIL_FAULT_KINDS:
            raise ValueError(f"CoilFault.kind: expected one of {COIL_FAULT_KINDS}, "
                             f"got {self.kind!r}")
        if not (isinstance(self.pair, int) and 0 <= self.pair < 10):
            raise ValueError(f"CoilFault.pair: expected 0..9 (M1..M10), got {self.pair!r}")
        if not (math.isfinite(self.start_s) and self.start_s >= 0.0):
            raise ValueError(f"CoilFault.start_s: expected a finite time >= 0 s, "
                             f"got {self.start_s!r}")
        if not self.duration_s > 0.0:
            raise ValueError(f"CoilFault.duration_s: expected > 0 s, got {self.duration_s!r}")
        if math.isinf(self.magnitude):
            raise ValueError(f"CoilFault.magnitude: expected a finite current (A) or NaN, "
                             f"got {self.magnitude!r}")


class _CoilFaultState:
    """One `CoilFault` while it runs: the current it forces on its pair (`Plant.step`)."""

    def __init__(self, fault: CoilFault) -> None:
        self.fault = fault
        self._held: float | None = None

    def current(self, t: float, i_now: float) -> float | None:
        """The pair's forced current over the period from t (A), or None (not faulty then)."""
        f = self.fault
        if t < f.start_s - 1e-12 or t >= f.start_s + f.duration_s - 1e-12:
            return None
        if f.kind == "open":
            return 0.0
        if self._held is None:
            self._held = i_now if math.isnan(f.magnitude) else float(f.magnitude)
        return self._held


class _SensorFaultState:
    """One `SensorFault` while it runs: applies it to a sample (held value, burst generator)."""

    def __init__(self, fault: SensorFault) -> None:
        self.fault = fault
        self._held: float | None = None
        self._rng = np.random.default_rng(fault.seed)

    def apply(self, t: float, xs: np.ndarray) -> None:
        f = self.fault
        if t < f.start_s - 1e-12 or t >= f.start_s + f.duration_s - 1e-12:
            return
        i = f.sensor
        if f.kind == "stuck":
            if self._held is None:
                self._held = float(xs[i])
            xs[i] = self._held
        elif f.kind == "drift":
            xs[i] += f.magnitude * (t - f.start_s)
        elif f.kind == "burst":
            xs[i] += f.magnitude * self._rng.standard_normal()
        else:
            xs[i] = f.magnitude


@dataclass(frozen=True)
class PlantOptions:
    """Model options of :class:`Plant`.

    Attributes
    ----------
    current_loop : {"second_order", "first_order", "ideal"}
        (9), (10) with T_i = 2 T_f, or i = i_ref.
    force_law : {"nonlinear", "linear"}
        (8) at each pair's own gap, or its linearisation at the operating point.
    sensor_filter : bool
        First-order filter T_F on the sensor signals (skipped as well if T_F = 0 in the model).
    command_delay_samples : int or None
        None: the model's.  With d, the command given to ``step`` at sample k acts over
        [t_(k+d), t_(k+d+1)].
    noise_std_m, quantisation_m : float or None
        None: the model's (config).
    sensor_offset_m : sequence of 6 floats or None
        None: the model's.
    seed : int
        Seed of the sensor noise; ``reset`` restarts the same sequence.
    sensor_faults : tuple of SensorFault
        Sensor faults injected after noise and quantisation (none by default).
    coil_faults : tuple of CoilFault
        Coil pairs whose current no longer follows the reference (none by default).
    """

    current_loop: str = "second_order"
    force_law: str = "nonlinear"
    sensor_filter: bool = True
    command_delay_samples: int | None = None
    noise_std_m: float | None = None
    quantisation_m: float | None = None
    sensor_offset_m: Sequence[float] | None = None
    seed: int = 0
    sensor_faults: tuple[SensorFault, ...] = ()
    coil_faults: tuple[CoilFault, ...] = ()

    def __post_init__(self) -> None:
        if self.current_loop not in CURRENT_LOOPS:
            raise ValueError(f"PlantOptions.current_loop: expected one of {CURRENT_LOOPS}, "
                             f"got {self.current_loop!r}")
        if self.force_law not in FORCE_LAWS:
            raise ValueError(f"PlantOptions.force_law: expected one of {FORCE_LAWS}, "
                             f"got {self.force_law!r}")
        if self.command_delay_samples is not None and not (
                isinstance(self.command_delay_samples, int) and self.command_delay_samples >= 0):
            raise ValueError("PlantOptions.command_delay_samples: expected None or an int >= 0, "
                             f"got {self.command_delay_samples!r}")
        for name in ("noise_std_m", "quantisation_m"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value >= 0):
                raise ValueError(f"PlantOptions.{name}: expected None or a finite value >= 0, "
                                 f"got {value!r}")
        if self.sensor_offset_m is not None:
            offset = np.asarray(self.sensor_offset_m, dtype=float)
            if offset.shape != (6,) or not np.all(np.isfinite(offset)):
                raise ValueError("PlantOptions.sensor_offset_m: expected None or 6 finite "
                                 f"values (m), got {self.sensor_offset_m!r}")
        if not all(isinstance(f, SensorFault) for f in self.sensor_faults):
            raise ValueError("PlantOptions.sensor_faults: expected a tuple of SensorFault, "
                             f"got {self.sensor_faults!r}")
        if not all(isinstance(f, CoilFault) for f in self.coil_faults):
            raise ValueError("PlantOptions.coil_faults: expected a tuple of CoilFault, "
                             f"got {self.coil_faults!r}")


class StateLayout(NamedTuple):
    """Slices of the plant state vector ``x``; ``size`` is its length.

    ``current_rate`` is empty unless the current loop is second order, ``current`` is empty for
    the ideal loop, ``sensor`` is empty without the sensor filter.
    """

    q: slice
    dq: slice
    current: slice
    current_rate: slice
    sensor: slice
    size: int


def _layout(options: PlantOptions, filtered: bool) -> StateLayout:
    n_i = {"second_order": 10, "first_order": 10, "ideal": 0}[options.current_loop]
    n_di = 10 if options.current_loop == "second_order" else 0
    n_s = 6 if filtered else 0
    start = 10
    cur = slice(start, start + n_i)
    rate = slice(cur.stop, cur.stop + n_di)
    sens = slice(rate.stop, rate.stop + n_s)
    return StateLayout(slice(0, 5), slice(5, 10), cur, rate, sens, sens.stop)


class _Step(NamedTuple):
    """Discretisation of one (contact set, step length): see ``Plant._discretise``."""

    pz: np.ndarray    # (n, nz) state and held inputs [x, 1, i_applied] -> predictor
    pr: np.ndarray    # (n, 20) squared field ratios -> predictor
    pf: np.ndarray    # (n, 5) disturbance force -> predictor and result
    qr: np.ndarray    # (n, 20) corrector on the change of the squared ratios
    qx: np.ndarray    # (n, n) corrector on the change of the state
    block: object = None   # `Plant._try` of this block in C (amb_kernel), or None


class Plant:
    """The simulated table: call ``sample()`` then ``step(i_ref)`` once per T_S.

    Parameters
    ----------
    model : TableModel
    options : PlantOptions, optional

    Attributes
    ----------
    t : float
        Time (s) of the current sample, ``k * T_S``.
    k : int
        Sample index.
    q, dq : ndarray (5,)
        Pose (m, rad) and its rate relative to the operating point (copies).
    coil_current : ndarray (10,)
        Coil currents (A).
    i_applied : ndarray (10,)
        Current reference that acted over the last period [t_(k-1), t_k] (after the command
        delay and clipping to the current limits).
    contact_force_q : ndarray (5,)
        Generalised force of the safety bearings at the current state (N, N m).
    x : ndarray
        The state vector (copy); ``layout`` gives its slices.
    """

    def __init__(self, model: TableModel, options: PlantOptions | None = None) -> None:
        self.options = options if options is not None else PlantOptions()
        self._kernel = amb_kernel.library()  # C or numpy for the contact-free step (amb_kernel)
        self._model = None
        self._z = None
        self.set_model(model)
        self.reset()

    # -- configuration ------------------------------------------------------------------------
    @property
    def model(self) -> TableModel:
        return self._model

    def set_model(self, model: TableModel) -> None:
        """Use another model (e.g. with a workpiece) from now on; the state is kept."""
        if not isinstance(model, TableModel):
            raise TypeError(f"Plant.set_model: expected a TableModel, got {type(model).__name__}")
        if self._model is not None and model.sample_time_s != self._model.sample_time_s:
            raise ValueError("Plant.set_model: the sample time cannot change while running "
                             f"(was {self._model.sample_time_s} s, got {model.sample_time_s} s)")
        opt = self.options
        filtered = bool(opt.sensor_filter and model.sensor_filter_s > 0.0)
        layout = _layout(opt, filtered)
        if self._z is not None and layout != self.layout:  # pragma: no cover - same options
            raise ValueError("Plant.set_model: state layout changed")
        self._model = model
        self.layout = layout
        self._filtered = filtered
        self._nonlinear = opt.force_law == "nonlinear"
        self._ideal = opt.current_loop == "ideal"
        self._delay = (model.command_delay_samples if opt.command_delay_samples is None
                       else opt.command_delay_samples)
        self._noise_std = (model.sensor_noise_std_m if opt.noise_std_m is None
                           else float(opt.noise_std_m))
        self._quant = (model.sensor_quantisation_m if opt.quantisation_m is None
                       else float(opt.quantisation_m))
        self._offset = (np.array(model.sensor_offset_m) if opt.sensor_offset_m is None
                        else np.array(opt.sensor_offset_m, dtype=float))
        self._limit = np.array(model.current_limit_a)
        self._neg_limit = -self._limit
        self._h = model.sample_time_s
        self._build_matrices()
        self._cache: OrderedDict[tuple[bytes, int], _Step] = OrderedDict()
        self._exp_cache: OrderedDict[bytes, tuple[np.ndarray, ...]] = OrderedDict()
        self._build_try_block()
        self._free = self._discretisation(self._no_contact, EVENT_UNITS)
        self._build_free_step()
        if self._z is not None:
            self._sample_k = -1

    def _build_matrices(self) -> None:
        m, lay = self._model, self.layout
        n = lay.size
        nz = n + 11
        self._n, self._nz = n, nz
        A = m.A_actuators
        self._A = A
        self._minv = np.linalg.inv(m.mass_matrix)
        # currents feeding the force law: states or held inputs
        cur_cols = (np.arange(nz - 10, nz) if self._ideal
                    else np.arange(lay.current.start, lay.current.stop))
        self._cur_cols = cur_cols
        self._cur_slice = slice(int(cur_cols[0]), int(cur_cols[-1]) + 1)
        const = n
        # K: [H0 + i (10), H0 - i (10), k1 - d (10), k2 + d (10)] from z = [x, 1, i_applied]
        K = np.zeros((40, nz))
        rows = np.arange(10)
        K[rows, const] = m.h0
        K[rows, cur_cols] = 1.0
        K[10 + rows, const] = m.h0
        K[10 + rows, cur_cols] = -1.0
        K[20:30, const] = m.k1 - m.d_op_m
        K[20:30, lay.q] = -A
        K[30:40, const] = m.k2 + m.d_op_m
        K[30:40, lay.q] = A
        self._K = K
        self._K_gap = np.ascontiguousarray(K[20:])
        # gap limits (the safety bearings) and gap rates
        self._gap_limit = np.concatenate([m.k1 - m.d_upper_m, m.k2 + m.d_lower_m])
        self._gap0 = K[20:, const].copy()
        kd = np.zeros((20, n))
        kd[:10, lay.dq] = -A
        kd[10:, lay.dq] = A
        self._K_rate = kd
        self._row_sign = np.concatenate([-np.ones(10), np.ones(10)])
        self._row_a = np.vstack([A, A])                          # (20, 5)
        self._contact_gen = (self._row_sign[:, None] * self._row_a).T   # (5, 20)
        self._no_contact = np.zeros(20, dtype=bool)
        self._kc = m.contact_stiffness_n_per_m
        self._cc = m.contact_damping_n_s_per_m
        # F_nl = W r2 with r2 the squared ratios; F_lin = L z
        self._W = np.hstack([np.diag(m.a), -np.diag(m.a)])
        L = np.zeros((10, nz))
        L[:, const] = fl.hybrid_force(0.0, m.d_op_m, m.a, m.h0, m.k1, m.k2)
        L[:, lay.q] = m.k_s_pair[:, None] * A
        L[rows, cur_cols] = m.k_i_pair
        self._L = L
        self._f0_pair = L[:, const].copy()

    def _build_try_block(self) -> None:
        """The buffers of `_try` in C (nonlinear force law, kernel loaded), shared by every
        block's bound call (K and the gap limits by the contact-free step's too);
        ``_try_fields`` None otherwise."""
        self._try_fields = None
        if self._kernel is None or not self._nonlinear:
            return
        n, nz = self._n, self._nz
        self._t_z, self._t_f = np.zeros(nz), np.zeros(5)
        self._t_active = np.zeros(20, dtype=bool)
        self._t_x, self._t_pen0, self._t_rate0 = np.zeros(n), np.zeros(20), np.zeros(20)
        self._t_pen, self._t_force = np.zeros((8, 20)), np.zeros((8, 20))
        self._try_fields = {
            "kt": amb_kernel.column_major(self._K), "kgt": amb_kernel.column_major(self._K_gap),
            "krt": amb_kernel.column_major(self._K_rate),
            "gap_limit": np.ascontiguousarray(self._gap_limit, dtype=float),
            "hg": np.ascontiguousarray(_HERMITE_GRID),
            "hrg": np.ascontiguousarray(_HERMITE_RATE_GRID),
            "z": self._t_z, "f": self._t_f, "active": self._t_active, "x_new": self._t_x,
            "pen0": self._t_pen0, "rate0": self._t_rate0, "pen": self._t_pen,
            "force": self._t_force, "work": np.zeros(40 + 20 + 20 + 2 * nz + 80),
            "kc": float(self._kc), "cc": float(self._cc), "n": n, "nz": nz}

    def _build_free_step(self) -> None:
        """The contact-free step on the buffer U (module docstring): U = [z (nz), r2 (20),
        f (5), z* (nz), r2* (20)], z = [x, 1, i_applied]; predictor x* = P U (the first
        nz + 25 entries), corrector x' = Q U, with ``Q = [Gamma_1 L_x | 0 | -Gamma_1 W | 0 |
        I - Gamma_1 L_x | 0 | Gamma_1 W]`` (``_step_free``)."""
        n, nz = self._n, self._nz
        d = self._free
        i_r2, i_f, i_zs = nz, nz + 20, nz + 25
        i_r2s = i_zs + nz
        size = i_r2s + 20
        old = getattr(self, "_u", None)
        if old is None or old.size != size:
            self._u = np.zeros(size)
            self._u[n] = 1.0
            self._u[i_zs + n] = 1.0
            if self._z is not None:                    # pragma: no cover - same options
                self._u[:nz] = self._z
        u = self._u
        self._z = u[:nz]
        self._zs = u[i_zs:i_r2s]
        self._u_pred = u[:i_zs]
        self._r2 = u[i_r2:i_f]
        self._f_slot = u[i_f:i_zs]
        self._zs_x = u[i_zs:i_zs + n]
        self._zs_in = u[i_zs + n + 1:i_r2s]
        self._r2s = u[i_r2s:]
        self._p_free = np.ascontiguousarray(np.hstack([d.pz, d.pr, d.pf]))
        q = np.zeros((n, size))
        if self._nonlinear:
            q[:, :n] = d.qx
            q[:, i_r2:i_f] = -d.qr
            q[:, i_zs:i_zs + n] = np.eye(n) - d.qx
            q[:, i_r2s:] = d.qr
        else:
            q[:, i_zs:i_zs + n] = np.eye(n)
        self._q_free = q
        self._v = np.zeros(40)
        self._v_ratio, self._v_gap = self._v[:20], self._v[20:]
        self._x_next = np.zeros(n)
        self._below = np.zeros(20, dtype=bool)
        self._no_contact_bytes = self._below.tobytes()
        self._f_held = False
        self._kernel_free = None
        if self._try_fields is not None:      # the kernel, the nonlinear force law
            pt, qt = (amb_kernel.column_major(m) for m in (self._p_free, q))
            self._kernel_free = self._kernel.bind(
                "amb_plant_free_step", kt=self._try_fields["kt"], pt=pt, qt=qt, u=u,
                v=self._v, x_next=self._x_next, gap_limit=self._try_fields["gap_limit"], n=n,
                nz=nz, size=size)

    def _continuous(self, contact: np.ndarray):
        """Linear part: ``xdot = Ac x + B_i i_applied + S_F F`` with the generalised force
        ``F = f_const + A^T k_i i_applied (ideal loop) + F_dist + A^T (F_hyb - F_lin)`` acting
        through ``S_F`` (M^-1 on the dq rows).  Returns (Ac, B_i or None, S_F, f_const)."""
        m, lay, n = self._model, self.layout, self._n
        A, minv = self._A, self._minv
        ac = np.zeros((n, n))
        ac[lay.q, lay.dq] = np.eye(5)
        # rigid body, magnets linearised at the operating point
        ac[lay.dq, lay.q] = minv @ (A.T @ (m.k_s_pair[:, None] * A))
        if not self._ideal:
            ac[lay.dq, lay.current] = minv @ (A.T * m.k_i_pair)
        f_const = A.T @ self._f0_pair + m.gravity_q
        # active bearing contacts: f = k pen + c pen_rate along the row sign, linear
        if contact.any():
            kc, cc = m.contact_stiffness_n_per_m, m.contact_damping_n_s_per_m
            ra = self._row_a[contact]
            sign = self._row_sign[contact]
            ac[lay.dq, lay.q] -= minv @ (kc * ra.T @ ra)
            ac[lay.dq, lay.dq] -= minv @ (cc * ra.T @ ra)
            f_const = f_const + ra.T @ (kc * sign * (self._gap_limit - self._gap0)[contact])
        # current loops
        tf = m.current_loop_tf_s
        b_i = None
        if self.options.current_loop == "second_order":          # (9)
            ac[lay.current, lay.current_rate] = np.eye(10)
            ac[lay.current_rate, lay.current] = np.diag(-1.0 / (2 * tf**2))
            ac[lay.current_rate, lay.current_rate] = np.diag(-1.0 / tf)
            b_i = np.zeros((n, 10))
            b_i[lay.current_rate] = np.diag(1.0 / (2 * tf**2))
        elif self.options.current_loop == "first_order":         # (10), T_i = 2 T_f
            ti = m.current_time_constant_s
            ac[lay.current, lay.current] = np.diag(-1.0 / ti)
            b_i = np.zeros((n, 10))
            b_i[lay.current] = np.diag(1.0 / ti)
        if self._filtered:                                       # sensor filter T_F
            tfil = m.sensor_filter_s
            ac[lay.sensor, lay.q] = m.C_sensors / tfil
            ac[lay.sensor, lay.sensor] = -np.eye(6) / tfil
        s_f = np.zeros((n, 5))
        s_f[lay.dq] = minv
        return ac, b_i, s_f, f_const

    def _augmented(self, contact: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
        """The generator ``[[Ac, B_i, S_F, 0], [0, 0, 0, 0], [0, 0, 0, I], [0, 0, 0, 0]]`` of the
        linear part with its inputs held (zero-order hold) and the remainder F_hyb - F_lin as
        held value plus a unit-rate ramp, independent of the step length; B_i's width (0 for
        the ideal current loop); f_const."""
        ac, b_i, s_f, f_const = self._continuous(contact)
        n = self._n
        ni = 0 if b_i is None else 10
        size = n + ni + 10
        big = np.zeros((size, size))
        big[:n, :n] = ac
        if b_i is not None:
            big[:n, n:n + ni] = b_i
        big[:n, n + ni:n + ni + 5] = s_f
        big[n + ni:n + ni + 5, n + ni + 5:] = np.eye(5)
        return big, ni, f_const

    def _exponentials(self, contact: np.ndarray) -> tuple[tuple[np.ndarray, ...], int, np.ndarray]:
        """``expm(M tau)`` of `_augmented` for the 11 dyadic block lengths tau = T_S / 1024 ..
        T_S: one expm of the shortest, then squared (exp(2 M tau) = exp(M tau)^2), so that a new
        contact set costs one expm instead of one per block length it is marched with; with
        B_i's width and f_const (cached per contact set; the least recently used set goes when
        the cache is full)."""
        key = contact.tobytes()
        cache = self._exp_cache
        found = cache.get(key)
        if found is not None:
            cache.move_to_end(key)
            return found
        big, ni, f_const = self._augmented(contact)
        ex = expm(big * (self._h / EVENT_UNITS))
        powers = [ex]
        for _ in range(_LEVELS - 1):
            ex = ex @ ex
            powers.append(ex)
        found = (tuple(powers), ni, f_const)
        if len(cache) >= _EXP_CACHE_LIMIT:
            cache.popitem(last=False)
        cache[key] = found
        return found

    def _discretise(self, contact: np.ndarray, units: int) -> _Step:
        """Exact discretisation of the linear part over ``units`` of T_S / EVENT_UNITS (a power
        of two): the blocks of the exponential of `_augmented` (`_exponentials`)."""
        h = self._h * units / EVENT_UNITS
        powers, ni, f_const = self._exponentials(contact)
        ex = powers[units.bit_length() - 1]
        n = self._n
        phi = ex[:n, :n]
        g_force = ex[:n, n + ni:n + ni + 5]          # held generalised force
        g_ramp = ex[:n, n + ni + 5:] / h            # generalised force ramping 0 -> 1 over h
        At = self._A.T
        if ni == 0:
            g_current = g_force @ (At * self._model.k_i_pair)
        else:
            g_current = ex[:n, n:n + ni]
        pz = np.hstack([phi, (g_force @ f_const)[:, None], g_current])
        g0 = g_force @ At                         # held remainder per pair
        g1 = g_ramp @ At                          # remainder ramp per pair
        if self._nonlinear:
            pz = pz - g0 @ self._L
            pr, qr, qx = g0 @ self._W, g1 @ self._W, (g1 @ self._L)[:, :n]
        else:
            pr = qr = np.zeros((n, 20))
            qx = np.zeros((n, n))
        return _Step(*(np.ascontiguousarray(mat) for mat in (pz, pr, g_force, qr, qx)))

    def _discretisation(self, contact: np.ndarray, units: int) -> _Step:
        """Cached discretisation for a contact set over ``units`` (T_S / EVENT_UNITS each);
        the least recently used entry goes when the cache is full."""
        key = (contact.tobytes(), units)
        cache = self._cache
        disc = cache.get(key)
        if disc is None:
            if len(cache) >= _CACHE_LIMIT:
                cache.popitem(last=False)
            disc = self._discretise(contact, units)
            if self._try_fields is not None:
                tau = self._h * units / EVENT_UNITS
                disc = disc._replace(block=self._kernel.bind(
                    "amb_plant_try_block", tau=tau, **self._try_fields,
                    **{f"{name}t": amb_kernel.column_major(getattr(disc, name))
                       for name in ("pz", "pr", "pf", "qr", "qx")}))
            cache[key] = disc
        else:
            cache.move_to_end(key)
        return disc

    # -- state ----------------------------------------------------------------------------------
    def reset(self, q=None, dq=None, landed: bool = False) -> None:
        """Restart at t = 0: pose q (default 0, or resting on the lower safety bearings with
        ``landed``), rate dq (default 0), zero coil currents, sensor filter settled at C q, zero
        commands queued, noise sequence restarted."""
        m, lay = self._model, self.layout
        if landed:
            if q is not None:
                raise ValueError("Plant.reset: give either q or landed=True, not both")
            q = m.landed_q_m
        q = np.zeros(5) if q is None else np.asarray(q, dtype=float).reshape(5)
        dq = np.zeros(5) if dq is None else np.asarray(dq, dtype=float).reshape(5)
        z = self._z
        z[:] = 0.0
        z[lay.q] = q
        z[lay.dq] = dq
        if self._filtered:
            z[lay.sensor] = m.C_sensors @ q
        z[self._n] = 1.0
        self._zs[:] = z
        self._f_slot[:] = 0.0
        self._f_held = False
        self.k = 0
        pen, rate = self._penetration(z)
        self._active = self._contact_rule(pen, self._kc * pen + self._cc * rate, self._no_contact)
        self._any_active = bool(self._active.any())
        # the queued references and their `ref_seq` tags (zero currents: -1, none)
        self._queue = deque((np.zeros(10), -1) for _ in range(self._delay))
        #: the `ref_seq` of the reference that acted over the last `step` (-1 before one)
        self.applied_seq = -1
        self._rng = np.random.default_rng(self.options.seed)
        self._noise_block_index = -1
        self._sample_k = -1
        self._sensor_faults = [_SensorFaultState(f) for f in self.options.sensor_faults]
        self._coil_faults = [_CoilFaultState(f) for f in self.options.coil_faults]

    def inject_coil_fault(self, fault: CoilFault) -> None:
        """Add a coil fault to a running plant (e.g. the simulator node's, from a test); its
        start_s is plant time. ``reset`` keeps only the faults of the options."""
        if not isinstance(fault, CoilFault):
            raise TypeError(f"Plant.inject_coil_fault: expected a CoilFault, got {fault!r}")
        self._coil_faults.append(_CoilFaultState(fault))

    def inject_sensor_fault(self, fault: SensorFault) -> None:
        """Add a sensor fault to a running plant (e.g. the simulator node's, from a test); its
        start_s is plant time. ``reset`` keeps only the faults of the options."""
        if not isinstance(fault, SensorFault):
            raise TypeError(f"Plant.inject_sensor_fault: expected a SensorFault, got {fault!r}")
        self._sensor_faults.append(_SensorFaultState(fault))

    @property
    def t(self) -> float:
        return self.k * self._h

    @property
    def kernel(self) -> str:
        """"c" where the contact-free step runs in the C kernel (amb_kernel), else "numpy"."""
        return "numpy" if self._kernel_free is None else "c"

    @property
    def command_delay_samples(self) -> int:
        """Samples between ``step(i_ref)`` and the period over which i_ref acts."""
        return self._delay

    @property
    def x(self) -> np.ndarray:
        return self._z[:self._n].copy()

    @property
    def q(self) -> np.ndarray:
        return self._z[:5].copy()

    @property
    def dq(self) -> np.ndarray:
        return self._z[5:10].copy()

    @property
    def coil_current(self) -> np.ndarray:
        return self._z[self._cur_slice].copy()

    @property
    def i_applied(self) -> np.ndarray:
        return self._z[self._n + 1:].copy()

    @property
    def contact_force_q(self) -> np.ndarray:
        if not self._any_active:        # no contact: the usual case
            return np.zeros(5)
        pen, rate = self._penetration(self._z)
        force = self._kc * pen + self._cc * rate
        return self._contact_gen @ np.where(self._active, np.maximum(force, 0.0), 0.0)

    def _penetration(self, z):
        """Penetration (m) and its rate (m/s) per contact row (upper gaps, then lower)."""
        return self._gap_limit - self._K_gap @ z, -(self._K_rate @ z[:self._n])

    def _contact_rule(self, pen, force, active):
        """Contact set after a state: an active contact stays while it pushes (force >= 0); an
        inactive one starts when it penetrates and pushes."""
        return (force >= 0.0) & (active | (pen >= 0.0))

    # -- sampling -------------------------------------------------------------------------------
    def sample(self) -> np.ndarray:
        """Sensor signals S1..S6 (m) at t_k: filtered displacement along each sensor direction,
        plus offset, noise and quantisation.  Repeated calls at the same k return the same
        values."""
        if self._sample_k == self.k:
            return self._sample.copy()
        z = self._z
        if self._filtered:
            xs = z[self.layout.sensor] + self._offset
        else:
            xs = self._model.C_sensors @ z[self.layout.q] + self._offset
        if self._noise_std > 0.0:
            block, row = divmod(self.k, _NOISE_BLOCK)
            while self._noise_block_index < block:
                # the block scaled once: the same products as per sample
                self._noise = self._noise_std * self._rng.standard_normal((_NOISE_BLOCK, 6))
                self._noise_block_index += 1
            if block < self._noise_block_index:   # pragma: no cover - only after manual k edits
                raise RuntimeError("Plant.sample: noise sequence out of order")
            xs += self._noise[row]
        if self._quant > 0.0:
            xs /= self._quant
            np.rint(xs, out=xs)                   # what np.round does for 0 decimals
            xs *= self._quant
        if self._sensor_faults:
            t = self.k * self._h
            for fault in self._sensor_faults:
                fault.apply(t, xs)
        self._sample = xs
        self._sample_k = self.k
        return xs.copy()

    # -- integration ----------------------------------------------------------------------------
    def step(self, i_ref, f_disturbance_q=None, ref_seq: int = -2) -> None:
        """Advance exactly one sample period T_S.

        Parameters
        ----------
        i_ref : array_like (10,)
            Coil current references M1..M10 (A), clipped to the current limits; with
            ``command_delay_samples`` d they act over [t_(k+d), t_(k+d+1)].
        f_disturbance_q : array_like (5,), optional
            Generalised disturbance force at B (N, N m), held over this period.
        ref_seq : int
            A tag of i_ref (the seq of the command it answers; -1 none, -2 not known), queued
            with it: `applied_seq` says which acted over this period.
        """
        i_ref = np.asarray(i_ref, dtype=float)
        # a sum is finite only if every element is (the elementwise check for overflowing sums)
        if i_ref.shape != (10,) or not (math.isfinite(sum(i_ref.tolist()))
                                        or np.isfinite(i_ref).all()):
            raise ValueError(f"Plant.step: i_ref must be 10 finite currents (A), got {i_ref!r}")
        i_ref = np.minimum(np.maximum(i_ref, self._neg_limit), self._limit)
        f = None
        if f_disturbance_q is not None:
            f = np.asarray(f_disturbance_q, dtype=float)
            f_list = f.tolist() if f.shape == (5,) else None
            if f_list is None or not (math.isfinite(sum(f_list)) or np.isfinite(f).all()):
                raise ValueError("Plant.step: f_disturbance_q must be 5 finite values "
                                 f"(N, N m), got {f!r}")
            if not any(f_list):
                f = None
        z = self._z
        n = self._n
        if self._delay:
            queue = self._queue
            queue.append((i_ref, ref_seq))
            z[n + 1:], self.applied_seq = queue.popleft()
        else:
            z[n + 1:], self.applied_seq = i_ref, ref_seq
        if self._coil_faults:
            self._apply_coil_faults()
        if self._any_active or not self._step_free(f):
            self._step_with_contacts(f)
        self.k += 1

    def _apply_coil_faults(self) -> None:
        """A faulty pair's current is forced over this period: its reference replaced by the
        fault's current and the loop's state set to it (an open winding carries no current, a
        stuck amplifier holds its value whatever the reference)."""
        z, n, lay = self._z, self._n, self.layout
        t = self.k * self._h
        current = self._z[self._cur_slice]
        for fault in self._coil_faults:
            j = fault.fault.pair
            forced = fault.current(t, float(current[j]))
            if forced is None:
                continue
            z[n + 1 + j] = forced
            if not self._ideal:
                z[lay.current.start + j] = forced
                if lay.current_rate.stop > lay.current_rate.start:
                    z[lay.current_rate.start + j] = 0.0

    def _step_free(self, f) -> bool:
        """The period without bearing contact, if none is found at its start or at the predicted
        end (else False, nothing changed).  Predictor-corrector:
        ``x* = Phi x + Gamma u + Gamma_0 g(x)``, ``x' = x* + Gamma_1 (g(x*) - g(x))`` with
        ``g = F_hyb - F_lin`` (folded into the matrices, see ``_discretise``), on the buffer U
        (``_build_free_step``)."""
        z = self._z
        n = self._n
        gap_limit = self._gap_limit
        below = self._below
        # the disturbance held over the period (zeros when there is none)
        if f is not None:
            self._f_slot[:] = f
            self._f_held = True
        elif self._f_held:
            self._f_slot[:] = 0.0
            self._f_held = False
        # "any gap at its bearing": the bytes of the bool array against zeros (a numpy
        # reduction such as .any() costs three times as much for 20 values)
        none = self._no_contact_bytes
        if self._kernel_free is not None:     # the nonlinear branch below in C (amb_kernel)
            return self._kernel_free() == 1
        if self._nonlinear:
            v, ratio, gap = self._v, self._v_ratio, self._v_gap
            self._K.dot(z, out=v)                 # [H0 + i, H0 - i, k1 - d, k2 + d] of (8)
            if np.less_equal(gap, gap_limit, out=below).tobytes() != none:
                return False
            np.divide(ratio, gap, out=self._r2)
            np.square(self._r2, out=self._r2)
            self._p_free.dot(self._u_pred, out=self._zs_x)             # predictor x*
            self._zs_in[:] = z[n + 1:]
            self._K.dot(self._zs, out=v)
            if np.less_equal(gap, gap_limit, out=below).tobytes() != none:
                return False
            np.divide(ratio, gap, out=self._r2s)
            np.square(self._r2s, out=self._r2s)
            self._q_free.dot(self._u, out=self._x_next)                # corrector
            z[:n] = self._x_next
        else:
            if (self._K_gap @ z <= gap_limit).any():
                return False
            self._p_free.dot(self._u_pred, out=self._zs_x)
            self._zs_in[:] = z[n + 1:]
            if (self._K_gap @ self._zs <= gap_limit).any():
                return False
            z[:n] = self._zs_x
        return True

    def _advance(self, z, disc: _Step, f):
        """One predictor-corrector step from z (inputs already in z): (x_new, predicted gaps)."""
        n = self._n
        zs = z.copy()
        if self._nonlinear:
            v = self._K @ z
            r2 = (v[:20] / v[20:]) ** 2
            xs = disc.pz @ z + disc.pr @ r2
        else:
            xs = disc.pz @ z
        if f is not None:
            xs += disc.pf @ f
        zs[:n] = xs
        if self._nonlinear:
            vs = self._K @ zs
            r2s = (vs[:20] / vs[20:]) ** 2
            xs = xs + disc.qr @ (r2s - r2) - disc.qx @ (xs - z[:n])
            gaps = vs[20:]
        else:
            gaps = self._K_gap @ zs
        return xs, gaps

    def _step_with_contacts(self, f) -> None:
        """One period with bearing contacts.

        The contact set is kept from step to step (``_contact_rule``).  If it holds over the whole
        period (checked at the end and at interior points of the cubic Hermite interpolant of each
        contact row), the period is one step with the cached discretisation of that set (a rotor
        resting on the bearings).  Otherwise the period is marched in aligned dyadic blocks: a
        block in which the set changes is halved, down to one unit (T_S / EVENT_UNITS); there the
        change is applied at the nearer end of the unit.
        """
        z = self._z
        n = self._n
        pen, rate = self._penetration(z)
        active = self._contact_rule(pen, self._kc * pen + self._cc * rate, self._active)
        x_new, event = self._try(z, active, self._discretisation(active, EVENT_UNITS), self._h,
                                 f)
        if event is None:
            z[:n] = x_new
        else:
            work = z.copy()
            pos, cap = 0, EVENT_UNITS // 2
            while pos < EVENT_UNITS:
                size = min(cap, pos & -pos if pos else EVENT_UNITS)
                pen, rate = self._penetration(work)
                active = self._contact_rule(pen, self._kc * pen + self._cc * rate, active)
                x_new, event = self._try(work, active, self._discretisation(active, size),
                                         self._h * size / EVENT_UNITS, f)
                if event is not None and size > 1:
                    cap = size // 2
                    continue
                if event is not None:
                    # the change at `fraction` of this unit: blend the unit without and with
                    # the change from its start, weighted by the time each is right
                    fraction, rows = event
                    active = active ^ rows
                    x_changed, _ = self._advance(work, self._discretisation(active, 1), f)
                    x_new = fraction * x_new + (1.0 - fraction) * x_changed
                work[:n] = x_new
                pos += size
                cap = EVENT_UNITS
            z[:n] = work[:n]
            pen, rate = self._penetration(z)
            active = self._contact_rule(pen, self._kc * pen + self._cc * rate, active)
        self._active = active
        self._any_active = bool(active.any())

    def _try(self, z, active, disc: _Step, tau: float, f):
        """Advance a copy of z by tau with a fixed contact set.

        Returns ``(x_new, event)``: ``event`` is None if the contact set holds throughout, else
        ``(fraction, rows)``: the first change, at ``fraction`` of tau (linear interpolation of the
        penetration for a starting contact, of the contact force for an ending one), and the
        rows whose state changes there.
        """
        kc, cc = self._kc, self._cc
        if disc.block is not None:                 # the block below in C (amb_kernel)
            self._t_z[:] = z
            self._t_active[:] = active
            if f is None:
                self._t_f[:] = 0.0
            else:
                self._t_f[:] = f
            if disc.block() == 0:
                return self._t_x.copy(), None
            x_new, pen0, rate0 = self._t_x.copy(), self._t_pen0, self._t_rate0
            pen, force = self._t_pen, self._t_force
        else:
            pen0, rate0 = self._penetration(z)
            x_new, _ = self._advance(z, disc, f)
            end = z.copy()
            end[:self._n] = x_new
            pen1, rate1 = self._penetration(end)
            ends = np.stack([pen0, tau * rate0, pen1, tau * rate1])      # (4, 20)
            pen = _HERMITE_GRID @ ends                                   # (8, 20), last = end
            force = (kc * _HERMITE_GRID + (cc / tau) * _HERMITE_RATE_GRID) @ ends
        changed = self._contact_rule(pen, force, active) != active
        if not changed.any():
            return x_new, None
        j = int(np.argmax(changed.any(axis=1)))
        rows = changed[j]
        # crossing of the penetration (starting contact) or the force (ending contact)
        g_now = np.where(active, force[j], pen[j])[rows]
        if j == 0:
            g_prev = np.where(active, kc * pen0 + cc * rate0, pen0)[rows]
            s_prev = 0.0
        else:
            g_prev = np.where(active, force[j - 1], pen[j - 1])[rows]
            s_prev = _S_GRID[j - 1]
        s_now = _S_GRID[j]
        with np.errstate(divide="ignore", invalid="ignore"):
            cross = s_prev + (s_now - s_prev) * g_prev / (g_prev - g_now)
        cross = np.where(np.isfinite(cross) & (cross > s_prev) & (cross <= s_now), cross, s_now)
        return x_new, (float(max(cross.min(), 1e-6)), rows)

    # -- continuous model ---------------------------------------------------------------------
    def derivative(self, t, x, i_applied, f_dist=None) -> np.ndarray:
        """Plain continuous model ``dx/dt = f(t, x, u)`` (for checks with solve_ivp).

        Parameters
        ----------
        t : float
            Unused (time-invariant); for the solve_ivp signature.
        x : ndarray (layout.size,)
            State.
        i_applied : ndarray (10,)
            Current reference acting on the current loops (A).
        f_dist : ndarray (5,), optional
            Generalised disturbance force (N, N m).
        """
        m, lay = self._model, self.layout
        x = np.asarray(x, dtype=float)
        i_applied = np.asarray(i_applied, dtype=float)
        q, dq = x[lay.q], x[lay.dq]
        i = i_applied if self._ideal else x[lay.current]
        d = m.d_op_m + m.A_actuators @ q
        if self._nonlinear:
            f_pair = fl.hybrid_force(i, d, m.a, m.h0, m.k1, m.k2)
        else:
            f_pair = self._f0_pair + m.k_s_pair * (d - m.d_op_m) + m.k_i_pair * i
        z = np.concatenate([x, [1.0], i_applied])
        pen, rate = self._penetration(z)
        contact = np.where(pen > 0.0, np.maximum(self._kc * pen + self._cc * rate, 0.0), 0.0)
        f_q = m.A_actuators.T @ f_pair + m.gravity_q + self._contact_gen @ contact
        if f_dist is not None:
            f_q = f_q + np.asarray(f_dist, dtype=float)
        dx = np.zeros_like(x)
        dx[lay.q] = dq
        dx[lay.dq] = np.linalg.solve(m.mass_matrix, f_q)
        tf = m.current_loop_tf_s
        if self.options.current_loop == "second_order":           # (9)
            di = x[lay.current_rate]
            dx[lay.current] = di
            dx[lay.current_rate] = (i_applied - i - 2 * tf * di) / (2 * tf**2)
        elif self.options.current_loop == "first_order":          # (10)
            dx[lay.current] = (i_applied - i) / m.current_time_constant_s
        if self._filtered:
            dx[lay.sensor] = (m.C_sensors @ q - x[lay.sensor]) / m.sensor_filter_s
        return dx
