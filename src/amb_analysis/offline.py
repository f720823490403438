"""Excite the one closed loop (`amb_loop`) and measure what it does.

`run_excited` runs the loop of `amb sim` (`amb_loop.sim.run_signals`: from the same equilibrium
start, references as given) with arbitrary per-sample signals:

- ``q_ref`` (n, 5): position reference (m, rad) -- the closed-loop matrix, Fig. 15/17/18;
- ``f_dist`` (n, 5): disturbance force on the plant (N, N m) -- compliance, Fig. 10/14;
- ``q_inject`` (n, 5): added to the measured position at the controller input: the loop is
  broken there, as ISO 14839-3 measures the sensitivity S = 1/(1+L) per axis: the controller
  sees ``q_meas + n`` and S = (q_meas + n) / n;
- ``f_inject`` (n, 5): added to the controller output (the input sensitivity, same peak per axis
  for a decoupled loop).

Every array follows the loop's time convention: row k is sample k at t_k = k T_S (the true pose
before the step from t_k), so input and response share their instants.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from amb_controller.parameters import ControllerSettings
from amb_loop import sim
from amb_loop.closed_loop import LoopRecord

from .frf import (
    FrequencyResponse,
    Multisine,
    SensitivityPeak,
    measure_matrix,
    sensitivity_peak,
)

__all__ = ["AXES", "closed_loop_frf", "compliance_frf", "default_multisine",
           "run_excited", "sensitivity_frf", "sensitivity_peaks"]

AXES = sim.AXES


def run_excited(*, config: str | Path = sim.DEFAULT_CONFIG, model=None,
                settings: ControllerSettings | None = None, mode: str = "cascade",
                t_sigma_s=5e-3, reference_prefilter: bool = True, plant: str = "full",
                added_mass_kg: float = 0.0, adapt_mass: bool = False, n_samples: int | None = None,
                q_ref=None, f_dist=None, q_inject=None, f_inject=None, settle_s: float = 0.1,
                seed: int = 0, noise: bool = True, plant_model=None) -> LoopRecord:
    """Run the loop with per-sample excitation (arrays (n, 5), None for zero); the record of
    the measured part (`amb_loop.closed_loop.LoopRecord`, k from 0).

    Parameters
    ----------
    plant : {"full", "ideal", "linear"}
        As `amb sim --plant`.
    added_mass_kg : float
        Workpiece carried by the plant (centred, rigid).
    adapt_mass : bool
        The controller knows the workpiece (its model includes it): the mass-adapted cascade.
        Otherwise it keeps the nominal model, as `amb sim --added-mass` does.
    settings : ControllerSettings, optional
        Overrides mode / t_sigma_s / reference_prefilter.
    plant_model : TableModel, optional
        What the plant really is (another force law, a workpiece anywhere), while the controller
        keeps `model` (`amb commission`); overrides `added_mass_kg` and `adapt_mass`.
    """
    signals = [q_ref, f_dist, q_inject, f_inject]
    n = n_samples or next((len(s) for s in signals if s is not None), None)
    if n is None:
        raise ValueError("run_excited: give n_samples or at least one excitation array")
    nominal = model if model is not None else sim.load_model(config)
    known = None
    if plant_model is not None:
        known = nominal
    else:
        plant_model = nominal.with_payload(added_mass_kg) if added_mass_kg else nominal
    scenario = sim.Scenario(config=config, mode=mode, t_sigma_s=t_sigma_s, plant=plant, seed=seed,
                            noise=noise, reference_prefilter=reference_prefilter,
                            settings=settings)
    if known is None:
        known = plant_model if adapt_mass else nominal
    record, _wall = sim.run_signals(
        known, n_samples=n,
        settings=scenario.controller_settings(), plant=plant, plant_model=plant_model,
        seed=seed, noise=noise, settle_s=settle_s, q_ref=q_ref, f_dist=f_dist,
        q_inject=q_inject, f_inject=f_inject)
    return record


# -- frequency responses --------------------------------------------------------------------------
def default_multisine(model, amplitude, *, period_s: float = 1.0, f_min_hz: float = 1.0,
                      f_max_hz: float = 300.0, n_lines: int = 40,
                      simultaneous: bool = False) -> Multisine:
    """Log-spaced multisine for the 5 DOF at the model's T_S (amplitude (5,) or scalar)."""
    return Multisine.log_spaced(model.sample_time_s, period_s, f_min_hz, f_max_hz, n_lines,
                                amplitude=np.broadcast_to(amplitude, (5,)), n_inputs=5,
                                simultaneous=simultaneous)


def _frf(channel: str, response: str, excitation: Multisine | None, default_amplitude,
         n_periods: int, progress, options) -> FrequencyResponse:
    model = options.get("model") or sim.load_model(options.get("config", sim.DEFAULT_CONFIG))
    options = dict(options, model=model)
    excitation = excitation or default_multisine(model, default_amplitude(model))

    def run(u):
        result = run_excited(**{channel: u}, **options)
        return getattr(result, response)

    names = tuple(AXES)
    return measure_matrix(run, excitation, n_periods=n_periods, input_names=names,
                          output_names=names, progress=progress)


def closed_loop_frf(excitation: Multisine | None = None, *, n_periods: int = 2, progress=None,
                    **options) -> FrequencyResponse:
    """Reference-to-position matrix q_i / q_ref,j (the paper's matrix frequency response).

    Default excitation: 1-300 Hz, 40 lines, 1 s period, peak 5 % of each DOF's clearance.
    `options` go to `run_excited` (mode, t_sigma_s, plant, added_mass_kg, ...).
    """
    return _frf("q_ref", "q", excitation, lambda m: 0.05 * np.asarray(m.clearance_q_m),
                n_periods, progress, options)


def compliance_frf(excitation: Multisine | None = None, *, n_periods: int = 2, progress=None,
                   **options) -> FrequencyResponse:
    """Disturbance-force-to-position matrix q_i / F_dist,j (m/N, rad/(N m), ...): the inverse of
    the dynamic stiffness. Default excitation peak: 2 % of each DOF's force limit."""
    return _frf("f_dist", "q", excitation, lambda m: 0.02 * np.asarray(m.force_limit_q),
                n_periods, progress, options)


def sensitivity_frf(excitation: Multisine | None = None, *, n_periods: int = 2, progress=None,
                    **options) -> FrequencyResponse:
    """Output sensitivity S = (q_meas + n) / n with n injected at the controller input.

    Default excitation peak: 2 % of each DOF's clearance (S peaks near 2-3 amplify it).
    """
    return _frf("q_inject", "q_controller", excitation,
                lambda m: 0.02 * np.asarray(m.clearance_q_m), n_periods, progress, options)


def sensitivity_peaks(frf: FrequencyResponse) -> dict[str, SensitivityPeak]:
    """Peak of |S_jj| per axis with its ISO 14839-3 zone."""
    freqs, diag = frf.diagonal()
    return {name: sensitivity_peak(freqs[j], diag[j]) for j, name in enumerate(frf.input_names)}
