"""Gap-sensor fault detection, isolation and the reduced sensor transform (no rclpy).

Six sensors measure five DOF: x_s = C q + e, C (6, 5).  The least-squares residual of (2),
``x_s - C J_SB x_s = (I - C J_SB) x_s``, lies in the one-dimensional null space of C^T, so it is
one number, the parity ``r = w . x_s`` with ``w`` the unit vector spanning null(C^T).  For the
shipped geometry ``w = (1, -1, 1, -1, 0, 0) / 2``: only the axial sensors S1..S4 are redundant
(a fault of S5 or S6 leaves r = 0: the radial DOF have no second sensor), and a fault f on any
of S1..S4 gives the same |r| = |f| / 2.  The residual therefore *detects* a fault but cannot say
*which* sensor it is: isolation needs the sensors' own signatures:

- dropout: the signal outside what the rotor can produce (the mechanical clearance projected on
  the sensor, with a margin): isolated in the same sample;
- stuck: the signal exactly unchanged for ``stuck_samples`` samples while the residual is above
  what quantisation alone can make (or, with no parity left, while the other sensors change);
- noise burst (or any jump within the range): the residual above ``threshold_sigmas`` times
  its noise for ``persist_samples`` samples, and one redundant sensor's increment energy (an
  average of (x_k - x_(k-1))^2) ``burst_ratio`` times above every other's;
- drift: the residual's average (time constant ``drift_time_constant_s``) above
  ``threshold_sigmas`` times its own noise: detected, *not* isolated (a slow offset on one of
  S1..S4 is indistinguishable in the six signals from one on another): the health says
  ``inconsistent`` and the six sensors stay in use.

An isolated sensor is excluded for good (until `reset`); the pose comes from the remaining rows,
J_SB' = (C'^T C')^-1 C'^T (2) with C' the healthy rows.  If they no longer have rank 5 (S5 or S6
lost, or a second axial sensor), the pose is unobservable: `SensorHealth.observable` is False
and the estimate is the minimum-norm one of the remaining rows (finite, not to be trusted).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SensorFaultDetector", "SensorFaultSettings", "SensorHealth", "parity_vector",
           "reduced_j_sb"]

SENSOR_NAMES = tuple(f"S{k}" for k in range(1, 7))
_RANK_TOL = 1e-9


def parity_vector(c_sensors) -> np.ndarray:
    """Unit vector w (6,) spanning null(C^T): r = w . x_s is the least-squares residual of (2)
    along its only direction (``(I - C J_SB) x_s = w r``). Sign: the first nonzero element
    positive."""
    c = np.asarray(c_sensors, dtype=float)
    u, s, _ = np.linalg.svd(c, full_matrices=True)
    if c.shape != (6, 5) or s[-1] < _RANK_TOL * s[0]:
        raise ValueError(f"parity_vector: expected C (6, 5) of rank 5, got shape {c.shape}")
    w = u[:, -1]
    w[np.abs(w) < 1e-12] = 0.0
    first = w[np.flatnonzero(w)[0]]
    return w if first > 0 else -w


def reduced_j_sb(c_sensors, healthy) -> tuple[np.ndarray, bool]:
    """J_SB (5, 6) from the healthy rows only: (2) on C' = C[healthy], zero columns for the
    others; True if C' has rank 5 (the pose is observable), else the minimum-norm solution
    (pseudo-inverse) and False."""
    c = np.asarray(c_sensors, dtype=float)
    mask = np.asarray(healthy, dtype=bool)
    j = np.zeros((5, c.shape[0]))
    rows = c[mask]
    if rows.size == 0:
        return j, False
    s = np.linalg.svd(rows, compute_uv=False)
    observable = rows.shape[0] >= 5 and s[4] > _RANK_TOL * s[0]
    j[:, mask] = np.linalg.pinv(rows, rcond=_RANK_TOL)
    return j, bool(observable)


class SensorFaultError(ValueError):
    """Settings of the sensor fault detection out of range."""


@dataclass(frozen=True)
class SensorFaultSettings:
    """Parameters of `SensorFaultDetector` (validated on construction).

    threshold_sigmas : float
        Detection thresholds in standard deviations of the residual's noise (> 3: below, the
        healthy noise alone trips it every few thousand samples).
    persist_samples : int
        Samples in a row above the per-sample threshold before a fault is declared (>= 1).
    stuck_samples : int
        Samples with an exactly unchanged signal before it counts as stuck (>= 4: with the
        shipped noise of 0.5 um and quantisation of 0.1 um a healthy sensor repeats its value
        with probability about 0.06 per sample).
    drift_time_constant_s : float
        Time constant of the residual's average for the drift detector (s, > 0).
    burst_time_constant_s : float
        Time constant of the increment energies that isolate a burst (s, > 0).
    burst_ratio : float
        How much the largest increment energy must exceed every other to isolate a burst (> 1).
    range_margin : float
        A signal beyond ``range_margin`` times the largest displacement the clearance allows at
        the sensor is a dropout (> 1).
    """

    threshold_sigmas: float = 6.0
    persist_samples: int = 2
    stuck_samples: int = 10
    drift_time_constant_s: float = 0.05
    burst_time_constant_s: float = 0.005
    burst_ratio: float = 4.0
    range_margin: float = 1.5

    def __post_init__(self) -> None:
        checks = (("threshold_sigmas", self.threshold_sigmas > 3.0, "> 3"),
                  ("persist_samples", isinstance(self.persist_samples, int)
                   and self.persist_samples >= 1, "an int >= 1"),
                  ("stuck_samples", isinstance(self.stuck_samples, int)
                   and self.stuck_samples >= 4, "an int >= 4"),
                  ("drift_time_constant_s", self.drift_time_constant_s > 0.0, "> 0 s"),
                  ("burst_time_constant_s", self.burst_time_constant_s > 0.0, "> 0 s"),
                  ("burst_ratio", self.burst_ratio > 1.0, "> 1"),
                  ("range_margin", self.range_margin > 1.0, "> 1"))
        for name, ok, expected in checks:
            value = getattr(self, name)
            if not ok or not math.isfinite(value):
                raise SensorFaultError(f"SensorFaultSettings.{name}: expected {expected}, "
                                       f"got {value!r}")


@dataclass(frozen=True)
class SensorHealth:
    """The sensors' state after a sample.

    excluded : tuple of int
        Sensors (0..5) isolated as faulty and no longer used, in the order they were found.
    observable : bool
        The healthy sensors determine all five DOF.
    inconsistent : bool
        The residual shows a fault that could not be isolated (the six stay in use).
    reason : str
        What was found, for /diagnostics ("" when healthy).
    """

    excluded: tuple[int, ...] = ()
    observable: bool = True
    inconsistent: bool = False
    reason: str = ""

    @property
    def degraded(self) -> bool:
        return bool(self.excluded) or self.inconsistent


HEALTHY = SensorHealth()


class SensorFaultDetector:
    """``check(x_s) -> bool`` once per sample: True when the set of sensors in use changed (the
    caller takes `j_sb`); `health` says what was found.

    Parameters
    ----------
    c_sensors : array_like (6, 5)
        Sensor rows C.
    clearance_q_m : array_like (5,)
        Safety-bearing clearance per DOF (m, rad): bounds what a healthy signal can read.
    noise_std_m, quantisation_m : float
        The sensors' noise and quantisation (m): set the residual's noise.
    sample_time_s : float
    settings : SensorFaultSettings, optional
    """

    def __init__(self, c_sensors, clearance_q_m, noise_std_m: float, quantisation_m: float,
                 sample_time_s: float, settings: SensorFaultSettings | None = None) -> None:
        self.settings = s = settings or SensorFaultSettings()
        self._c = np.asarray(c_sensors, dtype=float)
        w = parity_vector(self._c)
        self._w = w.tolist()
        self._redundant = [abs(v) > 1e-9 for v in self._w]
        # residual noise: white sensor noise and uniform quantisation, through |w| = 1
        sigma = math.sqrt(noise_std_m ** 2 + quantisation_m ** 2 / 12.0)
        self.sigma_r = sigma
        self.threshold_m = s.threshold_sigmas * sigma if sigma > 0 else 1e-9
        a = math.exp(-sample_time_s / s.drift_time_constant_s)
        self._a_drift = a
        self.drift_threshold_m = max(s.threshold_sigmas * sigma * math.sqrt((1 - a) / (1 + a)),
                                     quantisation_m, 1e-9)
        self._a_burst = math.exp(-sample_time_s / s.burst_time_constant_s)
        # what quantisation alone can put into r (|w|_1 q / 2), and a floor of 1 nm
        self.stuck_residual_m = 0.5 * quantisation_m * float(np.abs(w).sum()) + 1e-9
        reach = np.abs(self._c) @ np.asarray(clearance_q_m, dtype=float)
        self.range_m = (s.range_margin * reach).tolist()
        self.reset()

    def reset(self) -> None:
        """All six healthy again, the detectors' memories cleared."""
        self.healthy = [True] * 6
        self.health = HEALTHY
        self.j_sb, _ = reduced_j_sb(self._c, self.healthy)
        self.parity = True              # the healthy set still has a redundant direction
        self.residual_m = 0.0
        self._prev: list[float] | None = None
        self._same = [0] * 6
        self._above = 0
        self._since_residual = 1 << 30   # samples since |r| last exceeded stuck_residual_m
        self._mean = 0.0
        self._energy = [0.0] * 6
        self._w_now = self._w

    # -- per sample ----------------------------------------------------------------------------
    def check(self, x_s) -> bool:
        """One sample x_s (6,) (m, finite). True if a sensor was excluded in this sample."""
        x = x_s.tolist() if isinstance(x_s, np.ndarray) else [float(v) for v in x_s]
        healthy, s = self.healthy, self.settings
        r = sum(wi * xi for wi, xi in zip(self._w_now, x)) if self.parity else 0.0
        self.residual_m = r
        found: list[tuple[int, str]] = []
        # dropout: beyond what the clearance allows
        for i, (v, limit) in enumerate(zip(x, self.range_m)):
            if healthy[i] and (v > limit or v < -limit):
                found.append((i, f"dropout ({v * 1e6:.1f} um beyond +-{limit * 1e6:.1f} um)"))
        prev = self._prev
        self._prev = x
        if abs(r) > self.stuck_residual_m:
            self._since_residual = 0
        else:
            self._since_residual += 1
        if prev is not None:
            same, energy, b = self._same, self._energy, self._a_burst
            changing = 0
            for i in range(6):
                d = x[i] - prev[i]
                energy[i] = b * energy[i] + (1.0 - b) * d * d
                if d == 0.0:
                    same[i] += 1
                else:
                    same[i] = 0
                    changing += healthy[i]
            confirmed = (self._since_residual < s.stuck_samples if self.parity
                         else changing >= 3)
            if confirmed:
                for i in range(6):
                    if healthy[i] and same[i] >= s.stuck_samples:
                        found.append((i, f"stuck for {same[i]} samples"))
        # the residual: per sample (bursts, jumps) and its average (drift)
        inconsistent = self.health.inconsistent
        why = self.health.reason
        if self.parity:
            self._above = self._above + 1 if abs(r) > self.threshold_m else 0
            a = self._a_drift
            self._mean = a * self._mean + (1.0 - a) * r
            if self._above >= s.persist_samples and not found:
                i = self._burst_sensor()
                if i is not None:
                    found.append((i, f"jump or noise burst (residual {r * 1e6:.1f} um)"))
                elif not inconsistent:
                    inconsistent = True
                    why = f"residual {r * 1e6:.1f} um, not isolated"
            elif abs(self._mean) > self.drift_threshold_m and not inconsistent:
                inconsistent = True
                why = (f"residual drifting ({self._mean * 1e6:.2f} um average), not "
                       f"isolated")
        if found:   # one reason per sensor (a dropout may also look stuck)
            found = list({i: (i, what) for i, what in reversed(found)}.values())[::-1]
        if not found:
            if inconsistent != self.health.inconsistent:
                self.health = SensorHealth(self.health.excluded, self.health.observable, True,
                                           self._reason(why))
            return False
        for i, _ in found:
            healthy[i] = False
        self.j_sb, observable = reduced_j_sb(self._c, healthy)
        excluded = self.health.excluded + tuple(i for i, _ in found)
        text = "; ".join(f"{SENSOR_NAMES[i]} {what}" for i, what in found)
        previous = self.health.reason
        self.health = SensorHealth(excluded, observable, False,
                                   (previous + "; " if previous else "") + text
                                   + ("" if observable else "; pose unobservable"))
        self._parity_after_exclusion()
        return True

    def _reason(self, why: str) -> str:
        previous = self.health.reason
        return (previous + "; " if previous and why not in previous else "") + why

    def _burst_sensor(self) -> int | None:
        """The redundant healthy sensor whose increment energy is `burst_ratio` times every
        other's, or None."""
        candidates = [(e, i) for i, e in enumerate(self._energy)
                      if self.healthy[i] and self._redundant[i]]
        if len(candidates) < 2:
            return None
        candidates.sort(reverse=True)
        (e1, i1), (e2, _) = candidates[0], candidates[1]
        return i1 if e1 > self.settings.burst_ratio * e2 else None

    def _parity_after_exclusion(self) -> None:
        """Is a redundant direction left among the healthy rows? (Not for the shipped geometry:
        one axial sensor lost leaves five rows for five DOF.)"""
        rows = self._c[self.healthy]
        self.parity = rows.shape[0] > 5 and self.health.observable
        if self.parity:
            full = np.zeros(6)
            u, _, _ = np.linalg.svd(rows, full_matrices=True)
            full[np.flatnonzero(self.healthy)] = u[:, -1]
            self._w_now = full.tolist()
        self._above = 0
        self._mean = 0.0
