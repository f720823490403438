"""Vibration monitor: sliding-window RMS and peak displacement per DOF, and the ISO 14839-2 zone
against the safety-bearing clearance (no rclpy).

Per sample, O(1) work per DOF and no re-summing of the window (plain float arithmetic per DOF:
for 5 values numpy's call overhead would cost more than the sums; docs/performance.md):

- mean and RMS from running sums of q and q^2 over a ring buffer (the sample leaving the window
  is subtracted; compensated (Kahan) summation keeps the drift at rounding level);
- peak |q| from a monotonic deque of the window's candidates (amortised O(1));
- zone from peak / C_min per DOF with the boundaries in `ZONE_LIMITS` (fractions of the
  clearance C_min, here `TableModel.clearance_q_m`).

Zone limits: ISO 14839-2 (2004) judges the rotor displacement of AMB machinery against the
minimum touchdown clearance C_min. The standard itself could not be consulted here; the limits
used are A/B = 0.3, B/C = 0.4, C/D = 0.5 of C_min (docs/operation.md). The peak is taken from
the bearing centre (q = 0), static offset included, because it is the distance to the safety
bearing that matters.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

__all__ = ["ZONES", "ZONE_LIMITS", "VibrationMonitor", "VibrationState", "zone_of"]

#: Upper boundaries of zones A, B, C as fractions of the clearance C_min; above the last: D.
ZONE_LIMITS: tuple[tuple[str, float], ...] = (("A", 0.3), ("B", 0.4), ("C", 0.5))
ZONES = ("A", "B", "C", "D")


def zone_of(ratio: float) -> str:
    """Zone of a peak displacement given as a fraction of the clearance."""
    for zone, limit in ZONE_LIMITS:
        if ratio < limit:
            return zone
    return "D"


class VibrationState(NamedTuple):
    """Window statistics per DOF (5,): mean, rms (of q, offset included), rms_ac (about the
    mean), peak (max |q|), ratio (peak / clearance), zones (5 letters), zone (the worst),
    full (the window holds window_s of data)."""

    mean: np.ndarray
    rms: np.ndarray
    rms_ac: np.ndarray
    peak: np.ndarray
    ratio: np.ndarray
    zones: tuple
    zone: str
    full: bool


class VibrationMonitor:
    """Sliding-window vibration statistics of q (5,) once per sample.

    Parameters
    ----------
    sample_time_s : float
        T_S (s).
    window_s : float
        Window length (s); rounded to whole samples (at least 1).
    clearance_q_m : array_like (n,)
        C_min per DOF (m, rad), > 0 (`TableModel.clearance_q_m`).
    """

    def __init__(self, sample_time_s: float, window_s: float, clearance_q_m):
        t = float(sample_time_s)
        w = float(window_s)
        if not (math.isfinite(t) and t > 0.0):
            raise ValueError(f"VibrationMonitor: sample_time_s must be > 0, got {sample_time_s!r}")
        if not (math.isfinite(w) and w > 0.0):
            raise ValueError(f"VibrationMonitor: window_s must be > 0, got {window_s!r}")
        c = np.array(clearance_q_m, dtype=float).reshape(-1)
        if c.size == 0 or not np.all(np.isfinite(c) & (c > 0.0)):
            raise ValueError(f"VibrationMonitor: clearance_q_m must be positive, got {clearance_q_m!r}")
        self.sample_time_s = t
        self.window_samples = max(1, round(w / t))
        self.window_s = self.window_samples * t
        self.clearance_q_m = c
        self._clearance_list = c.tolist()
        self.n = c.size
        self.reset()

    def reset(self) -> None:
        n, w = self.n, self.window_samples
        self._buffer = [[0.0] * n] * w   # ring of the window's samples (lists, replaced whole)
        self._count = 0          # samples seen
        self._sum = [0.0] * n
        self._sum_c = [0.0] * n        # Kahan compensation of _sum
        self._sq = [0.0] * n
        self._sq_c = [0.0] * n
        # per DOF: deque of (index, |q|) with decreasing |q|: the window maximum is at the left
        self._peaks = [deque() for _ in range(n)]
        self._state_cache = None

    def update(self, q) -> VibrationState:
        """Add one sample q (n,) (m, rad); returns the window statistics (also in `state`)."""
        self.push(q)
        return self.state

    @property
    def state(self) -> VibrationState:
        """The window statistics after the last sample (computed when asked)."""
        if self._state_cache is None:
            self._state_cache = self._state()
        return self._state_cache

    def worst_zone(self) -> str:
        """The worst zone of the window's peaks (what `state` gives as ``zone``), cheaply: from
        the peak candidates on floats, no statistics computed."""
        if self._count == 0:
            return "A"
        return zone_of(max(p[0][1] / c for p, c in zip(self._peaks, self._clearance_list)))

    def push(self, q) -> None:
        """Add one sample q (n,) (m, rad) without computing the statistics (cheap)."""
        values = (q.tolist() if type(q) is np.ndarray and q.dtype == np.float64 and q.ndim == 1
                  else np.asarray(q, dtype=float).reshape(-1).tolist())
        if len(values) != self.n or not (math.isfinite(sum(values))
                                         or all(map(math.isfinite, values))):
            raise ValueError(f"VibrationMonitor.update: expected {self.n} finite values, got {q!r}")
        k, w = self._count, self.window_samples
        total, comp, total_sq, comp_sq = self._sum, self._sum_c, self._sq, self._sq_c
        leaving = self._buffer[k % w] if k >= w else None   # the oldest sample leaves the window
        oldest = k - w + 1               # first index still in the window
        for j, value in enumerate(values):
            # Kahan sums of q and q^2 (plus this sample, minus the one leaving)
            if leaving is None:
                add, add_sq = value, value * value
            else:
                old = leaving[j]
                add, add_sq = value - old, value * value - old * old
            y = add - comp[j]
            t = total[j] + y
            comp[j] = (t - total[j]) - y
            total[j] = t
            y = add_sq - comp_sq[j]
            t = total_sq[j] + y
            comp_sq[j] = (t - total_sq[j]) - y
            total_sq[j] = t
            # window maximum of |q|: drop the candidates it dominates, and the one leaving
            magnitude = abs(value)
            peaks = self._peaks[j]
            while peaks and peaks[-1][1] <= magnitude:
                peaks.pop()
            peaks.append((k, magnitude))
            if peaks[0][0] < oldest:
                peaks.popleft()
        self._buffer[k % w] = values
        self._count = k + 1
        self._state_cache = None

    def _state(self) -> VibrationState:
        n_in = min(self._count, self.window_samples)
        if n_in == 0:
            zeros = np.zeros(self.n)
            return VibrationState(zeros, zeros, zeros, zeros, zeros, ("A",) * self.n, "A", False)
        mean = np.array(self._sum) / n_in
        mean_sq = np.maximum(np.array(self._sq) / n_in, 0.0)
        rms = np.sqrt(mean_sq)
        rms_ac = np.sqrt(np.maximum(mean_sq - mean * mean, 0.0))
        peak = np.array([p[0][1] for p in self._peaks])
        ratio = peak / self.clearance_q_m
        zones = tuple(zone_of(r) for r in ratio)
        worst = max(zones)               # "A" < "B" < "C" < "D"
        return VibrationState(mean, rms, rms_ac, peak, ratio, zones, worst,
                              self._count >= self.window_samples)
