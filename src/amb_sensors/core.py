"""Sensor core: rotor pose from the six sensor signals, q = J_SB x_s (2), and its rate by a
filtered backward difference; a faulty sensor is found and left out (`amb_sensors.fault`).
No rclpy."""

from __future__ import annotations

import math

import numpy as np

import amb_kernel
from amb_model import TableModel

from .fault import HEALTHY, SensorFaultDetector, SensorFaultSettings, SensorHealth


class SensorDataError(ValueError):
    """A sensor sample is not 6 finite values, or the sample spacing is not a positive count."""


class SensorTransform:
    """``update(x_s) -> (q, dq)`` once per sample.

    Parameters
    ----------
    model : TableModel
        Provides J_SB (5, 6), T_S and the default velocity filter time constant.
    velocity_filter_s : float, optional
        Time constant T_v (s) of the first-order filter on the backward difference, discretised
        exactly for a held input: ``dq_k = alpha dq_(k-1) + (1 - alpha) (q_k - q_(k-1)) / dt``,
        ``alpha = exp(-dt / T_v)``; 0 gives the plain backward difference.  Default: the model's
        ``velocity_filter_s``.
    fault_detection : SensorFaultSettings, True or False
        Find a faulty sensor and go on with the others' J_SB (`amb_sensors.fault`); True: the
        default settings (the default), False: off (q = J_SB x_s with all six, always).

    Notes
    -----
    The first sample after construction or ``reset`` gives dq = 0.  `health` says which sensors
    are left out; once a sensor is excluded, q comes from the others (2) until `reset_faults`.
    """

    def __init__(self, model: TableModel, velocity_filter_s: float | None = None,
                 fault_detection: SensorFaultSettings | bool = True) -> None:
        tv = model.velocity_filter_s if velocity_filter_s is None else float(velocity_filter_s)
        if not (math.isfinite(tv) and tv >= 0.0):
            raise ValueError(f"SensorTransform: velocity_filter_s must be >= 0 s, got {tv!r}")
        self.velocity_filter_s = tv
        if fault_detection is True:
            fault_detection = SensorFaultSettings()
        self._detector = (SensorFaultDetector(
            model.C_sensors, model.clearance_q_m, model.sensor_noise_std_m,
            model.sensor_quantisation_m, model.sample_time_s, fault_detection)
            if fault_detection else None)
        self._library = amb_kernel.library()   # C or Python for `update` (amb_kernel)
        self._kernel = None        # `_KernelUpdate` while the state lives in its buffers
        self.set_model(model)
        self.reset()

    @property
    def health(self) -> SensorHealth:
        """Which sensors are excluded, whether the pose is observable (`SensorHealth`)."""
        return HEALTHY if self._detector is None else self._detector.health

    @property
    def detector(self) -> SensorFaultDetector | None:
        """The fault detector (None: detection off), its state up to date."""
        self._leave_kernel()
        return self._detector

    @property
    def kernel(self) -> str:
        """"c" where `update` runs in the C kernel (amb_kernel), else "numpy" (its Python
        lines)."""
        return "numpy" if self._library is None else "c"

    def reset_faults(self) -> None:
        """All six sensors in use again (after a repair)."""
        self._leave_kernel()
        if self._detector is not None:
            self._detector.reset()
        self._j_sb = self._j_sb_all

    def set_model(self, model: TableModel) -> None:
        """Take J_SB and T_S from another model (the filter state and the excluded sensors are
        kept)."""
        self._leave_kernel()
        self._j_sb_all = np.array(model.J_SB)
        self._j_sb = (self._j_sb_all if self._detector is None or not self._detector.health.excluded
                      else self._detector.j_sb)
        self._ts = model.sample_time_s
        # the filter factor of one sample spacing, the usual case (computed once)
        self._alpha_1 = (math.exp(-self._ts / self.velocity_filter_s)
                         if self.velocity_filter_s > 0.0 else 0.0)

    def reset(self) -> None:
        self._leave_kernel()       # the detector's state goes on
        self._q_prev = None        # the last pose and rate, as lists of 5 floats
        self._dq = [0.0] * 5

    def update(self, x_s, samples_since_last: int = 1):
        """Pose and rate from one sample.

        Parameters
        ----------
        x_s : array_like (6,)
            Sensor signals S1..S6 (m).
        samples_since_last : int
            Sample periods since the previous update (> 1 after missed samples), so the
            difference is taken over the real spacing.

        Returns
        -------
        q : ndarray (5,)
            (d_x, d_y, d_z, phi_x, phi_y) in (m, m, m, rad, rad).
        dq : ndarray (5,)
            Its rate (m/s, rad/s).
        """
        if (self._library is not None and samples_since_last == 1
                and type(samples_since_last) is int and type(x_s) is np.ndarray
                and x_s.shape == (6,) and x_s.dtype == np.float64):
            kernel = self._kernel or self._enter_kernel()
            kernel.x[:] = x_s
            if not kernel.call():   # nothing found: the whole sample, the lines below in C
                return kernel.q.copy(), kernel.dq.copy()
        self._leave_kernel()        # the Python lines on this sample, from the same state
        x = np.asarray(x_s, dtype=float)
        # a sum is finite only if every element is (inf - inf is nan); the elementwise check
        # only runs for sums that overflow
        if x.shape != (6,) or not (math.isfinite(sum(x.tolist())) or np.isfinite(x).all()):
            raise SensorDataError(f"SensorTransform.update: expected 6 finite sensor signals "
                                  f"(m), got {x_s!r}")
        if self._detector is not None and self._detector.check(x):
            self._j_sb = self._detector.j_sb      # (2) on the healthy rows
        q = self._j_sb.dot(x)                                        # (2)
        q_now = q.tolist()
        q_prev = self._q_prev
        if q_prev is None:
            self._q_prev, self._dq = q_now, [0.0] * 5
            return q, np.zeros(5)
        if samples_since_last == 1 and type(samples_since_last) is int:
            dt, alpha = self._ts, self._alpha_1
        elif isinstance(samples_since_last, (int, np.integer)) and samples_since_last > 0:
            dt = samples_since_last * self._ts
            alpha = (math.exp(-dt / self.velocity_filter_s) if self.velocity_filter_s > 0.0
                     else 0.0)
        else:
            raise SensorDataError("SensorTransform.update: samples_since_last must be an "
                                  f"int > 0, got {samples_since_last!r}")
        self._q_prev = q_now
        # on the 5 floats (numpy's call overhead dominates 5-vectors)
        if self.velocity_filter_s > 0.0:
            # dq_k = alpha dq_(k-1) + (1 - alpha) (q_k - q_(k-1)) / dt
            gain = 1.0 - alpha
            self._dq = [d * alpha + ((now - prev) / dt) * gain
                        for d, now, prev in zip(self._dq, q_now, q_prev)]
        else:
            self._dq = [(now - prev) / dt for now, prev in zip(q_now, q_prev)]
        return q, np.array(self._dq)

    # -- the C kernel ---------------------------------------------------------------------------
    def _enter_kernel(self) -> _KernelUpdate:
        """The state and the settings of this sample into a new binding of the kernel."""
        self._kernel = _KernelUpdate(self)
        return self._kernel

    def _leave_kernel(self) -> None:
        """The state back from the kernel's buffers into the Python lines' (before the Python
        lines run a sample, a reset, a new model, or someone reads the detector)."""
        kernel, self._kernel = self._kernel, None
        if kernel is None:
            return
        st = kernel.struct
        if st.have_q_prev:
            self._q_prev, self._dq = kernel.q_prev.tolist(), kernel.dq.tolist()
        d = self._detector
        if d is not None and st.have_prev:
            d._prev, d._energy = kernel.prev.tolist(), kernel.energy.tolist()
            d._same = [int(v) for v in kernel.same]
            d._above, d._since_residual = int(st.above), int(st.since_residual)
            d._mean, d.residual_m = st.mean, st.residual


class _KernelUpdate:
    """`SensorTransform.update` with its detector's check as one call of the C kernel
    (`amb_sensors_update`, kernel.c), on buffers holding the transform's and the detector's
    per-sample state, filled from them when bound (the settings: J_SB in use, the healthy set,
    the parity vector, the thresholds, as the Python lines hold them now)."""

    def __init__(self, transform: SensorTransform):
        d = transform._detector
        self.x = np.zeros(6)
        self.q, self.q_prev, self.dq = np.zeros(5), np.zeros(5), np.zeros(5)
        have_q_prev = transform._q_prev is not None
        if have_q_prev:
            self.q_prev[:], self.dq[:] = transform._q_prev, transform._dq
        self.jt = amb_kernel.column_major(transform._j_sb)
        if d is not None:
            self.w, self.range = np.array(d._w_now, float), np.array(d.range_m, float)
            self.healthy = np.array(d.healthy, float)
            self.redundant = np.array(d._redundant, float)
            self.prev = np.array(d._prev if d._prev is not None else [0.0] * 6, float)
            self.same, self.energy = np.array(d._same, float), np.array(d._energy, float)
            settings = d.settings
            detector = {
                "residual": d.residual_m, "mean": d._mean, "above": float(d._above),
                "since_residual": float(d._since_residual),
                "stuck_residual": d.stuck_residual_m, "threshold": d.threshold_m,
                "drift_threshold": d.drift_threshold_m, "a_drift": d._a_drift,
                "a_burst": d._a_burst, "burst_ratio": settings.burst_ratio,
                "stuck_samples": float(settings.stuck_samples),
                "persist_samples": float(settings.persist_samples), "detect": 1,
                "parity": int(d.parity), "inconsistent": int(d.health.inconsistent),
                "have_prev": int(d._prev is not None)}
        else:
            self.w = self.range = self.healthy = self.redundant = np.zeros(6)
            self.prev, self.same, self.energy = np.zeros(6), np.zeros(6), np.zeros(6)
            detector = {"detect": 0}
        self.call = transform._library.bind(
            "amb_sensors_update", x=self.x, jt=self.jt, w=self.w, range=self.range,
            healthy=self.healthy, redundant=self.redundant, prev=self.prev, same=self.same,
            energy=self.energy, q_prev=self.q_prev, dq=self.dq, q=self.q,
            alpha=transform._alpha_1, dt=transform._ts,
            filtered=int(transform.velocity_filter_s > 0.0), have_q_prev=int(have_q_prev),
            **detector)
        self.struct = self.call.keep[0]
