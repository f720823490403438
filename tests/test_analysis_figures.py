"""Every paper figure from short runs (`quick`), checked for what it shows, not only for a file."""

import json

import numpy as np
import pytest

from amb_analysis.figures import FIGURES, coupling_summary, make_figures
from amb_analysis.frf import FrequencyResponse

STEP = 40e-6


@pytest.fixture(scope="module")
def figures(tmp_path_factory):
    outdir = tmp_path_factory.mktemp("figures")
    results = make_figures(outdir, quick=True)
    return outdir, {r.name: r for r in results}


def test_all_figures_written_small_with_summary(figures):
    outdir, results = figures
    assert set(results) == set(FIGURES)
    for r in results.values():
        assert r.path.is_file() and r.path.suffix == ".png"
        assert 10_000 < r.path.stat().st_size < 150_000, r.name
    summary = json.loads((outdir / "summary.json").read_text())
    assert set(FIGURES) <= set(summary)


def test_fig08_t_sigma_sets_speed_and_dynamic_stiffness(figures):
    r = figures[1]["fig08"]
    rise, peak = [], []
    for key in ("4ms", "6ms", "8ms"):
        d, s = r.data[key], r.summary[key]
        final = d["control_dz_m"][-50:].mean()
        assert final == pytest.approx(STEP, rel=0.03), key  # the step reaches 40 um
        assert 0.0 < s["control"]["overshoot"] < 0.3  # prefiltered: (21) has 8 %
        assert s["control"]["stable"] and s["disturbance"]["stable"]
        # the disturbance peak follows (22) within 25 %
        assert s["disturbance"]["peak_displacement"] == pytest.approx(
            s["ideal_peak_displacement"], rel=0.25)
        rise.append(s["control"]["rise_time_s"])
        peak.append(s["disturbance"]["peak_displacement"])
    assert rise[0] < rise[1] < rise[2]  # larger T_sigma: slower
    assert peak[0] < peak[1] < peak[2]  # larger T_sigma: softer bearing (22)


def test_fig09_fig10_cascade_mass_dependence(figures):
    s9 = figures[1]["fig09"].summary
    nominal, heavy = s9["nominal (1867 kg)"], s9["+1000 kg"]
    for case in (nominal, heavy):
        assert case["stable"]
    # without prefilter the symmetrical optimum overshoots about 43 %; the heavier rotor more
    assert 0.3 < nominal["overshoot"] < 0.7
    assert heavy["overshoot"] > nominal["overshoot"] + 0.05
    for label in ("nominal (1867 kg)", "+1000 kg"):
        final = figures[1]["fig09"].data[label]["dz_m"][-50:].mean()
        assert final == pytest.approx(STEP, rel=0.03)
    s10 = figures[1]["fig10"].summary
    peaks = {k: v["peak_displacement"] for k, v in s10.items() if isinstance(v, dict)}
    assert all(20e-6 < p < 80e-6 for p in peaks.values())  # 2 kN: tens of um
    # with the controller sized for the real mass the dynamic stiffness scales with m, (22):
    mass_ratio = 2867 / 1867
    assert s10["stiffness_ratio_adapted_vs_nominal"] == pytest.approx(mass_ratio, rel=0.15)
    # with the nominal controller (the paper's experiment) it does not grow: within 25 %
    assert 0.75 < s10["stiffness_ratio_heavy_vs_nominal"] < 1.1
    for case in s10.values():
        if isinstance(case, dict):
            assert case["peak_displacement"] == pytest.approx(case["linear_model_peak_m"],
                                                              rel=0.2)


def test_fig11_fig12_sliding_mode_is_robust_to_mass_and_chatters(figures):
    s11, s12 = figures[1]["fig11"].summary, figures[1]["fig12"].summary
    a, b = s11["nominal (1867 kg)"], s11["+1000 kg"]
    assert a["stable"] and b["stable"]
    assert abs(a["overshoot"] - b["overshoot"]) < 0.1  # mass barely matters
    p_a, p_b = (s12[k]["peak_displacement"] for k in ("nominal (1867 kg)", "+1000 kg"))
    assert p_b == pytest.approx(p_a, rel=0.3)
    # stiffer than the cascade against the 2 kN step, noisier at rest (chattering)
    cascade = figures[1]["fig10"].summary["nominal (1867 kg)"]
    assert p_a < 0.5 * cascade["peak_displacement"]
    assert a["noise_rms_m"] > 1.5 * figures[1]["fig09"].summary["nominal (1867 kg)"][
        "noise_rms_m"]


def test_fig14_drilling_vibrates_near_8_hz_and_current_takes_the_static_force(figures):
    r = figures[1]["fig14"]
    s = r.summary
    assert s["d_y_dominant_frequency_hz"] == pytest.approx(8.0, abs=1.0)
    assert 5e-6 < s["d_y_peak_to_peak_drilling_m"] < 60e-6
    assert s["d_y_revolution_mean_max_abs_drilling_m"] < 1e-6  # static part compensated
    k_i_y = 350.0  # N/A, RTP2 centering pair M10 (config)
    expected = -s["static_radial_force_n"] / k_i_y
    assert s["i_y_revolution_mean_drilling_a"] == pytest.approx(expected, rel=0.3)
    assert abs(s["i_y_mean_idle_a"]) < 0.1
    assert not s["contact"] and not s["saturated"]
    assert r.data["d_y_m"].shape == r.data["t_s"].shape


def test_fig15_17_18_matrix_frequency_response(figures):
    res = figures[1]
    cascade = res["fig15"].data["dashed"]
    f, diag = cascade.diagonal()
    for j in range(5):
        low = f[j] < 5.0
        assert np.all(np.abs(20 * np.log10(np.abs(diag[j][low]))) < 1.0)  # tracks at low f
        assert 20 * np.log10(np.abs(diag[j][-1])) < -20.0  # rolls off
    s18 = res["fig18"].summary
    # the linear coupled model: decoupling removes the mass couplings by more than 10 dB
    assert s18["linear_max_off_diagonal_db"]["decoupled"] < \
        s18["linear_max_off_diagonal_db"]["cascade"] - 10.0
    # the full plant: couplings are there (tens of dB below the diagonal) and decoupling lowers
    # the largest one
    full = s18["full_max_off_diagonal_db"]
    assert -40.0 < full["cascade"] < -5.0
    assert full["decoupled"] < full["cascade"]
    assert s18["full_largest_reduction_db"] > 10.0  # "more than 10 dB" in some elements
    # Fig. 17: the model's and the plant's largest couplings are of the same size
    s17 = res["fig17"].summary
    solid = np.array(s17["solid_off_diagonal_peaks_db"], dtype=float)
    dashed = np.array(s17["dashed_off_diagonal_peaks_db"], dtype=float)
    assert abs(np.nanmax(solid) - np.nanmax(dashed)) < 6.0


def test_fig_sens_peaks_and_zones(figures):
    s = figures[1]["fig_sens"].summary
    for mode in ("cascade", "decoupled"):
        for peak in s[mode].values():
            assert 1.0 < peak["peak"] < 20.0
            assert peak["zone"] in "ABCD"
        # the supporting DOF peak near the crossover 1/(2 T_sigma) = 16 Hz
        assert 5.0 < s[mode]["dz"]["frequency_hz"] < 40.0


def test_fig_margins_before_after_and_decoupling(figures):
    """Issue 12: the paper's 5 ms leaves dz and the tilts in zone C/D; MARGIN_T_SIGMA_S (with
    the observer's disturbance state following T_sigma) puts every axis in zone A and lowers every supporting axis by more than
    3 dB; with the bias-current stiffness compensated at the predicted pose, decoupling lowers
    every coupling above the floor by several dB."""
    r = figures[1]["fig_margins"]
    s = r.summary
    for mode in ("cascade", "decoupled"):
        paper = s["sensitivity"]["RTP1"]["paper 5 ms"][mode]
        default = s["sensitivity"]["RTP1"]["margin"][mode]
        for axis in ("dz", "phi_x", "phi_y"):
            assert paper[axis]["zone"] in "CD", (mode, axis, paper[axis])
            assert default[axis]["peak_db"] < paper[axis]["peak_db"] - 3.0, (mode, axis)
        for axis in ("dx", "dy", "dz", "phi_x", "phi_y"):
            assert default[axis]["zone"] == "A", (mode, axis, default[axis])
    off = s["off_diagonal"]["RTP1"]
    assert off["min_reduction_db"] > 6.0, off
    assert off["max_decoupled_db"] < off["max_cascade_db"] - 10.0
    assert all(f"RTP1   margin      {mode}" in s["table"] for mode in ("cascade", "decoupled"))


def test_coupling_summary_reads_the_reduction_off_two_matrices():
    """Off-diagonal elements a tenth of the cascade's: 20 dB lower; one below the decoupled
    matrix's noise floor counts at the floor."""
    rng = np.random.default_rng(3)
    f = np.tile(np.geomspace(2.0, 200.0, 6), (5, 1))
    cascade = 0.1 * rng.uniform(0.5, 1.0, (5, 5, 6)) + np.eye(5)[:, :, None]
    decoupled = 0.1 * cascade + 0.9 * np.eye(5)[:, :, None]
    noise = np.full((5, 5, 6), 1e-5)
    decoupled[3, 1] = 1e-7                       # below the floor (1e-5 = -100 dB)
    names = tuple("abcde")
    summary = coupling_summary(FrequencyResponse(f, cascade, names, names, noise),
                               FrequencyResponse(f, decoupled, names, names, noise))
    reduction = np.array(summary["reduction_db"], dtype=float)
    off = ~np.eye(5, dtype=bool)
    expected = np.full((5, 5), 20.0)
    expected[3, 1] = 20 * np.log10(cascade[3, 1].max()) + 100.0
    np.testing.assert_allclose(reduction[off], expected[off], atol=0.05)
    assert summary["min_reduction_db"] == 20.0 and summary["decoupled_db"][3][1] is None
