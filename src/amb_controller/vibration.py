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

import amb_kernel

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
        self._dof = np.arange(c.size)
        self.n = c.size
        self._library = amb_kernel.library()   # C or Python for `push` (amb_kernel)
        self.reset()

    @property
    def kernel(self) -> str:
        """"c" where `push` runs in the C kernel (amb_kernel), else "numpy" (its Python
        lines)."""
        return "numpy" if self._library is None else "c"

    def reset(self) -> None:
        self._kernel = None      # `_KernelPush` while the window lives in its buffers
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
        count, _, _, peaks = self._window()
        if count == 0:
            return "A"
        return zone_of(max(p / c for p, c in zip(peaks, self._clearance_list)))

    def _window(self) -> tuple[int, list, list, list]:
        """(samples seen, the sums of q and q^2, the window's peak |q|) per DOF, from the
        kernel's buffers or the Python lines'."""
        kernel = self._kernel
        if kernel is not None:
            return (int(kernel.struct.count), kernel.sums[0].tolist(), kernel.sums[2].tolist(),
                    kernel.peak_value[self._dof, kernel.head.astype(int)].tolist())
        return (self._count, self._sum, self._sq,
                [p[0][1] if p else 0.0 for p in self._peaks])

    def push(self, q) -> None:
        """Add one sample q (n,) (m, rad) without computing the statistics (cheap)."""
        if (self._library is not None and type(q) is np.ndarray and q.shape == (self.n,)
                and q.dtype == np.float64):
            kernel = self._kernel or self._enter_kernel()
            kernel.x[:] = q
            if not kernel.call():     # the lines below in C
                self._state_cache = None
                return
        self._leave_kernel()          # the Python lines, from the same window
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
        # on floats, as numpy's elementwise lines would round them (0.07 ms of a 2 kHz
        # period in numpy calls on 5-vectors, once every `vibration_decimation` samples)
        count, total, total_sq, peaks = self._window()
        n_in = min(count, self.window_samples)
        if n_in == 0:
            zeros = np.zeros(self.n)
            return VibrationState(zeros, zeros, zeros, zeros, zeros, ("A",) * self.n, "A", False)
        mean = [s / n_in for s in total]
        mean_sq = [max(s / n_in, 0.0) for s in total_sq]
        rms = [math.sqrt(s) for s in mean_sq]
        rms_ac = [math.sqrt(max(s - m * m, 0.0)) for s, m in zip(mean_sq, mean)]
        ratio = [p / c for p, c in zip(peaks, self._clearance_list)]
        zones = tuple(zone_of(r) for r in ratio)
        worst = max(zones)               # "A" < "B" < "C" < "D"
        return VibrationState(np.array(mean), np.array(rms), np.array(rms_ac), np.array(peaks),
                              np.array(ratio), zones, worst, count >= self.window_samples)

    # -- the C kernel -----------------------------------------------------------------------------
    def _enter_kernel(self) -> _KernelPush:
        """The window of the Python lines into a new binding of the kernel."""
        self._kernel = _KernelPush(self)
        return self._kernel

    def _leave_kernel(self) -> None:
        """The window back from the kernel's buffers into the Python lines' (before they run
        a sample)."""
        kernel, self._kernel = self._kernel, None
        if kernel is None:
            return
        self._count = int(kernel.struct.count)
        self._sum, self._sum_c, self._sq, self._sq_c = kernel.sums.tolist()
        self._buffer = kernel.ring.tolist()
        cap = self.window_samples + 1
        self._peaks = [deque((int(kernel.peak_index[j, (h + i) % cap]),
                              float(kernel.peak_value[j, (h + i) % cap]))
                             for i in range(int(length)))
                       for j, (h, length) in enumerate(zip(kernel.head.astype(int),
                                                           kernel.len))]


class _KernelPush:
    """`VibrationMonitor.push` as one call of the C kernel (`amb_vibration_push`, kernel.c) on
    buffers holding the window: the ring of samples, the four Kahan sums and each DOF's deque
    of peak candidates, filled from the Python lines' when bound."""

    def __init__(self, monitor: VibrationMonitor):
        n, w = monitor.n, monitor.window_samples
        self.x = np.zeros(n)
        self.ring = np.array(monitor._buffer, dtype=float).reshape(w, n)
        self.sums = np.array([monitor._sum, monitor._sum_c, monitor._sq, monitor._sq_c],
                             dtype=float)
        self.peak_index, self.peak_value = np.zeros((n, w + 1)), np.zeros((n, w + 1))
        self.head, self.len = np.zeros(n), np.zeros(n)
        for j, peaks in enumerate(monitor._peaks):
            self.len[j] = len(peaks)
            for i, (index, value) in enumerate(peaks):
                self.peak_index[j, i], self.peak_value[j, i] = index, value
        self.call = monitor._library.bind(
            "amb_vibration_push", x=self.x, ring=self.ring, sums=self.sums,
            peak_index=self.peak_index, peak_value=self.peak_value, head=self.head,
            len=self.len, count=float(monitor._count), n=n, w=w)
        self.struct = self.call.keep[0]
