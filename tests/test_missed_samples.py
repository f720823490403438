"""Samples that do not come: the observer coasts over a gap with the held command, and filters
the next sample with the gap's Kalman gain (`KalmanObserver.coast`, `gap_gain`).

A host that falls behind its board skips to the newest sample (`catch_up_samples`), and a
realtime graph misses samples under load: the controller side sees a gap in the sequence
(below `max_missed_samples`). The amplifiers hold their last reference over it.

- closed form: on the observer's own noise-free chain, the coasting observer's prediction is
  exact through gaps of 1-3 samples at a command delay of 1 and 2 (without the coast it is off
  by the motion over the gap);
- the gap's gain: on the observer's own stochastic model, the prediction error after a gap has
  the covariance the Riccati recursion gives, and the steady gain's is larger;
- the closed loop: RTP1 and RTP2 on the full plant with noise, 5 % of the samples lost in
  bursts of 1-3, over seeds: levitating throughout, within a budget of the clearance;
- the direct estimator's difference spans the gap.
"""

from __future__ import annotations

import numpy as np
import pytest

import amb_kernel
from amb_controller.observer import DirectEstimator, KalmanObserver
from amb_loop.closed_loop import ClosedLoop
from amb_model import load_table
from amb_model.configs import config_path
from amb_model.model import TableModel
from amb_plant_sim.plant import PlantOptions


@pytest.fixture(scope="module")
def rtp1():
    return load_table(config_path("rtp1"))


def gap_pattern(rng, samples: int, share: float, longest: int) -> np.ndarray:
    """True where a sample is lost: bursts of 1..`longest`, starting with probability `share`
    after a sample that came."""
    lost = np.zeros(samples, bool)
    k = 0
    while k < samples:
        if rng.random() < share:
            n = int(rng.integers(1, longest + 1))
            lost[k:k + n] = True
            k += n
        k += 1
    return lost


def run_chain(obs: KalmanObserver, lost, commands, coast: bool, noise=None, rng=None):
    """The observer's own chain x' = A x + B u (+ w), y = C x (+ v) with the command of sample
    k acting over [t_(k+D), t_(k+D+1)], held where none was answered; `commands` (samples, 5)
    or a function of the true state and k. Returns the prediction error x_pred - x (n,) after
    every sample that came, and the index of that sample."""
    d = obs.delay_samples
    x = obs.x_pred.copy()                 # the truth starts where the observer does
    applied = obs._cmd_views[0].copy()    # what acts now: the reset's held force
    answers: dict[int, np.ndarray] = {}
    errors, at = [], []
    pending = 0
    for k, gone in enumerate(lost):
        if gone:
            pending += 1
        else:
            y = obs.c @ x + (0.0 if noise is None else noise[1](rng))
            if pending and coast:
                obs.coast(pending)
            pending = 0
            obs.estimate(y)
            u = commands(x, k) if callable(commands) else commands[k]
            obs.commit(u)
            answers[k] = u
        applied = answers.get(k - d, applied)
        x = obs.ad @ x + obs.bd @ applied + (0.0 if noise is None else noise[0](rng))
        if not gone:
            errors.append(obs.x_pred - x)
            at.append(k)
    return np.array(errors), np.array(at)


@pytest.mark.parametrize("delay", [1, 2])
@pytest.mark.parametrize("kernel", ["c", "numpy"])
def test_the_coasting_observer_predicts_its_own_chain_exactly_through_gaps(rtp1, monkeypatch,
                                                                           delay, kernel):
    """Noise-free, the observer started at the truth: every innovation is zero, so the
    prediction after each sample that came is the truth to rounding, gaps of 1-3 samples
    included, if the observer steps over the gap with the held command. Fed only the samples
    that came (no coast), it is off by the motion over each gap."""
    if kernel == "c" and amb_kernel.library() is None:
        pytest.skip(f"no C kernel here: {amb_kernel.status()}")
    monkeypatch.setenv("AMB_KERNEL", kernel)
    rng = np.random.default_rng(delay)
    lost = gap_pattern(rng, 2000, 0.05, 3)
    limit = np.asarray(rtp1.force_limit_q, float)
    kick = rng.normal(size=(lost.size, 5)) * 0.05 * limit
    worst = {}
    for coast in (True, False):
        obs = KalmanObserver(rtp1, delay_samples=delay)
        assert obs.kernel == kernel
        obs.reset(f_hold_q=0.1 * limit)
        errors, at = run_chain(obs, lost, stabilising(rtp1, obs, kick), coast)
        assert np.diff(at).max() == 4            # gaps of 3 among them
        worst[coast] = float(np.max(np.abs(errors[:, obs.index["q"]])))
    assert worst[True] <= 1e-12, worst           # m (the motion: some um)
    assert worst[False] > 1e-7, worst


def sampler(cov):
    """Draws of N(0, cov) (cov symmetric positive semi-definite; its entries span 20 orders of
    magnitude, so it is factored scaled to a unit diagonal)."""
    diag = np.sqrt(np.diag(cov))
    scale = np.where(diag > 0.0, diag, 1.0)
    w, v = np.linalg.eigh(0.5 * (cov + cov.T) / np.outer(scale, scale))
    root = scale[:, None] * v * np.sqrt(np.clip(w, 0.0, None))
    return lambda rng: root @ rng.normal(size=len(w))


def stabilising(model, obs: KalmanObserver, kick=None):
    """A command from the true state that keeps the open-loop unstable chain bounded (the
    prediction error does not depend on the commands, which the observer knows): the
    disturbance and K_s q compensated, 20 Hz and damping 0.7 per DOF; plus kick[k] (samples,
    5) if given."""
    mass = np.asarray(model.mass_matrix, float)
    k_s = np.asarray(model.stiffness_q, float)
    w = 2 * np.pi * 20.0
    q, v, d = obs.index["q"], obs.index["v"], obs.index["d"]
    return lambda x, k: (-(k_s @ x[q] + x[d]) - mass @ (w**2 * x[q] + 1.4 * w * x[v])
                         + (0.0 if kick is None else kick[k]))


@pytest.mark.parametrize("seed", range(3))
def test_after_a_gap_the_gap_gain_gives_the_riccati_covariance_and_beats_the_steady_gain(
        rtp1, seed):
    """The observer's own stochastic model (process noise Q_d, measurement noise R, as its
    design assumes), a gap of 2 samples every 25: the prediction error of q one sample after
    the gap has the covariance of the Riccati recursion over the gap with the gap's gain
    (trace within 15 % over 952 gaps; measured within 3.4 %), and below that of the steady
    gain used there (the coast alone; 8-10 % larger here, where the design's noise is the
    truth's: on the real plant, whose force noise is far below the design's, the steady
    gain's error after a gap was 1.7-2x, `test_the_table_levitates_through_lost_samples`)."""
    lost = np.zeros(24000, bool)
    lost[200::25] = lost[201::25] = True
    results = {}
    for gain in ("gap", "steady"):
        obs = KalmanObserver(rtp1)
        p, q_d, r = obs._noise
        if gain == "steady":                 # the coast with the steady gain after it
            obs._gap_gains.update({m: obs.gain for m in range(1, 4)})
        noise = (sampler(q_d), sampler(r))
        errors, at = run_chain(obs, lost, stabilising(rtp1, obs), True, noise,
                               np.random.default_rng(seed))
        first = np.flatnonzero(np.diff(at) > 1) + 1      # the first sample after each gap
        q = obs.index["q"]
        e = errors[first][:, q]
        results[gain] = float(np.mean(np.sum(e**2, axis=1)))
        # theory: two steps without update, the update with the gain used, one prediction
        p2 = p
        for _ in range(2):
            p2 = obs.ad @ p2 @ obs.ad.T + q_d
        k = obs.gap_gain(2)
        i_kc = np.eye(obs.n) - k @ obs.c
        post = i_kc @ p2 @ i_kc.T + k @ r @ k.T          # Joseph form: any gain
        prior = obs.ad @ post @ obs.ad.T + q_d
        results[gain + " theory"] = float(np.trace(prior[q, q]))
    assert results["gap"] == pytest.approx(results["gap theory"], rel=0.15), results
    assert results["steady"] == pytest.approx(results["steady theory"], rel=0.15), results
    assert results["gap theory"] < results["steady theory"], results
    assert results["gap"] < results["steady"], results     # the same noise draws in both


@pytest.mark.parametrize("delay, budget", [(1, 0.6), (2, 0.8)])
@pytest.mark.parametrize("table", ["rtp1", "rtp2"])
def test_the_table_levitates_through_lost_samples_over_seeds(table, delay, budget):
    """5 % of the samples lost in bursts of 1-3 (a host skipping to the newest sample under
    load), the amplifiers holding their reference, the full plant with the shipped noise and
    quantisation, a 2 kN force step in d_z halfway, at a command delay d of 1 and 2: over 8
    seeds the table levitates throughout, its largest displacement per DOF within `budget` of
    the clearance. Measured, RTP1 / RTP2: d = 1 0.26-0.45 / 0.26-0.46, d = 2 0.35-0.57 /
    0.39-0.65; without the coast and the gap's gain (6 seeds) medians 0.74 / 0.96 at d = 1
    with faults, and every seed of RTP1 at d = 2 faulted."""
    model = load_table(config_path(table))
    if delay != model.command_delay_samples:
        model = TableModel(model.config.replace({"command_delay_samples": delay}))
    clearance = np.asarray(model.clearance_q_m, float)
    worst = []
    for seed in range(8):
        lost = gap_pattern(np.random.default_rng(100 + seed), 2000, 0.05, 3)
        loop = ClosedLoop(model, plant_options=PlantOptions(seed=seed),
                          initial_state="levitating")
        for k, gone in enumerate(lost):
            loop.sensor_silent = bool(gone)
            loop.step(np.array([0, 0, 2000.0, 0, 0]) if k >= 1000 else None)
        record = loop.record()
        assert not any("fault" in text for _, text in loop.events), (seed, loop.events)
        worst.append(float(np.max(np.abs(record.q[200:]) / clearance)))
    assert max(worst) <= budget, worst


def test_the_direct_estimate_differences_over_the_gap(rtp1):
    """The direct estimator's backward difference after a gap of m samples spans m + 1
    periods: a ramp of 1 mm/s reads 1 mm/s after it (it read (m + 1) mm/s before)."""
    est = DirectEstimator(rtp1)
    t_s = rtp1.sample_time_s
    v = np.full(5, 1e-3)
    est.estimate(0 * v)
    est.estimate(v * t_s)
    est.coast(2)
    _, dq = est.estimate(v * 4 * t_s)
    np.testing.assert_allclose(dq, v, rtol=1e-12)
