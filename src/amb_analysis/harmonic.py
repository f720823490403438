"""Figures of the harmonic feed-forward (README "Periodic machining forces"): attenuation at
the excited harmonics over noise seeds, and the sensitivity with and without it.

    python -m amb_analysis.harmonic attenuation --case drilling --seeds 10
    python -m amb_analysis.harmonic sensitivity --case drilling --axis dy

Attenuation: `amb_loop.machining.attenuation_db` per seed (the cascade alone and with the
feed-forward, the same noise), over the window [t0, duration); a line counts as excited when
the cascade's amplitude stands at least 20 dB above the noise-driven motion on the lines next
to it. Sensitivity: the output sensitivity S = q_c / n of one axis (n injected at the
controller's input, as `offline.sensitivity_frf`) on a multisine of 0.25 Hz resolution, after
a transient long enough for the feed-forward to have settled, while the spindle turns (no
cutting force).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from amb_controller.harmonic import HarmonicSettings
from amb_controller.parameters import ControllerSettings
from amb_loop import sim
from amb_loop.machining import (
    DEFAULT_RUNS,
    MACHINING_CASES,
    attenuation_db,
    run_machining,
)

from .frf import Multisine, measure_matrix, sensitivity_peak

__all__ = ["attenuation_over_seeds", "sensitivity_with_spindle"]

def attenuation_over_seeds(case: str, seeds=range(10), excited_db: float = 20.0) -> dict:
    """Per order and DOF over the seeds: the cascade's median amplitude, the worst (largest)
    attenuation in dB of the lines excited in every seed, and per DOF the largest ratios of
    peak |q| and of the RMS over the window (feed-forward / cascade)."""
    duration, t0 = DEFAULT_RUNS[case]
    results, peaks, rms = [], [], []
    for seed in seeds:
        cascade = run_machining(case, seed=seed, duration_s=duration, feedforward=False)
        ff = run_machining(case, seed=seed, duration_s=duration)
        results.append(attenuation_db(cascade, ff, t0, duration))
        late = cascade.record.t >= t0
        peaks.append(np.abs(ff.record.q[late]).max(axis=0)
                     / np.abs(cascade.record.q[late]).max(axis=0))
        rms.append(np.sqrt(np.mean(ff.record.q[late] ** 2, axis=0)
                           / np.mean(cascade.record.q[late] ** 2, axis=0)))
    above = np.array([r["above_floor_db"] for r in results])
    db = np.array([r["db"] for r in results])
    excited = np.all(above >= excited_db, axis=0)
    return {"case": case, "seeds": list(seeds), "window_s": [t0, duration],
            "orders": results[0]["orders"],
            "cascade_median": np.median([r["cascade"] for r in results], axis=0).tolist(),
            "above_floor_min_db": above.min(axis=0).tolist(),
            "excited": excited.tolist(),
            "attenuation_worst_db": db.max(axis=0).tolist(),
            "attenuation_median_db": np.median(db, axis=0).tolist(),
            "worst_excited_db": float(db.max(axis=0)[excited].max()),
            "peak_ratio_max": np.max(peaks, axis=0).tolist(),
            "rms_ratio_max": np.max(rms, axis=0).tolist()}


def sensitivity_with_spindle(case: str, axis: str, f_max_hz: float, seed: int = 0,
                             transient_s: float = 6.0,
                             harmonic: HarmonicSettings | None = None) -> dict:
    """Peak of |S| of `axis` (1 Hz .. f_max_hz, 0.25 Hz lines) for the cascade alone and with
    the feed-forward (`harmonic` settings) while the spindle of `case` turns."""
    spec = MACHINING_CASES[case]
    model = spec.model()
    j = sim.AXES.index(axis)
    t_s = model.sample_time_s
    period = round(4.0 / t_s)
    lines = np.arange(4, round(f_max_hz * 4.0) + 1)
    amplitude = 0.02 * float(model.clearance_q_m[j])
    excitation = Multisine(t_s, period, (lines,), (amplitude,))
    settings = ControllerSettings(t_sigma_s=spec.t_sigma_s)
    out = {"case": case, "axis": axis}
    for name, spindle_on in (("cascade", False), ("feedforward", True)):
        def run(u, spindle_on=spindle_on):
            n = len(u)
            q_inject = np.zeros((n, 5))
            q_inject[:, j] = u[:, 0]
            spindle = (np.column_stack([np.full(n, spec.speed_rpm), np.full(n, spec.teeth)])
                       if spindle_on else None)
            record, _ = sim.run_signals(model, n_samples=n, settings=settings, seed=seed,
                                        settle_s=0.05 + 25.0 * spec.t_sigma_s, q_inject=q_inject,
                                        spindle=spindle, harmonic_settings=harmonic)
            return record.q_controller[:, j:j + 1]

        frf = measure_matrix(run, excitation, n_periods=2,
                             transient_samples=round(transient_s / t_s))
        f, s = frf.frequency_hz[0], frf.response[0, 0]
        peak = sensitivity_peak(f, s)
        harmonics = spec.speed_rpm / 60.0 * np.array([1, spec.teeth])
        at = [float(20 * np.log10(np.abs(s[np.argmin(np.abs(f - h))]))) for h in harmonics]
        out[name] = {"peak_db": peak.peak_db, "peak_hz": peak.frequency_hz, "zone": peak.zone,
                     "at_harmonics_hz": harmonics.tolist(), "at_harmonics_db": at}
    out["peak_rise_db"] = out["feedforward"]["peak_db"] - out["cascade"]["peak_db"]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    a = sub.add_parser("attenuation")
    a.add_argument("--case", choices=sorted(MACHINING_CASES), default="drilling")
    a.add_argument("--seeds", type=int, default=10)
    s = sub.add_parser("sensitivity")
    s.add_argument("--case", choices=sorted(MACHINING_CASES), default="drilling")
    s.add_argument("--axis", choices=sim.AXES, default="dy")
    s.add_argument("--f-max", type=float, default=80.0, metavar="HZ")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--max-rise-db", type=float, default=None, metavar="DB",
                   help="harmonic.max_sensitivity_rise_db (default: the parameter's)")
    args = parser.parse_args(argv)
    if args.what == "attenuation":
        result = attenuation_over_seeds(args.case, range(args.seeds))
    else:
        harmonic = (None if args.max_rise_db is None
                    else HarmonicSettings(max_sensitivity_rise_db=args.max_rise_db))
        result = sensitivity_with_spindle(args.case, args.axis, args.f_max, seed=args.seed,
                                          harmonic=harmonic)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
