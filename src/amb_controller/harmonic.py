"""Adaptive feed-forward of periodic machining forces at the spindle and tooth-passing
harmonics (no rclpy; not in the paper: issue 13 part 3).

The CNC knows its spindle speed n (rpm) and the cutting edges per revolution z (drill lips,
mill teeth) before the cutting force arrives. A force that repeats with the spindle angle
phi = integral of 2 pi n / 60 dt has its content at the harmonics m phi, m in
{1..N_s} (spindle: runout, lip asymmetry) and {z, 2z, .., N_t z} (tooth passing). Per harmonic
m a complex force phasor theta_m (5,) (N, N m) is adapted so that the displacement at that
harmonic vanishes (an LMS filter per harmonic, phase-corrected through the known closed loop,
"filtered-x" in the adaptive-control literature)::

    f_ff(k)      = g(k) Re( sum_m theta_m e^{j m phi_k} )                        (added to F_q)
    E_m(k)       = mean over the last revolution of 2 e(i) e^{-j m phi_i}
    theta_m    <- theta_m - T_S rate_m P_m^-1 E_m(k)

with e = q - q_ref (the controller's input) and P_m = P(j m omega) the response of the measured
position to a feed-forward force at that frequency through the loop the controller closes
(`loop_response`): with the cascade's law (18)-(20) on the rigid body of the model's mass
matrix (the observer's prediction removes the delay from the feedback path, not from the
feed-forward), the command delay, the current loop (9) and the sensor filter T_F. With the
exact P_m the error phasor of each harmonic decays at rate_m; a phase error of P_m below 90
degrees still converges. The mean over the last whole revolution matters: all orders are
integer multiples of the spindle frequency, so the cross terms e^{j (m' - m) phi} of the other
harmonics average out exactly. With the raw product instead, the high orders (small
compliance, large P_m^-1) fed back at the low ones, where the compliance is large: with
orders 1 and 2 of the drill at rate 10/s the loop diverged.

How fast: a harmonic adapting at rate r is a notch of about r rad/s in the sensitivity, and
beside it the sensitivity rises (waterbed), most where the loop's sensitivity is high: the
drill's 8 Hz lies on the flank of the RTP2 + 900 kg, 12 ms sensitivity peak (6.5 Hz), where
time constants of 0.1-0.2 s raised the measured peak by 7.4 dB (README). `adaptation_rates` picks per harmonic the
fastest rate up to 1 / adaptation_s whose rise `notch_change` predicts on the model within
max_sensitivity_rise_db. The fade gain g goes to 0 over `fade_s` when the spindle stops
(speed 0), its topic is silent for `silence_s` (counted in samples) or the feed-forward is
switched off, and the phasors are forgotten when it reaches 0; it comes back over the same
time. Across a speed change the phasors stay (they are forces at the spindle angle, which both
the cutting and phi follow); only P_m is evaluated at the new frequencies.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from amb_model.schema import ParamSpec

__all__ = ["HARMONIC_PARAMETERS", "HarmonicFeedforward", "HarmonicParameterError",
           "HarmonicSettings", "HarmonicTuning", "SpindleError", "adaptation_rates",
           "harmonic_orders", "loop_response", "notch_change", "plan_tuning"]

#: highest spindle speed accepted from the CNC (rpm)
MAX_SPINDLE_RPM = 60_000.0
#: most cutting edges per revolution accepted
MAX_TEETH = 100
#: below this spindle speed (rpm) the feed-forward stays off (a revolution's mean would need
#: more than 2000 samples at 2 kHz)
MIN_SPINDLE_RPM = 60.0


class HarmonicParameterError(ValueError):
    """A harmonic feed-forward setting the controller refuses; the message says why."""


class SpindleError(ValueError):
    """A spindle message the controller refuses (the previous speed stays)."""


@dataclass(frozen=True)
class HarmonicSettings:
    """One snapshot of the harmonic feed-forward's settings (parameters `harmonic.*`).

    enabled : adapt and add the feed-forward while the spindle turns
    spindle_harmonics : N_s, harmonics 1..N_s of the spindle frequency
    tooth_harmonics : N_t, harmonics 1..N_t of the tooth-passing frequency z n / 60
    adaptation_s : shortest time constant of a harmonic's adaptation, 1 / rate (s)
    max_frequency_hz : harmonics above it are left out (the loop model's phase is uncertain
        there and the displacement of the mass line is small)
    silence_s : no spindle message for this long (counted in samples): fade out
    fade_s : the feed-forward fades out (and back in) over this time (s)
    force_fraction : the sum of the harmonics' amplitudes per DOF is kept within this fraction
        of the model's force limit
    max_sensitivity_rise_db : each harmonic adapts at most as fast as keeps the sensitivity's
        rise next to its notch within this bound on the model (`adaptation_rates`)
    """

    enabled: bool = True
    spindle_harmonics: int = 2
    tooth_harmonics: int = 2
    adaptation_s: float = 0.1
    max_frequency_hz: float = 200.0
    silence_s: float = 0.25
    fade_s: float = 0.2
    force_fraction: float = 0.25
    max_sensitivity_rise_db: float = 0.5

    def validated(self) -> HarmonicSettings:
        """These settings, or HarmonicParameterError naming the one refused (never clamped)."""
        if not isinstance(self.enabled, (bool, np.bool_)):
            raise HarmonicParameterError(f"harmonic.enabled: expected a bool, got {self.enabled!r}")
        for name, low, high in (("spindle_harmonics", 0, 20), ("tooth_harmonics", 0, 20)):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, (int, np.integer))
                    or not low <= value <= high):
                raise HarmonicParameterError(f"harmonic.{name}: expected an integer in "
                                             f"[{low}, {high}], got {value!r}")
        for name, low, high in (("adaptation_s", 0.005, 10.0), ("max_frequency_hz", 1.0, 500.0),
                                ("silence_s", 0.001, 10.0), ("fade_s", 0.001, 10.0),
                                ("force_fraction", 0.0, 1.0),
                                ("max_sensitivity_rise_db", 0.05, 6.0)):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, (int, float, np.floating))
                    or not math.isfinite(value) or not low <= value <= high):
                raise HarmonicParameterError(f"harmonic.{name}: expected a value in "
                                             f"[{low:g}, {high:g}], got {value!r}")
        return self

    @classmethod
    def from_parameters(cls, params: Mapping[str, object], base: HarmonicSettings | None = None
                        ) -> HarmonicSettings:
        """Settings from `harmonic.*` parameter values (others ignored; missing ones from
        `base`); validated."""
        base = cls() if base is None else base
        changes = {spec.name.split(".", 1)[1]: params[spec.name] for spec in HARMONIC_PARAMETERS
                   if spec.name in params}
        return dataclasses.replace(base, **changes).validated()


_DEFAULT = HarmonicSettings()

#: ROS parameters of the controller node (`HarmonicSettings`), all settable at run time.
HARMONIC_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("harmonic.enabled", "bool", "", "adaptive feed-forward of the periodic machining "
              "force at the spindle and tooth-passing harmonics of controller/spindle; false: it "
              "fades out", default=_DEFAULT.enabled, read_only=False, source="issue 13"),
    ParamSpec("harmonic.spindle_harmonics", "integer", "1", "harmonics 1..N of the spindle "
              "frequency n / 60", default=_DEFAULT.spindle_harmonics, min=0, max=20,
              read_only=False),
    ParamSpec("harmonic.tooth_harmonics", "integer", "1", "harmonics 1..N of the tooth-passing "
              "frequency z n / 60", default=_DEFAULT.tooth_harmonics, min=0, max=20,
              read_only=False),
    ParamSpec("harmonic.adaptation_s", "double", "s", "shortest time constant of a harmonic's "
              "adaptation (1 / rate); near the sensitivity peak "
              "`harmonic.max_sensitivity_rise_db` makes it slower", default=_DEFAULT.adaptation_s,
              min=0.005, max=10.0, read_only=False),
    ParamSpec("harmonic.max_sensitivity_rise_db", "double", "dB", "bound on the rise of the "
              "sensitivity next to each harmonic's notch (on the loop model): sets how fast each "
              "harmonic may adapt", default=_DEFAULT.max_sensitivity_rise_db, min=0.05, max=6.0,
              read_only=False),
    ParamSpec("harmonic.max_frequency_hz", "double", "Hz", "harmonics above this frequency are "
              "left out", default=_DEFAULT.max_frequency_hz, min=1.0, max=500.0, read_only=False),
    ParamSpec("harmonic.silence_s", "double", "s", "no controller/spindle message for this long "
              "(counted in samples) and the feed-forward fades out",
              default=_DEFAULT.silence_s, min=0.001, max=10.0, read_only=False),
    ParamSpec("harmonic.fade_s", "double", "s", "the feed-forward fades out and in over this time",
              default=_DEFAULT.fade_s, min=0.001, max=10.0, read_only=False),
    ParamSpec("harmonic.force_fraction", "double", "1", "sum of the harmonics' amplitudes per DOF "
              "within this fraction of the force limit", default=_DEFAULT.force_fraction,
              min=0.0, max=1.0, read_only=False),
)


def harmonic_orders(teeth: int, settings: HarmonicSettings) -> np.ndarray:
    """The orders m (multiples of the spindle frequency), sorted and unique: 1..N_s and
    z, 2z, .., N_t z."""
    orders = set(range(1, settings.spindle_harmonics + 1))
    if teeth >= 1:
        orders |= {teeth * h for h in range(1, settings.tooth_harmonics + 1)}
    return np.array(sorted(orders), dtype=int)


def loop_response(model, controller_settings, omega_rad_s) -> np.ndarray:
    """P(j omega) (n, 5, 5) complex: measured q per feed-forward force added to the command.

    ``P = T_F(s) (M s^2 + C(s))^-1 G_a(s)`` at s = j omega, with M the model's mass matrix, the
    law's stiffness C(s) on the position error (cascade and decoupled (18)-(20):
    ``(M_d / T_sigma) (s + 1/(2 T_sigma) + 1/(8 T_sigma^2 s))``; sliding mode (28) in its
    boundary layer: ``M_d ((s/(2T) + 1/(8T^2)) + (n/T)(s + 1/(2T) + 1/(8T^2 s)))``), the
    actuator path ``G_a = e^{-s (d + 1/2) T_S}`` (the command delay and the hold) times the
    current loop (9), and the sensor filter ``T_F = 1/(1 + s T_F)``. The magnets' negative
    stiffness is compensated by the controller (Fig. 6) and left out.
    """
    omega = np.atleast_1d(np.asarray(omega_rad_s, dtype=float))
    s = 1j * omega[:, None]                                                   # (n, 1)
    t = np.asarray(controller_settings.t_sigma, dtype=float)[None, :]          # (1, 5)
    mode = controller_settings.mode
    m_law = np.asarray(model.mass_matrix if mode == "decoupled"
                       else model.mass_matrix_diagonal, dtype=float)
    cascade = (s + 1.0 / (2.0 * t) + 1.0 / (8.0 * t ** 2 * s)) / t            # (19), (20)
    if mode == "sliding_mode":
        n = float(controller_settings.sliding_layer_gain)
        cascade = (s / (2.0 * t) + 1.0 / (8.0 * t ** 2)) + n * cascade        # (28), (30)
    c = m_law[None, :, :] * cascade[:, None, :]                                # (n, 5, 5)
    body = np.asarray(model.mass_matrix, dtype=float)[None] * (s ** 2)[:, :, None] + c
    t_f = np.asarray(model.current_time_constant_q_s, dtype=float)[None, :] / 2.0
    current = 1.0 / (1.0 + 2.0 * t_f * s + 2.0 * (t_f * s) ** 2)               # (9)
    hold = np.exp(-s * (model.command_delay_samples + 0.5) * model.sample_time_s)
    sensor = 1.0 / (1.0 + s * model.sensor_filter_s)
    response = np.linalg.solve(body, np.eye(5)[None] * (hold * current)[:, None, :])
    return sensor[:, :, None] * response


def notch_change(model, controller_settings, omega0_rad_s: float, rate_per_s: float,
                 revolution_s: float, omega_rad_s) -> np.ndarray:
    """sigma_max of N(j omega) (n,): how the loop's sensitivity changes when one harmonic at
    omega0 adapts at `rate_per_s` (S' = S N).

    The adaptation is the controller ``f = K(s) e`` with, near omega0,
    ``K = -rate (P0^-1 H(s - j w0) / (s - j w0) + conj(P0^-1) H(s + j w0) / (s + j w0))``:
    the integrator of each phasor and ``H(d) = (1 - e^{-d T}) / (d T)`` for the mean over the
    last revolution T; ``N = (I - P(s) K(s))^-1``.
    """
    omega = np.atleast_1d(np.asarray(omega_rad_s, dtype=float))
    s = 1j * omega
    p = loop_response(model, controller_settings, omega)
    p0_inv = np.linalg.inv(loop_response(model, controller_settings, [omega0_rad_s])[0])
    k = np.zeros_like(p)
    for d, gain in ((s - 1j * omega0_rad_s, p0_inv), (s + 1j * omega0_rad_s, p0_inv.conj())):
        d = np.where(np.abs(d) < 1e-9, 1e-9, d)     # at omega0 itself: N -> 0 (the notch)
        x = d * revolution_s
        h = (1.0 - np.exp(-x)) / x
        k -= rate_per_s * gain[None] * (h / d)[:, None, None]
    n = np.linalg.inv(np.eye(5)[None] - p @ k)
    return np.linalg.svd(n, compute_uv=False)[:, 0]


def adaptation_rates(model, controller_settings, spindle_hz: float, orders,
                     settings: HarmonicSettings) -> np.ndarray:
    """Per order (H,): the adaptation rate (1/s), at most 1/adaptation_s, that keeps
    `notch_change` within max_sensitivity_rise_db on 80 frequencies either side of the
    harmonic (bisection on log rate, 8 steps)."""
    bound = 10.0 ** (settings.max_sensitivity_rise_db / 20.0)
    rate_max = 1.0 / settings.adaptation_s
    revolution_s = 1.0 / spindle_hz
    rates = []
    for m in np.asarray(orders):
        w0 = 2.0 * np.pi * spindle_hz * m
        offsets = np.linspace(-8.0, 8.0, 160) * rate_max
        grid = w0 + offsets[np.abs(offsets) < 0.5 * w0]

        def ok(rate, w0=w0, grid=grid):
            return notch_change(model, controller_settings, w0, rate, revolution_s,
                                grid).max() <= bound

        if ok(rate_max):
            rates.append(rate_max)
            continue
        low, high = rate_max / 1000.0, rate_max
        for _ in range(8):
            mid = math.sqrt(low * high)
            low, high = (mid, high) if ok(mid) else (low, mid)
        rates.append(low)
    return np.array(rates)


@dataclass(frozen=True)
class HarmonicTuning:
    """What a speed, teeth, settings and loop give (`plan_tuning`): the orders m (H,), the
    phase correction P_m^-1 (H, 5, 5), the adaptation rates (H,) (1/s) and the samples of one
    revolution (the mean's ring)."""

    key: tuple
    orders: np.ndarray
    correction: np.ndarray
    rates: np.ndarray
    ring_samples: int


def tuned_orders(settings: HarmonicSettings, speed_rpm: float, teeth: int) -> np.ndarray:
    """The orders a tuning at this speed and teeth adapts: `harmonic_orders` up to
    ``max_frequency_hz``, none below ``MIN_SPINDLE_RPM``."""
    spindle_hz = speed_rpm / 60.0
    orders = harmonic_orders(teeth, settings)
    if spindle_hz < MIN_SPINDLE_RPM / 60.0:
        orders = orders[:0]
    return orders[orders * spindle_hz <= settings.max_frequency_hz]


def plan_tuning(model, controller_settings, settings: HarmonicSettings, speed_rpm: float,
                teeth: int) -> HarmonicTuning:
    """The expensive part of a retune (the loop at the harmonics and `adaptation_rates`: tens
    to hundreds of ms; none without orders), a pure function of its arguments, so that a node
    can compute it away from the sample path (`HarmonicFeedforward(deferred=True)`)."""
    spindle_hz = speed_rpm / 60.0
    orders = tuned_orders(settings, speed_rpm, teeth)
    key = (speed_rpm, teeth)
    if not orders.size:
        return HarmonicTuning(key, orders, np.zeros((0, 5, 5), dtype=complex), np.zeros(0), 1)
    omega = 2.0 * np.pi * spindle_hz * orders
    return HarmonicTuning(
        key, orders, np.linalg.inv(loop_response(model, controller_settings, omega)),
        adaptation_rates(model, controller_settings, spindle_hz, orders, settings),
        max(1, round(1.0 / (spindle_hz * model.sample_time_s))))


class HarmonicFeedforward:
    """The adaptive harmonic feed-forward, one `update` per sample (module docstring).

    Parameters
    ----------
    model : TableModel
        The model the controller knows (mass matrix, force limits, signal chain).
    controller_settings : ControllerSettings
        The law whose closed loop phase-corrects the adaptation (`loop_response`).
    settings : HarmonicSettings, optional
    deferred : bool
        False: a retune (new speed, teeth, settings or loop) is computed at once. True: it is
        only asked for (`pending`, the arguments of `plan_tuning`) and the present tuning stays
        until the owner `install` s the result (a realtime node computes it in a worker process
        so that no sample waits for it).
    """

    def __init__(self, model, controller_settings, settings: HarmonicSettings | None = None,
                 deferred: bool = False):
        self.deferred = bool(deferred)
        self.pending: tuple | None = None   # plan_tuning's arguments of an asked-for retune
        self.settings = (settings or HarmonicSettings()).validated()
        self.sample_time_s = float(model.sample_time_s)
        self.speed_rpm = 0.0
        self.teeth = 0
        self.phase_rad = 0.0            # phi, the spindle angle since the first message
        self.gain = 0.0                 # g, the fade
        self.orders = np.zeros(0, dtype=int)
        self.theta = np.zeros((0, 5), dtype=complex)
        self.rates = np.zeros(0)        # adaptation rate per order (1/s)
        self._since = math.inf          # samples since the last spindle message
        # the last revolution of 2 e e^{-j m phi} (ring, its sum, next slot, slots filled)
        self._ring = np.zeros((0, 0, 5), dtype=complex)
        self._sum = np.zeros((0, 5), dtype=complex)
        self._slot = 0
        self._filled = 0
        self._correction = np.zeros((0, 5, 5), dtype=complex)
        self._output = np.zeros(5)
        self.set_loop(model, controller_settings)

    # -- inputs ----------------------------------------------------------------------------------
    def set_spindle(self, speed_rpm: float, teeth: int) -> None:
        """The CNC's spindle speed n (rpm, >= 0; 0: stopped) and edges per revolution z."""
        speed = float(speed_rpm)
        if not (math.isfinite(speed) and 0.0 <= speed <= MAX_SPINDLE_RPM):
            raise SpindleError(f"spindle speed: expected 0..{MAX_SPINDLE_RPM:g} rpm, "
                               f"got {speed_rpm!r}")
        if not (math.isfinite(float(teeth)) and float(teeth) == int(teeth)
                and 0 <= int(teeth) <= MAX_TEETH):
            raise SpindleError(f"spindle teeth: expected an integer 0..{MAX_TEETH}, got {teeth!r}")
        changed = speed != self.speed_rpm or int(teeth) != self.teeth
        self.speed_rpm, self.teeth = speed, int(teeth)
        self._since = 0
        if changed:
            self._retune()

    def apply(self, settings: HarmonicSettings) -> None:
        """New settings (validated), from the next `update`."""
        self.settings = settings.validated()
        self._retune()

    def set_loop(self, model, controller_settings) -> None:
        """The model or the law changed: P_m and the rates again, and the force bound."""
        self._model, self._law = model, controller_settings
        self._limit = np.asarray(model.force_limit_q, dtype=float)
        self._retune()

    def stop(self) -> None:
        """Off at once (the controller is not levitating: lifting, landing, fault)."""
        if self.gain == 0.0 and not np.count_nonzero(self.theta):
            return
        self.gain = 0.0
        self.theta[:] = 0.0
        self._clear_mean()
        self._output = np.zeros(5)

    # -- per sample --------------------------------------------------------------------------------
    @property
    def live(self) -> bool:
        """Adapting: enabled, the spindle turning, its messages not silent."""
        return (self.settings.enabled and self.orders.size > 0
                and self._since * self.sample_time_s <= self.settings.silence_s)

    @property
    def output(self) -> np.ndarray:
        """The feed-forward force of the last `update` (5,) (N, N m)."""
        return self._output

    def update(self, error_q) -> np.ndarray | None:
        """One sample: e = q - q_ref (5,) (m, rad) in; the feed-forward f_ff (5,) (N, N m)
        out, None while it is off (nothing to add)."""
        self._since += 1
        live = self.live
        if not live and self.gain == 0.0:
            if self._filled or np.count_nonzero(self.theta):  # (.any() costs 3 us)
                self.theta[:] = 0.0           # faded out: forget
                self._clear_mean()
            return None
        step = self.sample_time_s / self.settings.fade_s
        self.gain = min(1.0, self.gain + step) if live else max(0.0, self.gain - step)
        self.phase_rad = (self.phase_rad + 2.0 * math.pi * self.speed_rpm / 60.0
                          * self.sample_time_s) % (2.0 * math.pi)
        rotor = np.exp(1j * self.orders * self.phase_rad)                      # e^{j m phi}
        if live:
            self._adapt(np.asarray(error_q, dtype=float), rotor)
        elif self._filled:
            self._clear_mean()
        self._output = self.gain * (self.theta * rotor[:, None]).real.sum(axis=0)
        return self._output

    # -- internals ---------------------------------------------------------------------------------
    def _adapt(self, e: np.ndarray, rotor: np.ndarray) -> None:
        """E_m = mean of 2 e e^{-j m phi} over the last revolution; once a whole revolution is
        in, theta_m <- theta_m - T_S rate_m P_m^-1 E_m every sample."""
        demodulated = 2.0 * e[None, :] * rotor.conj()[:, None]                 # (H, 5)
        ring = self._ring
        self._sum += demodulated - ring[self._slot]
        ring[self._slot] = demodulated
        self._slot = (self._slot + 1) % ring.shape[0]
        if self._filled < ring.shape[0]:
            self._filled += 1
            return
        mean = self._sum / ring.shape[0]
        mu = (self.sample_time_s * self.rates)[:, None]
        self.theta -= mu * np.einsum("hij,hj->hi", self._correction, mean)
        self._bound()

    def _clear_mean(self) -> None:
        self._ring[:] = 0.0
        self._sum[:] = 0.0
        self._slot = self._filled = 0

    def _retune(self) -> None:
        """A retune for the present speed, teeth, settings and loop: at once, or asked for
        (`deferred`, unless it has no orders: nothing to compute)."""
        request = (self._model, self._law, self.settings, self.speed_rpm, self.teeth)
        if self.deferred and tuned_orders(self.settings, self.speed_rpm, self.teeth).size:
            self.pending = request
        else:                             # and an asked-for one is no longer wanted
            self.pending = None
            self.install(plan_tuning(*request))

    def install(self, tuning: HarmonicTuning) -> None:
        """Take the orders, P_m^-1, the rates and the revolution's ring of `tuning`; phasors of
        the orders that stay are kept. Clears `pending` if `tuning` answers it."""
        if self.pending is not None and tuning.key == self.pending[3:]:
            self.pending = None
        orders = tuning.orders
        theta = np.zeros((orders.size, 5), dtype=complex)
        for i, m in enumerate(orders):
            old = np.flatnonzero(self.orders == m)
            if old.size:
                theta[i] = self.theta[old[0]]
        self.orders, self.theta = orders, theta
        self._correction, self.rates = tuning.correction, tuning.rates
        self._ring = np.zeros((tuning.ring_samples, orders.size, 5), dtype=complex)
        self._sum = np.zeros((orders.size, 5), dtype=complex)
        self._slot = self._filled = 0

    def _bound(self) -> None:
        """The amplitudes summed per DOF within force_fraction of the force limit."""
        limit = self.settings.force_fraction * self._limit
        total = np.abs(self.theta).sum(axis=0)
        over = total > limit
        if over.any():
            self.theta[:, over] *= limit[over] / total[over]
