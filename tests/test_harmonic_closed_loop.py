"""The harmonic feed-forward in the one closed loop (full plant, sensor noise): the drilling of
Fig. 14 and a face mill, against the cascade alone with the same noise; a speed change and a
silent spindle topic do no harm. The README's figures come from `amb_loop.machining` too
(more seeds, longer runs)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from amb_bringup import cli
from amb_loop.machining import attenuation_db, harmonic_amplitudes, run_machining

#: (case, run length, start of the measured window): the slowest harmonic's adaptation time
#: (set by the sensitivity-rise bound) is about 2 s for the drill, 0.9 s for the mill's 60 Hz;
#: the drill's 8 Hz tilt lines need 7 s to be 20 dB down with the operating-point currents'
#: stiffness compensated at the predicted pose (the default; 5 s with the lagged measured one)
CASES = {"drilling": (9.0, 7.0), "milling": (4.0, 2.5)}


@pytest.fixture(scope="module")
def cascade_runs():
    return {}


def _cascade(cache, case, seed, duration_s, **options):
    key = (case, seed, duration_s, tuple(sorted(options.items())))
    if key not in cache:
        cache[key] = run_machining(case, seed=seed, duration_s=duration_s, feedforward=False,
                                   **options)
    return cache[key]


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("seed", [0, 1])
def test_the_excited_harmonics_are_20_db_lower_than_with_the_cascade_alone(case, seed,
                                                                          cascade_runs):
    duration, t0 = CASES[case]
    cascade = _cascade(cascade_runs, case, seed, duration)
    ff = run_machining(case, seed=seed, duration_s=duration)
    result = attenuation_db(cascade, ff, t0, duration)
    # lines far enough above the noise-driven motion next to them that 20 dB can be seen
    measurable = result["above_floor_db"] >= 26.0
    assert measurable.sum() >= 3, result["above_floor_db"]
    assert np.all(result["db"][measurable] <= -20.0), (result["orders"], result["db"])
    # nothing the cascade did not have: no line grows by more than the noise (3 dB)
    assert np.all(result["db"][result["above_floor_db"] >= 6.0] <= 3.0)
    assert not ff.record.contact.any()


def test_a_silent_spindle_topic_fades_the_feedforward_out_to_the_cascades_motion(cascade_runs):
    duration, silent_at = 4.0, 2.5
    cascade = _cascade(cascade_runs, "milling", 0, duration)
    ff = run_machining("milling", seed=0, duration_s=duration, silent_at_s=silent_at)
    t, q = ff.record.t, ff.record.q
    # faded out after silence_s + fade_s (0.25 + 0.2 s): the cascade's motion again, within the
    # noise; and while it faded no motion beyond the cascade's
    late = harmonic_amplitudes(ff, 3.2, duration)
    reference = harmonic_amplitudes(cascade, 3.2, duration)
    big = reference >= 0.3 * reference.max(axis=1, keepdims=True).max()
    assert np.all(np.abs(20 * np.log10(late[big] / reference[big])) <= 2.0)
    fading = (t >= silent_at) & (t < 3.2)
    assert np.all(np.abs(q[fading]).max(axis=0) <= 1.1 * np.abs(cascade.record.q[fading])
                  .max(axis=0) + 0.5e-6)


def test_a_speed_change_does_no_harm_and_the_new_harmonics_are_cancelled_again(cascade_runs):
    duration, change_at, factor = 4.0, 2.0, 1.2
    cascade = _cascade(cascade_runs, "milling", 0, duration, change_at_s=change_at,
                       speed_factor=factor)
    ff = run_machining("milling", seed=0, duration_s=duration, change_at_s=change_at,
                       speed_factor=factor)
    t = ff.record.t
    after = t >= change_at
    # right after the change: no more motion than the cascade's
    peak_ff = np.abs(ff.record.q[after]).max(axis=0)
    peak_cascade = np.abs(cascade.record.q[after]).max(axis=0)
    assert np.all(peak_ff <= 1.1 * peak_cascade + 0.5e-6)
    # and at the new tooth-passing frequency (72 Hz) the line is down again by the end
    result = attenuation_db(cascade, ff, 3.0, duration)
    measurable = result["above_floor_db"] >= 20.0
    assert measurable.any()
    assert np.all(result["db"][measurable] <= -10.0), (result["orders"], result["db"])


def test_amb_sim_machining_prints_the_attenuation_per_harmonic(capsys):
    status = cli.main(["sim", "--machining", "milling", "--duration", "1.5", "--seed", "3"])
    summary = json.loads(capsys.readouterr().out)
    assert status == 0 and summary["outcome"] == "stable" and not summary["contact"]
    assert summary["orders"] == [1, 2, 6, 12] and summary["spindle_hz"] == 10.0
    tooth = summary["orders"].index(6)
    cascade = np.array(summary["amplitude_cascade"][tooth])
    j = int(np.argmax(cascade))                     # the largest line of the tooth passing
    assert summary["attenuation_db"][tooth][j] < -6.0   # on its way down after 1.5 s
    assert cli.main(["sim", "--machining", "milling", "--spindle-factor", "0"]) == 2
