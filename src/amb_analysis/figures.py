"""The simulated analogues of the paper's figures (`amb figures OUTDIR`).

Each figure function runs the offline closed loop of the cores (amb_loop.sim, full plant:
nonlinear force law, current loops, sensor filter and noise, sampling, one sample of delay),
draws a PNG with the paper's quantities, units and cases, and returns a :class:`FigureResult`
with the plotted data and a JSON-friendly summary, so tests can check the content.

=========  ====================================================================================
fig08      dz steps, cascade, T_sigma = 4, 6, 8 ms (RTP1): 40 um reference, 1 kN force; (21)/(22)
fig09      cascade, 40 um reference step without prefilter, nominal and +1000 kg (RTP1)
fig10      cascade, 2 kN force step, nominal, +1000 kg, +1000 kg with the mass-adapted controller
fig11      sliding mode, 40 um reference step, nominal and +1000 kg
fig12      sliding mode, 2 kN force step, nominal and +1000 kg
fig14      RTP2 drilling (30 mm drill, T_sigma = 12 ms): d_y and i_y (coil M10) over time
fig15      5x5 matrix frequency response, cascade on the coupled plant (Table 2) vs (21)
fig17      the same, linear coupled model (32) vs the full plant
fig18      decoupled control (full mass matrix (32) in the velocity loop) vs cascade
fig_sens   sensitivity |S| per axis (ISO 14839-3 zone limits), cascade and decoupled
fig_margins  per table (RTP1, RTP2) and mode: sensitivity peak and zone per axis at the paper's
           5 ms and at MARGIN_T_SIGMA_S (3 ms on dz, 2.7 ms on the tilts); off-diagonal peaks with and
           without decoupling at the latter (Table 2 offsets, RTP2's assumed ones)
=========  ====================================================================================
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.signal

from amb_controller.parameters import MARGIN_T_SIGMA_S, MODES, ControllerSettings
from amb_loop import sim
from amb_model.configs import DEFAULT_CONFIG
from amb_plant_sim.drilling import DrillingProcess, drilling_force_q

from . import offline
from .frf import ISO_14839_3_ZONE_LIMITS, FrequencyResponse, Multisine, db

__all__ = ["FIGURES", "FigureResult", "coupling_summary", "make_figures", "matrix_excitation",
           "matrix_plot"]

CONFIG_DIR = DEFAULT_CONFIG.parent
RTP1 = CONFIG_DIR / "rtp1.yaml"
RTP2 = CONFIG_DIR / "rtp2.yaml"
STEP_M = 40e-6  # Fig. 9, 11
FORCE_N = 2000.0  # Fig. 10, 12
FIG8_FORCE_N = 1000.0  # Fig. 8 gives no amplitude; 2 kN at T_sigma = 8 ms reaches the bearings
ADDED_KG = 1000.0  # Fig. 9-12
T_STEP_S = 0.02
DURATION_S = 0.2
DPI = 80
COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")


@dataclass
class FigureResult:
    """One figure: name, title, PNG path, plotted data (arrays) and summary numbers."""

    name: str
    title: str
    path: Path | None
    data: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)


# -- closed forms ---------------------------------------------------------------------------------
def _step(num, den, t):
    """Unit step response at times t (s); zero before t = 0."""
    t = np.asarray(t, dtype=float)
    t_end = max(float(t.max()), 1e-3)
    grid = np.linspace(0.0, t_end, 2001)
    y = scipy.signal.step((num, den), T=grid)[1]
    return np.where(t >= 0.0, np.interp(t, grid, y), 0.0)


def cascade_reference_step(t, t_sigma, m_plant, m_ctrl, prefilter: bool, amplitude=1.0):
    """Linear cascade (19)-(20) on m_plant s^2 q = F (K_s compensated), controller sized for m_ctrl.

    q/r = g (P s + I) / (m_p s^3 + g s^2 + g P s + g I), g = m_ctrl / T_sigma; with the prefilter
    1/(1 + 4 T s) in front. m_plant = m_ctrl and the prefilter give (21).
    """
    g, p, i = m_ctrl / t_sigma, 1 / (2 * t_sigma), 1 / (8 * t_sigma**2)
    num = np.array([g * p, g * i])
    den = np.array([m_plant, g, g * p, g * i])
    if prefilter:
        den = np.polymul(den, [4 * t_sigma, 1.0])
    return amplitude * _step(num, den, t)


def cascade_force_step(t, t_sigma, m_plant, m_ctrl, amplitude=1.0):
    """q/F = s / (m_p s^3 + g s^2 + g P s + g I); m_plant = m_ctrl gives (22)."""
    g, p, i = m_ctrl / t_sigma, 1 / (2 * t_sigma), 1 / (8 * t_sigma**2)
    return amplitude * _step([1.0, 0.0], [m_plant, g, g * p, g * i], t)


def cascade_sensitivity(f_hz, t_sigma, m, k_s):
    """S = 1/(1+L) at the controller input of the linear cascade with K_s feed-forward:
    L = (C + k_s) / (m s^2 - k_s), C = (m/T)(s + P_q + I_q/s), so
    S = (m s^2 - k_s) / (m s^2 + (m/T)(s + P_q + I_q/s)) (per DOF, no small time constants)."""
    s = 2j * np.pi * np.asarray(f_hz)
    p, i = 1 / (2 * t_sigma), 1 / (8 * t_sigma**2)
    return (m * s**2 - k_s) / (m * s**2 + (m / t_sigma) * (s + p + i / s))


def closed_loop_21(f_hz, t_sigma):
    """(21) G_c(j w)."""
    s = 2j * np.pi * np.asarray(f_hz)
    return 1.0 / (1 + 4 * t_sigma * s + 8 * t_sigma**2 * s**2 + 8 * t_sigma**3 * s**3)


# -- plotting helpers -----------------------------------------------------------------------------
def new_figure(width_in, height_in):
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")


def save_figure(fig, outdir: Path | None, name: str, dpi: int = DPI) -> Path | None:
    if outdir is None:
        return None
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    path = outdir / f"{name}.png"
    fig.savefig(path, dpi=dpi, pil_kwargs={"optimize": True})
    return path


def _after_step(result, t_step_s=T_STEP_S):
    """(t in ms from the step, dz) of a SimResult, a few ms before the step included."""
    keep = result.t >= t_step_s - 0.005
    return (result.t[keep] - t_step_s) * 1e3, result.q[keep]


def _noise_rms(result, axis: int, t_step_s=T_STEP_S) -> float:
    """RMS of the position before the step (the steady-state noise / chattering level)."""
    before = result.t < t_step_s
    q = result.q[before, axis]
    return float(np.std(q)) if q.size > 1 else 0.0


def _simulate(**kw):
    kw.setdefault("duration_s", DURATION_S + T_STEP_S)
    kw.setdefault("ref_step_at_s", T_STEP_S)
    if kw.get("force_step"):
        kw.setdefault("force_step_at_s", T_STEP_S)
    return sim.simulate(**kw)


def _metrics(result):
    keys = ("stable", "overshoot", "rise_time_s", "settling_time_s", "peak_displacement",
            "dynamic_stiffness", "actuator_saturated", "contact")
    return {k: result.summary[k] for k in keys if k in result.summary}


# -- Fig. 8 ---------------------------------------------------------------------------------------
def fig08(outdir=None, quick=False, cache=None) -> FigureResult:
    """Control and disturbance step responses for T_sigma = 4, 6, 8 ms (RTP1, d_z)."""
    model = sim.load_model(RTP1)
    m = model.mass_kg
    fig = new_figure(9.0, 3.6)
    ax_c, ax_d = fig.subplots(1, 2)
    data, summary = {}, {}
    for color, t_sigma in zip(COLORS, (4e-3, 6e-3, 8e-3)):
        ref = _simulate(config=RTP1, model=model, t_sigma_s=t_sigma, ref_step=STEP_M)
        dist = _simulate(config=RTP1, model=model, t_sigma_s=t_sigma, force_step=FIG8_FORCE_N)
        t_ms, q_ref = _after_step(ref)
        _, q_dist = _after_step(dist)
        tau = t_ms * 1e-3
        ideal_c = cascade_reference_step(tau, t_sigma, m, m, True, STEP_M)
        ideal_d = cascade_force_step(tau, t_sigma, m, m, FIG8_FORCE_N)
        label = f"T_sigma = {t_sigma * 1e3:.0f} ms"
        ax_c.plot(t_ms, q_ref[:, 2] * 1e6, color=color, label=label)
        ax_c.plot(t_ms, ideal_c * 1e6, color=color, ls="--", lw=0.8)
        ax_d.plot(t_ms, q_dist[:, 2] * 1e6, color=color, label=label)
        ax_d.plot(t_ms, ideal_d * 1e6, color=color, ls="--", lw=0.8)
        key = f"{t_sigma * 1e3:.0f}ms"
        data[key] = {"t_ms": t_ms, "control_dz_m": q_ref[:, 2], "disturbance_dz_m": q_dist[:, 2],
                     "ideal_control_m": ideal_c, "ideal_disturbance_m": ideal_d}
        summary[key] = {"control": _metrics(ref), "disturbance": _metrics(dist),
                        "ideal_overshoot": float(ideal_c.max() / STEP_M - 1),
                        "ideal_peak_displacement": float(ideal_d.max())}
    ax_c.set(title="control: 40 um reference step (prefilter, (21) dashed)", xlabel="t (ms)",
             ylabel="d_z (um)")
    ax_d.set(title="disturbance: 1 kN force step ((22) dashed)", xlabel="t (ms)",
             ylabel="d_z (um)")
    for ax in (ax_c, ax_d):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Fig. 8 (simulated): cascade control, RTP1, d_z", fontsize=10)
    return FigureResult("fig08", "T_sigma = 4, 6, 8 ms step responses", save_figure(fig, outdir, "fig08"),
                        data, summary)


# -- Fig. 9-12 ------------------------------------------------------------------------------------
def _mass_cases(mode: str, kind: str, adapted: bool):
    model = sim.load_model(RTP1)
    heavy = model.with_payload(ADDED_KG)
    cases = [("nominal (1867 kg)", dict(model=model)),
             ("+1000 kg", dict(model=model, added_mass_kg=ADDED_KG))]
    if adapted:
        cases.append(("+1000 kg, controller knows it", dict(model=heavy)))
    if mode == "sliding_mode":  # the paper's sgn switching (24), d = 0, next to the default law
        cases += [("sgn (24), nominal", dict(model=model, sliding_law="sign")),
                  ("sgn (24), +1000 kg", dict(model=model, added_mass_kg=ADDED_KG,
                                              sliding_law="sign"))]
    step = dict(ref_step=STEP_M, reference_prefilter=False) if kind == "reference" else dict(
        force_step=FORCE_N)
    return model, heavy, [(label, dict(config=RTP1, mode=mode, t_sigma_s=5e-3, **step, **kw))
                          for label, kw in cases]


def _mass_figure(name, title, mode, kind, adapted=False, outdir=None) -> FigureResult:
    model, heavy, cases = _mass_cases(mode, kind, adapted)
    fig = new_figure(6.4, 4.0)
    ax = fig.subplots()
    data, summary = {}, {}
    t_sigma = 5e-3
    for color, (label, kw) in zip(COLORS, cases):
        result = _simulate(**kw)
        t_ms, q = _after_step(result)
        thin = kw.get("sliding_law") == "sign"
        ax.plot(t_ms, q[:, 2] * 1e6, color=color, label=label, lw=0.6 if thin else 1.5)
        m_plant = heavy.mass_kg if (kw.get("added_mass_kg") or kw["model"] is heavy) else \
            model.mass_kg
        m_ctrl = kw["model"].mass_kg
        tau = t_ms * 1e-3
        if mode == "cascade":
            ideal = (cascade_reference_step(tau, t_sigma, m_plant, m_ctrl, False, STEP_M)
                     if kind == "reference" else cascade_force_step(tau, t_sigma, m_plant, m_ctrl,
                                                                    FORCE_N))
            ax.plot(t_ms, ideal * 1e6, color=color, ls="--", lw=0.8)
        else:
            ideal = None
        data[label] = {"t_ms": t_ms, "dz_m": q[:, 2], "linear_model_m": ideal,
                       "plant_mass_kg": m_plant, "controller_mass_kg": m_ctrl}
        summary[label] = dict(_metrics(result), noise_rms_m=_noise_rms(result, 2),
                              plant_mass_kg=m_plant, controller_mass_kg=m_ctrl)
        if ideal is not None:
            peak = float(np.max(np.abs(ideal)))
            summary[label]["linear_model_peak_m" if kind == "force" else
                           "linear_model_overshoot"] = (peak if kind == "force"
                                                        else peak / STEP_M - 1)
    what = "40 um reference step, no prefilter" if kind == "reference" else "2 kN force step"
    ax.set(title=f"{title}: {mode.replace('_', ' ')}, RTP1, T_sigma = 5 ms\n{what}",
           xlabel="t (ms)", ylabel="d_z (um)")
    if mode == "cascade":
        ax.plot([], [], color="k", ls="--", lw=0.8, label="linear model (16)-(20)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return FigureResult(name, title, save_figure(fig, outdir, name), data, summary)


def fig09(outdir=None, quick=False, cache=None):
    return _mass_figure("fig09", "Fig. 9 (simulated)", "cascade", "reference", outdir=outdir)


def fig10(outdir=None, quick=False, cache=None):
    result = _mass_figure("fig10", "Fig. 10 (simulated)", "cascade", "force", adapted=True,
                          outdir=outdir)
    s = result.summary
    labels = list(s)
    nominal = s[labels[0]]["peak_displacement"]
    result.summary["stiffness_ratio_heavy_vs_nominal"] = nominal / s[labels[1]][
        "peak_displacement"]
    result.summary["stiffness_ratio_adapted_vs_nominal"] = nominal / s[labels[2]][
        "peak_displacement"]
    return result


def fig11(outdir=None, quick=False, cache=None):
    return _mass_figure("fig11", "Fig. 11 (simulated)", "sliding_mode", "reference",
                        outdir=outdir)


def fig12(outdir=None, quick=False, cache=None):
    return _mass_figure("fig12", "Fig. 12 (simulated)", "sliding_mode", "force", outdir=outdir)


# -- Fig. 14 --------------------------------------------------------------------------------------
#: Fig. 14: RTP2 with the workpiece of Fig. 1 (about 900 kg, centred, known to the controller).
DRILL_WORKPIECE_KG = 900.0
DRILL_T_SIGMA_S = 12e-3


def fig14(outdir=None, quick=False, cache=None) -> FigureResult:
    """d_y and i_y (coil M10, the y centering pair) while drilling with a 30 mm drill (RTP2)."""
    model = sim.load_model(RTP2).with_payload(DRILL_WORKPIECE_KG)
    duration = 1.2 if quick else 2.5
    process = DrillingProcess(start_s=0.2, entry_s=0.2)
    n = round(duration / model.sample_time_s)
    t = np.arange(n) * model.sample_time_s
    f_dist = drilling_force_q(process, t)
    run = offline.run_excited(config=RTP2, model=model, t_sigma_s=DRILL_T_SIGMA_S, f_dist=f_dist)
    d_y = run.q[:, 1]
    i_y = run.coil_current[:, 9]
    # mean over one spindle revolution: the static part the integrators take over
    window = round(1.0 / (process.spindle_hz * model.sample_time_s))
    kernel = np.ones(window) / window
    d_y_mean = np.convolve(d_y, kernel, mode="same")
    i_y_mean = np.convolve(i_y, kernel, mode="same")
    d_y_mean[:window // 2] = d_y_mean[-(window // 2):] = np.nan  # incomplete windows
    i_y_mean[:window // 2] = i_y_mean[-(window // 2):] = np.nan
    fig = new_figure(9.0, 3.4)
    ax_d, ax_i = fig.subplots(1, 2)
    ax_d.plot(t, d_y * 1e6, lw=0.7, color="tab:blue")
    ax_d.plot(t, d_y_mean * 1e6, lw=1.2, color="navy", label="mean over one revolution")
    ax_d.set(title="displacement d_y", xlabel="t (s)", ylabel="d_y (um)")
    ax_i.plot(t, i_y, lw=0.5, color="salmon")
    ax_i.plot(t, i_y_mean, lw=1.2, color="darkred", label="mean over one revolution")
    ax_i.set(title="current i_y (centering pair M10)", xlabel="t (s)", ylabel="i_y (A)")
    ax_d.legend(fontsize=7, loc="lower right")
    ax_i.legend(fontsize=7, loc="lower right")
    for ax in (ax_d, ax_i):
        ax.grid(alpha=0.3)
        ax.axvspan(process.start_s, process.start_s + process.entry_s, color="0.9", zorder=0)
    fig.suptitle(f"Fig. 14 (simulated): drilling, 30 mm drill, thrust {process.thrust_n:.0f} N, "
                 f"spindle {process.spindle_hz:g} Hz, T_sigma = 12 ms, RTP2 + "
                 f"{DRILL_WORKPIECE_KG:.0f} kg", fontsize=10)
    steady = t >= process.start_s + process.entry_s + 0.3
    idle = t < process.start_s
    # whole revolutions, so that the spindle frequency falls on a DFT line
    revolution = 1.0 / (process.spindle_hz * model.sample_time_s)
    n_fft = int(np.floor(steady.sum() / revolution) * revolution)
    window = d_y[steady][:n_fft]
    spectrum_f = np.fft.rfftfreq(n_fft, model.sample_time_s)
    spectrum = np.abs(np.fft.rfft(window - window.mean()))
    dominant = float(spectrum_f[1:][np.argmax(spectrum[1:])])
    summary = {
        "thrust_n": process.thrust_n,
        "static_radial_force_n": process.static_radial_fraction * process.thrust_n,
        "rotating_radial_force_n": process.rotating_radial_fraction * process.thrust_n,
        "spindle_hz": process.spindle_hz,
        "workpiece_kg": DRILL_WORKPIECE_KG,
        "d_y_mean_drilling_m": float(d_y[steady].mean()),
        "d_y_peak_to_peak_drilling_m": float(np.ptp(d_y[steady])),
        "d_y_dominant_frequency_hz": dominant,
        "i_y_mean_idle_a": float(i_y[idle].mean()),
        "i_y_mean_drilling_a": float(i_y[steady].mean()),
        "i_y_peak_to_peak_drilling_a": float(np.ptp(i_y[steady])),
        "contact": bool(run.contact.any()), "saturated": bool(run.saturated.any()),
    }
    valid = steady & np.isfinite(i_y_mean)
    summary["i_y_revolution_mean_drilling_a"] = float(np.mean(i_y_mean[valid]))
    summary["d_y_revolution_mean_max_abs_drilling_m"] = float(np.max(np.abs(d_y_mean[valid])))
    data = {"t_s": t, "d_y_m": d_y, "i_y_a": i_y, "f_dist_q": f_dist, "d_y_mean_m": d_y_mean,
            "i_y_mean_a": i_y_mean}
    return FigureResult("fig14", "drilling: d_y and i_y", save_figure(fig, outdir, "fig14"), data,
                        summary)


# -- Fig. 15, 17, 18 and the sensitivity ----------------------------------------------------------
def matrix_excitation(model, quick: bool, amplitude_fraction=0.1) -> tuple[Multisine, int]:
    """fig18's multisine for the 5x5 reference response and its number of averaged periods."""
    if quick:
        ms = offline.default_multisine(model, amplitude_fraction * np.asarray(model.clearance_q_m),
                                       period_s=0.5, f_min_hz=2.0, f_max_hz=200.0, n_lines=14)
        return ms, 2
    ms = offline.default_multisine(model, amplitude_fraction * np.asarray(model.clearance_q_m),
                                   period_s=1.0, f_min_hz=1.0, f_max_hz=300.0, n_lines=30)
    return ms, 3


def _matrices(quick: bool, cache: dict | None, progress=None) -> dict[str, FrequencyResponse]:
    key = ("matrices", quick)
    if cache is not None and key in cache:
        return cache[key]
    model = sim.load_model(RTP1)
    excitation, n_periods = matrix_excitation(model, quick)
    out = {}
    # Sensor noise and quantisation off: with the 0.5 um RMS noise the couplings, 15-40 dB
    # below the diagonal, drown in the noise at a few averaged periods.
    for plant in ("full", "linear"):
        for mode in ("cascade", "decoupled"):
            if progress:
                progress(f"matrix frequency response: {plant} plant, {mode}")
            out[f"{plant}_{mode}"] = offline.closed_loop_frf(
                excitation, n_periods=n_periods, config=RTP1, model=model, mode=mode,
                t_sigma_s=5e-3, plant=plant, noise=False,
                settings=_predicted(mode, 5e-3) if plant == "full" else None)
    if cache is not None:
        cache[key] = out
    return out


def _predicted(mode: str, t_sigma_s) -> ControllerSettings:
    """The full plant's settings of the decoupling figures: the operating-point currents'
    stiffness compensated at the predicted pose (stiffness_compensation "predicted", README
    "Stability margins per axis and decoupling")."""
    return ControllerSettings(mode=mode, t_sigma_s=t_sigma_s, stiffness_compensation="predicted")


#: off-diagonal peaks count only lines this far above the noise floor (dB)
SNR_DB = 6.0
MATRIX_DPI = 68


def _peak_text(value) -> str:
    return "<fl" if not np.isfinite(value) else f"{value:.0f}"


def _peaks_list(peaks) -> list:
    """Peaks (dB) as nested lists, None on the diagonal and where nothing is above the floor."""
    return [[None if not np.isfinite(v) else round(float(v), 1) for v in row] for row in peaks]


def matrix_plot(name, title, solid: FrequencyResponse | None, dashed: FrequencyResponse,
                 solid_label, dashed_label, outdir, ideal_diagonal=False) -> FigureResult:
    fig = new_figure(11.0, 9.0)
    axes = fig.subplots(5, 5, sharex=True, sharey=True)
    names = dashed.input_names
    t_sigma = 5e-3
    f_fine = np.geomspace(1.0, 300.0, 200)
    solid_peaks = None if solid is None else solid.off_diagonal_peaks_db(snr_db=SNR_DB)
    dashed_peaks = dashed.off_diagonal_peaks_db(snr_db=SNR_DB)
    for i in range(5):
        for j in range(5):
            ax = axes[i, j]
            f, h = dashed.element(i, j)
            if dashed.noise is not None:
                ax.semilogx(f, db(dashed.noise[i, j]), color="0.7", lw=0.6)
            ax.semilogx(f, db(h), color="k", ls="--", lw=0.8)
            if solid is not None:
                fs, hs = solid.element(i, j)
                ax.semilogx(fs, db(hs), color="tab:blue", lw=1.0)
            if ideal_diagonal and i == j:
                ax.semilogx(f_fine, db(closed_loop_21(f_fine, t_sigma)), color="tab:blue", lw=1.0)
            if i != j:
                text = _peak_text(dashed_peaks[i, j])
                if solid_peaks is not None:
                    text = f"{_peak_text(solid_peaks[i, j])} / {text}"
                ax.text(0.97, 0.92, text + " dB", transform=ax.transAxes, ha="right", va="top",
                        fontsize=7)
            ax.set_ylim(-70, 10)
            ax.grid(alpha=0.3, which="both", lw=0.4)
            if i == 4:
                ax.set_xlabel(f"f (Hz)\nref {names[j]}", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"{names[i]}\n|H| (dB)", fontsize=8)
            ax.tick_params(labelsize=7)
    fig.suptitle(f"{title}\nsolid: {solid_label}; dashed: {dashed_label}; grey: noise floor of "
                 f"the dashed\nnumbers: off-diagonal peaks (solid / dashed) counted "
                 f"{SNR_DB:.0f} dB above the floor (dB of m/m, rad/m, m/rad, rad/rad; '<fl': "
                 "none)", fontsize=9)
    summary = {"dashed_off_diagonal_peaks_db": _peaks_list(dashed_peaks),
               "dashed": dashed_label, "solid": solid_label,
               "peaks_above_noise_floor_db": SNR_DB}
    if solid_peaks is not None:
        summary["solid_off_diagonal_peaks_db"] = _peaks_list(solid_peaks)
    data = {"solid": solid, "dashed": dashed}
    return FigureResult(name, title, save_figure(fig, outdir, name, dpi=MATRIX_DPI), data, summary)


def fig15(outdir=None, quick=False, cache=None, progress=None):
    m = _matrices(quick, cache, progress)
    return matrix_plot("fig15", "Fig. 15 (simulated): matrix frequency response q_i / q_ref,j, "
                        "cascade, coupled plant (Table 2), T_sigma = 5 ms, RTP1", None,
                        m["full_cascade"], "desired decoupled behaviour (21) (diagonal)",
                        "full plant, cascade", outdir, ideal_diagonal=True)


def fig17(outdir=None, quick=False, cache=None, progress=None):
    m = _matrices(quick, cache, progress)
    return matrix_plot("fig17", "Fig. 17 (simulated): coupled model vs full plant, cascade, "
                        "T_sigma = 5 ms, RTP1", m["linear_cascade"], m["full_cascade"],
                        "linear coupled model (17), (32)", "full plant", outdir)


def fig18(outdir=None, quick=False, cache=None, progress=None):
    m = _matrices(quick, cache, progress)
    result = matrix_plot("fig18", "Fig. 18 (simulated): decoupled control (M^-1 of (32) in the "
                          "velocity loop) vs cascade, full plant, T_sigma = 5 ms, RTP1",
                          m["full_decoupled"], m["full_cascade"], "decoupled",
                          "cascade (Fig. 15)", outdir)
    for plant in ("full", "linear"):
        cascade = m[f"{plant}_cascade"].off_diagonal_peaks_db(snr_db=SNR_DB)
        decoupled = m[f"{plant}_decoupled"].off_diagonal_peaks_db(snr_db=SNR_DB)
        result.summary[f"{plant}_cascade_off_diagonal_peaks_db"] = _peaks_list(cascade)
        result.summary[f"{plant}_decoupled_off_diagonal_peaks_db"] = _peaks_list(decoupled)
        # largest off-diagonal peak of each matrix, and the largest reduction of one element
        # (an element below the floor in the decoupled loop counts at the floor: "at least")
        floor = np.where(np.isfinite(decoupled), decoupled, _floor_peaks(m[f"{plant}_decoupled"]))
        reduction = np.where(np.isfinite(cascade), cascade - floor, np.nan)
        result.summary[f"{plant}_max_off_diagonal_db"] = {
            "cascade": _finite_max(cascade), "decoupled": _finite_max(decoupled)}
        result.summary[f"{plant}_largest_reduction_db"] = _finite_max(reduction)
    return result


def coupling_summary(cascade: FrequencyResponse, decoupled: FrequencyResponse) -> dict:
    """Off-diagonal peaks (dB, counted `SNR_DB` above the noise floor) of both matrices, their
    largest, and the smallest reduction by decoupling with its pair (output / input); a
    coupling the decoupled loop has below its floor counts at the floor (as in fig18)."""
    c = cascade.off_diagonal_peaks_db(snr_db=SNR_DB)
    d = decoupled.off_diagonal_peaks_db(snr_db=SNR_DB)
    reduction = np.where(np.isfinite(c), c - np.where(np.isfinite(d), d, _floor_peaks(decoupled)),
                         np.nan)
    i, j = np.unravel_index(int(np.nanargmin(reduction)), reduction.shape)
    return {"cascade_db": _peaks_list(c), "decoupled_db": _peaks_list(d),
            "reduction_db": _peaks_list(reduction), "max_cascade_db": _finite_max(c),
            "max_decoupled_db": _finite_max(d), "min_reduction_db": round(float(reduction[i, j]), 1),
            "min_reduction_pair": f"{cascade.output_names[i]} / {cascade.input_names[j]}"}


def _finite_max(values):
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return round(float(v.max()), 1) if v.size else None


def _floor_peaks(frf: FrequencyResponse) -> np.ndarray:
    """Largest noise-floor level per element (dB): the bound for elements below the floor."""
    if frf.noise is None:
        return np.full(frf.response.shape[:2], -np.inf)
    return db(frf.noise.max(axis=2))


def fig_sens(outdir=None, quick=False, cache=None, progress=None) -> FigureResult:
    """|S| per axis, injection at the controller input, cascade and decoupled, T_sigma = 5 ms."""
    model = sim.load_model(RTP1)
    if quick:
        ms = offline.default_multisine(model, 0.02 * np.asarray(model.clearance_q_m), period_s=0.5,
                                       f_min_hz=2.0, f_max_hz=200.0, n_lines=20)
        n_periods = 2
    else:
        ms = offline.default_multisine(model, 0.02 * np.asarray(model.clearance_q_m), period_s=1.0,
                                       f_min_hz=2.0, f_max_hz=200.0, n_lines=40)
        n_periods = 3
    fig = new_figure(9.0, 3.6)
    axes = fig.subplots(1, 2, sharey=True)
    data, summary = {}, {}
    for ax, mode in zip(axes, ("cascade", "decoupled")):
        if progress:
            progress(f"sensitivity: {mode}")
        frf = offline.sensitivity_frf(ms, n_periods=n_periods, config=RTP1, model=model,
                                      mode=mode, t_sigma_s=5e-3)
        peaks = offline.sensitivity_peaks(frf)
        freqs, diag = frf.diagonal()
        f_fine = np.geomspace(2.0, 200.0, 400)
        ideal = {}
        for color, (j, axis) in zip(COLORS, enumerate(frf.input_names)):
            p = peaks[axis]
            ax.semilogx(freqs[j], db(diag[j]), color=color,
                        label=f"{axis}: {p.peak_db:.1f} dB at {p.frequency_hz:.0f} Hz ({p.zone})")
            s_lin = cascade_sensitivity(f_fine, 5e-3, model.mass_matrix_diagonal[j, j],
                                        model.stiffness_q[j, j])
            ax.semilogx(f_fine, db(s_lin), color=color, ls="--", lw=0.7)
            ideal[axis] = float(db(np.abs(s_lin).max()))
        for zone, limit in ISO_14839_3_ZONE_LIMITS:
            ax.axhline(db(limit), color="0.5", lw=0.6, ls=":")
            ax.text(2.1, db(limit) + 0.3, f"{zone}/{chr(ord(zone) + 1)}", fontsize=7, color="0.4")
        ax.set(title=f"{mode}", xlabel="f (Hz)", ylim=(-30, 20))
        ax.grid(alpha=0.3, which="both", lw=0.4)
        ax.legend(fontsize=7, loc="lower right")
        data[mode] = frf
        summary[mode] = {axis: p.to_dict() for axis, p in peaks.items()}
        summary["linear_cascade_peak_db"] = ideal
    axes[0].set_ylabel("|S_jj| (dB)")
    fig.suptitle("Sensitivity per axis, injection at the controller input, T_sigma = 5 ms, RTP1;"
                 " dotted: ISO 14839-3 zone limits\ndashed: linear cascade with K_s "
                 "feed-forward and no small time constants (closed form)", fontsize=9)
    return FigureResult("fig_sens", "sensitivity per axis", save_figure(fig, outdir, "fig_sens"), data,
                        summary)


#: T_sigma cases of `fig_margins`: the paper's one value (the default), and MARGIN_T_SIGMA_S
#: (3 ms on dz, 2.7 ms on the tilts, the observer's disturbance state following T_sigma)
MARGIN_TUNINGS = {"paper 5 ms": 5e-3, "margin": MARGIN_T_SIGMA_S}
DOF_NAMES = tuple(offline.AXES)


def _sensitivity_excitation(model, quick: bool) -> tuple[Multisine, int]:
    """The multisine of the sensitivity (peak 2 % of the clearance, 2-400 Hz: a short
    T_sigma's peak sits at 150-200 Hz)."""
    if quick:
        return offline.default_multisine(model, 0.02 * np.asarray(model.clearance_q_m),
                                         period_s=0.5, f_min_hz=2.0, f_max_hz=400.0,
                                         n_lines=20), 2
    return offline.default_multisine(model, 0.02 * np.asarray(model.clearance_q_m),
                                     period_s=1.0, f_min_hz=2.0, f_max_hz=400.0, n_lines=40), 3


def margins_table(summary: dict) -> str:
    """The text table of `fig_margins`' summary (what `amb figures` prints); without its
    "off_diagonal" part, the sensitivity only."""
    lines = ["table  T_sigma     mode          " + "  ".join(f"{n:>11}" for n in DOF_NAMES)]
    for table, cases in summary["sensitivity"].items():
        for tuning, modes in cases.items():
            for mode, peaks in modes.items():
                cells = "  ".join(f"{peaks[n]['peak_db']:6.1f} dB {peaks[n]['zone']}"
                                  for n in DOF_NAMES)
                lines.append(f"{table:6} {tuning:11} {mode:13} {cells}")
    if "off_diagonal" not in summary:     # the graph's (`fig_graph_margins`): sensitivity only
        return "\n".join(lines)
    lines.append("off-diagonal peaks (dB), margin T_sigma: largest cascade / decoupled, and the "
                 "smallest reduction by decoupling over the pairs above the noise floor")
    for table, c in summary["off_diagonal"].items():
        lines.append(f"{table:6} largest {c['max_cascade_db']:.1f} / {c['max_decoupled_db']:.1f}"
                     f"; smallest reduction {c['min_reduction_db']:.1f} dB "
                     f"({c['min_reduction_pair']})")
    return "\n".join(lines)


def sensitivity_grid(configs, modes, measure, progress=None, what: str = "margins"):
    """The sensitivity per axis per table (a row of the figure), tuning of `MARGIN_TUNINGS` (a
    column) and mode, the cascade's curves plotted with the ISO 14839-3 zone limits.

    measure(config, model, t_sigma, mode) -> ({axis: SensitivityPeak}, freq (5, n), |S_jj| (5,
    n), datum). Returns (figure, axes (rows, 2), {table: {tuning: {mode: {axis: peak dict}}}},
    {(table, tuning, mode): datum})."""
    fig = new_figure(10.0, 3.4 * len(configs))
    axes = np.atleast_2d(fig.subplots(len(configs), 2, sharex=True, sharey=True))
    sens, data = {}, {}
    for row, config in zip(axes, configs):
        model = sim.load_model(config)
        table = model.name or config.stem
        sens[table] = {}
        for ax, (tuning, t_sigma) in zip(row, MARGIN_TUNINGS.items()):
            sens[table][tuning], f_label = {}, None
            for mode in modes:
                if progress:
                    progress(f"{what}: {table} sensitivity, {tuning}, {mode}")
                peaks, freqs, mags, datum = measure(config, model, t_sigma, mode)
                sens[table][tuning][mode] = {n: p.to_dict() for n, p in peaks.items()}
                data[(table, tuning, mode)] = datum
                if mode != "cascade":
                    continue
                for color, (j, (axis, p)) in zip(COLORS, enumerate(peaks.items())):
                    ax.semilogx(freqs[j], db(mags[j]), color=color, label=(
                        f"{axis}: {p.peak_db:.1f} dB at {p.frequency_hz:.0f} Hz ({p.zone})"))
                f_label = 1.05 * float(np.min(freqs))
            for zone, limit in ISO_14839_3_ZONE_LIMITS:
                ax.axhline(db(limit), color="0.5", lw=0.6, ls=":")
                if f_label is not None:
                    ax.text(f_label, db(limit) + 0.3, f"{zone}/{chr(ord(zone) + 1)}",
                            fontsize=7, color="0.4")
            ms = ", ".join(f"{t * 1e3:g}" for t in np.broadcast_to(t_sigma, (5,)))
            ax.set(title=f"{table}, cascade, T_sigma = ({ms}) ms", ylim=(-30, 20))
            ax.grid(alpha=0.3, which="both", lw=0.4)
            ax.legend(fontsize=7, loc="lower right")
    for ax in axes[:, 0]:
        ax.set_ylabel("|S_jj| (dB)")
    for ax in axes[-1]:
        ax.set_xlabel("f (Hz)")
    return fig, axes, sens, data


def fig_margins(outdir=None, quick=False, cache=None, progress=None) -> FigureResult:
    """Sensitivity per axis at the paper's 5 ms (the default; before) and at `MARGIN_T_SIGMA_S`
    (after: 3 ms on dz, 2.7 ms on the tilts, the observer's disturbance state following
    T_sigma), both tables, every mode; and the 5x5 off-diagonal peaks with and without
    decoupling at the latter."""
    configs = (RTP1,) if quick else (RTP1, RTP2)  # quick (tests): RTP1, two modes
    modes = ("cascade", "decoupled") if quick else MODES

    def measure(config, model, t_sigma, mode):
        excitation, n_periods = _sensitivity_excitation(model, quick)
        frf = offline.sensitivity_frf(excitation, n_periods=n_periods, config=config,
                                      model=model, mode=mode, t_sigma_s=t_sigma)
        return (offline.sensitivity_peaks(frf), *frf.diagonal(), frf)

    fig, _, sens, data = sensitivity_grid(configs, modes, measure, progress)
    off = {}
    for config in configs:
        model = sim.load_model(config)
        table = model.name or config.stem
        # off-diagonal peaks with and without decoupling, MARGIN_T_SIGMA_S, no sensor noise
        m_exc, m_periods = matrix_excitation(model, quick)
        matrices = {}
        for mode in ("cascade", "decoupled"):
            if progress:
                progress(f"margins: {table} matrix frequency response, {mode}")
            matrices[mode] = offline.closed_loop_frf(
                m_exc, n_periods=m_periods, config=config, model=model, mode=mode,
                t_sigma_s=MARGIN_T_SIGMA_S, noise=False,
                settings=_predicted(mode, MARGIN_T_SIGMA_S)).off_diagonal_peaks_db(snr_db=SNR_DB)
        cascade, decoupled = matrices["cascade"], matrices["decoupled"]
        both = np.isfinite(cascade) & np.isfinite(decoupled)
        reduction = np.where(both, cascade - decoupled, np.inf)
        i, j = np.unravel_index(int(np.argmin(reduction)), reduction.shape)
        off[table] = {"cascade_db": _peaks_list(cascade), "decoupled_db": _peaks_list(decoupled),
                      "max_cascade_db": _finite_max(cascade),
                      "max_decoupled_db": _finite_max(decoupled),
                      "min_reduction_db": round(float(reduction[i, j]), 1),
                      "min_reduction_pair": f"{DOF_NAMES[i]} / {DOF_NAMES[j]}"}
    fig.suptitle("Sensitivity per axis (injection at the controller input), full plant with "
                 "noise; left (before): the paper's T_sigma = 5 ms, right (after): MARGIN_T_SIGMA_S, "
                 "3 ms on dz, 2.7 ms on the tilts; dotted: ISO 14839-3 zone limits", fontsize=9)
    summary = {"sensitivity": sens, "off_diagonal": off,
               "t_sigma_s": {k: list(np.broadcast_to(v, (5,))) for k, v in MARGIN_TUNINGS.items()},
               "peaks_above_noise_floor_db": SNR_DB}
    summary["table"] = margins_table(summary)
    return FigureResult("fig_margins", "stability margins and decoupling per table",
                        save_figure(fig, outdir, "fig_margins"), data, summary)


FIGURES: dict[str, Callable[..., FigureResult]] = {
    "fig08": fig08, "fig09": fig09, "fig10": fig10, "fig11": fig11, "fig12": fig12,
    "fig14": fig14, "fig15": fig15, "fig17": fig17, "fig18": fig18, "fig_sens": fig_sens,
    "fig_margins": fig_margins,
}


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    return obj


def make_figures(outdir, names=None, quick: bool = False,
                 progress: Callable[[str], None] | None = None,
                 figures: dict | None = None) -> list[FigureResult]:
    """Write the PNGs (and summary.json) into outdir; returns the results in order.

    names : subset of FIGURES (default all); quick : shorter runs and coarser grids (tests);
    figures : more figures (name: function taking outdir, quick, cache, progress), e.g. the
    bringup's measured on a composed node graph (`amb_bringup.graph_figures`).
    """
    outdir = Path(outdir)
    available = {**FIGURES, **(figures or {})}
    names = list(available) if names is None else list(names)
    unknown = [n for n in names if n not in available]
    if unknown:
        raise ValueError(f"unknown figure(s) {', '.join(unknown)}; expected some of "
                         f"{', '.join(available)}")
    cache: dict = {}
    results = []
    t0 = time.monotonic()
    for k, name in enumerate(names):
        if progress:
            progress(f"[{k + 1}/{len(names)}] {name} ({time.monotonic() - t0:.0f} s)")
        fn = available[name]
        kwargs = ({"progress": progress} if name in ("fig15", "fig17", "fig18", "fig_sens",
                                                     "fig_margins", *(figures or ())) else {})
        results.append(fn(outdir, quick=quick, cache=cache, **kwargs))
    outdir.mkdir(parents=True, exist_ok=True)
    path = outdir / "summary.json"
    summary = {}
    if path.is_file():  # a subset (--only) updates its entries and keeps the others
        try:
            summary = json.loads(path.read_text())
        except ValueError:
            summary = {}
    summary.update({r.name: {"title": r.title, "png": r.path.name if r.path else None,
                             **_jsonable(r.summary)} for r in results})
    summary["wall_s"] = {**(summary.get("wall_s") if isinstance(summary.get("wall_s"), dict)
                            else {}), ",".join(names): round(time.monotonic() - t0, 1)}
    path.write_text(json.dumps(summary, indent=1) + "\n")
    return results
