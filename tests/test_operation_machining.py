"""Machining forces against hand-computed values: one milling tooth, the mean slotting force,
the drilling thrust through the shared drilling model, and the program's placement."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from amb_plant_sim.drilling import DrillingProcess, drilling_force_q
from amb_plant_sim.machining import (
    Drilling,
    MachiningProgram,
    MillingProcess,
    generalised_force_q,
)

P = (0.3, -0.2, 0.25)


def test_one_tooth_at_ninety_degrees_by_hand():
    # one tooth, full slot, tooth at phi = 90 deg at t = 0.25 rev / n
    mill = MillingProcess(teeth=1, spindle_rpm=600.0, width_m=0.08, diameter_m=0.08,
                          immersion="up", depth_m=2e-3, feed_per_tooth_m=0.1e-3,
                          specific_cutting_force_pa=2000e6, radial_force_ratio=0.3,
                          axial_force_ratio=0.2, position_m=P, entry_s=0.0)
    t = 0.25 / 10.0
    f_t = 2000e6 * 2e-3 * 0.1e-3              # 400 N, chip h = f_z sin 90 deg
    f_r = 0.3 * f_t
    # on the cutter (feed, normal) = (-F_t cos - F_r sin, F_t sin - F_r cos) = (-F_r, F_t);
    # the workpiece feels the opposite, and the axial force presses it down
    expected = np.array([f_r, -f_t, -0.2 * f_t])
    assert_allclose(mill.force_on_table(t)[0], expected, rtol=1e-9)
    p = np.array(P)
    moment = np.cross(p, expected)
    assert_allclose(mill.force_q(t), np.r_[expected, moment[:2]], rtol=1e-9)
    assert mill.force_q(t).shape == (5,)
    assert mill.force_q(np.array([t, t])).shape == (2, 5)
    # outside the cut (phi = 270 deg) no force
    assert_allclose(mill.force_q(0.75 / 10.0), np.zeros(5), atol=1e-9)


def test_mean_slotting_force_over_a_revolution():
    z, a_p, f_z, k_c, k_r, k_a = 4, 3e-3, 0.12e-3, 1800e6, 0.35, 0.25
    mill = MillingProcess(teeth=z, spindle_rpm=1200.0, width_m=0.05, diameter_m=0.05,
                          immersion="up", depth_m=a_p, feed_per_tooth_m=f_z,
                          specific_cutting_force_pa=k_c, radial_force_ratio=k_r,
                          axial_force_ratio=k_a, feed_direction_deg=90.0, entry_s=0.0)
    t = (np.arange(200000) + 0.5) / 200000 / 20.0    # one revolution at 20 rev/s
    mean = mill.force_on_table(t).mean(axis=0)
    # on the cutter: feed -z a_p f_z k_r k_c / 4, normal +z a_p f_z k_c / 4 (Altintas);
    # feed along +y here, the normal along -x
    feed = z * a_p * f_z * k_r * k_c / 4
    normal = -z * a_p * f_z * k_c / 4
    axial = -k_a * k_c * a_p * f_z * z / math.pi
    assert_allclose(mean, [-normal, feed, axial], rtol=1e-5)
    assert mill.tooth_passing_hz == pytest.approx(80.0)


def test_milling_refuses_invalid_parameters():
    with pytest.raises(ValueError, match="width_m"):
        MillingProcess(width_m=0.2, diameter_m=0.1)
    with pytest.raises(ValueError, match="teeth"):
        MillingProcess(teeth=0)
    with pytest.raises(ValueError, match="immersion"):
        MillingProcess(immersion="sideways")


def test_drilling_is_the_shared_model_with_its_thrust():
    process = DrillingProcess(hole_position_m=P, start_s=0.0, entry_s=0.1, end_s=2.0)
    drill = Drilling(process)
    t = np.linspace(0.0, 2.5, 101)
    assert_allclose(drill.force_q(t), drilling_force_q(process, t))
    # full engagement, thrust ripple at zero: F_z = -F_f = -0.5 k_c (D/2) f_n sin(59 deg)
    thrust = 0.5 * 2000e6 * 0.015 * 0.1e-3 * math.sin(math.radians(59.0))
    t_zero = 1.0 / 8.0                     # sin(2 * 2 pi 8 Hz t) = 0, cos(w) = 1
    f = drill.force_q(t_zero + 0.5)
    assert f[2] == pytest.approx(-thrust, rel=1e-9)
    force = np.array([0.08 * thrust, 0.10 * thrust, -thrust])
    assert_allclose(f, generalised_force_q(P, force)[0], rtol=1e-9)


def test_program_places_drill_then_mill_and_sums_only_the_active_step():
    drill = DrillingProcess(hole_position_m=P, entry_s=0.1)
    mill = MillingProcess(position_m=(-0.35, 0.2, 0.25))
    prog = MachiningProgram.sequence([("drill", drill, 2.0), ("mill", mill, 2.0)],
                                     start_s=1.0, pause_s=0.2)
    assert [(s.name, s.start_s, s.end_s) for s in prog.steps] == [("drill", 1.0, 3.0),
                                                                 ("mill", 3.2, 5.2)]
    assert prog.end_s == pytest.approx(5.2)
    assert prog.active(2.0) == "drill" and prog.active(4.0) == "mill" and prog.active(3.1) is None
    assert_allclose(prog.force_q(0.5), np.zeros(5))
    assert_allclose(prog.force_q(3.1), np.zeros(5), atol=1e-9)
    assert_allclose(prog.force_q(6.0), np.zeros(5))
    placed_drill = prog.steps[0].process
    assert_allclose(prog.force_q(2.0), placed_drill.force_q(2.0))
    assert_allclose(prog.force_q(4.0), prog.steps[1].process.force_q(4.0))
    # the ramps stay inside the windows
    assert np.all(np.abs(prog.force_q(np.array([1.0, 3.0, 3.2, 5.2]))) < 1e-9)
    with pytest.raises(ValueError, match="duration"):
        MachiningProgram.sequence([("drill", drill, 0.0)])
