"""Sensor core: rotor pose from the six sensor signals, q = J_SB x_s (2), and its rate by a
filtered backward difference; a faulty sensor is found and left out (`amb_sensors.fault`).
No rclpy."""

from __future__ import annotations

import math

import numpy as np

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
        self.set_model(model)
        self.reset()

    @property
    def health(self) -> SensorHealth:
        """Which sensors are excluded, whether the pose is observable (`SensorHealth`)."""
        return HEALTHY if self._detector is None else self._detector.health

    @property
    def detector(self) -> SensorFaultDetector | None:
        return self._detector

    def reset_faults(self) -> None:
        """All six sensors in use again (after a repair)."""
        if self._detector is not None:
            self._detector.reset()
        self._j_sb = self._j_sb_all

    def set_model(self, model: TableModel) -> None:
        """Take J_SB and T_S from another model (the filter state and the excluded sensors are
        kept)."""
        self._j_sb_all = np.array(model.J_SB)
        self._j_sb = (self._j_sb_all if self._detector is None or not self._detector.health.excluded
                      else self._detector.j_sb)
        self._ts = model.sample_time_s
        # the filter factor of one sample spacing, the usual case (computed once)
        self._alpha_1 = (math.exp(-self._ts / self.velocity_filter_s)
                         if self.velocity_filter_s > 0.0 else 0.0)

    def reset(self) -> None:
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
