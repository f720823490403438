"""`amb commission`: what an engineer does with a new table or workpiece, as one procedure on the
one closed loop (`amb_loop.ClosedLoop`, offline; README "amb commission"), or against the running
graph (`amb_analysis.commission_graph`: the same `identify_on` and `tune` on a graph's data).
The excitation goes in through the controller's own input (`ControllerSide.set_excitation`, in
the graph the topic controller/excitation).

The controller knows only the table's config (the nominal model, no workpiece); the plant is
the table as it really is (`real_table`: another force-law gain, a workpiece nobody announced).
The procedure uses only what the controller side measures (the sensors' q and its own command).
Steps 1 and 2 run at one stated tuning, `IDENTIFICATION_T_SIGMA_S` (the paper's 5 ms on every
DOF), whatever tuning the controller runs otherwise: the fit's bias from the controller's answer
to the sensor noise depends on the loop (`TABLE_EXCITATION`), the identified figures must not.

1. table (empty, levitating): a random binary force command added at the controller output per
   DOF (the small current steps, ``i = F / k_i``) -> alpha (real / model current gain) and the
   magnets' stiffness per axis (`amb_model.identification.fit_gain_and_stiffness`, the rotor's
   mass matrix known), and the empty table's holding force;
2. workpiece: lift-off from the bearings with the workpiece on, ready, the holding force ->
   mass and cog x, y relative to the empty table's (`payload_from_holding_force`); a lateral and
   tilt excitation -> the cog height (`fit_cog_height`);
3. sensitivity per axis (ISO 14839-3, `sensitivity_frf` at the controller input, with the
   model the written file gives the nodes) for a scan of T_sigma, each axis' T_sigma chosen for
   the target zone (the largest that meets it, else the one with the lowest peak), and the
   chosen per-axis tuning measured again with `VERIFY_SEEDS` noise seeds: the zone reported is
   that of the worst peak with a 1 dB allowance for the measurement's spread. An axis still
   outside the target zone moves by `REFINE_STEP_S` towards the lower peak of its scan (not
   below its own bound T_i + T_F + T_S) with the other axes at their choice, and the whole
   tuning is measured again, at most `REFINE_ROUNDS` times (the scan gives every axis the same
   T_sigma, so an axis' peak there includes its neighbours' at that T_sigma: the tilts next to
   radial axes at 2.5-3 ms);
4. files: ``commission.yaml`` (ROS 2 parameters the nodes load with ``--params-file`` after the
   table config: the identified force-law gain per pair for every node, the controller's
   per-axis ``t_sigma`` and the workpiece), ``commission.json`` (the report) and
   ``sensitivity.png``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from amb_controller.parameters import (
    PAPER_T_SIGMA_S,
    ControllerSettings,
    t_sigma_min_q_s,
    t_sigma_min_s,
)
from amb_controller.supervisor import MachineState
from amb_loop.closed_loop import ClosedLoop
from amb_model import TableModel
from amb_model.config import TableConfig, load_parameters
from amb_model.configs import config_path
from amb_model.identification import (
    fit_cog_height,
    fit_gain_and_stiffness,
    payload_from_holding_force,
)
from amb_plant_sim.plant import PlantOptions

from .frf import ISO_14839_3_ZONE_LIMITS, Multisine, SensitivityPeak, iso14839_zone
from .offline import AXES, sensitivity_frf, sensitivity_peaks

__all__ = [
    "IDENTIFICATION_T_SIGMA_S",
    "ZONES",
    "CommissionReport",
    "Identification",
    "LoopTable",
    "commission",
    "identified_model",
    "identify",
    "identify_on",
    "pair_force_law_a",
    "real_table",
    "tune",
    "write_outputs",
]

ZONES = tuple(zone for zone, _ in ISO_14839_3_ZONE_LIMITS) + ("D",)
#: T_sigma (s, per DOF) of steps 1 and 2: the paper's 5 ms on every DOF, not the controller's
#: default. The bias of the k_i/k_s fit (`TABLE_EXCITATION`) grows with how hard the loop
#: answers the sensor noise (the margin tuning's 2.7-3 ms: 3-4x more, k_s of z and the tilts
#: 5-10 % low), so the procedure identifies at one stated tuning; step 3 then chooses the tuning.
IDENTIFICATION_T_SIGMA_S = (PAPER_T_SIGMA_S,) * 5
#: T_sigma scan (s) of step 3 (from the admissible bound up)
T_SIGMA_SCAN_S = (2.5e-3, 3e-3, 4e-3, 5e-3, 6e-3, 8e-3)
#: random binary force command of step 1 as a share of the force limit per DOF (x, y carry one
#: radial sensor each: more excitation against the noise). In closed loop the command carries
#: the controller's answer to the sensor noise, which the measured q'' carries too: a bias of
#: k_i and k_s that falls with the square of the excitation (tilts, seeds 0-7 on RTP1 at
#: `IDENTIFICATION_T_SIGMA_S`: mean -1.0 % at 2 %, -0.35 % at 3 %). 3 % takes the tilts to 0.47
#: of the clearance (trip 0.667; 4 %: 0.63, and a trip on some seeds).
TABLE_EXCITATION = (0.1, 0.1, 0.03, 0.03, 0.03)
#: ... of step 2 (lateral and tilt)
BODY_EXCITATION = (0.1, 0.1, 0.0, 0.02, 0.02)
EXCITATION_SAMPLES = 1500   # per DOF (0.75 s)
BODY_SAMPLES = 12000        # per DOF of step 2 (6 s: the cog height within 3.8 mm over seeds 0-7; 3 s: 5.7)
SWITCH_SAMPLES = 8          # the random binary level holds 4 ms
BODY_TAU_S = 8e-3          # state-variable filter of the cog height fit (against the noise in x'')
#: the chosen tuning is measured with this many noise seeds; the zone reported is that of the
#: worst peak raised by ZONE_ALLOWANCE (1 dB: the peaks of one tuning spread by up to 0.8 dB
#: over seeds 0, 7, 8 on RTP1 with a 900 kg workpiece)
VERIFY_SEEDS = 3
#: step 3's refinement: an axis outside the target zone moves by this much per round (s) ...
REFINE_STEP_S = 0.25e-3
#: ... for at most this many rounds, each measured with VERIFY_SEEDS seeds
REFINE_ROUNDS = 3
ZONE_ALLOWANCE = 10 ** (1.0 / 20)
SETTLE_S = 0.5              # after ready, before the holding force is averaged


def real_table(config, force_law_gain: float = 1.0, workpiece=None) -> TableModel:
    """The simulated table as it really is: the config's force law with every pair's gain a
    times `force_law_gain`, carrying `workpiece` = (mass_kg, cog_m, inertia_kgm2) or None."""
    params = load_parameters(config_path(config))
    params["table.actuators.force_law_a"] = [float(v) * force_law_gain
                                             for v in params["table.actuators.force_law_a"]]
    model = TableModel(TableConfig.from_parameters(params))
    return model.with_payload(*workpiece) if workpiece else model


@dataclass
class CommissionReport:
    """What `commission` found (SI units); `to_dict` is commission.json."""

    table: str
    gain_ratio: np.ndarray
    k_i_q: np.ndarray
    k_s_q: np.ndarray
    fit_residual: np.ndarray
    mass_kg: float
    cog_m: np.ndarray
    inertia_kgm2: np.ndarray
    inertia_about_b_kgm2: np.ndarray
    scan: dict          # {t_sigma_s: {axis: peak_db}}
    scan_frequency_hz: dict
    refinement: list    # [(t_sigma_s (5,), {axis: worst peak_db})]: the verified tunings, in order
    chosen_t_sigma_s: np.ndarray
    chosen_peaks: dict  # {axis: SensitivityPeak}
    target_zone: str
    mode: str
    model_a: np.ndarray
    notes: list = field(default_factory=list)
    curves: dict = field(default_factory=dict)   # {label: (freq (5, n), |S| (5, n))}

    @property
    def zones(self) -> dict:
        return {axis: peak.zone for axis, peak in self.chosen_peaks.items()}

    @property
    def target_met(self) -> bool:
        return all(ZONES.index(z) <= ZONES.index(self.target_zone) for z in self.zones.values())

    def force_law_a(self) -> np.ndarray:
        """The force-law gain a per pair (10,) of the written file (`pair_force_law_a`)."""
        return self.model_a * _pair_ratio(self.gain_ratio)

    def to_dict(self) -> dict:
        return {
            "table": self.table, "mode": self.mode,
            "identified": {
                "current_gain_ratio": self.gain_ratio.tolist(),
                "k_i_q": dict(zip(AXES, self.k_i_q.tolist())),
                "k_s_q": dict(zip(AXES, self.k_s_q.tolist())),
                "fit_residual": dict(zip(AXES, self.fit_residual.tolist())),
                "force_law_a": self.force_law_a().tolist(),
            },
            "workpiece": {"mass_kg": self.mass_kg, "cog_m": self.cog_m.tolist(),
                          "inertia_kgm2": self.inertia_kgm2.tolist(),
                          "inertia_about_b_kgm2_whole_body": self.inertia_about_b_kgm2.tolist()},
            "sensitivity_scan_db": {f"{t * 1e3:g} ms": peaks for t, peaks in self.scan.items()},
            "refinement_db": [{"t_sigma_s": dict(zip(AXES, t.tolist())), "worst_peak_db": peaks}
                              for t, peaks in self.refinement],
            "tuning": {"t_sigma_s": dict(zip(AXES, self.chosen_t_sigma_s.tolist())),
                       "sensitivity": {a: p.to_dict() for a, p in self.chosen_peaks.items()},
                       "target_zone": self.target_zone, "target_met": self.target_met,
                       "slope_db_per_ms": self.slopes()},
            "notes": self.notes,
        }

    def slopes(self) -> dict:
        """d(peak dB)/d(T_sigma ms) per axis at the chosen T_sigma, from the scan's neighbours:
        how much the zone moves if the tuning is off by a millisecond."""
        times = sorted(self.scan)
        out = {}
        for j, axis in enumerate(AXES):
            t = float(self.chosen_t_sigma_s[j])
            i = int(np.argmin([abs(t - x) for x in times]))
            lo, hi = times[max(i - 1, 0)], times[min(i + 1, len(times) - 1)]
            out[axis] = ((self.scan[hi][axis] - self.scan[lo][axis]) / ((hi - lo) * 1e3)
                         if hi > lo else None)
        return out


def _pair_ratio(gain_ratio) -> np.ndarray:
    """alpha per pair (10,): the supporting pairs (M1-M8) take the mean alpha of z and the
    tilts, M9 that of x, M10 that of y."""
    gain_ratio = np.asarray(gain_ratio, dtype=float)
    return np.array([float(np.mean(gain_ratio[2:]))] * 8 + [gain_ratio[0], gain_ratio[1]])


def pair_force_law_a(base: TableModel, gain_ratio) -> np.ndarray:
    """The force-law gain a per pair (10,) that makes the model's k_i the identified one."""
    return np.asarray(base.a, dtype=float) * _pair_ratio(gain_ratio)


def _binary_force(model: TableModel, axes, shares, n_per_axis: int, rng) -> np.ndarray:
    """Random binary levels (+-share of the force limit), one DOF after the other."""
    limit = np.asarray(model.force_limit_q, dtype=float)
    rows = []
    for j in axes:
        levels = rng.choice((-1.0, 1.0), size=-(-n_per_axis // SWITCH_SAMPLES))
        block = np.zeros((n_per_axis, 5))
        block[:, j] = np.repeat(levels, SWITCH_SAMPLES)[:n_per_axis] * shares[j] * limit[j]
        rows.append(block)
    return np.vstack(rows)


def _play(loop: ClosedLoop, f_inject: np.ndarray):
    """The excitation (n, 5) through the controller's own input (`ControllerSide.set_excitation`,
    what controller/excitation does in the graph), one value per sample."""
    k0 = loop.k
    side = loop.side
    side.set_commissioning(True)
    for row in f_inject:
        side.set_excitation(row)
        loop.step()
    side.set_commissioning(False)
    return loop.record().since(k0)


def _rest(loop: ClosedLoop, duration_s: float):
    """Mean command and pose over `duration_s` at rest."""
    k0 = loop.k
    loop.run(duration_s)
    record = loop.record().since(k0)
    return record.f_q.mean(axis=0), record.q_meas.mean(axis=0)


def _lift(loop: ClosedLoop, settle_s: float, timeout_s: float = 3.0) -> None:
    ok, message = loop.request("levitate")
    if not ok:
        raise RuntimeError(f"commission: lift-off refused: {message}")
    loop.run(timeout_s, until=lambda lp: lp.state is MachineState.READY)
    if loop.state is not MachineState.READY:
        raise RuntimeError(f"commission: the table did not reach ready within {timeout_s} s "
                           f"(state {loop.state.value})")
    loop.side.set_reference_shaping(False)
    loop.run(settle_s)     # the integrators settle on the holding force


class LoopTable:
    """The table the procedure works on, offline: a `ClosedLoop` from landed with `plant_model`
    as the real table, its controller at `t_sigma_s` (default `IDENTIFICATION_T_SIGMA_S`).
    `lift`, `rest` (mean command and pose) and `play` (an excitation through the controller's
    input; returns what the controller side saw: q_meas, f_q (n, 5)) are what the procedure
    needs of a table (`amb_analysis.commission_graph.GraphTable` in the graph)."""

    def __init__(self, base: TableModel, plant_model: TableModel, seed: int,
                 t_sigma_s=IDENTIFICATION_T_SIGMA_S):
        self.loop = ClosedLoop(base, plant_model=plant_model,
                               plant_options=PlantOptions(seed=seed), initial_state="landed",
                               controller_settings=ControllerSettings(t_sigma_s=t_sigma_s))

    def lift(self, settle_s: float) -> None:
        _lift(self.loop, settle_s)

    def rest(self, duration_s: float):
        return _rest(self.loop, duration_s)

    def play(self, f_inject: np.ndarray):
        record = _play(self.loop, f_inject)
        return record.q_meas, record.f_q


class Identification(NamedTuple):
    """Steps 1 and 2 of `commission`: the fit (`AxisFit`), k_i, k_s per axis (5,), the
    workpiece's mass (kg), cog (3,) (m, from B; 0 if none found) and (J_x, J_y, J_xy) about its
    own cog (kg m^2), the whole body's inertia about B (3,) and notes."""

    base: TableModel
    fit: object
    k_i_q: np.ndarray
    k_s_q: np.ndarray
    mass_kg: float
    cog_m: np.ndarray
    inertia_kgm2: np.ndarray
    inertia_about_b_kgm2: np.ndarray
    notes: tuple


def identify(model: TableModel, real: TableModel, *, real_empty: TableModel | None = None,
             seed: int = 0, progress=None) -> Identification:
    """Steps 1 and 2 of the module docstring on the offline loop (parameters as `commission`)."""
    base = TableModel(model.config)
    empty = real_empty or TableModel(real.config)
    return identify_on(base, LoopTable(base, empty, seed),
                       lambda: LoopTable(base, real, seed + 1), seed=seed, progress=progress)


def identify_on(base: TableModel, empty, loaded, *, seed: int = 0,
                progress=None) -> Identification:
    """Steps 1 and 2 on tables that offer `lift`, `rest` and `play` (`LoopTable`): `empty` the
    table without the workpiece, `loaded` a callable that returns it with the workpiece on
    (called after step 1), or None (no workpiece step). The tables' controllers run at
    `IDENTIFICATION_T_SIGMA_S` (`LoopTable`; in the graph `commission_graph` sets it)."""
    say = progress or (lambda text: None)
    rng = np.random.default_rng(1000 + seed)
    notes = []
    # 1. the empty table: current gain and stiffness per axis, its holding force
    say("table: levitating empty, force steps per axis")
    empty.lift(SETTLE_S)
    f_empty, q_empty = empty.rest(0.25)
    q_meas, f_q = empty.play(_binary_force(base, range(5), TABLE_EXCITATION, EXCITATION_SAMPLES,
                                           rng))
    fit = fit_gain_and_stiffness(base, q_meas, f_q)
    k_i = fit.gain_ratio * np.asarray(base.k_i_q)
    k_s = np.diag(fit.stiffness_q).copy()
    inertia = np.asarray(base.inertia_kgm2, dtype=float)
    if loaded is None:
        notes.append("no workpiece step: the table as it is was identified")
        return Identification(base, fit, k_i, k_s, 0.0, np.zeros(3), np.zeros(3), inertia,
                              tuple(notes))

    # 2. the workpiece: mass and cog from the holding force, the height from an excitation
    say("workpiece: lift-off, holding force, lateral and tilt excitation")
    table = loaded()
    table.lift(SETTLE_S)
    f_hold, q_hold = table.rest(0.5)
    # relative to the empty table's holding force: the magnets' own force cancels
    payload = payload_from_holding_force(base, f_hold, q_hold, gain_ratio=fit.gain_ratio,
                                         empty=(f_empty, q_empty))
    mass, cog = payload.mass_kg, payload.cog_m.copy()
    if mass > 0.01 * base.max_payload_kg:
        total = base.mass_kg + mass
        r_xy = (base.mass_kg * np.asarray(base.r_bc_m[:2]) + mass * cog[:2]) / total
        q_meas, f_q = table.play(_binary_force(base, (0, 1, 3, 4), BODY_EXCITATION,
                                               BODY_SAMPLES, rng))
        body = fit_cog_height(base, q_meas, f_q, fit, total, r_xy, tau_s=BODY_TAU_S)
        cog[2] = (total * body.r_z_m - base.mass_kg * float(base.r_bc_m[2])) / mass
        inertia = body.inertia_kgm2
        # the workpiece's own (J_x, J_y, J_xy) about its cog: the body's less the rotor's and
        # the point mass's (parallel-axis theorem); J_x, J_y not below 0
        own = inertia - np.asarray(base.with_payload(mass, cog).inertia_kgm2, dtype=float)
        own[:2] = np.maximum(own[:2], 0.0)
    else:
        mass, cog, own = 0.0, np.zeros(3), np.zeros(3)
        notes.append("no workpiece found (holding force within 1 % of the rated payload of the "
                     "empty table's)")
    return Identification(base, fit, k_i, k_s, float(mass), cog, own,
                          np.asarray(inertia, dtype=float), tuple(notes))


def commission(model: TableModel, real: TableModel, *, real_empty: TableModel | None = None,
               mode: str = "cascade", target_zone: str = "A", seed: int = 0,
               t_sigma_scan_s=T_SIGMA_SCAN_S, sensitivity_period_s: float = 1.0,
               progress=None) -> CommissionReport:
    """Run the procedure of the module docstring.

    Parameters
    ----------
    model : TableModel
        The controller's model (the table config, no workpiece).
    real : TableModel
        The plant: the real table with its workpiece (`real_table`).
    real_empty : TableModel, optional
        The real table without the workpiece, for step 1 (default: `real` without payload,
        i.e. built from its config).
    """
    if target_zone not in ZONES:
        raise ValueError(f"target_zone: expected one of {', '.join(ZONES)}, got {target_zone!r}")
    found = identify(model, real, real_empty=real_empty, seed=seed, progress=progress)
    known = identified_model(found)
    excitation = Multisine.log_spaced(found.base.sample_time_s, sensitivity_period_s, 4.0, 150.0,
                                      24, amplitude=0.02 * np.asarray(found.base.clearance_q_m),
                                      n_inputs=5, simultaneous=True)
    return tune(found, lambda t_sigma, i: _sensitivity(known, real, mode, t_sigma, excitation,
                                                       seed + i),
                mode=mode, target_zone=target_zone, t_sigma_scan_s=t_sigma_scan_s,
                progress=progress)


def identified_model(found: Identification) -> TableModel:
    """The model the written file gives the nodes: the identified force law, the workpiece."""
    base = found.base
    identified = TableModel(base.config.replace(
        {"table.actuators.force_law_a": pair_force_law_a(base, found.fit.gain_ratio).tolist()}))
    return (identified.with_payload(found.mass_kg, found.cog_m, found.inertia_kgm2)
            if found.mass_kg > 0.0 else identified)


def tune(found: Identification, measure, *, mode: str, target_zone: str = "A",
         t_sigma_scan_s=T_SIGMA_SCAN_S, progress=None, notes=()) -> CommissionReport:
    """Step 3: `measure(t_sigma, i)` -> ({axis: SensitivityPeak}, (freq, |S|)) the sensitivity
    with T_sigma (one value or five) and noise run i; the scan, the choice per axis, the chosen
    tuning measured `VERIFY_SEEDS` times; the report of steps 1-3."""
    if target_zone not in ZONES:
        raise ValueError(f"target_zone: expected one of {', '.join(ZONES)}, got {target_zone!r}")
    say = progress or (lambda text: None)
    base, fit = found.base, found.fit
    notes = list(found.notes) + list(notes)
    bound = t_sigma_min_s(base)
    scan, freqs, curves = {}, {}, {}
    for t_sigma in t_sigma_scan_s:
        if t_sigma < bound:
            notes.append(f"T_sigma {t_sigma * 1e3:g} ms below the bound {bound * 1e3:.2f} ms: "
                         "not scanned")
            continue
        say(f"sensitivity at T_sigma = {t_sigma * 1e3:g} ms")
        peaks, curve = measure(t_sigma, 0)
        scan[t_sigma] = {a: p.peak_db for a, p in peaks.items()}
        freqs[t_sigma] = {a: p.frequency_hz for a, p in peaks.items()}
        curves[f"{t_sigma * 1e3:g} ms"] = curve
    if not scan:
        raise ValueError("t_sigma_scan_s: no value at or above the bound")
    chosen = np.array([_choose(scan, axis, target_zone) for axis in AXES])
    chosen, chosen_peaks, curves["chosen"], refinement = _refine(
        chosen, scan, measure, target_zone, t_sigma_min_q_s(base), say)
    report = CommissionReport(
        table=base.name, gain_ratio=fit.gain_ratio, k_i_q=found.k_i_q, k_s_q=found.k_s_q,
        fit_residual=fit.residual, mass_kg=float(found.mass_kg), cog_m=found.cog_m,
        inertia_kgm2=found.inertia_kgm2,
        inertia_about_b_kgm2=np.asarray(found.inertia_about_b_kgm2, dtype=float), scan=scan,
        scan_frequency_hz=freqs, refinement=refinement, chosen_t_sigma_s=chosen,
        chosen_peaks=chosen_peaks,
        target_zone=target_zone, mode=mode, model_a=np.asarray(base.a, dtype=float),
        notes=notes, curves=curves)
    if not report.target_met:
        report.notes.append(f"zone {target_zone} not reached on every axis with the laws "
                            f"offered (per-axis T_sigma, refined {len(report.refinement) - 1} "
                            f"times); the tuning written is the measured one with the fewest "
                            f"axes outside it")
    return report


def _verified(t_sigma, measure, say):
    """The tuning measured with VERIFY_SEEDS noise runs: per axis the worst peak, its zone with
    the allowance for the measurement's spread; the first run's curves."""
    say(f"sensitivity with T_sigma ({', '.join(f'{t * 1e3:g}' for t in t_sigma)}) ms "
        f"({VERIFY_SEEDS} noise seeds)")
    runs = [measure(tuple(t_sigma.tolist()), i) for i in range(VERIFY_SEEDS)]
    peaks = {}
    for axis in AXES:
        worst = max((p[axis] for p, _ in runs), key=lambda p: p.peak)
        peaks[axis] = SensitivityPeak(worst.peak, worst.peak_db, worst.frequency_hz,
                                      iso14839_zone(worst.peak * ZONE_ALLOWANCE))
    return peaks, runs[0][1]


def _refine(chosen, scan, measure, target_zone, bound_q, say):
    """The scan's choice verified, and refined (module docstring, step 3): (t_sigma (5,),
    {axis: SensitivityPeak}, curves, [(t_sigma, {axis: peak_db})]). Of the tunings measured,
    the first with the fewest axes outside the target zone."""
    times = sorted(scan)
    limit = ZONES.index(target_zone)
    t_sigma, tried, best = chosen.astype(float), [], None
    # per axis the direction towards the lower peak of the scan's neighbours of its choice
    step = np.zeros(len(AXES))
    for j, axis in enumerate(AXES):
        i = times.index(float(chosen[j]))
        lower, upper = times[max(i - 1, 0)], times[min(i + 1, len(times) - 1)]
        step[j] = -REFINE_STEP_S if scan[lower][axis] <= scan[upper][axis] else REFINE_STEP_S
    for _ in range(REFINE_ROUNDS + 1):
        peaks, curve = _verified(t_sigma, measure, say)
        tried.append((t_sigma.copy(), {a: p.peak_db for a, p in peaks.items()}))
        missed = [j for j, a in enumerate(AXES) if ZONES.index(peaks[a].zone) > limit]
        if best is None or len(missed) < best[0]:
            best = (len(missed), t_sigma.copy(), peaks, curve)
        if not missed:
            break
        moved = t_sigma.copy()
        moved[missed] = np.maximum(t_sigma[missed] + step[missed], bound_q[missed])
        if np.array_equal(moved, t_sigma):
            break
        t_sigma = moved
    return best[1], best[2], best[3], tried


def _sensitivity(known, real, mode, t_sigma, excitation, seed):
    settings = ControllerSettings(mode=mode, t_sigma_s=t_sigma)
    frf = sensitivity_frf(excitation, n_periods=2, model=known, plant_model=real,
                          settings=settings, seed=seed)
    freq, diag = frf.diagonal()
    return sensitivity_peaks(frf), (freq, np.abs(diag))


def _choose(scan: dict, axis: str, target_zone: str) -> float:
    """The largest T_sigma whose peak on `axis`, with the allowance, is in the target zone, else
    the one with the lowest peak."""
    limit = dict(ISO_14839_3_ZONE_LIMITS).get(target_zone)
    meeting = [t for t, peaks in scan.items()
               if limit is None or 10 ** (peaks[axis] / 20) * ZONE_ALLOWANCE < limit]
    if meeting:
        return max(meeting)
    return min(scan, key=lambda t: scan[t][axis])


def write_outputs(report: CommissionReport, outdir, table_config: str = "") -> dict:
    """commission.yaml, commission.json and sensitivity.png in `outdir`; returns their paths."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = {name: outdir / name for name in ("commission.yaml", "commission.json",
                                              "sensitivity.png")}
    a = ", ".join(f"{v:.6e}" for v in report.force_law_a())
    t_sigma = ", ".join(f"{t:g}" for t in report.chosen_t_sigma_s)
    cog = ", ".join(f"{v:.4f}" for v in report.cog_m)
    zones = ", ".join(f"{axis} {zone}" for axis, zone in report.zones.items())
    inertia = ", ".join(f"{v:.2f}" for v in report.inertia_kgm2)
    lines = [
        f"# written by amb commission for {report.table}: load after the table config,",
        (f"#   --ros-args --params-file {table_config or 'config/<table>.yaml'} "
         f"--params-file {paths['commission.yaml'].name}"),
        "# identified: current gain alpha (real / model) per axis "
        + ", ".join(f"{v:.4f}" for v in report.gain_ratio),
        f"# sensitivity with this tuning: {zones} (target {report.target_zone})",
        "/**:",
        "  ros__parameters:",
        "    table:",
        "      actuators:",
        f"        force_law_a: [{a}]   # N m^2/A^2: the config's a x the identified alpha",
        "/**/controller:",
        "  ros__parameters:",
        f"    mode: \"{report.mode}\"",
        f"    t_sigma: [{t_sigma}]   # s, per axis (dx, dy, dz, phi_x, phi_y)",
        "    workpiece:",
        f"      mass_kg: {report.mass_kg:.2f}",
        f"      cog_m: [{cog}]",
        f"      inertia_kgm2: [{inertia}]   # J_x, J_y, J_xy about its own cog",
    ]
    paths["commission.yaml"].write_text("\n".join(lines) + "\n", encoding="utf-8")
    data = report.to_dict()
    data["files"] = {k: str(v) for k, v in paths.items()}
    paths["commission.json"].write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    _plot(report, paths["sensitivity.png"])
    return {k: str(v) for k, v in paths.items()}


def _plot(report: CommissionReport, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 5, figsize=(17, 3.6), sharey=True)
    for j, (ax, axis) in enumerate(zip(axes, AXES)):
        for label, (freq, mag) in report.curves.items():
            style = ({"color": "k", "lw": 2.0} if label == "chosen"
                     else {"lw": 0.8, "alpha": 0.7})
            ax.semilogx(freq[j], 20 * np.log10(mag[j]), label=label, **style)
        for zone, limit in ISO_14839_3_ZONE_LIMITS:
            ax.axhline(20 * np.log10(limit), ls=":", color="grey")
            ax.text(4.2, 20 * np.log10(limit) - 1.2, f"{zone}/", fontsize=7, color="grey")
        ax.set_title(f"{axis}: {report.chosen_t_sigma_s[j] * 1e3:g} ms, zone "
                     f"{report.chosen_peaks[axis].zone}")
        ax.set_xlabel("f [Hz]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("|S| [dB]")
    axes[-1].legend(fontsize=7, title="T_sigma")
    fig.suptitle(f"{report.table}: sensitivity per axis (ISO 14839-3), {report.mode}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_commission_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "commission", help="identify k_i, k_s, the workpiece; choose per-axis tuning; write a "
                           "params file, a JSON report and a plot",
        description="Commissioning on the offline closed loop: lift-off, k_i and k_s per axis "
                    "from force (current) steps, mass and centre of gravity from the holding "
                    "force and an excitation, the sensitivity per axis over a T_sigma scan, "
                    "per-axis T_sigma for the target zone; writes commission.yaml (load with "
                    "--params-file after the table config), commission.json, sensitivity.png.",
        epilog="exit status: 0 target zone met on every axis, 1 not met (files written), "
               "2 invalid arguments")
    p.add_argument("outdir", metavar="OUTDIR")
    p.add_argument("--config", default="rtp1", help="table config (rtp1, rtp2 or a file)")
    p.add_argument("--mode", default="cascade", choices=("cascade", "decoupled", "sliding_mode"))
    p.add_argument("--target-zone", default="A", choices=ZONES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--t-sigma-scan", type=float, nargs="+", default=None, metavar="MS",
                   help="T_sigma values of the sensitivity scan (ms; default "
                        + " ".join(f"{t * 1e3:g}" for t in T_SIGMA_SCAN_S) + ")")
    p.add_argument("--real-force-law-gain", type=float, default=1.0, metavar="RATIO",
                   help="the simulated real table: every pair's force-law gain a times RATIO "
                        "(hidden from the procedure)")
    p.add_argument("--real-workpiece", type=float, nargs=4, default=None,
                   metavar=("KG", "X", "Y", "Z"),
                   help="the simulated real table carries this workpiece (hidden from the "
                        "procedure): mass and cog relative to B")
    p.add_argument("--graph", action="store_true",
                   help="against the running graph (amb run) in --namespace instead of the "
                        "offline loop: excitation through controller/excitation, q and F_q from "
                        "sensors/position and controller/command; --config is the table config "
                        "the graph runs")
    p.add_argument("--namespace", default="amb", help="--graph: the graph's namespace")
    p.add_argument("--sim-workpiece", type=float, nargs=4, default=None,
                   metavar=("KG", "X", "Y", "Z"),
                   help="--graph on the simulator: after step 1 the table lands, this workpiece "
                        "is put on it (plant_sim/workpiece) and it lifts off again; without it "
                        "only the table as it is is identified (no workpiece step)")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S",
                   help="--graph: wall time any one step may take")
    p.set_defaults(func=_run_commission)


def _run_commission(args) -> int:
    import sys

    from amb_loop.sim import load_model

    model = load_model(args.config)
    scan = T_SIGMA_SCAN_S if args.t_sigma_scan is None else tuple(
        t * 1e-3 for t in args.t_sigma_scan)
    progress = lambda text: print(f"[commission] {text}", file=sys.stderr)
    if args.graph:
        if args.real_workpiece or args.real_force_law_gain != 1.0:
            print("amb commission: --real-* simulate a table offline; with --graph the table is "
                  "the graph's", file=sys.stderr)
            return 2
        report = _commission_graph(args, model, scan, progress)
    else:
        if args.sim_workpiece:
            print("amb commission: --sim-workpiece needs --graph", file=sys.stderr)
            return 2
        report = _commission_offline(args, model, scan, progress)
    files = write_outputs(report, args.outdir, str(config_path(args.config)))
    data = report.to_dict()
    data["files"] = files
    json.dump(data, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0 if report.target_met else 1


def _commission_graph(args, model, scan, progress) -> CommissionReport:
    import rclpy

    from .commission_graph import CommissionSession, commission_graph

    context = rclpy.Context()
    rclpy.init(context=context)
    session = CommissionSession(context, args.namespace, timeout_s=args.timeout,
                                sample_time_s=model.sample_time_s)
    try:
        load = None
        if args.sim_workpiece:
            mass, *cog = args.sim_workpiece
            load = lambda: session.put_workpiece(mass, cog)
        return commission_graph(session, model, load_workpiece=load, mode=args.mode,
                                target_zone=args.target_zone, seed=args.seed,
                                t_sigma_scan_s=scan, progress=progress)
    finally:
        session.close()
        rclpy.try_shutdown(context=context)


def _commission_offline(args, model, scan, progress) -> CommissionReport:
    workpiece = None
    if args.real_workpiece:
        mass, *cog = args.real_workpiece
        workpiece = (mass, tuple(cog), (0.0, 0.0, 0.0))
    real = real_table(args.config, args.real_force_law_gain, workpiece)
    return commission(model, real, mode=args.mode, target_zone=args.target_zone,
                      seed=args.seed, t_sigma_scan_s=scan, progress=progress)
