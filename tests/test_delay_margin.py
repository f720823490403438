"""The default T_sigma follows the command delay: answers that come later than the observer
predicts (a host that is late) are held, on the full plant with noise, for every seed tried.

A host given d = 2 periods to answer is one that can be late; a late answer acts one or more
samples after the instant the observer predicted for, a delay the controller does not know
(`PlantOptions.command_delay_samples` above the model's, sustained here: harder than the bursts
of a real run). `default_t_sigma_s`: the margin tuning at d = 1, the paper's 5 ms from d = 2 on.
"""

import os

import numpy as np
import pytest
import rclpy

from amb_controller.composition import ControllerSide
from amb_controller.node import ControllerNode
from amb_controller.parameters import (
    DELAYED_T_SIGMA_S,
    MARGIN_T_SIGMA_S,
    ControllerSettings,
    default_t_sigma_s,
)
from amb_loop.closed_loop import ClosedLoop
from amb_model import holding_force_q
from amb_model.config import TableConfig, load_parameters
from amb_model.configs import config_path
from amb_model.model import TableModel
from amb_plant_sim.plant import PlantOptions

SEEDS = (0, 1, 2, 3)
RUN_S = 0.6                  # the first half settles from the start, the second is judged
# of the clearance per DOF: held (seeds 0-5: on time 1.1-1.5 % in cascade, 2.8-3.8 % in sliding
# mode; late as tested 1.3-4.6 %); a loop that does not hold passes the trip (82-95 %)
HELD_FRACTION = 0.10
TRIP_FRACTION = 2.0 / 3.0    # the supervisor's displacement trip (trips are off in these runs)


def model_with_delay(d: int, config: str = "rtp1") -> TableModel:
    values = load_parameters(config_path(config))
    values["table.command_delay_samples"] = d
    return TableModel(TableConfig.from_parameters(values))


def worst_share_of_clearance(model, plant_delay: int, settings: ControllerSettings | None,
                             seed: int) -> float:
    """Largest |q| / clearance over the DOF in the second half of a run levitating at rest, the
    plant's answers acting `plant_delay` samples after their sample (the model's delay is what
    the observer predicts over)."""
    loop = ClosedLoop(model, plant="full",
                      plant_options=PlantOptions(seed=seed, command_delay_samples=plant_delay),
                      controller_settings=settings, initial_state="levitating",
                      reference_shaping=False, trips=False, f_hold_q=holding_force_q(model))
    loop.run(RUN_S)
    q = loop.record().q
    return float(np.max(np.abs(q[q.shape[0] // 2:]) / np.asarray(model.clearance_q_m)))


def test_the_default_follows_the_command_delay():
    d1, d2, d3 = model_with_delay(1), model_with_delay(2), model_with_delay(3)
    assert default_t_sigma_s(d1) == MARGIN_T_SIGMA_S
    assert default_t_sigma_s(d2) == default_t_sigma_s(d3) == DELAYED_T_SIGMA_S == (5e-3,) * 5
    # the composition's default, which the offline loop and the node both use
    assert ControllerSide(d1).settings.t_sigma_s == MARGIN_T_SIGMA_S
    assert ControllerSide(d2).settings.t_sigma_s == DELAYED_T_SIGMA_S


@pytest.mark.parametrize("delay", [1, 2])
def test_the_controller_node_declares_the_default_of_its_table_s_delay(tmp_path, delay):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
               args=["--ros-args", "--params-file", str(config_path("rtp1")),
                     "-p", f"table.command_delay_samples:={delay}",
                     "-p", f"record_dir:={tmp_path / 'records'}"])
    try:
        node = ControllerNode(context=ctx)
        try:
            expected = MARGIN_T_SIGMA_S if delay == 1 else DELAYED_T_SIGMA_S
            assert tuple(node.get_parameter("t_sigma").value) == expected
            assert node.side.settings.t_sigma_s == expected
            assert f"a command delay of {delay}" in node.describe_parameter(
                "t_sigma").description
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


@pytest.mark.parametrize("mode, late", [("cascade", 1), ("cascade", 2), ("decoupled", 1),
                                        ("decoupled", 2), ("sliding_mode", 1)])
def test_at_two_samples_the_default_holds_answers_that_come_late(mode, late):
    """d = 2, the default (5 ms): answers `late` samples later than predicted, sustained, are
    held in every seed."""
    model = model_with_delay(2)
    settings = ControllerSettings(mode=mode, t_sigma_s=default_t_sigma_s(model))
    worst = [worst_share_of_clearance(model, 2 + late, settings, seed) for seed in SEEDS]
    assert max(worst) < HELD_FRACTION, worst


def test_at_one_sample_the_margin_tuning_holds_an_answer_a_sample_late():
    model = model_with_delay(1)
    worst = [worst_share_of_clearance(model, 2, None, seed) for seed in SEEDS]
    assert max(worst) < HELD_FRACTION, worst


def test_at_two_samples_the_margin_tuning_has_no_sample_to_spare():
    """Why the default changes with d: at d = 2 the margin tuning, its answers one sample later
    than predicted, goes beyond the displacement trip in every seed."""
    model = model_with_delay(2)
    settings = ControllerSettings(t_sigma_s=MARGIN_T_SIGMA_S)
    on_time = [worst_share_of_clearance(model, 2, settings, seed) for seed in SEEDS[:2]]
    late = [worst_share_of_clearance(model, 3, settings, seed) for seed in SEEDS[:2]]
    assert max(on_time) < HELD_FRACTION, on_time
    assert min(late) > TRIP_FRACTION, late
