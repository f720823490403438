"""State estimation for the control laws: a Kalman filter of the signal chain, or direct.

Why an observer: the laws compensate the negative stiffness K_s with the displacement (Fig. 6)
and damp with the velocity. On the real chain the measured position lags by the sensor filter
T_F (1 ms), the sampling and one sample of computation delay, and the force lags the command by
the current loop (9). Compensating K_s with a signal delayed by tau leaves about K_s tau of
negative damping, the same order as the velocity loop's m / T_sigma, so measured q and a
difference velocity only work on an ideal plant.

`KalmanObserver` models the chain per sample (5 DOF with the model's mass matrix):

    q' = v,   M v' = K_s q + f + d           rigid body, linearised stiffness (17), (32)
    f  = G_c(s) F_cmd                        current loop (9) (second order, T_f = T_i / 2)
    y' = (q - y) / T_F                       sensor filter, y sampled (+ noise)
    d' = w                                   constant disturbance force (gravity, cutting force)

The random walk w of d sets how fast the disturbance estimate follows (and how much sensor noise
it passes). In the cascade and decoupled modes it follows the loop: per DOF it grows as
(5 ms / T_sigma)^4 below the paper's 5 ms (`ObserverTuning.for_loop`), so that a short T_sigma
does not wait for a disturbance estimate tuned for 5 ms; at T_sigma >= 5 ms and in the sliding
mode (whose equivalent control takes the estimate in, and wants it quiet) it is the fixed
`disturbance_accel`. This is what puts the supporting axes in ISO 14839-3 zone A at the default
tuning (README "Stability margins per axis and decoupling"). A switch to a quieter disturbance
state does not start the new design from the fast one's noisy estimate: it `replay`s the recent
samples an `ObserverHistory` kept (`amb_controller.core`).

discretised exactly (ZOH) at T_S with the command delay of the model: the command computed at
sample k acts over [t_{k+D}, t_{k+D+1}]. A steady-state Kalman gain comes from
`scipy.linalg.solve_discrete_are` once per design (model or T_sigma change), never per tick.
`estimate` returns q and dq predicted to the middle of the first hold interval of the command being
computed plus the current loop's equivalent lag T_i, i.e. the instant the command's force acts.
A force the controller knows but the linear model lacks (the permanent magnets' force beyond K_s q
when the controller compensates the nonlinear force law) enters the prediction as a known input,
so that the disturbance estimate d is the external force alone (gravity imbalance, workpiece,
cutting force).
"""

from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.linalg

import amb_kernel

__all__ = ["ChainModel", "DirectEstimator", "GapForce", "GapForceMap", "KalmanObserver",
           "ObserverHistory", "ObserverTuning", "chain_model", "discretise"]

N_DOF = 5


@dataclass(frozen=True)
class ChainModel:
    """Continuous linear model of the signal chain, x' = A x + B F_cmd, y = C x.

    Attributes
    ----------
    a, b, c : ndarray
        (n, n), (n, 5), (5, n).
    index : dict[str, slice]
        Blocks of the state: "q", "v", "f" (force produced by the coils), optionally "fdot",
        "y" (filtered position, absent without a sensor filter) and "d" (disturbance force).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    index: dict

    @property
    def n(self) -> int:
        return self.a.shape[0]


def chain_model(mass_matrix, stiffness_q, current_time_constant_q_s, sensor_filter_s,
                current_order: int = 2, disturbance: bool = True) -> ChainModel:
    """Build the linear chain model (see module docstring).

    Parameters
    ----------
    mass_matrix, stiffness_q : array_like (5, 5)
        M (32) and K_s (N/m, N m/rad).
    current_time_constant_q_s : array_like (5,)
        T_i per DOF (s). `current_order` 2 uses (9) with T_f = T_i / 2, 1 uses (10), 0 none.
    sensor_filter_s : float
        T_F (s); 0 means the position is measured unfiltered.
    disturbance : bool
        Append the constant disturbance force state d.
    """
    m = np.asarray(mass_matrix, dtype=float)
    k_s = np.asarray(stiffness_q, dtype=float)
    t_i = np.broadcast_to(np.asarray(current_time_constant_q_s, dtype=float), (N_DOF,))
    m_inv = np.linalg.inv(m)
    blocks = ["q", "v"]
    if current_order >= 1:
        blocks.append("f")
    if current_order == 2:
        blocks.append("fdot")
    if sensor_filter_s > 0.0:
        blocks.append("y")
    if disturbance:
        blocks.append("d")
    index = {name: slice(N_DOF * j, N_DOF * (j + 1)) for j, name in enumerate(blocks)}
    n = N_DOF * len(blocks)
    a = np.zeros((n, n))
    b = np.zeros((n, N_DOF))
    q, v = index["q"], index["v"]
    a[q, v] = np.eye(N_DOF)
    a[v, q] = m_inv @ k_s
    if current_order == 0:
        b[v] = m_inv
    else:
        f = index["f"]
        a[v, f] = m_inv
        if current_order == 1:  # (10)
            a[f, f] = -np.diag(1.0 / t_i)
            b[f] = np.diag(1.0 / t_i)
        else:  # (9): 2 T_f^2 f'' + 2 T_f f' + f = F_cmd, T_f = T_i / 2
            t_f = t_i / 2.0
            fd = index["fdot"]
            a[f, fd] = np.eye(N_DOF)
            a[fd, f] = -np.diag(1.0 / (2.0 * t_f**2))
            a[fd, fd] = -np.diag(1.0 / t_f)
            b[fd] = np.diag(1.0 / (2.0 * t_f**2))
    if disturbance:
        a[v, index["d"]] = m_inv
    c = np.zeros((N_DOF, n))
    if "y" in index:
        y = index["y"]
        a[y, q] = np.eye(N_DOF) / sensor_filter_s
        a[y, y] = -np.eye(N_DOF) / sensor_filter_s
        c[:, y] = np.eye(N_DOF)
    else:
        c[:, q] = np.eye(N_DOF)
    return ChainModel(a, b, c, index)


def discretise(a, b, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: (Ad, Bd) = expm([[A, B], [0, 0]] dt) blocks."""
    n, m = b.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a
    aug[:n, n:] = b
    phi = scipy.linalg.expm(aug * dt)
    return phi[:n, :n], phi[:n, n:]


@dataclass(frozen=True)
class ObserverTuning:
    """Noise model of the Kalman design, per DOF scaled with the DOF's mass or inertia.

    Attributes
    ----------
    disturbance_accel : float or sequence of 5 floats
        Random walk of the disturbance force divided by the mass, (m/s^2)/sqrt(s), one for all
        DOF or per DOF (dx, dy, dz, phi_x, phi_y).
    force_accel : float
        White force noise on the rigid body divided by the mass, (m/s^2) sqrt(s).
    min_noise_std_m : float
        Floor of the measurement noise standard deviation (m) for noise-free plants.
    horizon : str
        Prediction target: "force" (instant the command's force acts: start of its hold
        interval + T_S/2 + T_i), "command" (start of its hold interval) or "none" (filtered
        estimate at the sample instant).
    """

    disturbance_accel: float = 20.0
    force_accel: float = 0.0
    min_noise_std_m: float = 0.05e-6
    horizon: str = "force"
    #: `for_loop`: the random walk grows as (reference / T_sigma)^exponent below the reference,
    #: down to the floor (shorter T_sigma: no further growth; the full chain's stable range
    #: down to T_i + T_F + T_S needs that)
    disturbance_t_sigma_exponent: float = 4.0
    disturbance_t_sigma_ref_s: float = 5e-3
    disturbance_t_sigma_floor_s: float = 2.7e-3

    def for_loop(self, t_sigma_s, mode: str) -> ObserverTuning:
        """This tuning with the disturbance random walk per DOF for the loop it serves:
        disturbance_accel x max(1, T_ref / max(T_sigma, T_floor))^n in the cascade and decoupled
        modes (n = `disturbance_t_sigma_exponent`, T_ref 5 ms: unchanged at the paper's 5 ms and
        above; T_floor 2.7 ms: at most x 11.8), the plain
        disturbance_accel in the sliding mode. Measured (README, issue 12): at T_sigma (5, 5, 3,
        2.7, 2.7) ms the random walk (20, 20, 154, 235, 235) takes the tilts' sensitivity peak
        from 10.1-10.9 dB (fixed 20) to at most 8.3 dB (four seeds, both tables)."""
        base = np.broadcast_to(np.asarray(self.disturbance_accel, dtype=float), (N_DOF,))
        if mode != "sliding_mode" and self.disturbance_t_sigma_exponent:
            t = np.broadcast_to(np.asarray(t_sigma_s, dtype=float), (N_DOF,))
            ratio = np.maximum(1.0, self.disturbance_t_sigma_ref_s
                               / np.maximum(t, self.disturbance_t_sigma_floor_s))
            base = base * ratio**self.disturbance_t_sigma_exponent
        return dataclasses.replace(self, disturbance_accel=tuple(base.tolist()))


class _Design(NamedTuple):
    """The solved part of a `KalmanObserver` design (`KalmanObserver._solve`)."""

    model: object           # the model it was solved for (kept: the cache's key holds its id)
    gain: np.ndarray        # steady Kalman gain (n, 5)
    noise: tuple            # P, Q_d, R of the prediction, for the gains after a gap
    ad: np.ndarray
    bd: np.ndarray
    c: np.ndarray
    index: dict
    bd_known: np.ndarray
    out_x: np.ndarray
    out_u: np.ndarray
    n: int


#: Solved designs by (model, tuning, noise, T_S, current order), the newest `DESIGNS_KEPT`: a
#: switch between two loops (lift-off and landing at d = 1 take the paper's 5 ms, `ros2 param
#: set t_sigma` and back) solves each once, and `prepare` solves one outside the per-sample
#: path (7-11 ms a switch before, 14-22 samples of a realtime loop)
_DESIGNS: collections.OrderedDict = collections.OrderedDict()
DESIGNS_KEPT = 16


def store_design(key: tuple, design: _Design) -> _Design:
    """Keep `design` under `key` (`KalmanObserver.design_key`), the oldest beyond
    `DESIGNS_KEPT` dropped."""
    _DESIGNS[key] = design
    _DESIGNS.move_to_end(key)
    while len(_DESIGNS) > DESIGNS_KEPT:
        _DESIGNS.popitem(last=False)
    return design


def solve_design(model, tuning: ObserverTuning, noise_std_m, sample_time_s: float,
                 current_order: int) -> _Design:
    """The solved part of a `KalmanObserver` design (what `KalmanObserver.design` folds);
    a function of its arguments alone, so that another process can solve it
    (`amb_controller.design_solver`)."""
    t_s = sample_time_s
    t_i = np.asarray(model.current_time_constant_q_s, dtype=float)
    chain = chain_model(model.mass_matrix, model.stiffness_q, t_i, float(model.sensor_filter_s),
                        current_order=current_order)
    ad, bd = discretise(chain.a, chain.b, t_s)
    idx = chain.index
    n = chain.n
    scale_mass = np.abs(np.diag(np.asarray(model.mass_matrix, dtype=float)))
    # process noise: force noise on the body, random walk of the disturbance (per DOF ~ mass)
    q_c = np.zeros((n, n))
    w_f = (tuning.force_accel * scale_mass) ** 2
    w_d = (np.asarray(tuning.disturbance_accel, dtype=float) * scale_mass) ** 2
    d = idx["d"]
    q_c[d, d] = np.diag(w_d)
    # force noise enters like the disturbance (through M^-1), as white noise
    g_f = chain.a[:, d]  # (n, 5): M^-1 in the v rows
    q_c += g_f @ np.diag(w_f) @ g_f.T
    q_d = _discrete_noise(chain.a, q_c, t_s)
    noise = noise_std_m
    if noise is None:
        noise = _model_noise_std(model)
    noise = max(float(noise), tuning.min_noise_std_m)
    j_sb = getattr(model, "J_SB", None)
    if j_sb is not None:
        r = noise**2 * np.asarray(j_sb, dtype=float) @ np.asarray(j_sb, dtype=float).T
    else:
        r = noise**2 * np.eye(N_DOF)
    # state scaling keeps the Riccati equation well conditioned (m next to N)
    s = np.ones(n)
    unit = {"q": 1e-5, "v": 1e-3, "f": 1e3, "fdot": 1e6, "y": 1e-5, "d": 1e3}
    for name, sl in idx.items():
        s[sl] = unit[name] * (scale_mass / scale_mass[2] if name in ("f", "fdot", "d") else 1.0)
    s_y = 1e-5
    ad_s = ad / s[:, None] * s[None, :]
    c_s = chain.c * s[None, :] / s_y
    q_s = q_d / s[:, None] / s[None, :]
    r_s = r / s_y**2
    p = scipy.linalg.solve_discrete_are(ad_s.T, c_s.T, q_s, r_s)
    k_s = p @ c_s.T @ np.linalg.inv(c_s @ p @ c_s.T + r_s)
    gain = k_s * s[:, None] / s_y  # (n, 5): x_filt = x_pred + gain (y - C x_pred)
    # a known force enters like the disturbance (through M^-1), held over the sample
    bd_known = discretise(chain.a, chain.a[:, d], t_s)[1]
    # prediction beyond the start of the hold interval, with the last command held
    if tuning.horizon == "force":
        h = 0.5 * t_s + float(np.max(t_i)) * (current_order > 0)
    elif tuning.horizon in ("command", "none"):
        h = 0.0
    else:
        raise ValueError(f"horizon: expected force, command or none, got {tuning.horizon!r}")
    ad_h, bd_h = discretise(chain.a, chain.b, h) if h > 0 else (np.eye(n), np.zeros_like(bd))
    qv = np.r_[np.arange(n)[idx["q"]], np.arange(n)[idx["v"]]]
    # for the samples after a gap (`coast`): the prediction's covariance P, Q_d and R
    noise_model = (p * s[:, None] * s[None, :], q_d, r)
    return _Design(model, gain, noise_model, ad, bd, chain.c, idx, bd_known,
                   ad_h[qv], bd_h[qv], n)


class GapForce(NamedTuple):
    """A force (5,) known as a function of q through the magnetic gaps (the permanent magnets'
    force (8) at zero current, `laws.MagnetStiffness`):

        f(q) = force_matrix @ clip(gap_matrix @ q + gap_offset, gap_min, gap_max) ** -2
               + force_offset + linear @ q

    gap_matrix (g, 5), gap_offset, gap_min, gap_max (g,), force_matrix (5, g), force_offset
    (5,), linear (5, 5). The observer folds everything but the clip and the power into its
    per-sample matrices.
    """

    gap_matrix: np.ndarray
    gap_offset: np.ndarray
    gap_min: np.ndarray
    gap_max: np.ndarray
    force_matrix: np.ndarray
    force_offset: np.ndarray
    linear: np.ndarray

    def __call__(self, q) -> np.ndarray:
        gaps = np.minimum(np.maximum(self.gap_matrix @ q + self.gap_offset, self.gap_min),
                          self.gap_max)
        return self.force_matrix @ gaps**-2 + self.force_offset + self.linear @ q


class GapForceMap:
    """A `GapForce` without its linear part, from the unclipped gaps themselves:
    ``force_matrix @ clip(gaps, gap_min, gap_max) ** -2 + force_offset`` ((8) at zero current
    from the 20 gaps), one clip, one power and one product (the offset inside it).

    ``__call__(gaps)`` clips `gaps` in place; the arrays are the kernel's as well
    (`KalmanObserver.set_output_map`).
    """

    def __init__(self, force: GapForce) -> None:
        if np.any(force.linear):
            raise ValueError("GapForceMap: expected a GapForce without a linear part")
        n_g = len(force.gap_offset)
        self.gap_min = np.ascontiguousarray(np.broadcast_to(force.gap_min, (n_g,)), float)
        self.gap_max = np.ascontiguousarray(np.broadcast_to(force.gap_max, (n_g,)), float)
        # [force_matrix | force_offset] on [g^-2; 1]
        self.force_ext = np.ascontiguousarray(
            np.hstack([force.force_matrix, np.asarray(force.force_offset, float)[:, None]]))
        self.r_ext = np.ones(n_g + 1)
        self._r = self.r_ext[:-1]

    def __call__(self, gaps) -> np.ndarray:
        np.maximum(gaps, self.gap_min, out=gaps)
        np.minimum(gaps, self.gap_max, out=gaps)
        np.power(gaps, -2.0, out=self._r)
        return self.force_ext.dot(self.r_ext)


class KalmanObserver:
    """Steady-state Kalman filter of the chain with prediction; 5 DOF at once.

    Parameters
    ----------
    model : TableModel
        Uses `mass_matrix`, `stiffness_q`, `current_time_constant_q_s`, `sensor_filter_s`,
        `sample_time_s`, `command_delay_samples` and, if present, `J_SB` with the sensor noise.
    sample_time_s, delay_samples : optional overrides of the model's T_S and command delay.
    tuning : ObserverTuning
    noise_std_m : float, optional
        Standard deviation of one sensor signal (m); default the model's if it has one.

    Notes
    -----
    Per sample (command delay D >= 1, no known force or a `GapForce`) the filter, the known
    force's input, the D prediction steps and the output map are one affine map of the vector
    ``X = [x_pred, u_1 .. u_D, y, 1, g^-2]`` (u_1 the oldest command still to act, y the
    measurement, g^-2 the known force's squared reciprocal gaps), folded once per design into
    two matrices: ``M1 X`` gives the known force's gaps at the filtered pose and the
    disturbance estimate, ``M2 X`` (after the clip and the power) the next prediction and
    (q_hat, v_hat). Two matrix-vector products instead of about 15 small numpy calls; the same
    filter, rounding aside. Other cases (D = 0, a known force given as a plain function) run
    the step by step form. The folded step, with the output map's force if one is set, is one
    call of the C kernel where `amb_kernel` provides it (`kernel` says which runs).
    """

    def __init__(self, model, *, sample_time_s=None, delay_samples=None,
                 tuning: ObserverTuning | None = None, noise_std_m=None, current_order: int = 2):
        self.tuning = tuning or ObserverTuning()
        self.current_order = current_order
        self.sample_time_s = float(sample_time_s or model.sample_time_s)
        self.delay_samples = int(model.command_delay_samples if delay_samples is None
                                 else delay_samples)
        self._noise_std_m = noise_std_m
        self._known_force = None
        self._output_map = None
        self._output_force = None
        self._buffer = None
        self._kernel = amb_kernel.library()  # C or numpy for the folded step (amb_kernel)
        self._kernel_step = None
        #: `set_output_map`'s rows at the last `estimate` (None without a map)
        self.extra = None
        self.design(model)
        self.reset()

    # -- design (once per model change) ---------------------------------------------------------
    def design(self, model, build: bool = True) -> None:
        """(Re)compute the discrete model, the Kalman gain and the prediction matrices.

        The state estimate and the command history are kept, so a redesign is bumpless.  The
        solved part (the Riccati equation, 3-10 ms) comes from `_DESIGNS` where this model and
        tuning were solved before or `prepare`d. Without `build`, the per-sample matrices wait
        for the caller's next `set_known_force` or `set_output_map` (one folding a switch,
        about 0.3 ms each).
        """
        found = self._solved(model, self.tuning)
        self.gain, self._noise = found.gain, found.noise
        self._gap_gains = {0: found.gain}     # this observer's own (`gap_gain` fills it)
        self.ad, self.bd, self.c = found.ad, found.bd, found.c
        idx = self.index = found.index
        self._q, self._v, self._d = idx["q"], idx["v"], idx["d"]
        self._y = idx.get("y", idx["q"])
        self._bd_known, self._out_x, self._out_u = found.bd_known, found.out_x, found.out_u
        self.n = found.n
        if build:
            self._build_per_sample()

    def prepare(self, model, tuning: ObserverTuning) -> None:
        """Solve the design of (model, tuning) ahead, for a later `design` (this observer's
        state and design untouched): a switch of loop in the per-sample path then costs its
        folding, not the Riccati equation."""
        self._solved(model, tuning)

    def design_key(self, model, tuning: ObserverTuning) -> tuple:
        """What a solved design depends on (`_DESIGNS`' key; the model by identity)."""
        return (id(model), tuning, self._noise_std_m, self.sample_time_s, self.current_order)

    def design_arguments(self, model, tuning: ObserverTuning) -> tuple:
        """`solve_design`'s arguments for (model, tuning)."""
        return (model, tuning, self._noise_std_m, self.sample_time_s, self.current_order)

    def prepared(self, model, tuning: ObserverTuning) -> bool:
        """Whether the design of (model, tuning) is solved (`design` will not solve it)."""
        found = _DESIGNS.get(self.design_key(model, tuning))
        return found is not None and found.model is model

    def _solved(self, model, tuning: ObserverTuning) -> _Design:
        key = self.design_key(model, tuning)
        found = _DESIGNS.get(key)
        if found is not None and found.model is model:
            _DESIGNS.move_to_end(key)
            return found
        return store_design(key, self._solve(model, tuning))

    def _solve(self, model, tuning: ObserverTuning) -> _Design:
        return solve_design(model, tuning, self._noise_std_m, self.sample_time_s,
                            self.current_order)

    def gap_gain(self, missed: int) -> np.ndarray:
        """The Kalman gain (n, 5) for the sample after `missed` samples without a measurement:
        the prediction's covariance grows from the steady state's P over them without an
        update, P_m = A P_(m-1) A^T + Q_d, and K_m = P_m C^T (C P_m C^T + R)^-1 (K_0 the
        steady gain). Computed once per design and gap length."""
        missed = int(missed)
        gain = self._gap_gains.get(missed)
        if gain is None:
            p, q_d, r = self._noise
            for _ in range(missed):
                p = self.ad @ p @ self.ad.T + q_d
            gain = self._gap_gains[missed] = p @ self.c.T @ np.linalg.inv(
                self.c @ p @ self.c.T + r)
        return gain

    def _build_per_sample(self) -> None:
        """The state vector X and, where they apply, the folded per-sample matrices M1, M2
        (class notes). Keeps the state and the commands in X."""
        n, n_u = self.n, max(self.delay_samples, 1)
        known = self._known_force if isinstance(self._known_force, GapForce) else None
        n_g = 0 if known is None else known.gap_matrix.shape[0]
        i_u, i_y = n, n + N_DOF * n_u
        i_1 = i_y + N_DOF
        i_g = i_1 + 1
        size = i_g + n_g
        old = self._buffer
        self._kernel_step = None
        x = np.zeros(size)
        if old is not None and old.size >= i_g:
            x[:i_g] = old[:i_g]
        x[i_1] = 1.0
        self._buffer = x
        self._x_pred = x[:n]
        self._cmd_views = [x[i_u + N_DOF * j:i_u + N_DOF * (j + 1)] for j in range(n_u)]
        self._cmd_block = x[i_u:i_y]
        self._y_view = x[i_y:i_1]
        self._fast = self.delay_samples >= 1 and (self._known_force is None or known is not None)
        if not self._fast:
            return
        eye = np.eye(size)
        sel_p, sel_y, sel_g, one = eye[:n], eye[i_y:i_1], eye[i_g:], eye[i_1]
        sel_u = [eye[i_u + N_DOF * j:i_u + N_DOF * (j + 1)] for j in range(n_u)]
        x_f = sel_p + self.gain @ (sel_y - self.c @ sel_p)      # filtered state
        rows = [x_f[self._d]]                                    # disturbance estimate
        known_in = 0.0
        if known is not None:
            q_k = x_f[self._q] + (0.5 * self.sample_time_s) * x_f[self._v]
            rows.insert(0, known.gap_matrix @ q_k + np.outer(known.gap_offset, one))
            known_in = self._bd_known @ (known.force_matrix @ sel_g
                                         + np.outer(known.force_offset, one) + known.linear @ q_k)
        x_next = self.ad @ x_f + self.bd @ sel_u[0] + known_in  # prediction to the next sample
        x_end = x_next
        for u in sel_u[1:]:
            x_end = self.ad @ x_end + self.bd @ u + known_in
        out = self._out_x @ x_end + self._out_u @ sel_u[-1]
        rows2 = [x_next, out]
        if self._output_map is not None:
            matrix, offset = self._output_map
            rows2.append(matrix @ out + np.outer(offset, one))
        self._m1 = np.ascontiguousarray(np.vstack(rows))
        self._m2 = np.ascontiguousarray(np.vstack(rows2))
        self._n_g = n_g
        self._g_view = x[i_g:]
        self._gap_limits = None if known is None else (known.gap_min, known.gap_max)
        self._kernel_step = None if self._kernel is None else self._bind_kernel(n_g, i_g)

    def _bind_kernel(self, n_g: int, i_g: int):
        """The C kernel's `estimate` on this design's M1, M2 and X (amb_kernel); the same
        products, clip and power as the numpy lines of `estimate`."""
        m1t, m2t = amb_kernel.column_major(self._m1), amb_kernel.column_major(self._m2)
        self._h1 = np.zeros(self._m1.shape[0])
        self._h2 = np.zeros(self._m2.shape[0])
        if n_g:
            gap_min = np.ascontiguousarray(np.broadcast_to(self._gap_limits[0], (n_g,)), float)
            gap_max = np.ascontiguousarray(np.broadcast_to(self._gap_limits[1], (n_g,)), float)
        else:
            gap_min = gap_max = np.zeros(1)
        force = self._output_force
        if force is not None:    # the force of the output map's gaps (`set_output_map`)
            f_t, r_ext = amb_kernel.column_major(force.force_ext), force.r_ext.copy()
            o_min, o_max = force.gap_min, force.gap_max
            n_o, rows_f = len(o_min), force.force_ext.shape[0]
        else:
            f_t = r_ext = o_min = o_max = np.zeros(1)
            n_o = rows_f = 0
        self._extra = np.zeros(rows_f)
        return self._kernel.bind(
            "amb_observer_estimate", m1t=m1t, m2t=m2t, x=self._buffer, h1=self._h1,
            h2=self._h2, gap_min=gap_min, gap_max=gap_max, ft=f_t, r_ext=r_ext, out_min=o_min,
            out_max=o_max, extra=self._extra, size=self._buffer.size, rows1=self._m1.shape[0], rows2=self._m2.shape[0],
            n_g=n_g, i_g=i_g, n=self.n, n_o=n_o, i_o=self.n + 2 * N_DOF, rows_f=rows_f)

    def settling_samples(self, tolerance: float = 1e-3, limit: int = 400) -> int:
        """Samples after which two runs of this filter on the same measurements and commands,
        started from different states, differ by at most `tolerance` of the initial
        difference: the predicted state's error follows x_(k+1) = Ad (I - K C) x_k, so
        ceil(ln(tolerance) / ln(rho)), rho its spectral radius (at most `limit`).

        A state recorded under another design has become this design's own after that many
        samples (`replay`; RTP1: 32 samples, 16 ms, with the fixed disturbance random walk of
        20; 30 with the 154 / 235 of `MARGIN_T_SIGMA_S`)."""
        rho = float(np.max(np.abs(np.linalg.eigvals(self.ad - self.ad @ self.gain @ self.c))))
        if not rho < 1.0:
            return int(limit)
        if rho <= 0.0:
            return 1
        return int(min(limit, max(1, math.ceil(math.log(tolerance) / math.log(rho)))))

    @property
    def replayable(self) -> bool:
        """True where the per-sample vector holds the measurement (the folded step, delay
        D >= 1): what `ObserverHistory` records and `replay` runs again."""
        return self._fast

    def replay(self, history: ObserverHistory, samples: int | None = None) -> int:
        """Continue from the state `history` recorded `samples` samples ago (default
        `settling_samples`, at most what it holds) and run this design over the measurements
        and commands since: the state this design would have now, had it run all along (to
        `settling_samples`' tolerance of the difference to the recorded one). The same chain
        and command delay as the recorded observer. Returns the samples run."""
        rows = history.rows_since(self.settling_samples() if samples is None else samples)
        if rows is None:
            return 0
        n, i_y = self.n, self.n + N_DOF * len(self._cmd_views)
        if rows.shape[1] != i_y + N_DOF:
            raise ValueError("replay: a different chain model or command delay")
        self._x_pred[:] = rows[0, :n]
        self._cmd_block[:] = rows[0, n:i_y]
        for row in rows[1:]:
            self.estimate(row[i_y:])
            self.commit(row[i_y - N_DOF:i_y])
        return len(rows) - 1

    @property
    def kernel(self) -> str:
        """"c" where `estimate` runs in the C kernel (amb_kernel), else "numpy"."""
        return "numpy" if self._kernel_step is None or not self._fast else "c"

    @property
    def x_pred(self) -> np.ndarray:
        """The predicted state at the next sample (copy)."""
        return self._x_pred.copy()

    @x_pred.setter
    def x_pred(self, value) -> None:
        self._x_pred[:] = value

    # -- run time --------------------------------------------------------------------------------
    def reset(self, q=None, f_hold_q=None, disturbance_q=None) -> None:
        """Rest at q (default 0) with the coils producing f_hold_q (default 0) against a
        disturbance -f_hold_q (equilibrium), or against `disturbance_q` if given (at q != 0 the
        permanent magnets' force change takes part in the balance)."""
        x = np.zeros(self.n)
        if q is not None:
            x[self.index["q"]] = q
            if "y" in self.index:
                x[self.index["y"]] = q
        f_hold = np.zeros(N_DOF) if f_hold_q is None else np.asarray(f_hold_q, dtype=float)
        d_hold = -f_hold if disturbance_q is None else np.asarray(disturbance_q, dtype=float)
        x[self.index["f"]] = f_hold
        x[self.index["d"]] = d_hold
        self._x_pred[:] = x
        for view in self._cmd_views:
            view[:] = f_hold
        self._x_filt, self._kf = x.copy(), 0.0
        self.disturbance = d_hold.copy()
        self.missed = 0          # samples `coast`ed over since the last `estimate`

    def set_output_map(self, matrix, offset, force: GapForceMap | None = None) -> None:
        """Also give ``matrix @ [q_hat, v_hat] + offset`` at every `estimate` (as `extra`),
        folded into the per-sample matrices: e.g. the magnetic gaps at q_hat for the law's
        stiffness feed-forward, at no extra numpy call. None: no extra rows. With `force`,
        `extra` is ``force(gaps)`` of those rows (the law's f_s(q_hat) from the gaps at q_hat,
        `laws.MagnetStiffness.gap_map`), in the same step (and the same C call)."""
        self._output_map = (None if matrix is None else
                            (np.asarray(matrix, dtype=float), np.asarray(offset, dtype=float)))
        self._output_force = None if matrix is None else force
        self._build_per_sample()

    def set_known_force(self, known_force, build: bool = True) -> None:
        """Force outside the linear model that the body feels and the controller knows, as a
        function of q (5,) -> (5,) (the permanent magnets' force beyond K_s q), or None. A
        `GapForce` is folded into the per-sample matrices (without `build`: at the caller's
        next `set_output_map`); any other function is called."""
        self._known_force = known_force
        if build:
            self._build_per_sample()

    def coast(self, samples: int = 1) -> None:
        """`samples` samples that did not come (a gap in the sequence: the host skipped to a
        newer one): predict over them without a measurement, the newest command held as the
        amplifiers hold their last reference, x_pred <- A x_pred + B u_1 (+ the known force
        at the predicted pose), the commands moving on. The next `estimate` filters with the
        gap's gain (`gap_gain`): after the gap the prediction is less certain than the
        steady gain assumes, and the steady gain would carry its error (the velocity's
        above all) into the samples after."""
        x, cmds = self._x_pred, self._cmd_views
        for _ in range(int(samples)):
            x[:] = self.ad @ x + self.bd @ cmds[0] + self._known_input(x)
            if len(cmds) > 1:
                self._cmd_block[:-N_DOF] = self._cmd_block[N_DOF:]
            self.missed += 1

    def estimate(self, q_meas) -> tuple[np.ndarray, np.ndarray]:
        """Filter the measurement of this sample and predict (q, dq) to the instant the command
        computed now acts. Call `commit` with that command afterwards."""
        if not self._fast or self.missed:
            missed, self.missed = self.missed, 0
            if self._fast:
                self._y_view[:] = q_meas     # the measurement in X, as `ObserverHistory` reads
            return self._estimate_stepwise(np.asarray(q_meas, dtype=float),
                                           self.gap_gain(missed))
        x = self._buffer
        self._y_view[:] = q_meas
        n_g, n = self._n_g, self.n
        force = self._output_force
        if self._kernel_step is not None:   # the numpy lines below in C (amb_kernel)
            self._kernel_step()
            h1, h2 = self._h1.copy(), self._h2.copy()   # fresh: the views handed out stay valid
            extra = None if force is None else self._extra.copy()
        else:
            h1 = self._m1.dot(x)            # fresh arrays: the views handed out stay valid
            if n_g:  # the known force's gaps at the filtered pose, clipped, as g^-2 into X
                gaps = h1[:n_g]
                np.maximum(gaps, self._gap_limits[0], out=gaps)
                np.minimum(gaps, self._gap_limits[1], out=gaps)
                np.power(gaps, -2.0, out=self._g_view)
            h2 = self._m2.dot(x)
            self._x_pred[:] = h2[:n]
            # the output map's gaps to their force (the law's f_s(q_hat))
            extra = None if force is None else force(h2[n + 2 * N_DOF:])
        self.disturbance = h1[n_g:]
        self.extra = (None if self._output_map is None else
                      h2[n + 2 * N_DOF:] if force is None else extra)
        return h2[n:n + N_DOF], h2[n + N_DOF:n + 2 * N_DOF]

    def _known_input(self, x):
        """The known force's input over one sample, held at its value at the pose of state x
        half a sample on (0.0 without a known force)."""
        if not self._known_force:
            return 0.0
        return self._bd_known @ self._known_force(x[self._q] + (0.5 * self.sample_time_s)
                                                  * x[self._v])

    def _estimate_stepwise(self, q_meas, gain) -> tuple[np.ndarray, np.ndarray]:
        x_pred = self._x_pred
        x = x_pred + gain @ (q_meas - x_pred[self._y])  # C selects y (or q)
        self.disturbance = x[self._d]
        cmds = self._cmd_views
        kf = self._known_input(x)   # held at its value at the filtered pose
        if self.delay_samples == 0:
            self._x_filt, self._kf = x, kf  # propagated in commit with the command
        else:
            x = self.ad @ x + self.bd @ cmds[0] + kf
            self._x_pred[:] = x
            for u in cmds[1:]:
                x = self.ad @ x + self.bd @ u + kf
        out = self._out_x @ x + self._out_u @ cmds[-1]
        if self._output_map is not None:
            self.extra = self._output_map[0] @ out + self._output_map[1]
            if self._output_force is not None:   # the gaps to their force, as in `estimate`
                self.extra = self._output_force(self.extra)
        return out[:N_DOF], out[N_DOF:]

    def commit(self, f_cmd) -> None:
        """Record the command computed from this sample (the force the controller sent)."""
        if self.delay_samples == 0:
            f_cmd = np.array(f_cmd, dtype=float)
            self._x_pred[:] = self.ad @ self._x_filt + self.bd @ f_cmd + self._kf
        elif len(self._cmd_views) > 1:
            self._cmd_block[:-N_DOF] = self._cmd_block[N_DOF:]
        self._cmd_views[-1][:] = f_cmd


class ObserverHistory:
    """The last `size` samples of a `KalmanObserver` (its `replayable` per-sample vector after
    each sample: the prediction for the next, the commands still to act and the measurement),
    for `KalmanObserver.replay`. `record` after every sample (`Controller.update`), `clear`
    where the observer's state was set anew."""

    __slots__ = ("count", "index", "observer", "rows", "size", "width")

    def __init__(self, observer: KalmanObserver, size: int):
        self.observer = observer
        self.size = int(size)
        self.width = observer.n + N_DOF * (len(observer._cmd_views) + 1)
        self.rows = np.zeros((self.size, self.width))
        self.index = 0
        self.count = 0

    def record(self) -> None:
        """The observer's state, commands and measurement after this sample."""
        i = self.index
        self.rows[i] = self.observer._buffer[:self.width]
        self.index = i + 1 if i + 1 < self.size else 0
        self.count += 1

    def clear(self) -> None:
        self.count = 0

    def rows_since(self, samples: int):
        """The rows of the last `samples` samples with the one before them (oldest first;
        fewer where fewer were recorded), or None with fewer than two."""
        take = min(int(samples) + 1, self.count, self.size)
        if take < 2:
            return None
        order = (np.arange(self.index - take, self.index)) % self.size
        return self.rows[order]


class DirectEstimator:
    """Measured q and a backward-difference velocity (for plants without small time constants)."""

    def __init__(self, model=None, *, sample_time_s=None):
        self.sample_time_s = float(sample_time_s or model.sample_time_s)
        self.reset()

    def design(self, model) -> None:
        """Nothing to design; kept for the common interface."""

    def set_known_force(self, known_force, build: bool = True) -> None:
        """Not used by a direct estimate."""

    def reset(self, q=None, f_hold_q=None, disturbance_q=None) -> None:
        self._q_prev = None if q is None else np.array(q, dtype=float)
        self._periods = 1          # sample periods since `_q_prev`
        self.disturbance = np.zeros(N_DOF)

    def estimate(self, q_meas) -> tuple[np.ndarray, np.ndarray]:
        q = np.array(q_meas, dtype=float)
        dq = (np.zeros(N_DOF) if self._q_prev is None
              else (q - self._q_prev) / (self._periods * self.sample_time_s))
        self._q_prev, self._periods = q, 1
        return q, dq

    def coast(self, samples: int = 1) -> None:
        """`samples` samples that did not come: the next difference spans them too."""
        self._periods += int(samples)

    def commit(self, f_cmd) -> None:
        """Nothing to record."""


def _discrete_noise(a, q_c, dt: float) -> np.ndarray:
    """Van Loan: covariance of the integrated continuous white noise over one sample."""
    n = a.shape[0]
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -a
    m[:n, n:] = q_c
    m[n:, n:] = a.T
    phi = scipy.linalg.expm(m * dt)
    phi22 = phi[n:, n:]
    q_d = phi22.T @ phi[:n, n:]
    return 0.5 * (q_d + q_d.T)


def _model_noise_std(model) -> float:
    for name in ("sensor_noise_std_m", "noise_std_m"):
        value = getattr(model, name, None)
        if value is not None:
            return float(np.max(np.atleast_1d(value)))
    return 0.2e-6
