"""The 5-DOF position controller: estimator + law + limits, with bumpless switching.

Per sample (`update`): limit and prefilter the position reference, estimate (q, dq) at the
instant the command acts, compute the law's generalised force F_q, limit it, integrate the error
(held while an output or the velocity setpoint is saturated in the error's direction: anti-windup),
and record the command for the estimator.

`apply(settings)` and `set_model(model)` switch mode, T_sigma, estimator or the mass matrix while
levitating: the outgoing output is affine in the integrator z, so the incoming law's z is solved
such that both give the same output (bumpless) for the running means (time constant
`HANDOVER_AVERAGE_S`) of the law inputs (e, q_hat, v_hat, v_ref, f_ref), not for the last sample
alone: the velocity estimate is noisy at the mm/s level, and one sample's noise, weighted by the
difference of the two laws' velocity gains, would be frozen into the incoming integrator as a
lasting velocity-setpoint offset (tens of micrometres of drift after a T_sigma change). For the
sign law, whose output is not affine, the running mean of its output is matched instead.

The observer's disturbance state follows the loop (`ObserverTuning.for_loop`). Where the new
settings' observer has the faster disturbance state (a lower T_sigma, the sliding mode back to
the cascade) it is redesigned and continues from the running estimate: it forgets that start
within a few milliseconds. The other way round (the cascade at `MARGIN_T_SIGMA_S` into the
sliding mode, or to a longer T_sigma) the running estimate carries the fast state's noise, which
a quiet design started from it keeps for its own settling time, and the sliding mode feeds the
disturbance estimate forward: the table was kicked (RTP1, seeds 0-5, cascade -> sliding mode:
up to 33.8 urad on a tilt against a noise floor of 3.6). There the redesigned observer replays
the last `KalmanObserver.settling_samples` (32 on RTP1, 16 ms) of the measurements and commands
from the state recorded before them (`ObserverHistory`, kept while such a switch is possible:
a random walk above the fixed one on some DOF) and so continues from the state it would have
had, had it run all along; then the law is handed over as above, in the same sample
(cascade -> sliding mode at the margin tuning, the same seeds: at most 4.0 against 3.6).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

import amb_kernel

from .laws import CascadeLaw, MagnetStiffness, SlidingModeLaw, force_lag_q
from .observer import DirectEstimator, KalmanObserver, ObserverHistory, ObserverTuning
from .parameters import N_DOF, ControllerSettings

__all__ = ["HANDOVER_AVERAGE_S", "HANDOVER_REPLAY_SAMPLES", "Controller", "ControllerState"]

_ZEROS = np.zeros(N_DOF)
_ZEROS.flags.writeable = False
_ZERO_LIST = [0.0] * N_DOF


def _floats(values) -> list:
    """5 floats of an array or sequence (a list of Python floats)."""
    if type(values) is np.ndarray and values.dtype == np.float64 and values.shape == (N_DOF,):
        return values.tolist()
    return np.broadcast_to(np.asarray(values, dtype=float), (N_DOF,)).tolist()


#: Time constant (s) of the running means the bumpless handover matches on.
HANDOVER_AVERAGE_S = 20e-3
#: A new model's mass matrix reaches the cascade in this many steps, this many samples apart
#: (16 ms; `set_model`). A 900 kg workpiece taken 0.5-0.54 s after ready at 6 instants x
#: seeds 0-5, default tuning, RTP1: the growth of the largest |translation| over 0.2 s at most
#: 1.57 um, median 0.37 (in one step: 2.53, median 0.73; the paper's 5 ms ramped: 0.62).
MODEL_RAMP_STEPS, MODEL_RAMP_SPACING = 8, 4
#: Samples of the observer's history kept for the handover to a quieter disturbance state
#: (module docstring; it replays `KalmanObserver.settling_samples` of them, 32 on RTP1).
HANDOVER_REPLAY_SAMPLES = 128
#: f_s kept per (model, compensation): the running one, one announced ahead, one going back
_STIFFNESSES_KEPT = 4


class ControllerState(NamedTuple):
    """What the controller did in its last `update` (arrays (5,) in q / F_q units).

    reference: position reference after limit and prefilter; feedback: q estimate; error:
    reference - feedback; output: F_q sent; velocity_estimate: dq estimate; saturated: output at
    its limit (bool); integrator: z; switching: sliding-mode s (zeros in the cascade modes).
    """

    reference: np.ndarray
    feedback: np.ndarray
    error: np.ndarray
    output: np.ndarray
    velocity_estimate: np.ndarray
    saturated: np.ndarray
    integrator: np.ndarray
    switching: np.ndarray


class _KernelUpdate:
    """`Controller.update` as one call of the C kernel (`amb_controller_update`, kernel.c) on
    the controller's law and its observer's folded step `step` (the observer's buffers): the
    inputs (5, 5) [q_meas, q_ref, limit, v_ref, f_ref] in, the state (qf, z, means) held here
    while the controller runs in C, the outputs and what `last` reads."""

    def __init__(self, controller: Controller, step):
        law, observer = controller._law, controller._estimator
        self.step = step
        self.inputs = np.zeros((5, N_DOF))
        self.qf, self.z, self.z_used = np.zeros(N_DOF), np.zeros(N_DOF), np.zeros(N_DOF)
        self.means = np.zeros(7 * N_DOF)
        self.out, self.e, self.s = np.zeros(N_DOF), np.zeros(N_DOF), np.zeros(N_DOF)
        self.saturated = np.zeros(N_DOF, bool)
        code, self.constants, self.vgt, self.lrt, self.lvt, lag = self._law_arrays(controller,
                                                                                   law)
        dkbt = amb_kernel.column_major(law.stiffness.bias_stiffness_q)
        tsig = np.ascontiguousarray(np.broadcast_to(np.asarray(law.t_sigma_s, dtype=float),
                                                    (N_DOF,)))
        #: w_prev (5) and whether it is held (the law's `_w_prev` while the kernel runs)
        self.w_prev = np.zeros(N_DOF + 1)
        self.law, self._code = law, code
        h1, h2, x, n = observer._h1, observer._h2, observer._buffer, observer.n
        n_u = len(observer._cmd_views)
        f_s = observer._extra if observer._output_force is not None else h2[n + 2 * N_DOF:]
        #: (q_hat, v_hat) of the last call: views of the observer's output
        self.q_hat, self.v_hat = h2[n:n + N_DOF], h2[n + N_DOF:n + 2 * N_DOF]
        self.call = observer._kernel.bind(
            "amb_controller_update", obs=step, y=x[n + N_DOF * n_u:], cmd=x[n:],
            inputs=self.inputs, c=self.constants, vgt=self.vgt, dkbt=dkbt, q_hat=self.q_hat,
            v_hat=self.v_hat, f_s=f_s, d_hat=h1[observer._n_g:], qf=self.qf, z=self.z,
            z_used=self.z_used, means=self.means, out=self.out, e=self.e, s=self.s,
            saturated=self.saturated, t_s=controller.sample_time_s, lrt=self.lrt,
            lvt=self.lvt, tsig=tsig, wp=self.w_prev, lag=int(lag),
            mean_keep=controller._average_keep, mean_new=controller._average_alpha, n_u=n_u,
            law=code, ff=int(controller._disturbance_feedforward),
            bias=int(controller._bias_correction))

    @staticmethod
    def _law_arrays(controller: Controller, law) -> tuple:
        """What the kernel takes of `law`: (its code, the constants (12, 5) [prefilter alpha,
        force limit, the law's gains], Mc / T_sigma, the lag matching's two gains, both
        column-major, whether lag matched)."""
        zeros = np.zeros(N_DOF)
        if isinstance(law, SlidingModeLaw):
            code = 3 if law.law == "sign" else 2
            gains = (zeros, zeros, zeros, zeros, law.mass_q, law.k_e, law.k_z, law.u_max,
                     law._m_d, law.layer)
            velocity_gain = np.zeros((N_DOF, N_DOF))
        else:
            code = 0 if law._diagonal else 1
            gains = (law.p_q, law.i_q, law.velocity_limit, np.diag(law.velocity_gain),
                     zeros, zeros, zeros, zeros, zeros, zeros)
            velocity_gain = law.velocity_gain
        constants = np.ascontiguousarray(np.concatenate(
            [np.broadcast_to(np.asarray(v, dtype=float), (N_DOF,))
             for v in (controller._prefilter_alpha, controller._force_limit, *gains)]))
        # the decoupled law's lag matching (laws.CascadeLaw): its gains, T_sigma and w_prev
        lag = bool(getattr(law, "lag_matched", False))
        zero_matrix = np.zeros((N_DOF, N_DOF))
        return (code, constants, amb_kernel.column_major(velocity_gain),
                amb_kernel.column_major(law.lag_rate_gain if lag else zero_matrix),
                amb_kernel.column_major(law.lag_velocity_gain if lag else zero_matrix), lag)

    def retarget(self, controller: Controller, law) -> bool:
        """Bind `law`, a cascade of the bound one's kind with another mass matrix (the ramp of
        `Controller.set_model`), by writing its gains into the bound arrays (a binding anew
        costs 0.5-0.8 ms here, a period and more); False where its kind differs."""
        code, constants, vgt, lrt, lvt, lag = self._law_arrays(controller, law)
        if code != self._code or lag != bool(getattr(self.law, "lag_matched", False)) or \
                not np.array_equal(law.t_sigma_s, self.law.t_sigma_s):
            return False
        self.constants[:], self.vgt[:], self.lrt[:], self.lvt[:] = constants, vgt, lrt, lvt
        self.law = law
        return True


class Controller:
    """Position controller of the five DOF (DESIGN.md `amb_controller`).

    Parameters
    ----------
    model : TableModel
        Nominal model: mass matrix, K_s, force limits, clearances, time constants.
    settings : ControllerSettings, optional
        Validated against `model` (raises `ControllerParameterError`).
    sample_time_s : float, optional
        Override of the model's T_S (for studies of the discretisation only).
    observer_tuning : ObserverTuning, optional
    """

    def __init__(self, model, settings: ControllerSettings | None = None, *,
                 sample_time_s: float | None = None, observer_tuning: ObserverTuning | None = None):
        settings = (settings or ControllerSettings()).validated(model)
        self.model = model
        self.settings = settings
        self.sample_time_s = float(sample_time_s or model.sample_time_s)
        self.observer_tuning = observer_tuning or ObserverTuning()
        self._estimator = self._make_estimator(model, settings)
        self._kernel = None            # `_KernelUpdate` of this law and observer design, or None
        self._in_kernel = False        # the state (q_filtered, z, means) lives in its buffers
        self._history = None           # `ObserverHistory` for the handover, or None
        self._mass_ramp: list = []     # the law's mass matrices still to come (`set_model`)
        self._ramp_countdown = 0
        #: (id(model), kind) -> (model, MagnetStiffness), built ahead by `prepare_model`
        self._stiffnesses: dict = {}
        self._configure(model, settings)
        self._keep_history()
        self.reset()

    # -- construction ---------------------------------------------------------------------------
    def _tuning_for(self, settings) -> ObserverTuning:
        """The observer's tuning for the loop of `settings` (the disturbance random walk per DOF
        follows T_sigma in the cascade modes, `ObserverTuning.for_loop`)."""
        return self.observer_tuning.for_loop(settings.t_sigma, settings.mode)

    def _make_estimator(self, model, settings):
        if settings.estimator == "observer":
            return KalmanObserver(model, sample_time_s=self.sample_time_s,
                                  tuning=self._tuning_for(settings))
        return DirectEstimator(model, sample_time_s=self.sample_time_s)

    def _configure(self, model, settings, mass_matrix=None) -> None:
        """Law, limits and prefilter coefficient for (model, settings); no state touched. A
        cascade's `mass_matrix`, if given, instead of the model's (the ramp of `set_model`)."""
        self._leave_kernel()           # bound again at the next update, to this law
        t = settings.t_sigma
        stiffness = self._stiffness(model, settings.stiffness_compensation)
        # the law's f_s(q_hat) from the observer's output: from the gaps at q_hat (the clip,
        # the power and one product in the observer's step) or K_s q_hat itself
        self._f_s_from_observer = isinstance(self._estimator, KalmanObserver)
        # f_s(q) - K_s q: None for the linear kind, else folded into the observer's matrices
        # (with the output map below, in one folding)
        self._estimator.set_known_force(stiffness.known_force(),
                                        build=not self._f_s_from_observer)
        if self._f_s_from_observer:
            rest = np.zeros((N_DOF, N_DOF))
            if stiffness.gap_force is not None:
                g = stiffness.gap_force
                self._estimator.set_output_map(
                    np.hstack([g.gap_matrix, np.zeros((len(g.gap_offset), N_DOF))]),
                    g.gap_offset, force=stiffness.gap_map)
            else:
                self._estimator.set_output_map(np.hstack([stiffness.stiffness_q, rest]),
                                               np.zeros(N_DOF))
        # sliding mode: the disturbance estimate joins the equivalent control (28)
        self._disturbance_feedforward = (settings.mode == "sliding_mode"
                                         and settings.sliding_disturbance_feedforward)
        if settings.mode == "sliding_mode":
            m_q = np.diag(np.asarray(model.mass_matrix_diagonal, dtype=float))
            u_max = settings.sliding_u_max_fraction * settings.force_limit_fraction * np.asarray(
                model.force_limit_q, dtype=float)
            self._law = SlidingModeLaw(m_q, stiffness, t, u_max,
                                       layer_gain=settings.sliding_layer_gain,
                                       d_per_s=settings.sliding_d_per_s, law=settings.sliding_law)
        else:
            mass = self._law_mass(model, settings) if mass_matrix is None else mass_matrix
            # lag matching of the decoupled law where the observer predicts to the force's
            # instant over the model's current loops (laws.CascadeLaw)
            lag = (force_lag_q(model) if settings.mode == "decoupled"
                   and isinstance(self._estimator, KalmanObserver)
                   and self._estimator.tuning.horizon == "force" else None)
            self._law = CascadeLaw(mass, stiffness, t, settings.velocity_limit,
                                   force_lag_q=lag, sample_time_s=self.sample_time_s)
        self._force_limit = settings.force_limit_fraction * np.asarray(model.force_limit_q,
                                                                       dtype=float)
        self._position_limit = settings.position_limit_fraction * np.asarray(model.clearance_q_m,
                                                                             dtype=float)
        # reference prefilter 1/(1 + 4 T_sigma s), exact discretisation (21)
        self._prefilter_alpha = (1.0 - np.exp(-self.sample_time_s / (4.0 * t))
                                 if settings.reference_prefilter else np.ones(N_DOF))
        self._sliding = isinstance(self._law, SlidingModeLaw)
        self._bias_correction = (isinstance(self._estimator, KalmanObserver)
                                 and bool(np.any(stiffness.bias_stiffness_q)))
        # running means m_k = (1 - a) m_(k-1) + a x_k of the handover (HANDOVER_AVERAGE_S)
        self._average_alpha = float(1.0 - np.exp(-self.sample_time_s / HANDOVER_AVERAGE_S))
        self._average_keep = 1.0 - self._average_alpha
        # per-sample constants as floats (lists of the 5 DOF): `update` does its 5-vector
        # arithmetic on floats, where numpy's call overhead would dominate
        self._alpha_list = np.broadcast_to(self._prefilter_alpha, (N_DOF,)).tolist()
        self._position_limit_list = self._position_limit.tolist()
        self._force_limit_list = self._force_limit.tolist()

    def _stiffness(self, model, kind: str) -> MagnetStiffness:
        """f_s of `model` (0.1-0.3 ms to build here), kept for the newest few (a model given is
        built ahead by `prepare_model`, not in the switching sample)."""
        key = (id(model), kind)
        found = self._stiffnesses.get(key)
        if found is None or found[0] is not model:
            found = self._stiffnesses[key] = (model, MagnetStiffness(model, kind))
            while len(self._stiffnesses) > _STIFFNESSES_KEPT:
                del self._stiffnesses[next(iter(self._stiffnesses))]
        return found[1]

    # -- run time -------------------------------------------------------------------------------
    def reset(self, f_hold_q=None, q=None) -> None:
        """Forget all states. With `f_hold_q` (5,), start in equilibrium at rest at q (default 0):
        the integrators are set so that the output is f_hold_q at zero error, and the observer
        knows that force is holding the table."""
        self._in_kernel = False
        self._mass_ramp = []
        zeros = np.zeros(N_DOF)
        f_hold = zeros.copy() if f_hold_q is None else np.array(f_hold_q, dtype=float)
        q0 = zeros.copy() if q is None else np.array(q, dtype=float)
        # at rest at q0 the coils' f_hold, the permanent magnets' force change f_s(q0) that the
        # law compensates and the disturbance balance: d = -(f_hold + f_s(q0)) (-f_hold at q0 = 0;
        # a lift-off starts on the safety bearings, where f_s is ~11 kN on RTP1)
        d_hold = -(f_hold + self._law.stiffness(q0))
        self._estimator.reset(q0, f_hold, disturbance_q=d_hold)
        if isinstance(self._law, CascadeLaw):
            self._law.reset_rate()
        if self._history is not None:
            self._history.clear()
        self._q_filtered = q0.tolist()
        # the observer starts with the disturbance d_hold; the sliding mode's feed-forward of
        # it then already makes f_hold, and its integrator holds nothing
        f_law = -d_hold if (self._disturbance_feedforward
                            and isinstance(self._estimator, KalmanObserver)) else zeros
        z = self._law.integrator_for(f_hold, zeros, q0, zeros, zeros, f_law)
        self._z = z.tolist()
        # running means of (e, q_hat, v_hat, v_ref, f_ref, output, d_hat) for the handover,
        # one flat list of 7 x 5 floats
        self._means = np.concatenate([zeros, q0, zeros, zeros, zeros, f_hold, d_hold]).tolist()
        self._last = ControllerState(q0, q0, zeros, f_hold, zeros, np.zeros(N_DOF, bool),
                                     z.copy(), zeros)
        self._last_lists = self._last_kernel = None
        self.saturated = self._last.saturated

    @property
    def last(self) -> ControllerState:
        """What the last `update` did (built on first access: most samples nobody asks)."""
        k = self._last_kernel
        if k is not None:
            self._last = ControllerState(
                k.qf.copy(), k.q_hat.copy(), k.e.copy(), k.out.copy(), k.v_hat.copy(),
                self.saturated, k.z_used.copy(), k.s.copy() if self._sliding else _ZEROS)
            self._last_kernel = None
        lists = self._last_lists
        if lists is not None:
            q_filtered, q_hat, e, output, v_hat, z, s = lists
            if s is None:
                reference, error, integrator = np.array((q_filtered, e, z), float)
                s = _ZEROS
            else:
                reference, error, integrator, s = np.array((q_filtered, e, z, s), float)
            self._last = ControllerState(reference, q_hat, error, output, v_hat,
                                         self.saturated, integrator, s)
            self._last_lists = None
        return self._last

    def update(self, q_meas, q_ref, v_ref=None, f_ref=None, reference_limit_q=None) -> np.ndarray:
        """One sample: generalised force command F_q (5,) from the measured q (5,) and the
        reference q_ref (5,); optional pre-steering velocity v_ref (5,) and force f_ref (5,).
        `reference_limit_q` (5,), optional: the |q_ref| limit for this sample instead of
        position_limit_fraction x clearance (the supervisor's lift-off and landing paths run to
        the safety bearings)."""
        if self._mass_ramp:
            self._ramp_mass()
        kernel = self._kernel_for_sample()
        if kernel is not None:    # the lines below in one C call (amb_kernel)
            inputs = kernel.inputs
            inputs[0] = q_meas
            inputs[1] = q_ref
            inputs[2] = self._position_limit if reference_limit_q is None else reference_limit_q
            inputs[3] = 0.0 if v_ref is None else v_ref
            inputs[4] = 0.0 if f_ref is None else f_ref
            self.saturated = (kernel.saturated.copy() if kernel.call()
                              else np.zeros(N_DOF, bool))
            self._last_kernel, self._last_lists = kernel, None
            if self._history is not None:
                self._history.record()
            return kernel.out.copy()
        if self._in_kernel:
            self._leave_kernel(keep_binding=True)   # (bound again at the next sample)
        limit = (self._position_limit_list if reference_limit_q is None
                 else _floats(reference_limit_q))
        v_ref = _ZERO_LIST if v_ref is None else _floats(v_ref)
        f_ref = _ZERO_LIST if f_ref is None else _floats(f_ref)
        estimator = self._estimator
        q_hat, v_hat = estimator.estimate(q_meas)
        law = self._law
        if self._f_s_from_observer:
            f_s = estimator.extra.tolist()
        else:
            f_s = law.stiffness(q_hat).tolist()
        q_h = q_hat.tolist()
        d_hat = estimator.disturbance.tolist()
        # position reference: limited, then the prefilter 1/(1 + 4 T_sigma s) (21); e = q_ref - q_hat
        q_filtered, e = [], []
        for f, a, r, lim, q in zip(self._q_filtered, self._alpha_list, _floats(q_ref), limit, q_h):
            # (conditional expressions: the min/max builtins cost ten times as much here)
            f += a * ((lim if r > lim else (-lim if r < -lim else r)) - f)  # noqa: FURB136
            q_filtered.append(f)
            e.append(f - q)
        z = self._z
        f_law = ([fr - d for fr, d in zip(f_ref, d_hat)] if self._disturbance_feedforward
                 else f_ref)
        v_h = v_hat.tolist()
        force, hold = law.forces(e, z, v_h, v_ref, f_law, f_s)
        if self._bias_correction:  # bias-current stiffness at q_hat, not at the lagged q_meas
            force = [f + b for f, b in zip(force, law.stiffness.bias_correction(
                q_hat, q_meas).tolist())]
        # output limit; anti-windup: no integration into a saturated output or velocity setpoint
        t_s = self.sample_time_s
        out, z_next, saturated = [], [], []
        for f, h, ej, zj, lim in zip(force, hold, e, z, self._force_limit_list):
            if f > lim:
                o = lim
                h += 1.0
            elif f < -lim:
                o = -lim
                h -= 1.0
            else:
                o = f
                if math.isnan(f):
                    h = f
            out.append(o)
            z_next.append(zj + t_s * ej * (1.0 if h * ej <= 0.0 else 0.0))
            saturated.append(f != o)
        self.saturated = np.array(saturated) if True in saturated else np.zeros(N_DOF, bool)
        self._z = z_next
        self._q_filtered = q_filtered
        output = np.array(out, float)
        estimator.commit(output)
        # the handover's running means, per sample on the 35 floats (no block to fold: a fold
        # of 32 samples' inputs cost 40-65 us every 32nd sample, which set the p99)
        keep, alpha = self._average_keep, self._average_alpha
        self._means = [keep * m + alpha * x for m, x in zip(
            self._means, e + q_h + v_h + v_ref + f_ref + out + d_hat)]
        # the state (`last`) is built from these only when asked for
        self._last_lists = (q_filtered, q_hat, e, output, v_hat, z,
                            law.last_switch if self._sliding else None)
        self._last_kernel = None
        if self._history is not None:
            self._history.record()
        return output

    def coast(self, samples: int) -> None:
        """`samples` samples that did not come before the next one (a gap in the sequence):
        the observer predicts over them with the last command held, as the amplifiers held
        it, and filters the next with the gap's gain (`KalmanObserver.coast`; that sample
        runs the Python lines). The law's states stay."""
        if samples > 0:
            self._estimator.coast(samples)
            if self._history is not None:   # no measurement to replay over the gap
                self._history.clear()

    # -- the C kernel -----------------------------------------------------------------------------
    @property
    def kernel(self) -> str:
        """"c" where `update` runs in the C kernel (amb_kernel, with the observer's folded
        step), else "numpy" (the Python lines of `update`)."""
        return "numpy" if self._observer_step() is None else "c"

    def _observer_step(self):
        """The observer's folded step in C (its `_kernel_step`), or None (also for the sample
        after a gap, which the observer filters with the gap's gain in its Python lines)."""
        estimator = self._estimator
        step = getattr(estimator, "_kernel_step", None)
        return step if step is not None and estimator._fast and not estimator.missed else None

    def _kernel_for_sample(self):
        """The `_KernelUpdate` for this sample, bound to the observer's present design and
        holding the state; None where the observer's step is not the C kernel's."""
        step = self._observer_step()
        if step is None:
            return None
        kernel = self._kernel
        if kernel is None or kernel.step is not step:
            self._leave_kernel()
            kernel = self._kernel = _KernelUpdate(self, step)
        if not self._in_kernel:
            kernel.qf[:] = self._q_filtered
            kernel.z[:] = self._z
            kernel.means[:] = self._means
            w_prev = getattr(kernel.law, "_w_prev", None)
            kernel.w_prev[:] = 0.0
            if w_prev is not None:
                kernel.w_prev[:N_DOF], kernel.w_prev[N_DOF] = w_prev, 1.0
            self._in_kernel = True
        return kernel

    def _leave_kernel(self, keep_binding: bool = False) -> None:
        """The state back from the kernel's buffers into the lists of the Python lines (before
        a reset, a switch or a new design, or for one sample of them), and the binding dropped
        unless `keep_binding`."""
        kernel = self._kernel
        if self._in_kernel and kernel is not None:
            self._q_filtered = kernel.qf.tolist()
            self._z = kernel.z.tolist()
            self._means = kernel.means.tolist()
            if getattr(kernel.law, "lag_matched", False):
                kernel.law._w_prev = (kernel.w_prev[:N_DOF].copy() if kernel.w_prev[N_DOF]
                                      else None)
            if self._last_kernel is not None:
                _ = self.last                  # built now, from buffers still valid
        self._in_kernel = False
        if not keep_binding:
            self._kernel = None

    # -- switching ------------------------------------------------------------------------------
    def apply(self, settings: ControllerSettings) -> None:
        """Switch to new settings while running (mode, T_sigma, limits, estimator), bumpless.

        Raises `ControllerParameterError` (and keeps the old settings) if `settings` are invalid.
        """
        settings = settings.validated(self.model)
        self._switch(self.model, settings)

    def prepare(self, settings: ControllerSettings, model=None, solver=None) -> None:
        """Solve the observer's design for `settings` (and `model`, default the present one)
        ahead, so that switching to them in the per-sample path (`apply`, `set_model`) does
        not solve it there; with a `DesignSolver`, have it solved there (`DesignSolver.waiting`
        says until when). Nothing else changes."""
        if isinstance(self._estimator, KalmanObserver) and settings.estimator == "observer":
            model, tuning = model or self.model, self._tuning_for(settings)
            if solver is None:
                self._estimator.prepare(model, tuning)
            else:
                solver.request(self._estimator, model, tuning)

    def prepare_model(self, model, settings: ControllerSettings) -> None:
        """Build `model`'s f_s for `settings` ahead (`set_model` then takes it, 0.1-0.3 ms
        less in the sample that switches)."""
        self._stiffness(model, settings.stiffness_compensation)

    def set_model(self, model) -> None:
        """Use a new nominal model (e.g. a workpiece loaded: mass matrix, gravity), bumpless.

        Raises `ControllerParameterError` (and keeps the old model) if the settings do not fit it.
        """
        self.settings.validated(model)
        # the cascade's mass matrix (19), (32) reaches the new model's in MODEL_RAMP_STEPS steps
        # (the observer has it at once): a step of it multiplies the velocity error's noise at
        # once (+48 % with a 900 kg workpiece on RTP1: up to 3.9 um at the default tuning)
        steps = []
        if isinstance(self._law, CascadeLaw) and self.settings.mode != "sliding_mode":
            old_mass = self._law.mass_matrix
            new_mass = np.asarray(self._law_mass(model, self.settings), dtype=float)
            if not np.array_equal(old_mass, new_mass):
                steps = [old_mass + (new_mass - old_mass) * (k / MODEL_RAMP_STEPS)
                         for k in range(1, MODEL_RAMP_STEPS + 1)]
        self._switch(model, self.settings, steps[0] if steps else None)
        if steps:
            self._mass_ramp = steps[1:]
            self._ramp_countdown = MODEL_RAMP_SPACING

    @staticmethod
    def _law_mass(model, settings):
        """The cascade's Mc: the full mass matrix (32) in the decoupled mode, else its
        diagonal (18)."""
        return model.mass_matrix if settings.mode == "decoupled" else model.mass_matrix_diagonal

    def _switch(self, model, settings, mass_matrix=None) -> None:
        old = self.settings
        self._leave_kernel()
        self._mass_ramp = []           # a ramp under way ends at the new law (`set_model`)
        means = np.array(self._means, float).reshape(7, N_DOF)
        if settings.estimator != old.estimator:
            estimator = self._make_estimator(model, settings)
            estimator.reset(means[1], means[5])
            if isinstance(estimator, DirectEstimator):
                estimator._q_prev = self.last.feedback.copy()
            self._estimator = estimator
        elif isinstance(self._estimator, KalmanObserver) and (
                model is not self.model or self._estimator.tuning != self._tuning_for(settings)):
            # a new model or loop (T_sigma, mode): redesigned, state and commands kept (bumpless);
            # to a quieter disturbance state, the state it would have had (module docstring)
            tuning = self._tuning_for(settings)
            quieter = self._quieter(tuning)
            self._estimator.tuning = tuning
            replay = quieter and self._history is not None
            self._estimator.design(model, build=replay)   # else folded in `_configure`
            if replay:
                self._estimator.replay(self._history)
        self.model = model
        self.settings = settings
        old_law, z, old_feedforward = self._law, np.array(self._z), self._disturbance_feedforward
        e, q_hat, v_hat, v_ref, f_ref, out_mean, d_hat = means
        if getattr(old_law, "law", None) != "sign":
            f_law = f_ref - d_hat if old_feedforward else f_ref
            out_mean = old_law.output(e, z, q_hat, v_hat, v_ref, f_law)[0]
        self._configure(model, settings, mass_matrix)
        # the incoming law reproduces the outgoing output (running means, see module docstring)
        f_law = f_ref - d_hat if self._disturbance_feedforward else f_ref
        self._z = self._law.integrator_for(out_mean, e, q_hat, v_hat, v_ref, f_law).tolist()
        self._keep_history()

    def _retarget_law(self, mass_matrix) -> None:
        """The cascade with another mass matrix, its integrator set so that its output at the
        running means is the outgoing one's (bumpless, as `_switch`); the kernel's binding
        kept, its gains rewritten (`_KernelUpdate.retarget`)."""
        self._leave_kernel(keep_binding=True)
        old = self._law
        e, q_hat, v_hat, v_ref, f_ref = np.array(self._means, float).reshape(7, N_DOF)[:5]
        out = old.output(e, np.array(self._z), q_hat, v_hat, v_ref, f_ref)[0]
        self._law = CascadeLaw(mass_matrix, old.stiffness, old.t_sigma_s, old.velocity_limit,
                               force_lag_q=old.force_lag_q, sample_time_s=old.sample_time_s)
        self._z = self._law.integrator_for(out, e, q_hat, v_hat, v_ref, f_ref).tolist()
        if self._kernel is not None and not self._kernel.retarget(self, self._law):
            self._kernel = None

    def _ramp_mass(self) -> None:
        self._ramp_countdown -= 1
        if self._ramp_countdown <= 0:
            self._retarget_law(self._mass_ramp.pop(0))
            self._ramp_countdown = MODEL_RAMP_SPACING

    # -- the observer's handover to a quieter disturbance state ---------------------------------
    def _quieter(self, tuning: ObserverTuning) -> bool:
        """True if `tuning`'s disturbance random walk is lower than the running observer's on
        any DOF."""
        new = np.broadcast_to(np.asarray(tuning.disturbance_accel, dtype=float), (N_DOF,))
        now = np.broadcast_to(np.asarray(self._estimator.tuning.disturbance_accel, dtype=float),
                              (N_DOF,))
        return bool(np.any(new < now))

    def _keep_history(self) -> None:
        """An `ObserverHistory` of the running observer where a switch could make its
        disturbance state quieter (its random walk above the fixed one on some DOF: the cascade
        modes below 5 ms), else none (nothing recorded per sample)."""
        estimator = self._estimator
        wanted = (isinstance(estimator, KalmanObserver) and estimator.replayable
                  and self._quieter(self.observer_tuning.for_loop(self.settings.t_sigma,
                                                                  "sliding_mode")))
        if not wanted:
            self._history = None
        elif self._history is None or self._history.observer is not estimator:
            self._history = ObserverHistory(estimator, HANDOVER_REPLAY_SAMPLES)
